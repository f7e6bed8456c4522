"""recipes/report_stats.py: rliable's IQM, CIs, P(improvement) and steps-to-level on runs whose
values are worked out by hand."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rliable")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import report_stats  # noqa: E402

STEPS = np.arange(1, 11) * 1000.0  # 10 evaluations, one per 1000 env steps


def run(success) -> dict:
    return {"steps": STEPS, "success": np.asarray(success, dtype=float)}


def flat(value: float) -> dict:
    return run([value] * 10)


def test_iqm_probability_of_improvement_and_steps_to_level():
    """HER: 4 runs flat at 0, 0.2, 0.4, 1.0: IQM = mean of the middle two = 0.3 at any budget.
    EBP: 4 runs rising 0.1 per evaluation from 0.1 (each score = the mean of the last 5
    evaluations: at 10000 steps (0.6 + … + 1.0) / 5 = 0.8; at 5000, 0.3), so its IQM reaches
    0.5 at 7000 steps (mean of 0.3..0.7) and never reaches 0.9. P(EBP > HER) at 10000 steps:
    EBP's 0.8 beats 0, 0.2, 0.4 and loses to 1.0 for each pair: 3/4."""
    rising = [0.1 * (k + 1) for k in range(10)]
    runs = {"uniform": [flat(0.0), flat(0.2), flat(0.4), flat(1.0)], "ebp": [run(rising)] * 4}
    stats = report_stats.arm_stats(runs, [5000.0, 10000.0], reps=200)
    assert stats["_budgets"] == [5000.0, 10000.0]
    her, ebp = stats["uniform"], stats["ebp"]
    assert her["iqm"][10000.0][0] == pytest.approx(0.3)
    assert ebp["iqm"][5000.0][0] == pytest.approx(0.3)
    assert ebp["iqm"][10000.0] == pytest.approx((0.8, 0.8, 0.8))  # identical runs: no spread
    low, high = her["iqm"][10000.0][1:]
    assert 0.0 <= low < 0.3 < high <= 1.0
    assert ebp["reach"][0.5][0] == 7000.0
    assert ebp["reach"][0.9][0] > STEPS[-1]  # "not reached"
    assert ebp["p_improve"][10000.0][0] == pytest.approx(0.75)
    text = report_stats.stats_markdown(stats, "toy")
    assert "0.300 [" in text and "| HER+EBP (4 runs) |" in text and "not reached by 10000" in text
    assert "0.75 [" in text


def test_probability_of_improvement_against_another_baseline_arm():
    """``baseline="bare"``: P(arm > bare) over every pair of runs at 10000 steps. Bare runs at
    0.2 and 0.6; EBP at 0.4 and 0.7 wins 3 of the 4 pairs (0.4 < 0.6): 0.75; HER at 0.5 twice
    wins 2 of 4: 0.5. The bare arm itself has none; the table names it as the baseline."""
    runs = {
        "uniform": [flat(0.5), flat(0.5)],
        "bare": [flat(0.2), flat(0.6)],
        "ebp": [flat(0.4), flat(0.7)],
    }
    stats = report_stats.arm_stats(runs, [10000.0], reps=200, baseline="bare")
    assert stats["ebp"]["p_improve"][10000.0][0] == pytest.approx(0.75)
    assert stats["uniform"]["p_improve"][10000.0][0] == pytest.approx(0.5)
    assert stats["bare"]["p_improve"] == {}
    text = report_stats.stats_markdown(stats, "toy")
    assert "| P(arm > bare PyTorch DDPG+HER) | @ 10000 |" in text
    assert "| HER+EBP | 0.75 [" in text and "| HER | 0.50 [" in text
    assert "steps of bare PyTorch DDPG+HER / steps of the arm" in text
    without = report_stats.arm_stats({"ebp": runs["ebp"]}, [10000.0], reps=200, baseline="bare")
    assert without["ebp"]["p_improve"] == {}  # no baseline runs: no comparison


