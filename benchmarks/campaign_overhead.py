"""The run-epoch in campaign mode: two processes side by side, one torch thread each, as the
project's long runs go (two at a time on a 2-core box), each timing the recipe's arms and the
bare loop on the same schedule, interleaved cycle by cycle.

Usage::

    python benchmarks/campaign_overhead.py                      # FetchPush, DDPG + SAC ebp, bare
    python benchmarks/campaign_overhead.py --env fetch_pick_and_place
    python benchmarks/campaign_overhead.py --quick --out /tmp/c  # CI smoke size

Each process builds ``overhead_arms``' arms (the recipe's learner for every ``--algos`` ×
``--samplers``, the DDPG ``ebp`` arm again with ``collector.tensor_policy=false`` unless
``--no-sequential``, again with ``collector.batch_episodes=false`` (one env, episode after
episode: the default before 2026-12-23) unless ``--no-one-env``, and ``bare_ddpg_her.py``,
also on a vector env of a cycle's episodes, as the recipe's default steps them, unless
``--no-one-env``) and runs ``--epochs`` epochs of each, the arms in turn every cycle, each
epoch closed by its test episodes and checkpoint; seconds per run-epoch are split into collect,
sample, update, test and checkpoint. The targets (issue 39; PASS / MISS, never asserted):
the recipe's DDPG ``ebp`` run-epoch ≤ 1.05× the bare loop's, its collection ≤ 1.2× the bare
loop's, SAC's run-epoch ≤ 1.5× DDPG's. Ratios are taken within each process (the same load)
and then their median over the processes. Details: ``docs/benchmarks.md``, Campaign mode.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

TARGETS = (  # (name, numerator arm, denominator arm, phase or "total", threshold)
    ("recipe_run_epoch_vs_bare", "ddpg_ebp", "bare", "total", 1.05),
    ("recipe_collect_vs_bare", "ddpg_ebp", "bare", "collect", 1.2),
    ("sac_run_epoch_vs_ddpg", "sac_ebp", "ddpg_ebp", "total", 1.5),
)
# the DDPG ebp arm once more, its policies stepped as TensorDictSequentials (the recipe before
# collector.tensor_policy): the tensor policy's gain, in the same processes
SEQUENTIAL = ("ddpg_ebp_sequential", "ddpg", "ebp", ("collector.tensor_policy=false",))
# the DDPG ebp arm with one env stepping each cycle's (and each test's) episodes one after the
# other (collector.batch_episodes=false; the default, true, steps them in one vector env), and
# the bare loop stepping its episodes in a vector env as the recipe's default does
ONE_ENV = ("ddpg_ebp_one_env", "ddpg", "ebp", ("collector.batch_episodes=false",))
GAINS = (  # (name, arm, reference arm, phase): ratios reported, no target
    ("tensor_policy_collect_vs_sequential", "ddpg_ebp", "ddpg_ebp_sequential", "collect"),
    ("tensor_policy_run_epoch_vs_sequential", "ddpg_ebp", "ddpg_ebp_sequential", "total"),
    ("sequential_collect_vs_bare", "ddpg_ebp_sequential", "bare", "collect"),
    ("one_env_collect_vs_bare", "ddpg_ebp_one_env", "bare", "collect"),
    ("one_env_run_epoch_vs_bare", "ddpg_ebp_one_env", "bare", "total"),
    ("batched_collect_vs_one_env", "ddpg_ebp", "ddpg_ebp_one_env", "collect"),
    ("batched_test_vs_one_env", "ddpg_ebp", "ddpg_ebp_one_env", "test"),
    ("batched_collect_vs_bare_vector", "ddpg_ebp", "bare_vector", "collect"),
    ("batched_run_epoch_vs_bare_vector", "ddpg_ebp", "bare_vector", "total"),
)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="fetch_push", help="recipe env preset")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--cycles", type=int, help="cycles per epoch (default: the preset's 50)")
    parser.add_argument("--procs", type=int, default=2, help="processes side by side")
    parser.add_argument("--algos", default="ddpg,sac", help="recipe algos, comma-separated")
    parser.add_argument("--samplers", default="ebp", help="recipe samplers, comma-separated")
    parser.add_argument(
        "--no-sequential",
        dest="sequential",
        action="store_false",
        help="leave out the DDPG ebp arm with collector.tensor_policy=false",
    )
    parser.add_argument(
        "--no-one-env",
        dest="one_env",
        action="store_false",
        help="leave out the DDPG ebp arm with collector.batch_episodes=false and the bare loop "
        "on a vector env of a cycle's episodes",
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="FetchReach, 2 cycles of 2 updates")
    parser.add_argument("--out", type=Path, help="folder for the JSON (default benchmarks/results)")
    parser.add_argument(
        "--suffix", default="", help="added to the JSON's name (campaign_overhead_ENV{suffix})"
    )
    parser.add_argument("--process", type=int, help=argparse.SUPPRESS)  # a child: its index
    parser.add_argument("--child-out", type=Path, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def schedule(args) -> dict:
    """``overhead_arms``' schedule of this benchmark: its full one or the quick one, one thread."""
    from overhead_arms import FULL, QUICK

    sched = dict(QUICK if args.quick else FULL, threads=1, epochs=args.epochs, warmup=1)
    if not args.quick:
        sched["env"] = args.env
    if args.cycles:
        sched["cycles"] = args.cycles
    return sched


