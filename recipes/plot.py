"""Learning curves of ``ddpg_her_ebp.py`` runs: test success against env steps.

    python recipes/plot.py runs/fetch_push/*/seed* -o curves.png

Runs are grouped by their ``config.yaml`` (env and sampler, the seed aside); a group of several
runs is drawn as its mean ± std over seeds, on the env steps that all its runs reached.
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402


def read_scalar(run_dir: Path, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps [K], values [K])`` of ``run_dir/scalars/<metric>.csv``, one value per step.

    A step logged twice (a run resumed from a checkpoint older than its last log line) keeps
    its last value.
    """
    path = run_dir / "scalars" / f"{metric}.csv"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: {run_dir} is not a run_dir of ddpg_her_ebp.py with the CSV logger, "
            "or it has not finished an epoch yet."
        )
    with path.open() as f:
        by_step = {int(float(step)): float(value) for step, value in csv.reader(f)}
    steps = np.array(sorted(by_step))
    return steps, np.array([by_step[step] for step in steps])


def group_name(run_dir: Path) -> str:
    config = OmegaConf.load(run_dir / "config.yaml")
    return f"{config.env.name} / {config.sampler.name}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "runs", nargs="+", type=Path, help="run directories (run_dir of ddpg_her_ebp.py)"
    )
    parser.add_argument(
        "-o", "--output", type=Path, default=Path("curves.png"), help="image to write"
    )
    parser.add_argument(
        "--metric", default="test/success", help="scalar to plot (default: test/success)"
    )
    args = parser.parse_args(argv)

    groups = defaultdict(list)
    for run_dir in args.runs:
        if not (run_dir / "config.yaml").is_file():
            parser.error(f"{run_dir} holds no config.yaml: pass run directories of ddpg_her_ebp.py")
        groups[group_name(run_dir)].append(read_scalar(run_dir, args.metric))

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, curves in sorted(groups.items()):
        last = min(steps[-1] for steps, _ in curves)
        grid = curves[0][0][curves[0][0] <= last]
        values = np.stack([np.interp(grid, steps, vals) for steps, vals in curves])  # [seeds, K]
        mean, std = values.mean(0), values.std(0)
        ax.plot(grid, mean, label=f"{name} ({len(curves)} run{'s' if len(curves) > 1 else ''})")
        if len(curves) > 1:
            ax.fill_between(grid, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("env steps")
    ax.set_ylabel(args.metric)
    if args.metric.endswith("success"):
        ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=150)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
