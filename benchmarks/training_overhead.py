"""Training overhead of the samplers: the recipe's uniform HER, EBP and PER, and SB3 DDPG + HER.

Usage::

    .venv/bin/python benchmarks/training_overhead.py              # FetchPush, 1 epoch, 10 cycles
    .venv/bin/python benchmarks/training_overhead.py --cycles 20 --epochs 2
    .venv/bin/python benchmarks/training_overhead.py --quick --out /tmp/bench   # CI smoke size
    .venv/bin/python benchmarks/training_overhead.py --workers 2   # 2 env processes
    .venv/bin/python benchmarks/training_overhead.py --workers 2 --compile   # compile=true

The analog of the paper's Table 2 (training time relative to HER: EBP ~0.97-1.02x, PER 2-11x).

Arms, all in one process on the same schedule, interleaved cycle by cycle: the recipe's learner
(``uniform``, ``ebp``, ``per``; ``overhead_arms.py``), the bare-PyTorch DDPG+HER and SB3 DDPG +
HER. ``--compile`` runs the recipe arms with ``compile=true`` (the compile, on each arm's
first update, is in no timed cycle: it falls in the warm-up). ``--workers N`` collects each
cycle's episodes with N env processes: the recipe with ``collector.num_workers=N``
(``MultiSyncCollector``) and ``collector.split_cycle=true`` keeping the one-worker schedule, the
bare loop with an ``AsyncVectorEnv`` of N envs; SB3 keeps one env. The
report (``overhead_report.py``) gives per-phase seconds per epoch, ratios and the
targets (PASS / MISS, never asserted). Details: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))


import torch  # noqa: E402
import utils as recipe  # noqa: E402  (recipes/utils.py: imports MuJoCo before torchrl)
from machine import output_dir  # noqa: E402
from overhead_arms import ARMS, FULL, QUICK, BareArm, RecipeArm, SB3Arm  # noqa: E402
from overhead_report import build_report, loop_report, plot, print_report  # noqa: E402

# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="CI smoke size: FetchReach, 1 cycle, 2 updates of batch 32",
    )
    parser.add_argument("--env", help=f"recipe env preset ({FULL['env']})")
    for key in (
        "epochs",
        "cycles",
        "episodes_per_cycle",
        "batches",
        "batch_size",
        "buffer_size",
        "warmup",
        "eval_episodes",
    ):
        parser.add_argument(
            f"--{key.replace('_', '-')}",
            type=int,
            dest=key,
            help=f"default {FULL[key]} ({QUICK[key]} with --quick)",
        )
    parser.add_argument(
        "--threads",
        help="torch threads of every arm: auto (every core, the "
        "recipe's default) or N; default auto (1 with --quick)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        help="env processes collecting each cycle (default 1): the recipe's "
        "collector.num_workers, the bare arm's AsyncVectorEnv; results go to "
        "training_overhead_workersN.json/.png for N > 1",
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        default=None,
        help="the recipe arms with compile=true; results go to training_overhead*_compile.json",
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for training_overhead.json and .png (default "
        "benchmarks/results; with --quick a temporary folder, so a smoke "
        "run never overwrites the committed results)",
    )
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    sched = dict(QUICK if args.quick else FULL)
    for key in sched:
        if getattr(args, key, None) is not None:
            sched[key] = getattr(args, key)
    if sched["threads"] != "auto":
        sched["threads"] = int(sched["threads"])
    args.out = output_dir(args.out, args.quick, "training_overhead")
    threads = recipe.resolve_threads(sched["threads"])
    torch.set_num_threads(threads)
    load_before = list(os.getloadavg())
    start = time.perf_counter()
    arms = [RecipeArm(name, sched, args.seed) for name in ARMS]
    sb3 = SB3Arm(arms[0].cfg, args.seed)
    workers = sched["workers"]
    bare = BareArm(arms[0].cfg, args.seed, workers, "async" if workers > 1 else "sync")
    everyone = [*arms, sb3, bare]
    try:
        for _ in range(sched["warmup"]):
            for arm in everyone:
                arm.cycle(timed=False)
        for i in range(sched["epochs"] * sched["cycles"]):
            k = i % len(everyone)
            for arm in everyone[k:] + everyone[:k]:
                arm.cycle()
            print(
                f"cycle {i + 1}/{sched['epochs'] * sched['cycles']}: "
                + " ".join(f"{a.name}={a.times['total'][-1]:.2f}s" for a in everyone),
                flush=True,
            )
            if (i + 1) % sched["cycles"] == 0:
                for arm in everyone[k:] + everyone[:k]:
                    arm.end_epoch(i // sched["cycles"])
    finally:
        for arm in everyone:
            arm.close()
    wall_s = time.perf_counter() - start
    report = build_report(args, sched, arms, sb3, load_before, wall_s, threads)
    report["loop"] = loop_report(arms, sb3, bare, sched["epochs"])
    args.out.mkdir(parents=True, exist_ok=True)
    name = "training_overhead" + (f"_workers{workers}" if workers > 1 else "")
    name += "_compile" if sched["compile"] else ""
    (args.out / f"{name}.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(report, args.out / f"{name}.png")
    print_report(report)
    print(f"\nwrote {args.out / name}.json")


if __name__ == "__main__":
    main()
