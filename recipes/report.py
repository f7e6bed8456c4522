"""Curves and tables of the HER / HER+EBP / HER+PER comparison, from the committed logs alone.

    python recipes/report.py [results] [-o results] [--epochs 30 | --epochs ENV=N ...]
        [--stats [ENV=B1,B2 ...]] [--r-at S1,S2] [--set test|eval] [--baseline ARM]

Reads ``results/<env>/<arm>/seed<k>/`` (written by ``recipes/experiments.py``), prints the
tables and, with ``-o DIR``, writes per env ``DIR/<env>/curves.png`` (test success against env
steps, mean ± std over seeds) and ``DIR/<env>/report.md``. The tables: final, last-5-epochs
and best success, success at equal env steps, sample efficiency (the paper's measure), wall
time per epoch (the paper's Table 2) and the energy–TD-error correlation. Every seed that ran
is in the means; partial or crashed runs are marked. ``--epochs N`` (or ``ENV=N ...`` per env)
compares every run over its first N epochs. ``--set eval`` scores the common evaluation set
(``eval/success``, the same seeded resets for every run) instead of each run's test episodes.
``--baseline ARM`` compares every arm with ARM instead of HER (``uniform``): the sample
efficiency, the epoch time and P(arm > ARM), e.g. ``--baseline bare`` for the bare loop's init arm.
``--r-at 100000,250000`` adds each arm's energy–TD-error r at those env steps to ``--stats``.

Details (how each table is computed): docs/recipe.md (Experiments and report).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from experiments import epochs_per_env  # noqa: E402
from plot import read_scalar  # noqa: E402
from report_stats import LABELS, first_reach  # noqa: E402  (numpy only; rliable is imported on use)

ARMS = ("uniform", "ebp", "per")
# --set: the success the tables score (``<set>/success``, ``<set>/success_at_reset``), the
# evaluations a run's score averages (about 50 episodes either way) and what the set is
SETS = {
    "test": (5, "each run's own test episodes (test/success: 10 an epoch from its seed chain)"),
    "eval": (1, "the common evaluation set (eval/success: the same 50 seeded resets for every "
             "run, every 5 epochs)"),
}  # fmt: skip


def load_runs(
    env_dir: Path, epochs: int | None = None, evaluation: str = "test"
) -> tuple[dict[str, list[dict]], list[str]]:
    """``({arm: [run]}, left_out)``; a run holds its status, ``<evaluation>/success`` curve and
    per-epoch wall times, over its first ``epochs`` epochs (all when ``None``). ``left_out``
    names (``arm/seedK (why)``) the runs with logs but none of that set, or none within the
    compared epochs."""
    runs: dict[str, list[dict]] = {}
    left_out: list[str] = []
    for seed_dir in sorted(env_dir.glob("*/seed*")):
        name = f"{seed_dir.parent.name}/{seed_dir.name}"
        if not (seed_dir / "scalars" / evaluation / "success.csv").is_file():
            if (seed_dir / "scalars").is_dir():
                left_out.append(f"{name} (no {evaluation}/ logs)")
            continue
        steps, success = read_scalar(seed_dir, f"{evaluation}/success")
        wall_steps, wall = read_scalar(seed_dir, "time/wall")  # one row an epoch
        summary_path = seed_dir / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
        status = summary.get("status", "unknown")
        if epochs is not None and len(wall) > epochs:  # ran on past the compared epochs
            status = f"{status} ({len(wall)} epochs, cut to {epochs})"
            wall_steps, wall = wall_steps[:epochs], wall[:epochs]
            kept = steps <= wall_steps[-1]
            steps, success = steps[kept], success[kept]
        if not steps.size:
            within = f"in its first {epochs} epochs" if epochs is not None else "logged"
            left_out.append(f"{name} (no {evaluation} evaluation {within})")
            continue
        run = {
            "seed": seed_dir.name,
            "algo": _algo(seed_dir),
            "status": status,
            "steps": steps,
            "success": success,
            "epoch_s": np.diff(wall, prepend=0.0),
        }
        at_reset = f"{evaluation}/success_at_reset"  # the episodes that start solved
        for key, metric in (("energy_td_r", "analysis/energy_td_r"), ("at_reset", at_reset)):
            try:
                run[key] = read_scalar(seed_dir, metric)
            except FileNotFoundError:  # logged on request / by runs since 2026-12-15
                continue
            at = run[key][0] <= steps[-1]  # within the compared epochs
            run[key] = (run[key][0][at], run[key][1][at])
        runs.setdefault(seed_dir.parent.name, []).append(run)
    return runs, left_out


def _algo(seed_dir: Path) -> str:
    """The run's ``algo.name`` (``ddpg`` for runs from before ``algo=`` existed)."""
    config = seed_dir / "config.yaml"
    if not config.is_file():
        return "ddpg"
    from omegaconf import OmegaConf

    return OmegaConf.select(OmegaConf.load(config), "algo.name", default="ddpg")


