"""rliable statistics of the arms of one env (``report.py --stats``; needs the report extra).

The score of a run at a budget of B env steps is its mean test success over its last 5 test
evaluations at or before B (10 episodes each: one evaluation is too noisy to rank runs by).
Per budget: the IQM over runs with its 95 % stratified-bootstrap CI, and the probability of
improvement P(arm > HER) with its CI (or P(arm > another arm): ``report.py --baseline``); per
level (0.5, 0.9): the env steps the arm's IQM curve needs to first reach it, with a bootstrap
CI over runs ("not reached by N" where it does not); the paper's sample efficiency against the
baseline with a bootstrap CI; the energy–TD-error r of each arm at given env steps. It also
draws the IQM curves with their CI bands and the performance profiles at the largest budget.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

LAST = 5  # evaluations averaged into a score
LEVELS = (0.5, 0.9)
REPS = 2000  # bootstrap resamples
# an IQM is a mean of success rates, so a level can be met to within rounding only
# ((0.84 + 0.96) / 2 = 0.8999999999999999): a level counts as reached within this
TIE = 1e-9
# the arms of recipes/experiments.py, and benchmarks/bare_ddpg_her.py run as a learner
LABELS = {
    "uniform": "HER",
    "ebp": "HER+EBP",
    "per": "HER+PER",
    "bare": "bare PyTorch DDPG+HER",
    "bare_init_default": "bare PyTorch DDPG+HER, PyTorch's default init",
}


def score_matrix(runs: list[dict], grid: np.ndarray, last: int = LAST) -> np.ndarray:
    """``[runs, 1, len(grid)]``: each run's mean success over its last ``last`` evaluations at
    or before each budget of ``grid`` (rliable's layout: runs × tasks × budgets)."""
    scores = np.empty((len(runs), 1, len(grid)))
    for i, run in enumerate(runs):
        for j, budget in enumerate(grid):
            upto = run["success"][run["steps"] <= budget]
            scores[i, 0, j] = upto[-last:].mean() if upto.size else 0.0
    return scores


def runs_reaching(runs: dict[str, list[dict]], budget: float) -> tuple[dict, list[str]]:
    """The runs that reached ``budget`` env steps, by arm (arms with none are dropped), and
    ``"ARM seedK (last step)"`` for each run left out: statistics at a budget a run has not
    reached would score it by its last evaluations instead. When no run reached it, every run
    is kept (``arm_stats`` then falls back to the last common step)."""
    kept: dict[str, list[dict]] = {}
    left_out = []
    for arm, arm_runs in runs.items():
        for run in arm_runs:
            if run["steps"][-1] >= budget:
                kept.setdefault(arm, []).append(run)
            else:
                name = f"{LABELS.get(arm, arm)} {run.get('seed', '?')}"
                left_out.append(f"{name} ({run['steps'][-1]:.0f})")
    return (kept, left_out) if kept else (runs, [])


def iqm_per_budget(scores: np.ndarray) -> np.ndarray:
    """``[budgets]``: the IQM over runs of ``scores`` ``[runs, 1, budgets]`` at each budget.

    rliable's ``aggregate_iqm`` is ``scipy.stats.trim_mean(x, 0.25)``; this is that function's
    own partition and mean, along the runs axis for every budget at once (one call per budget,
    through scipy's argument-checking wrapper, made a 5-arm report's bootstraps take minutes).
    ``tests/test_report_stats.py`` checks it against rliable, bit for bit."""
    x = scores.reshape(-1, scores.shape[-1])
    low = int(0.25 * x.shape[0])
    high = x.shape[0] - low
    return np.mean(np.partition(x, (low, high - 1), axis=0)[low:high], axis=0)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's ``probability_of_improvement`` of one task (``x`` ``[n, 1]``, ``y``
    ``[m, 1]``): P(X > Y) + P(X = Y) / 2 over every pair of runs, the Mann-Whitney U that
    rliable gets from ``scipy.stats.mannwhitneyu`` divided by ``n·m`` (exact: U counts pairs
    and half pairs)."""
    x, y = x.reshape(-1, 1), y.reshape(1, -1)
    u = (x > y).sum() + 0.5 * (x == y).sum()
    return u / (x.size * y.size)


def reaches(curve: np.ndarray, level: float) -> np.ndarray:
    """Where ``curve`` is at ``level`` or above, to within rounding (``TIE``)."""
    return curve >= level - TIE


def first_reach(
    curve: np.ndarray, grid: np.ndarray, level: float, never: float | None = None
) -> float:
    """The first budget of ``grid`` where ``curve`` reaches ``level`` (:func:`reaches`);
    ``never`` where it never does, ``2 × grid[-1]`` unless told (a finite "not reached", so
    that bootstrap percentiles stay defined)."""
    hit = np.nonzero(reaches(curve, level))[0]
    if hit.size:
        return float(grid[hit[0]])
    return 2.0 * float(grid[-1]) if never is None else never


def sample_efficiency(base: np.ndarray, arm: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``[1]``: the paper's sample efficiency of ``arm`` against ``base`` (score matrices
    ``[runs, 1, len(grid)]``): the env steps the baseline's IQM curve needs to first reach its
    own final IQM (at ``grid[-1]``) / the env steps the arm's IQM curve needs to reach that
    level; 0 where the arm never does (so that bootstrap percentiles stay defined)."""
    base_curve = iqm_per_budget(base)
    final = base_curve[-1]
    arm_steps = first_reach(iqm_per_budget(arm), grid, final)
    reached = arm_steps <= grid[-1]
    return np.array([first_reach(base_curve, grid, final) / arm_steps if reached else 0.0])