def child(args) -> None:
    """One process: every arm, interleaved cycle by cycle; writes its epoch records."""
    import torch
    from overhead_arms import BareArm, RecipeArm
    from overhead_report import epoch_record

    torch.set_num_threads(1)
    sched, seed = schedule(args), args.seed + args.process
    specs = [
        (f"{a}_{s}", a, s, ()) for a in args.algos.split(",") for s in args.samplers.split(",")
    ]
    arms = []
    optional = [*([SEQUENTIAL] if args.sequential else []), *([ONE_ENV] if args.one_env else [])]
    for name, algo, sampler, extra in [*specs, *optional]:
        arm = RecipeArm(sampler, {**sched, "algo": algo}, seed, extra)
        arm.name = name
        arms.append(arm)
    arms.append(BareArm(arms[0].cfg, seed, 1))
    if args.one_env:  # a cycle's episodes (and the test's) in one SyncVectorEnv
        arms.append(BareArm(arms[0].cfg, seed, sched["episodes_per_cycle"]))
        arms[-1].name = "bare_vector"
    try:
        for arm in arms:
            arm.cycle(timed=False)  # warm-up
        for i in range(sched["epochs"] * sched["cycles"]):
            k = i % len(arms)  # a different arm first each cycle
            for arm in arms[k:] + arms[:k]:
                arm.cycle()
            if (i + 1) % sched["cycles"] == 0:
                for arm in arms[k:] + arms[:k]:
                    arm.end_epoch(i // sched["cycles"])
            print(f"process {args.process}: cycle {i + 1}", file=sys.stderr, flush=True)
        records = {arm.name: epoch_record(arm, sched["epochs"]) for arm in arms}
    finally:
        for arm in arms:
            arm.close()
    args.child_out.write_text(json.dumps(records, indent=2) + "\n")


def ratios(records: list[dict], targets=TARGETS) -> list[dict]:
    """Each ratio of ``targets`` (``GAINS``: without a threshold) in every process (the same
    load), and their median; a ratio of an arm not run is left out."""
    rows = []
    for name, top, bottom, phase, *threshold in targets:
        if top not in records[0] or bottom not in records[0]:
            continue
        values = [
            _seconds(process[top], phase) / _seconds(process[bottom], phase) for process in records
        ]
        row = dict(name=name, per_process=values, median=statistics.median(values))
        if threshold:
            row.update(threshold=threshold[0], status=_status(row["median"], threshold[0]))
        rows.append(row)
    return rows


def _status(value: float, threshold: float) -> str:
    return "PASS" if value <= threshold else "MISS"


def _seconds(record: dict, phase: str) -> float:
    return record["total"] if phase == "total" else record["seconds_per_epoch"][phase]


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.process is not None:
        return child(args)
    from machine import machine_info, output_dir

    out = output_dir(args.out, args.quick, "campaign_overhead")
    out.mkdir(parents=True, exist_ok=True)
    load_before, start = list(os.getloadavg()), time.perf_counter()
    children = []
    for index in range(args.procs):
        path = out / f"campaign_process{index}.json"
        command = [sys.executable, __file__, *(argv or sys.argv[1:])]
        command += ["--process", str(index), "--child-out", str(path)]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        children.append((subprocess.Popen(command, env=env), path))
    codes = [proc.wait() for proc, _ in children]
    if any(codes):
        sys.exit(f"campaign_overhead: a process failed (exit codes {codes})")
    records = [json.loads(path.read_text()) for _, path in children]
    for _, path in children:
        path.unlink()
    report = dict(
        machine=machine_info(),
        schedule=schedule(args),
        procs=args.procs,
        load_before=load_before,
        load_after=list(os.getloadavg()),
        wall_s=time.perf_counter() - start,
        processes=records,
        targets=ratios(records),
        gains=ratios(records, GAINS),
    )
    name = f"campaign_overhead_{schedule(args)['env']}{args.suffix}.json"
    (out / name).write_text(json.dumps(report, indent=2) + "\n")
    print_report(report)
    print(f"\nwrote {out / name}")


def print_report(report: dict) -> None:
    phases = ("collect", "sample", "update", "train", "test", "checkpoint")
    print(f"{'process':>7} {'arm':>19} " + " ".join(f"{p:>10}" for p in phases) + "      total")
    for index, process in enumerate(report["processes"]):
        for arm, record in process.items():
            cells = [record["seconds_per_epoch"].get(p) for p in phases]
            row = " ".join(f"{'':>10}" if c is None else f"{c:10.2f}" for c in cells)
            print(f"{index:>7} {arm:>19} {row} {record['total']:10.2f}")
    for row in report["targets"] + report["gains"]:
        values = ", ".join(f"{v:.3f}" for v in row["per_process"])
        verdict = f" <= {row['threshold']}: {row['status']}" if "threshold" in row else ""
        print(f"{row['name']}: {row['median']:.3f} (processes: {values}){verdict}")


if __name__ == "__main__":
    main()
