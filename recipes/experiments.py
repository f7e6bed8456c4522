"""Run the paper's comparison (HER vs HER+EBP vs HER+PER) as resumable background jobs.

    python recipes/experiments.py --env fetch_push --arms uniform ebp per --seeds 1 2 3 --epochs 30
    python recipes/experiments.py --env fetch_push fetch_pick_and_place hand_egg \
        --epochs fetch_push=30 fetch_pick_and_place=50 hand_egg=10   # epochs per env
    python recipes/experiments.py --export        # only copy the logs of every run to results/
    python recipes/experiments.py --algo sac --arms uniform ebp --epochs 40  # runs/sac, results_sac

Each job is ``ddpg_her_ebp.py env=<env> sampler=<arm> seed=<k> epochs=<n>`` with its checkpoints
in ``runs/<env>/<arm>/seed<k>``, at most ``--parallel`` at once. Running this again resumes every
unfinished job; Ctrl-C (or SIGTERM) makes the jobs checkpoint and stop. After every job, and with
``--export``, the committed part of each run (CSV logs, ``config.yaml``, ``summary.json``) goes to
``results/<env>/<arm>/seed<k>/``, which ``recipes/report.py`` reads.

Details: docs/recipe.md (Experiments and report).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from run_lock import lock_holder

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "recipes" / "ddpg_her_ebp.py"


@dataclass
class Job:
    env: str
    arm: str
    seed: int
    epochs: int
    overrides: list[str] = field(default_factory=list)
    runs: Path = ROOT / "runs"
    results: Path = ROOT / "results"

    @property
    def name(self) -> str:
        return f"{self.env}/{self.arm}/seed{self.seed}"

    @property
    def run_dir(self) -> Path:
        return self.runs / self.name

    @property
    def result_dir(self) -> Path:
        return self.results / self.name

    def args(self) -> list[str]:
        return [
            f"env={self.env}",
            f"sampler={self.arm}",
            f"seed={self.seed}",
            f"epochs={self.epochs}",
            f"run_dir={_short(self.run_dir)}",
            *self.overrides,
        ]


def _short(path: Path) -> str:
    """``path`` relative to the repository when inside it (so commands read as typed)."""
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def last_value(run_dir: Path, metric: str) -> float | None:
    path = run_dir / "scalars" / f"{metric}.csv"
    if not path.is_file():
        return None
    rows = list(csv.reader(path.open()))
    return float(rows[-1][1]) if rows else None


def epochs_done(run_dir: Path) -> int:
    """Epochs of the last checkpoint (0 without one); the checkpoint's own counter."""
    if not (run_dir / "checkpoint.pt").is_file():
        return 0
    import torch  # only here: the runner itself needs no torch

    checkpoint = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    return int(checkpoint["progress"]["epoch"])


def command_for(job: Job) -> list[str]:
    """The recipe command that continues ``job`` from where its run_dir stands."""
    base = [sys.executable, str(RECIPE), *job.args()]
    if (job.run_dir / "checkpoint.pt").is_file():
        return [*base, f"resume={_short(job.run_dir)}"]
    if job.run_dir.exists():  # died before its first checkpoint: nothing to resume
        shutil.rmtree(job.run_dir)
    return base


def _read_summary(job: Job) -> dict:
    path = job.result_dir / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else {"commands": []}


