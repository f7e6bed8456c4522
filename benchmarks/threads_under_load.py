"""Seconds per epoch of the recipe at each ``threads=`` setting, on an idle box and with one core
held by another process: does the run degrade gracefully when it does not have the machine?

Usage::

    python benchmarks/threads_under_load.py                       # FetchPush, 5 cycles, 2 rounds
    python benchmarks/threads_under_load.py --quick --out /tmp/b  # CI smoke size

Each run is ``recipes/ddpg_her_ebp.py env=ENV epochs=1 cycles=N`` in a fresh run_dir, its
``time/wall`` the epoch's seconds. The arms (``ARMS``): ``threads=auto`` with OpenMP's own
spin-then-sleep wait, the same told to sleep at once (``OMP_WAIT_POLICY=PASSIVE``) or to spin
less, and ``threads=1``. The loads: ``idle`` (nothing else of this script's), and
``one_core_busy``: a process spinning a pure-Python loop at the normal priority, as a second run,
a compiler or a browser tab would. Rounds alternate the arms. Details: docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from algo_speed import last  # noqa: E402
from machine import machine_info, output_dir  # noqa: E402

# arm: (threads=, OpenMP's environment), set before the recipe imports torch. libgomp (torch's
# OpenMP) spins GOMP_SPINCOUNT times before a waiting thread sleeps: 300 000 when nothing is set
# (the recipe's default before 2026-12-22, "auto"), 0 with OMP_WAIT_POLICY=PASSIVE (its default
# since, "auto_passive"); the recipe sets PASSIVE only where neither variable is set.
OPENMP = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
ARMS = {
    "auto": ("auto", {"GOMP_SPINCOUNT": "300000"}),
    "auto_passive": ("auto", {"OMP_WAIT_POLICY": "PASSIVE"}),
    "auto_spin10k": ("auto", {"GOMP_SPINCOUNT": "10000"}),
    "one": ("1", {"GOMP_SPINCOUNT": "300000"}),
}
LOADS = ("idle", "one_core_busy")
TARGET_BUSY_VS_ONE = 1.2  # issue 38: threads=auto with a core taken <= 1.2x threads=1


@contextlib.contextmanager
def load(kind: str):
    """``one_core_busy``: a spinning process for the duration; ``idle``: nothing."""
    if kind == "idle":
        yield
        return
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        spinner.kill()
        spinner.wait()


def one_epoch(arm: str, overrides: list[str]) -> float:
    threads, openmp = ARMS[arm]
    env = {k: v for k, v in os.environ.items() if k not in OPENMP} | openmp
    with tempfile.TemporaryDirectory(prefix=f"threads_{arm}_") as tmp:
        run_dir = Path(tmp) / "run"
        command = [sys.executable, str(ROOT / "recipes" / "ddpg_her_ebp.py"), "epochs=1"]
        command += [*overrides, f"threads={threads}", f"run_dir={run_dir}"]
        out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env=env)
        if out.returncode != 0:
            raise SystemExit(f"{' '.join(command)} failed:\n{out.stderr[-3000:]}")
        return last(run_dir, "time/wall")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="fetch_push")
    parser.add_argument("--cycles", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    parser.add_argument("--quick", action="store_true", help="FetchReach, 2 cycles, 1 round")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    overrides = [f"env={args.env}", f"cycles={args.cycles}", "seed=1", "eval.fixed_seeds=0"]
    if args.quick:
        args.rounds = 1
        overrides = ["env=fetch_reach", "cycles=2", "batches=5", "eval_episodes=2"]
        overrides += ["buffer_size=5000"]
    out_dir = output_dir(args.out, args.quick, "threads_under_load")
    meta = machine_info() | {"quick": args.quick, "overrides": overrides}
    seconds = {kind: {arm: [] for arm in args.arms} for kind in LOADS}
    for round_ in range(args.rounds):
        for kind in LOADS:
            with load(kind):
                for arm in args.arms if round_ % 2 == 0 else reversed(args.arms):
                    seconds[kind][arm].append(one_epoch(arm, overrides))
                    print(f"round {round_ + 1} {kind} {arm}: {seconds[kind][arm][-1]:.1f} s")
    results = {
        kind: {arm: {"s_per_epoch": statistics.median(s), "rounds": s} for arm, s in arms.items()}
        for kind, arms in seconds.items()
    }
    targets = []
    if "one" in args.arms:
        for arm in (a for a in args.arms if a != "one"):
            busy = results["one_core_busy"]
            ratio = busy[arm]["s_per_epoch"] / busy["one"]["s_per_epoch"]
            targets.append(
                {
                    "name": f"{arm}_busy_vs_one_busy",
                    "target": f"<= {TARGET_BUSY_VS_ONE}",
                    "value": ratio,
                    "status": "PASS" if ratio <= TARGET_BUSY_VS_ONE else "MISS",
                }
            )
    report = {"meta": meta, "results": results, "targets": targets}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "threads_under_load.json").write_text(json.dumps(report, indent=2) + "\n")
    for kind, arms in results.items():
        print(kind, {arm: round(r["s_per_epoch"], 1) for arm, r in arms.items()})
    for target in targets:
        print(f"{target['name']}: {target['value']:.2f} ({target['status']})")
    print(f"wrote {out_dir / 'threads_under_load.json'}")


if __name__ == "__main__":
    main()