def test_budgets_past_the_runs_fall_back_to_the_last_common_step(tmp_path):
    runs = {"uniform": [flat(0.1), flat(0.3)], "ebp": [flat(0.5), flat(0.7)]}
    stats = report_stats.arm_stats(runs, [50_000.0], reps=200)
    assert stats["_budgets"] == [10000.0]
    assert stats["ebp"]["iqm"][10000.0][0] == pytest.approx(0.6)
    assert stats["ebp"]["p_improve"][10000.0][0] == pytest.approx(1.0)
    report_stats.plot_stats(stats, "toy", tmp_path / "stats.png")
    assert (tmp_path / "stats.png").stat().st_size > 0


def test_runs_short_of_the_largest_budget_are_left_out_and_named():
    """A 150k-step arm and a partial run do not enter statistics at 300k: scoring them there
    would use their last evaluations. With no run at the budget, all are kept."""
    long_steps = np.arange(1, 61) * 5000.0
    full = {"steps": long_steps, "success": np.zeros(60), "seed": "seed1"}
    partial = {"steps": long_steps[:45], "success": np.zeros(45), "seed": "seed5"}
    short = {"steps": long_steps[:30], "success": np.zeros(30), "seed": "seed1"}
    runs = {"uniform": [full, partial], "ebp": [full], "bare": [short]}
    kept, left_out = report_stats.runs_reaching(runs, 300_000.0)
    assert kept == {"uniform": [full], "ebp": [full]}
    assert left_out == ["HER seed5 (225000)", "bare PyTorch DDPG+HER seed1 (150000)"]
    assert report_stats.runs_reaching(runs, 400_000.0) == (runs, [])


def test_the_vectorised_iqm_and_improvement_are_rliables_own_bit_for_bit():
    """The bootstraps call these 10^4-10^5 times: they are rliable's functions (scipy's
    ``trim_mean`` per budget, ``mannwhitneyu`` per task) without scipy's per-call wrapper, and
    must give the same floats, ties included."""
    from rliable import metrics

    rng = np.random.default_rng(7)
    for runs, budgets in ((5, 60), (3, 7), (13, 40), (2, 3), (4, 1)):
        scores = rng.integers(0, 11, size=(runs, 1, budgets)) / 10  # test success: many ties
        per_budget = [metrics.aggregate_iqm(scores[..., k]) for k in range(budgets)]
        assert report_stats.iqm_per_budget(scores).tolist() == per_budget
        other = rng.integers(0, 11, size=(runs + 1, 1)) / 10
        rliable = metrics.probability_of_improvement(scores[..., 0], other)
        assert report_stats.probability_of_improvement(scores[..., 0], other) == rliable
    # by hand: x = 0.5, 0.5 against y = 0.5, 0.2, 0.9: wins 2, ties 2, losses 2 -> 3/6
    x, y = np.array([[0.5], [0.5]]), np.array([[0.5], [0.2], [0.9]])
    assert report_stats.probability_of_improvement(x, y) == 0.5


