"""Seconds per epoch of the recipe with ``algo=ddpg``, ``td3`` and ``sac``, and each one's ratio
to DDPG: the recipe itself, run as users run it, round robin over the algos.

Usage::

    python benchmarks/algo_speed.py                      # FetchPush, 1 epoch of 50 cycles, 2 rounds
    python benchmarks/algo_speed.py --quick --out /tmp/b # CI smoke size (FetchReach, 2 cycles)

Each run is ``recipes/ddpg_her_ebp.py env=ENV algo=A epochs=1`` in a fresh temporary run_dir;
its ``time/wall`` (collection, updates, test episodes, logging and the checkpoint) is the
epoch's seconds, and ``time/env_steps_per_s`` and ``time/updates_per_s`` its parts. Medians over
``--rounds``; the rounds alternate the algos so that a change of load hits them alike. Stop
other work first: the load average is recorded.

Beside the times, the arithmetic: the matrix-multiply FLOPs of one update of each algo (forward
and backward, counted at the dispatcher on a batch of the recipe's buffer; TD3's averaged over
its actor delay), which no machine changes; and the ms of one update of each, alternated in one
process (2·``--rounds`` rounds of 40), which a change of load between the epochs' processes
does not skew. Details: docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import torch  # noqa: E402
from machine import machine_info, output_dir  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402

ALGOS = ("ddpg", "td3", "sac")
TARGET_SAC_VS_DDPG = 1.5  # issue 18: SAC's s/epoch at most 1.5 × DDPG's


def last(run_dir: Path, name: str) -> float:
    rows = list(csv.reader((run_dir / "scalars" / f"{name}.csv").open()))
    return float(rows[-1][1])


def one_epoch(algo: str, overrides: list[str]) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"algo_speed_{algo}_") as tmp:
        run_dir = Path(tmp) / "run"
        command = [sys.executable, str(ROOT / "recipes" / "ddpg_her_ebp.py"), f"algo={algo}"]
        command += ["epochs=1", *overrides, f"run_dir={run_dir}"]
        out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"{' '.join(command)} failed:\n{out.stderr[-3000:]}")
        return {
            "s_per_epoch": last(run_dir, "time/wall"),
            "env_steps_per_s": last(run_dir, "time/env_steps_per_s"),
            "updates_per_s": last(run_dir, "time/updates_per_s"),
        }


class MatmulFlops(TorchDispatchMode):
    """Counts ``2·m·n·k`` FLOPs (times the batch of a ``bmm``) of every matrix multiply run
    under it, forward and backward: ``linear`` reaches the dispatcher as ``addmm``/``mm``,
    ``vmap``'s stacked critics as ``bmm``. (``torch.utils.flop_counter.FlopCounterMode`` also
    tracks the modules it runs, and its tracker fails on the losses' TensorDict parameters.)"""

    OPS = ("mm", "addmm", "bmm", "baddbmm")

    def __init__(self):
        super().__init__()
        self.flops = 0
        self._ops = {getattr(torch.ops.aten, name): name for name in self.OPS}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = self._ops.get(func.overloadpacket)
        if name is not None:
            a, b = args[1:3] if name in ("addmm", "baddbmm") else args[:2]
            batch = a.shape[0] if a.ndim == 3 else 1
            self.flops += 2 * batch * a.shape[-2] * a.shape[-1] * b.shape[-1]
        return func(*args, **(kwargs or {}))


def update_costs(quick: bool, env: str, threads: str, rounds: int) -> tuple[dict, dict]:
    """Matmul FLOPs of one update per algo, and ms per update of each, alternated in one
    process (a change of load hits the algos alike, unlike the epochs' separate processes):
    on a batch of the recipe's buffer after a cycle, at the recipe's ``threads``."""
    from overhead_arms import FULL, QUICK, RecipeArm, recipe

    threads = threads if threads == "auto" else int(threads)
    sched = dict(QUICK) if quick else dict(FULL, env=env)
    arms, batches = {}, {}
    try:
        for algo in ALGOS:
            arm = arms[algo] = RecipeArm("ebp", sched | {"algo": algo, "threads": threads}, seed=1)
            arm.cycle(timed=False)
            batches[algo] = arm.rb.sample()
        flops = {algo: count_flops(arm.learner, batches[algo]) for algo, arm in arms.items()}
        torch.set_num_threads(recipe.resolve_threads(threads))
        times = {algo: [] for algo in ALGOS}
        for round_ in range(1 if quick else 2 * rounds):
            for algo in ALGOS if round_ % 2 == 0 else reversed(ALGOS):
                times[algo].append(ms_per_update(arms[algo].learner, batches[algo], quick))
    finally:
        for arm in arms.values():
            arm.close()
    update_ms = {a: {"ms_per_update": statistics.median(t), "rounds": t} for a, t in times.items()}
    for algo in ALGOS:
        for costs, key in ((flops, "matmul_flops_per_update"), (update_ms, "ms_per_update")):
            costs[algo]["vs_ddpg"] = costs[algo][key] / costs["ddpg"][key]
    return flops, update_ms