def mean_curve(runs: list[dict], last_step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    grid = runs[0]["steps"][runs[0]["steps"] <= last_step]
    values = np.stack([np.interp(grid, run["steps"], run["success"]) for run in runs])
    return grid, values.mean(0), values.std(0)


def plot_curves(curves: dict, runs: dict, env: str, path: Path) -> None:
    """Mean ± std of test success over seeds against env steps, one line per arm."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for arm, (grid, mean, std) in curves.items():
        ax.plot(grid, mean, label=f"{LABELS.get(arm, arm)} ({len(runs[arm])} seeds)")
        ax.fill_between(grid, mean - std, mean + std, alpha=0.2)
    ax.set(xlabel="env steps", ylabel="test success", ylim=(-0.02, 1.02), title=env)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def report_env(
    env_dir: Path,
    out_dir: Path | None,
    epochs: int | None = None,
    budgets: list[float] | None = None,
    evaluation: str = "test",
    baseline: str | None = None,
    loaded: tuple[dict, list[str]] | None = None,
    r_at: tuple[float, ...] = (),
) -> str:
    """The env's table (and, with ``budgets``, the rliable statistics of ``report_stats``),
    scored on the ``evaluation`` set (``SETS``), every arm against ``baseline`` (HER,
    ``uniform``, when None; an arm named but without runs here is refused); with ``out_dir``,
    also ``out_dir/<env>/`` ``report.md``, ``curves.png`` (and ``stats.png``). ``loaded``: what
    :func:`load_runs` returned for these arguments, where the caller has read it already;
    ``r_at``: the env steps of the statistics' energy–TD r table."""
    runs, left_out = loaded if loaded is not None else load_runs(env_dir, epochs, evaluation)
    last, what = SETS[evaluation]
    left = f" Left out: {', '.join(left_out)}." if left_out else ""
    if not runs:
        return f"### {env_dir.name}\n\nNo run to score on {what}.{left}\n" if left_out else ""
    if baseline is not None and baseline not in runs:
        raise SystemExit(missing_baseline(env_dir, baseline, runs, left_out, what))
    baseline = baseline or "uniform"
    base_name = LABELS.get(baseline, baseline)
    arms = [arm for arm in ARMS if arm in runs] + sorted(set(runs) - set(ARMS))
    common = min(run["steps"][-1] for arm in arms for run in runs[arm])  # equal env steps
    curves = {arm: mean_curve(runs[arm], min(r["steps"][-1] for r in runs[arm])) for arm in arms}
    algo = the_learner(env_dir, runs)  # before any file is written
    if out_dir is not None:
        (out_dir / env_dir.name).mkdir(parents=True, exist_ok=True)
        plot_curves(curves, runs, env_dir.name, out_dir / env_dir.name / "curves.png")
    base_epoch = (
        np.mean([np.median(r["epoch_s"]) for r in runs[baseline]]) if baseline in runs else np.nan
    )
    title = f"### {env_dir.name}" + ("" if algo == "ddpg" else f" (algo={algo})")
    lines = [title, "", f"Scored on {what}.{left}", "", *table_head(common, base_name, last)]
    for arm in arms:
        efficiency = efficiency_cell(runs[baseline], runs[arm]) if baseline in runs else "–"
        cells = arm_cells(runs[arm], curves[arm], common, efficiency, base_epoch, last)
        lines.append("| " + " | ".join([LABELS.get(arm, arm), *cells]) + " |")
    text = "\n".join(lines) + "\n"
    if budgets is not None:
        text += stats_section(runs, budgets, env_dir.name, out_dir, last, baseline, r_at)
    if out_dir is not None:
        (out_dir / env_dir.name / "report.md").write_text(text)
    return text


def the_learner(env_dir: Path, runs: dict) -> str:
    """The ``algo.name`` every run of ``env_dir`` shares; runs of several learners are refused
    (their table would compare learners, not samplers)."""
    algos = sorted({run["algo"] for arm_runs in runs.values() for run in arm_runs})
    if len(algos) > 1:
        raise SystemExit(
            f"{env_dir}: its runs mix learners ({', '.join(algos)}); report each apart."
        )
    return algos[0]


def table_head(common: float, base_name: str, last: int) -> list[str]:
    """The main table's preamble (equal env steps, how efficiency is read) and header rows."""
    return [
        f"Equal env steps = {common:.0f}. Sample efficiency = env steps for {base_name}'s mean "
        "curve to reach its success at the last env step both arms have (shown as success @ "
        "step) / env steps for the arm's mean curve to reach it (– while that success is 0).",
        "",
        f"| arm | seeds (status) | final success | success, last {last} evaluations | "
        f"starting solved, last {last} | best success | success @ equal steps | "
        f"sample efficiency vs {base_name} | s / epoch | epoch time vs {base_name} | energy-TD r |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]


def missing_baseline(env_dir: Path, baseline: str, runs: dict, left_out: list, what: str) -> str:
    """Why ``--baseline`` cannot be used for ``env_dir``: no scored run of that arm (its runs
    left out, named, where it has some), and the arms it has."""
    gone = [name for name in left_out if name.startswith(f"{baseline}/")]
    why = f" (left out: {', '.join(gone)})" if gone else ""
    return (
        f"--baseline {baseline}: {env_dir} has no run of that arm to score on {what}{why}; "
        f"its arms: {', '.join(sorted(runs))}. Name one of them, or report that env apart."
    )


def efficiency_cell(base_runs: list[dict], arm_runs: list[dict]) -> str:
    """The table's sample efficiency of an arm against the baseline, on both mean curves up to
    the last env step both arms' runs have, so that the baseline's final success and the
    arm's steps to it come from the same horizon (an arm's partial run cuts only its pairs)."""
    horizon = min(run["steps"][-1] for run in (*base_runs, *arm_runs))
    grid, base, _ = mean_curve(base_runs, horizon)
    arm_grid, arm, _ = mean_curve(arm_runs, horizon)
    if not (grid.size and arm_grid.size and base[-1] > 0):  # nothing evaluated by then, or 0
        return "–"
    final = base[-1]
    reach = first_reach(arm, arm_grid, final, never=np.nan)
    level = f"({final:.3f} @ {grid[-1]:.0f})"
    if np.isnan(reach):
        return f"not reached {level}"
    return f"{first_reach(base, grid, final) / reach:.2f}× {level}"


def arm_cells(runs, curve, common, efficiency: str, base_epoch, last_n: int) -> list[str]:
    """The table's cells of one arm (its ``runs`` and mean ``curve``), after its label, with
    its ``efficiency`` cell; ``base_epoch``: the baseline's (HER's) s/epoch."""
    grid, mean, std = curve
    best = np.mean([run["success"].max() for run in runs])
    last = [run["success"][-last_n:].mean() for run in runs]
    at_common = [np.interp(common, run["steps"], run["success"]) for run in runs]
    epoch_s = np.mean([np.median(run["epoch_s"]) for run in runs])
    statuses = ", ".join(f"{run['seed']} {run['status']}" for run in runs)
    r_values = [run["energy_td_r"][1] for run in runs if "energy_td_r" in run]
    r_values = [values for values in r_values if values.size]  # none within the epochs
    r = f"{np.mean([v[len(v) // 2] for v in r_values]):.2f}" if r_values else "–"
    solved = [run["at_reset"][1][-last_n:] for run in runs if "at_reset" in run]
    solved = [values.mean() for values in solved if values.size]
    solved = f"{np.mean(solved):.3f} ({len(solved)} runs)" if solved else "–"
    return [
        f"{len(runs)} ({statuses})",
        f"{mean[-1]:.3f} ± {std[-1]:.3f} @ {grid[-1]:.0f}",
        f"{np.mean(last):.3f} ± {np.std(last):.3f}",
        solved,
        f"{best:.3f}",
        f"{np.mean(at_common):.3f} ± {np.std(at_common):.3f}",
        efficiency,
        f"{epoch_s:.1f}",
        f"{epoch_s / base_epoch:.2f}×" if np.isfinite(base_epoch) else "–",  # no baseline run
        r,
    ]


def stats_section(
    runs,
    budgets: list[float],
    env: str,
    out_dir: Path | None,
    last: int,
    baseline: str,
    r_at: tuple[float, ...] = (),
) -> str:
    """The rliable statistics at ``budgets`` env steps (``report_stats``), every arm against
    ``baseline``, and its plot."""
    import report_stats

    kept, left_out = report_stats.runs_reaching(runs, max(budgets)) if budgets else (runs, [])
    n_runs = sum(len(arm_runs) for arm_runs in kept.values())
    print(f"{env}: bootstrapping {len(kept)} arms, {n_runs} runs ...", file=sys.stderr, flush=True)
    stats = report_stats.arm_stats(kept, budgets, last=last, baseline=baseline, r_at=r_at)
    text = "\n" + report_stats.stats_markdown(stats, env)
    if baseline in runs and baseline not in kept:
        name = report_stats.LABELS.get(baseline, baseline)
        text += (
            f"\nNo P(arm > {name}) and no sample efficiency against it: every {name} run is "
            f"short of {max(budgets):.0f} env steps.\n"
        )
    if left_out:
        text += f"\nLeft out of these statistics, short of {max(budgets):.0f} env steps: "
        text += ", ".join(left_out) + ".\n"
    if out_dir is not None:
        report_stats.plot_stats(stats, env, out_dir / env / "stats.png")
    return text


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", nargs="?", type=Path, default=Path("results"))
    parser.add_argument(
        "-o",
        "--out",
        type=Path,
        default=None,
        help="write <env>/report.md, curves.png (and stats.png) here; without it the tables are "
        "printed only (the committed reports stay as they are unless asked)",
    )
    parser.add_argument(
        "--epochs",
        nargs="+",
        default=None,
        help="compare the first N epochs of every run: N, or ENV=N for each env",
    )
    parser.add_argument(
        "--stats",
        nargs="*",
        default=None,
        metavar="ENV=B1,B2",
        help="rliable IQM/CI, P(improvement) and steps-to-level (pip install -e '.[report]') at "
        "env-step budgets per env, e.g. fetch_push=100000,150000; none given: the last common",
    )
    parser.add_argument(
        "--r-at",
        default="",
        metavar="S1,S2",
        help="with --stats: each arm's energy-TD-error r at these env steps (the runs log it "
        "every analysis.energy_td_every epochs), e.g. 100000,250000",
    )
    parser.add_argument(
        "--set",
        dest="evaluation",
        choices=sorted(SETS),
        default="test",
        help="score the runs' own test episodes (test/success, the default) or the common "
        "evaluation set (eval/success: the same seeded resets for every run)",
    )
    parser.add_argument(
        "--baseline",
        default=None,
        metavar="ARM",
        help="the arm every other is compared with (sample efficiency, epoch time, P(arm > "
        "ARM)): uniform (HER) unless told, e.g. bare for the bare loop's init arm",
    )
    return parser


def _env_steps(parser, flag: str, item: str, values: str, expected: str) -> list[float]:
    """``values`` ("100000,1.5e5") as env steps, at least one, or the parser's error naming
    ``flag`` and the ``expected`` form."""
    try:
        steps = [float(v) for v in values.split(",") if v]
    except ValueError:
        steps = []
    if not steps:
        parser.error(f"{flag} {item!r}: expected {expected} (env steps)")
    return steps


def main() -> None:
    parser = _parser()
    args = parser.parse_args()
    out = args.out
    env_dirs = sorted(p for p in args.results.iterdir() if p.is_dir())
    epochs = {} if args.epochs is None else epochs_per_env([d.name for d in env_dirs], args.epochs)
    budgets = {}
    for item in args.stats or []:
        env, _, values = item.partition("=")
        budgets[env] = _env_steps(parser, "--stats", item, values, "ENV=B1,B2,...")
    r_at = tuple(
        _env_steps(parser, "--r-at", args.r_at, args.r_at, "S1,S2,...") if args.r_at else ()
    )
    if r_at and args.stats is None:
        parser.error("--r-at adds a table to --stats: give --stats as well")
    loaded = {d: load_runs(d, epochs.get(d.name), args.evaluation) for d in env_dirs}
    for env_dir, (runs, left_out) in loaded.items() if args.baseline else ():
        if runs and args.baseline not in runs:  # every env checked before any prints
            what = SETS[args.evaluation][1]
            parser.error(missing_baseline(env_dir, args.baseline, runs, left_out, what))
    for env_dir in env_dirs:
        stats = budgets.get(env_dir.name, []) if args.stats is not None else None
        print(
            report_env(
                env_dir,
                out,
                epochs.get(env_dir.name),
                stats,
                args.evaluation,
                args.baseline,
                loaded=loaded[env_dir],
                r_at=r_at,
            )
        )
    if out is None:
        print(
            "(printed only: -o DIR writes report.md and the plots under DIR/<env>/)",
            file=sys.stderr,
        )


if __name__ == "__main__":
    main()