def _write_summary(job: Job, summary: dict) -> None:
    job.result_dir.mkdir(parents=True, exist_ok=True)
    (job.result_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def record_start(job: Job, command: list[str]) -> None:
    """Adds ``command`` to the run's summary, status ``running``, before the job starts.

    A runner killed outright (the session ends) never exports; the summary then still names
    every command that ran, and says the run did not stop cleanly.
    """
    summary = _read_summary(job)
    summary["commands"].append(" ".join(["python", _short(RECIPE), *command[2:]]))
    summary["status"] = "running"
    _write_summary(job, summary)


def export(job: Job, status: str) -> None:
    """Copies the committed part of ``job``'s run to ``results/`` and writes its summary.

    A job that died before writing its config has nothing to copy, but its summary (from
    :func:`record_start`) still gets the final status, so it does not stay ``running``.
    """
    out = job.result_dir
    if (job.run_dir / "config.yaml").is_file():
        if (job.run_dir / "scalars").is_dir():
            shutil.copytree(job.run_dir / "scalars", out / "scalars", dirs_exist_ok=True)
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy2(job.run_dir / "config.yaml", out / "config.yaml")
    elif not (out / "summary.json").is_file():
        return  # never started: nothing to export
    summary = _read_summary(job)
    success = []
    if (out / "scalars" / "test" / "success.csv").is_file():
        success = [
            float(v) for _, v in csv.reader((out / "scalars" / "test" / "success.csv").open())
        ]
    done = epochs_done(job.run_dir)
    summary.update(
        env=job.env,
        arm=job.arm,
        seed=job.seed,
        epochs_planned=job.epochs,
        epochs_done=done,
        status=status if status == "crashed" else ("finished" if done >= job.epochs else "partial"),
        test_success_last=success[-1] if success else None,
        test_success_best=max(success) if success else None,
        env_steps=last_value(out, "progress/env_steps"),
        wall_s=last_value(out, "time/wall"),
        exported=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )
    _write_summary(job, summary)


def run(jobs: list[Job], parallel: int) -> int:
    """Run the unfinished ``jobs``, ``parallel`` at a time; Ctrl-C or SIGTERM stops them (each
    checkpoints) and starts no more. The exit code: 1 if a job crashed, else 128 + the signal
    if stopped (130 for Ctrl-C), else 0."""

    def finished(job: Job) -> None:
        print(f"finished: {job.name}")
        export(job, "finished")

    todo = [job for job in jobs if epochs_done(job.run_dir) < job.epochs]
    for job in jobs:
        if job not in todo:
            finished(job)
    running: dict[str, tuple[Job, subprocess.Popen]] = {}
    stopping = 0  # the signal that stopped the runner, once one has

    def stop(signum, frame):
        nonlocal stopping
        stopping = stopping or signum
        for _, process in running.values():
            process.send_signal(signal.SIGINT)  # the recipe checkpoints on Ctrl-C

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    failures = 0
    while (todo and not stopping) or running:
        while todo and not stopping and len(running) < parallel:
            job = todo.pop(0)
            holder = lock_holder(job.run_dir)
            if holder is not None:  # another chain (or a terminal) runs it now: leave it be
                print(f"skipped:  {job.name} (run_dir {job.run_dir} is in use by process {holder})")
                continue
            if epochs_done(job.run_dir) >= job.epochs:  # another runner finished it meanwhile
                finished(job)
                continue
            command = command_for(job)
            job.run_dir.parent.mkdir(parents=True, exist_ok=True)
            log = (job.run_dir.parent / f"{job.run_dir.name}.log").open("a")
            print(f"start:    {job.name} ({'resume' if 'resume=' in command[-1] else 'fresh'})")
            record_start(job, command)
            process = subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
            running[job.name] = (job, process)
        time.sleep(5)
        for name, (job, process) in list(running.items()):
            rc = process.poll()
            if rc is None:
                continue
            del running[name]
            status = "crashed" if rc not in (0, 130) else "ok"
            failures += status == "crashed"
            export(job, status)
            done = epochs_done(job.run_dir)
            ended = "finished" if rc == 0 and done >= job.epochs else "stopped"
            print(
                f"{status if status == 'crashed' else ended}:  {name} (exit {rc}, "
                f"{done}/{job.epochs} epochs; log {job.run_dir}.log)"
            )
    if failures:
        return 1
    # stopped: 128 + the signal, as the shell reports it, so that `experiments.py ... && next`
    # does not go on to `next` after a Ctrl-C
    return 128 + stopping if stopping else 0


def epochs_per_env(envs: list[str], values: list[str]) -> dict[str, int]:
    """``["30"]`` -> 30 for every env; ``["fetch_push=30", "hand_egg=10"]`` -> per env."""
    if len(values) == 1 and "=" not in values[0]:
        return dict.fromkeys(envs, int(values[0]))
    pairs = dict(value.split("=", 1) for value in values if "=" in value)
    if len(pairs) != len(values) or set(pairs) != set(envs):
        raise SystemExit(
            f"--epochs {' '.join(values)}: give one number, or ENV=N for each of --env "
            f"{' '.join(envs)}."
        )
    return {env: int(n) for env, n in pairs.items()}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", nargs="+", default=["fetch_push"], help="env presets")
    parser.add_argument("--arms", nargs="+", default=["uniform", "ebp", "per"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument(
        "--epochs",
        nargs="+",
        default=["30"],
        help="epochs of every run (N), or per env (ENV=N ...)",
    )
    parser.add_argument(
        "--algo",
        choices=["ddpg", "td3", "sac"],
        default="ddpg",
        help="the learner (the recipe's algo=); another than ddpg keeps its checkpoints in "
        "runs/<algo>/ and its logs in results_<algo>/ unless --runs/--results are given",
    )
    parser.add_argument("--parallel", type=int, default=2)
    parser.add_argument("--export", action="store_true", help="only export every run in --runs")
    parser.add_argument(
        "--runs", type=Path, default=None, help="checkpoints (not committed; default runs/)"
    )
    parser.add_argument(
        "--results", type=Path, default=None, help="committed logs (default results/)"
    )
    parser.add_argument("overrides", nargs="*", help="extra recipe overrides, key=value")
    args = parser.parse_args()
    if any(o.startswith("algo=") for o in args.overrides):
        raise SystemExit("pass the learner as --algo NAME, not algo=NAME: it also picks the dirs.")
    suffix = "" if args.algo == "ddpg" else args.algo
    args.runs = args.runs or ROOT / "runs" / suffix
    args.results = args.results or ROOT / (f"results_{suffix}" if suffix else "results")
    if args.export:
        from omegaconf import OmegaConf

        for config in sorted(args.runs.glob("*/*/seed*/config.yaml")):
            env, arm, seed = config.parent.relative_to(args.runs).parts
            epochs = int(OmegaConf.load(config).epochs)
            seed = int(seed.removeprefix("seed"))
            export(Job(env, arm, seed, epochs, runs=args.runs, results=args.results), "ok")
            print(f"exported: {env}/{arm}/seed{seed}")
        return
    epochs = epochs_per_env(args.env, args.epochs)
    overrides = list(args.overrides) + ([f"algo={args.algo}"] if args.algo != "ddpg" else [])
    if not any(o.startswith("threads=") for o in overrides):  # the cores shared by the jobs
        overrides.append(f"threads={max(1, len(os.sched_getaffinity(0)) // args.parallel)}")
    jobs = [
        Job(env, arm, seed, epochs[env], overrides, args.runs.absolute(), args.results)
        for env in args.env
        for seed in args.seeds
        for arm in args.arms
    ]
    sys.exit(run(jobs, args.parallel))


if __name__ == "__main__":
    main()