def count_flops(learner, batch) -> dict:
    counts = []
    for step in range(learner.policy_delay):  # TD3: with and without its actor
        with MatmulFlops() as counter:
            learner.update(batch.clone(), step)
        counts.append(counter.flops)
    return {"matmul_flops_per_update": statistics.mean(counts), "batch_size": len(batch)}


def ms_per_update(learner, batch, quick: bool) -> float:
    updates = 2 if quick else 40  # a multiple of TD3's delay
    start = time.perf_counter()
    for step in range(updates):
        learner.update(batch.clone(), step)
    return (time.perf_counter() - start) / updates * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="fetch_push")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", default="auto", help="the recipe's threads=")
    parser.add_argument("--quick", action="store_true", help="FetchReach, 2 cycles, 1 round")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    overrides = [f"env={args.env}", f"threads={args.threads}", "seed=1"]
    if args.quick:
        args.rounds = 1
        overrides = ["env=fetch_reach", "cycles=2", "batches=5", "eval_episodes=2"]
        overrides += ["buffer_size=5000", f"threads={args.threads}"]
    out_dir = output_dir(args.out, args.quick, "algo_speed")
    load_before = list(os.getloadavg())
    runs = {algo: [] for algo in ALGOS}
    for round_ in range(args.rounds):
        for algo in ALGOS if round_ % 2 == 0 else reversed(ALGOS):
            runs[algo].append(one_epoch(algo, overrides))
            print(f"round {round_ + 1} {algo}: {runs[algo][-1]}", flush=True)
    results = {}
    for algo, records in runs.items():
        results[algo] = {key: statistics.median(r[key] for r in records) for key in records[0]} | {
            "rounds": records
        }
    ddpg = results["ddpg"]["s_per_epoch"]
    for algo in ALGOS:
        results[algo]["s_per_epoch_vs_ddpg"] = results[algo]["s_per_epoch"] / ddpg
    ratio = results["sac"]["s_per_epoch_vs_ddpg"]
    flops, update_ms = update_costs(args.quick, args.env, args.threads, args.rounds)
    report = {
        "meta": machine_info()
        | {"quick": args.quick, "overrides": overrides, "load_avg_before": load_before},
        "results": results,
        "update_flops": flops,
        "update_ms": update_ms,
        "targets": [
            {
                "name": "sac_s_per_epoch_vs_ddpg",
                "target": f"<= {TARGET_SAC_VS_DDPG}",
                "value": ratio,
                "status": "PASS" if ratio <= TARGET_SAC_VS_DDPG else "MISS",
            }
        ],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "algo_speed.json").write_text(json.dumps(report, indent=2) + "\n")
    for algo in ALGOS:
        r = results[algo]
        print(
            f"{algo}: {r['s_per_epoch']:.1f} s/epoch ({r['s_per_epoch_vs_ddpg']:.2f}x ddpg), "
            f"{r['env_steps_per_s']:.0f} env steps/s, {r['updates_per_s']:.0f} updates/s, "
            f"{flops[algo]['matmul_flops_per_update'] / 1e6:.1f} MFLOP an update "
            f"({flops[algo]['vs_ddpg']:.2f}x ddpg), {update_ms[algo]['ms_per_update']:.2f} ms an "
            f"update in one process ({update_ms[algo]['vs_ddpg']:.2f}x ddpg)"
        )
    print(f"wrote {out_dir / 'algo_speed.json'}")


if __name__ == "__main__":
    main()