def energy_td_at(runs: dict[str, list[dict]], steps: list[float]) -> dict:
    """``{arm: {step: [r of each run]}}``: each run's energy–TD-error Pearson r logged at
    ``step`` env steps (``analysis/energy_td_r``; a run that logged none there is left out)."""
    out: dict = {}
    for arm, arm_runs in runs.items():
        logged = [run["energy_td_r"] for run in arm_runs if "energy_td_r" in run]
        out[arm] = {
            step: [float(values[at == step][0]) for at, values in logged if np.any(at == step)]
            for step in steps
        }
    return out


def arm_stats(
    runs: dict[str, list[dict]],
    budgets: list[float],
    seed: int = 0,
    reps: int = REPS,
    last: int = LAST,
    baseline: str = "uniform",
    r_at: tuple[float, ...] = (),
) -> dict:
    """``{arm: {"iqm": {budget: (point, low, high)}, "reach": {level: (point, low, high)},
    "p_improve": {budget: (point, low, high)}, "efficiency": (point, low, high) | None}}``:
    P(arm > ``baseline``) and the sample efficiency against it for every arm but the
    ``baseline`` arm (HER unless told), none where it has no runs; ``"_energy_td_r"``: the
    runs' r at the env steps ``r_at`` (:func:`energy_td_at`)."""
    from rliable import library as rly

    common = min(run["steps"][-1] for arm_runs in runs.values() for run in arm_runs)
    grid = np.unique(np.concatenate([run["steps"] for r in runs.values() for run in r]))
    grid = grid[grid <= common]
    budgets = [b for b in budgets if b <= common] or [common]
    curves = {arm: score_matrix(arm_runs, grid, last) for arm, arm_runs in runs.items()}
    # scored at the budgets themselves: a budget between two evaluations takes the earlier one
    at = {
        arm: score_matrix(arm_runs, np.asarray(budgets, float), last)
        for arm, arm_runs in runs.items()
    }

    np.random.seed(seed)  # rliable's bootstrap draws from numpy's global generator
    point, ci = rly.get_interval_estimates(at, iqm_per_budget, reps=reps)
    out = {arm: {"iqm": {}, "reach": {}, "p_improve": {}, "efficiency": None} for arm in runs}
    for arm in runs:
        for k, budget in enumerate(budgets):
            out[arm]["iqm"][budget] = (point[arm][k], ci[arm][0][k], ci[arm][1][k])
    for level in LEVELS:

        def reach(scores, level=level):
            return np.array([first_reach(iqm_per_budget(scores), grid, level)])

        for arm in runs:
            out[arm]["reach"][level] = _runs_interval(curves[arm], reach, reps)
    if baseline in runs:
        for arm in (a for a in runs if a != baseline):
            for k, budget in enumerate(budgets):
                out[arm]["p_improve"][budget] = _pair_interval(
                    at[arm][..., k], at[baseline][..., k], probability_of_improvement, reps
                )
            out[arm]["efficiency"] = _efficiency_ci(
                runs, arm, baseline, grid, max(budgets), last, reps
            )
    out["_grid"], out["_curves"], out["_budgets"], out["_reps"] = grid, curves, budgets, reps
    out["_last"], out["_baseline"], out["_at"] = last, baseline, at
    out["_energy_td_r"] = energy_td_at(runs, list(r_at))
    return out