def test_sample_efficiency_is_the_papers_measure_with_a_bootstrap_ci():
    """Scores = the raw success (``last=1``). HER: 4 identical runs rising 0.05 an evaluation
    to 0.4 at 8000 steps, then flat: its IQM at 10000 (its final) is 0.4, first reached at
    8000. EBP: two runs rising 0.1 an evaluation (0.4 at 4000) and two rising 0.2 (0.4 at
    2000); the IQM of 4 runs is the mean of the middle two, one of each: 0.15 an evaluation,
    >= 0.4 first at 3000 -> 8000 / 3000 = 2.67. A resample with 3 or 4 of the slow runs has
    both middle runs slow (4000: 2.0x), with 3 or 4 fast ones 2000 (4.0x); each has
    probability 5/16 > 2.5 %, so the 95 % CI is exactly [2.0, 4.0]. PER flat at 0.3 never
    reaches 0.4: 0. At the budget 6000 HER's final is its IQM there (0.3, first at 6000) and
    EBP's IQM reaches 0.3 at 2000: 3.0."""
    her = [run([0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.4, 0.4])] * 4
    slow = run([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
    fast = run([0.2, 0.4, 0.6, 0.8, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    runs = {"uniform": her, "ebp": [slow, slow, fast, fast], "per": [flat(0.3)] * 3}
    stats = report_stats.arm_stats(runs, [5000.0, 10000.0], reps=400, last=1)
    assert stats["uniform"]["efficiency"] is None
    assert stats["ebp"]["efficiency"] == pytest.approx((8 / 3, 2.0, 4.0))
    assert stats["per"]["efficiency"] == (0.0, 0.0, 0.0)
    text = report_stats.stats_markdown(stats, "toy")
    assert "reach its IQM at 10000 (0.400)" in text
    assert "HER+EBP 2.67× [2.00×, 4.00×]; HER+PER not reached [not reached, not reached]." in text
    at_6000 = report_stats.arm_stats(runs, [6000.0], reps=50, last=1)
    assert at_6000["ebp"]["efficiency"][0] == pytest.approx(3.0)
    nothing = {"uniform": [flat(0.0)] * 2, "ebp": [slow, fast]}  # HER's final is 0
    text = report_stats.stats_markdown(report_stats.arm_stats(nothing, [10000.0], reps=50), "toy")
    assert "(0.000) / env steps" in text and "undefined while HER's IQM there is 0." in text
    assert "HER+EBP 1.00×" not in text


def test_curve_statistics_resample_whole_runs_and_budgets_take_no_later_evaluation():
    """Two runs an arm, 5 evaluations 1000 steps apart, scores = the raw success (``last=1``);
    the IQM of 2 runs is their mean. HER h1 = .1 .2 .3 .4 .4, h2 = 0 .1 .2 .2 .2; EBP e1 = .2 .4
    .6 .8 1, e2 = 0 .1 .2 .3 .4. A resample of whole runs is one of 3 per arm (hh 1/4, mixed
    1/2): HER's final (at 5000) and its first step there are h1h1 0.4 @ 4000, mixed 0.3 @ 4000,
    h2h2 0.2 @ 3000; EBP's steps to those levels: e1e1 2000 / 2000 / 1000, mixed 3000 / 3000 /
    2000, e2e2 5000 / 4000 / 3000. The 9 ratios run from 0.8 (h1h1, e2e2) to 3.0 (h2h2, e1e1),
    each 1/16 > 2.5 %: the CI is exactly [0.8, 3.0] around the point 4000 / 3000. (Mixed HER
    reaches its final 0.3 = (0.4 + 0.2) / 2 = 0.30000000000000004 at 4000, where e2e2 is 0.3:
    that is reached, 1.0, not 0.8.) A budget of 3500 scores the evaluations at 3000, not 4000."""
    grid = np.arange(1, 6) * 1000.0

    def run5(success):
        return {"steps": grid, "success": np.asarray(success, dtype=float)}

    her = [run5([0.1, 0.2, 0.3, 0.4, 0.4]), run5([0.0, 0.1, 0.2, 0.2, 0.2])]
    ebp = [run5([0.2, 0.4, 0.6, 0.8, 1.0]), run5([0.0, 0.1, 0.2, 0.3, 0.4])]
    stats = report_stats.arm_stats(
        {"uniform": her, "ebp": ebp}, [3500.0, 5000.0], reps=1000, last=1
    )
    assert stats["ebp"]["efficiency"] == pytest.approx((4 / 3, 0.8, 3.0))
    assert stats["ebp"]["iqm"][3500.0][0] == pytest.approx(0.4)  # (0.6 + 0.2) / 2, at 3000
    assert stats["uniform"]["iqm"][3500.0][0] == pytest.approx(0.25)
    # EBP's IQM reaches 0.5 at 4000 (0.55); resamples: e1e1 at 3000, e2e2 never (2 × 5000)
    assert stats["ebp"]["reach"][0.5] == pytest.approx((4000.0, 3000.0, 10000.0))
    # every resample of a curve statistic is made of whole runs: each run here is 2x its
    # first value at its second budget, which a curve pieced from two runs is not
    whole = np.array([[[1.0, 2.0, 3.0]], [[10.0, 20.0, 30.0]], [[5.0, 10.0, 0.0]]])

    def doubled(scores):
        return np.array([float(np.all(scores[:, 0, 1] == 2 * scores[:, 0, 0]))])

    assert report_stats._runs_interval(whole, doubled, 200) == (1.0, 1.0, 1.0)
    # up to a budget of 3500 HER's final is its IQM at 3000, 0.25 (first there); EBP's IQM
    # reaches 0.25 at 2000: 1.5 (the curves up to 4000 would give 0.3 @ 4000 / 3000)
    at_3500 = report_stats.arm_stats({"uniform": her, "ebp": ebp}, [3500.0], reps=50, last=1)
    assert at_3500["ebp"]["efficiency"][0] == pytest.approx(1.5)


def test_a_level_met_to_within_rounding_is_reached():
    """Runs of 0.84 and 0.96 have an IQM of 0.8999999999999999: IQM 0.9 is reached there."""
    curve = report_stats.iqm_per_budget(np.array([[[0.5, 0.84]], [[0.5, 0.96]]]))
    assert curve[1] != 0.9  # the rounding this is about
    assert report_stats.first_reach(curve, np.array([1000.0, 2000.0]), 0.9) == 2000.0


def test_energy_td_r_at_given_steps_per_run():
    """Each run's r logged at the asked step; a run that logged none there is left out, and a
    step no run logged shows '–'."""
    ebp = [
        {**flat(0.5), "energy_td_r": (np.array([5000.0, 10000.0]), np.array([0.2, 0.6]))},
        {**flat(0.5), "energy_td_r": (np.array([5000.0]), np.array([0.4]))},
        flat(0.5),  # logged no r
    ]
    runs = {"uniform": [flat(0.1)], "ebp": ebp}
    assert report_stats.energy_td_at(runs, [5000.0, 10000.0]) == {
        "uniform": {5000.0: [], 10000.0: []},
        "ebp": {5000.0: [0.2, 0.4], 10000.0: [0.6]},
    }
    stats = report_stats.arm_stats(runs, [10000.0], reps=50, r_at=(5000.0, 10000.0))
    text = report_stats.stats_markdown(stats, "toy")
    assert "| energy–TD r: mean (each run) | @ 5000 | @ 10000 |" in text
    assert "| HER+EBP | 0.30 (0.20, 0.40) | 0.60 (0.60) |" in text
    assert "| HER | – | – |" in text
    assert "energy–TD r" not in report_stats.stats_markdown(
        report_stats.arm_stats(runs, [10000.0], reps=50), "toy"
    )


def test_report_refuses_bad_env_steps_and_names_the_argument(tmp_path):
    """--r-at without --stats, and env steps that are not numbers, get the parser's error
    (exit 2) naming the flag and the form it expects, not a traceback."""
    import subprocess

    script = Path(__file__).resolve().parents[1] / "recipes" / "report.py"
    for args, expected in (
        (["--r-at", "100000"], "--r-at adds a table to --stats"),
        (["--stats", "--r-at", "1e5,x"], "--r-at '1e5,x': expected S1,S2"),
        (["--stats", "push=1e5,x"], "--stats 'push=1e5,x': expected ENV=B1,B2"),
        (["--stats", "push"], "--stats 'push': expected ENV=B1,B2"),
    ):
        done = subprocess.run(
            [sys.executable, str(script), str(tmp_path), *args], capture_output=True, text=True
        )
        assert done.returncode == 2 and expected in done.stderr, done.stderr