def _rows(scores: np.ndarray) -> np.ndarray:
    """``[runs, 1]``: the run indices of ``scores``, as the array rliable resamples."""
    return np.arange(len(scores))[:, None]


def _take(scores: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The runs of ``scores`` that a resample of :func:`_rows` drew, each run whole."""
    return scores[rows[:, 0]]


def _runs_interval(scores, func, reps) -> tuple[float, float, float]:
    """``func(scores)`` with its bootstrap CI over runs: (point, low, high). Whole runs are
    resampled (their indices go through rliable): rliable's bootstrap of a ``[runs, 1,
    budgets]`` matrix draws a run for every budget apart, which is right for a statistic at
    one budget but makes a curve of pieces of several runs."""
    from rliable import library as rly

    def of_rows(rows):
        return func(_take(scores, rows))

    point, ci = rly.get_interval_estimates({"arm": _rows(scores)}, of_rows, reps=reps)
    return float(np.ravel(point["arm"])[0]), *map(float, np.ravel(ci["arm"]))


def _pair_interval(x, y, func, reps) -> tuple[float, float, float]:
    """``func(x, y)`` of two score arrays with its stratified-bootstrap CI (the whole runs of
    each resampled apart, as in :func:`_runs_interval`): (point, low, high)."""
    from rliable import library as rly

    def of_rows(x_rows, y_rows):
        return func(_take(x, x_rows), _take(y, y_rows))

    pair = {"pair": (_rows(x), _rows(y))}
    point, ci = rly.get_interval_estimates(pair, of_rows, reps=reps)
    return float(np.ravel(point["pair"])[0]), *map(float, np.ravel(ci["pair"]))


def _efficiency_ci(runs, arm, baseline, grid, budget, last, reps) -> tuple[float, float, float]:
    """:func:`sample_efficiency` of ``arm`` against ``baseline`` on the curves up to
    ``budget`` (the baseline's final IQM is its IQM there), with its CI."""
    upto = np.union1d(grid[grid <= budget], [budget])

    def efficiency(base, other):
        return sample_efficiency(base, other, upto)

    base, other = (score_matrix(runs[a], upto, last) for a in (baseline, arm))
    return _pair_interval(base, other, efficiency, reps)


def _fmt(value: float, last: float) -> str:
    return f"> {last:.0f}" if value > last else f"{value:.0f}"


def _ratio(her: float, arm: float, grid: np.ndarray) -> str:
    """The baseline's (HER's) steps / the arm's steps to a level: ``> x`` where the baseline
    never reached it (its steps are at least the last budget), undefined where the arm did
    not."""
    last = float(grid[-1])
    if arm > last:
        return "undefined (arm not reached)"
    return f"> {last / arm:.2f}×" if her > last else f"{her / arm:.2f}×"


def stats_markdown(stats: dict, env: str) -> str:
    budgets, grid = stats["_budgets"], stats["_grid"]
    arms = [a for a in stats if not a.startswith("_")]  # "_grid", ... are not arms
    lines = [
        f"#### {env}: IQM over runs with 95 % stratified-bootstrap CIs (rliable, {stats['_reps']} "
        f"resamples); a run's score at B = its mean success over its last {stats['_last']} "
        "evaluations up to B",
        "",
        "| arm | "
        + " | ".join(f"IQM @ {b:.0f}" for b in budgets)
        + " | "
        + " | ".join(f"steps to IQM {lv}" for lv in LEVELS)
        + " |",
        "|---|" + "---|" * (len(budgets) + len(LEVELS)),
    ]
    for arm in arms:
        cells = [f"{p:.3f} [{lo:.3f}, {hi:.3f}]" for p, lo, hi in stats[arm]["iqm"].values()]
        for p, lo, hi in stats[arm]["reach"].values():
            last = float(grid[-1])
            shown = f"not reached by {last:.0f}" if p > last else _fmt(p, last)
            cells.append(f"{shown} [{_fmt(lo, last)}, {_fmt(hi, last)}]")
        lines.append(
            f"| {LABELS.get(arm, arm)} ({len(stats['_curves'][arm])} runs) | "
            + " | ".join(cells)
            + " |"
        )
    base = stats["_baseline"]
    name = LABELS.get(base, base)
    if base in arms and len(arms) > 1:
        lines += ["", f"Sample efficiency, steps of {name} / steps of the arm to IQM {LEVELS}: "]
        for arm in (a for a in arms if a != base):
            ratios = [
                _ratio(stats[base]["reach"][lv][0], stats[arm]["reach"][lv][0], grid)
                for lv in LEVELS
            ]
            lines[-1] += f"{LABELS.get(arm, arm)} {' and '.join(ratios)}; "
        lines[-1] = lines[-1].rstrip("; ") + "."
    improve = [a for a in arms if stats[a]["p_improve"]]
    if improve:
        lines += [
            "",
            f"| P(arm > {name}) | " + " | ".join(f"@ {b:.0f}" for b in budgets) + " |",
            "|---|" + "---|" * len(budgets),
        ]
        for arm in improve:
            cells = [
                f"{p:.2f} [{lo:.2f}, {hi:.2f}]" for p, lo, hi in stats[arm]["p_improve"].values()
            ]
            lines.append(f"| {LABELS.get(arm, arm)} | " + " | ".join(cells) + " |")
    lines += _efficiency_lines(stats, arms, name) + _energy_td_lines(stats["_energy_td_r"])
    return "\n".join(lines) + "\n"


def _efficiency_lines(stats: dict, arms: list[str], name: str) -> list[str]:
    arms = [arm for arm in arms if stats[arm]["efficiency"] is not None]
    if not arms:
        return []
    final_budget = max(stats["_budgets"])
    final = stats[stats["_baseline"]]["iqm"][final_budget][0]
    line = (
        f"Sample efficiency as the paper defines it: env steps for {name}'s IQM to reach its "
        f"IQM at {final_budget:.0f} ({final:.3f}) / env steps for the arm's IQM to reach it "
        "(0 where it does not), with its 95 % stratified-bootstrap CI: "
    )
    if not final > 0:  # every arm "reaches" 0 at once
        return ["", line + f"undefined while {name}'s IQM there is 0."]
    for arm in arms:
        point, low, high = stats[arm]["efficiency"]
        shown = [f"{v:.2f}×" if v > 0 else "not reached" for v in (point, low, high)]
        line += f"{LABELS.get(arm, arm)} {shown[0]} [{shown[1]}, {shown[2]}]; "
    return ["", line.rstrip("; ") + "."]


def _energy_td_lines(r_at: dict) -> list[str]:
    steps = next(iter(r_at.values()), {})
    if not steps:
        return []
    lines = [
        "",
        "| energy–TD r: mean (each run) | " + " | ".join(f"@ {s:.0f}" for s in steps) + " |",
        "|---|" + "---|" * len(steps),
    ]
    for arm, at in r_at.items():
        cells = [
            f"{np.mean(rs):.2f} ({', '.join(f'{r:.2f}' for r in rs)})" if rs else "–"
            for rs in at.values()
        ]
        lines.append(f"| {LABELS.get(arm, arm)} | " + " | ".join(cells) + " |")
    return lines


def plot_stats(stats: dict, env: str, path: Path) -> None:
    """IQM curves with their CI bands (left) and performance profiles at the largest budget."""
    import matplotlib.pyplot as plt
    from rliable import library as rly

    grid, curves = stats["_grid"], stats["_curves"]
    arms = [a for a in stats if not a.startswith("_")]

    np.random.seed(1)
    point, ci = rly.get_interval_estimates(curves, iqm_per_budget, reps=500)
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for arm in arms:
        left.plot(grid, point[arm], label=LABELS.get(arm, arm))
        left.fill_between(grid, ci[arm][0], ci[arm][1], alpha=0.2)
    left.set(xlabel="env steps", ylabel="IQM test success", ylim=(-0.02, 1.02), title=env)
    left.grid(alpha=0.3)
    left.legend()
    top = stats["_budgets"].index(max(stats["_budgets"]))
    last = {arm: stats["_at"][arm][:, :, top] for arm in arms}  # the scores at that budget
    taus = np.linspace(0.0, 1.0, 41)
    profiles, profile_cis = rly.create_performance_profile(last, taus, reps=500)
    for arm in arms:
        right.plot(taus, profiles[arm], label=LABELS.get(arm, arm))
        right.fill_between(taus, profile_cis[arm][0], profile_cis[arm][1], alpha=0.2)
    right.set(
        xlabel="test success τ",
        ylabel="fraction of runs with score > τ",
        title=f"performance profile @ {max(stats['_budgets']):.0f} steps",
    )
    right.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
