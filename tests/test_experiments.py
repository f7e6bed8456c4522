"""recipes/experiments.py resumes runs and exports their logs; recipes/report.py reads them."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TINY = ["cycles=2", "batches=5", "eval_episodes=2", "buffer_size=10000"]


def experiments(tmp_path, epochs):
    command = [
        sys.executable,
        "recipes/experiments.py",
        "--env",
        "fetch_reach",
        "--arms",
        "uniform",
        "ebp",
        "--seeds",
        "1",
        "--epochs",
        str(epochs),
        "--runs",
        str(tmp_path / "runs"),
        "--results",
        str(tmp_path / "results"),
        *TINY,
    ]
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)


@pytest.mark.slow  # real recipe runs, resumed
def test_runner_resumes_exports_and_report_reads_the_exports(tmp_path):
    first = experiments(tmp_path, 1)
    assert first.returncode == 0, first.stdout + first.stderr
    assert first.stdout.count("(fresh)") == 2
    assert first.stdout.count("finished:") == 2 and "stopped:" not in first.stdout
    second = experiments(tmp_path, 2)  # one more epoch: both runs continue from checkpoints
    assert second.returncode == 0, second.stdout + second.stderr
    assert second.stdout.count("(resume)") == 2
    summary = json.loads((tmp_path / "results/fetch_reach/ebp/seed1/summary.json").read_text())
    assert summary["status"] == "finished" and summary["epochs_done"] == 2
    assert len(summary["commands"]) == 2 and summary["commands"][1].endswith("ebp/seed1")
    success = (tmp_path / "results/fetch_reach/ebp/seed1/scalars/test/success.csv").read_text()
    assert len(success.splitlines()) == 2  # one line per epoch, none lost or duplicated
    third = experiments(tmp_path, 2)  # nothing left to do
    assert third.stdout.count("finished:") == 2

    report = subprocess.run(
        [sys.executable, "recipes/report.py", str(tmp_path / "results")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert report.returncode == 0, report.stderr
    assert "| HER | 1 (seed1 finished)" in report.stdout
    assert "| HER+EBP | 1 (seed1 finished)" in report.stdout
    # printed only: the results (committed, in a project) are left as they were without -o
    assert not list((tmp_path / "results").rglob("*.md")) + list(
        (tmp_path / "results").rglob("*.png")
    )
    out = tmp_path / "report"
    command = [sys.executable, "recipes/report.py", str(tmp_path / "results"), "-o", str(out)]
    written = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert written.returncode == 0, written.stderr
    assert sorted(p.name for p in (out / "fetch_reach").iterdir()) == ["curves.png", "report.md"]
    assert (out / "fetch_reach" / "report.md").read_text() + "\n" == written.stdout
    assert (out / "fetch_reach" / "curves.png").stat().st_size > 0


def fake_run(
    results: Path,
    arm: str,
    seed: int,
    success: list[float],
    status="finished",
    at_reset=None,
    energy_td_r: dict | None = None,
    epoch_s: float = 10.0,
):
    """A run's exported logs, one epoch each 1000 env steps and ``epoch_s`` seconds;
    ``energy_td_r``: ``{step: r}``."""
    run = results / "push" / arm / f"seed{seed}"
    walls = [epoch_s * (k + 1) for k in range(len(success))]
    scalars = {"test/success": success, "time/wall": walls}
    if at_reset is not None:
        scalars["test/success_at_reset"] = at_reset
    rows = {name: dict(enumerate(values, 1)) for name, values in scalars.items()}
    if energy_td_r is not None:
        rows["analysis/energy_td_r"] = {step // 1000: r for step, r in energy_td_r.items()}
    for name, values in rows.items():
        path = run / "scalars" / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{1000 * k},{v}\n" for k, v in values.items()))
    (run / "summary.json").write_text(json.dumps({"status": status}))


def test_report_compares_equal_epochs_and_leaves_an_undefined_ratio_undefined(tmp_path):
    results = tmp_path / "results"
    fake_run(results, "uniform", 1, [0.0, 0.0, 0.0])
    # went on for a fourth epoch; logged the test episodes that start solved, and the
    # energy-TD r only after the first 3 epochs (a run resumed with analysis.energy_td_every)
    fake_run(
        results,
        "ebp",
        1,
        [0.0, 0.5, 0.5, 1.0],
        at_reset=[0.1, 0.2, 0.3, 0.9],
        energy_td_r={4000: 0.37},
    )
    fake_run(results, "per", 1, [0.0, 0.5], status="partial")

    def report(*args):
        out = subprocess.run(
            [sys.executable, "recipes/report.py", str(results), *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr
        return {line.split(" | ")[0]: line.split(" | ") for line in out.stdout.splitlines()}

    rows = report("--epochs", "3")
    assert rows["| HER+EBP"][1] == "1 (seed1 finished (4 epochs, cut to 3))"
    env = next(p.name for p in results.iterdir() if p.is_dir())
    assert report("--epochs", f"{env}=3") == rows  # the same, per env
    assert rows["| HER+EBP"][2] == "0.500 ± 0.000 @ 3000" and rows["| HER+EBP"][5] == "0.500"
    assert rows["| HER+EBP"][3] == "0.333 ± 0.000"  # the mean of its 3 (< 5) epochs
    assert rows["| HER+EBP"][4] == "0.200 (1 runs)" and rows["| HER"][4] == "–"  # cut to 3
    assert rows["| HER+PER"][1] == "1 (seed1 partial)"
    assert rows["| HER"][7] == "–"  # HER's final success is 0: no sample-efficiency ratio
    assert rows["| HER+EBP"][10] == "– |"  # no energy-TD r within the 3 epochs compared
    whole = report()["| HER+EBP"]
    assert whole[2] == "1.000 ± 0.000 @ 4000" and whole[4] == "0.375 (1 runs)"
    assert whole[10] == "0.37 |"

    fake_run(results, "uniform", 1, [0.0, 0.0, 0.5])  # HER reaches its final 0.5 at 3000 steps
    rows = report("--epochs", "3")
    assert rows["| HER"][7] == "1.00× (0.500 @ 3000)"
    assert rows["| HER+EBP"][7] == "1.50× (0.500 @ 3000)"  # EBP reaches 0.5 at 2000 steps
    # PER's run ends at 2000 steps, where HER's success is still 0: no ratio against HER's
    # success at 3000, which PER's runs could not have been measured against
    assert rows["| HER+PER"][7] == "–"


def test_without_a_her_run_the_ratios_to_her_are_dashes_and_the_rest_is_scored(tmp_path):
    """EBP and PER runs only: each arm's own cells as ever (PER's median epoch 14 s, its final
    success 0.25), no efficiency or epoch ratio against a HER it does not have ("–", not
    "nan×")."""
    results = tmp_path / "results"
    fake_run(results, "ebp", 1, [0.0, 0.5, 0.75], epoch_s=12.0)
    fake_run(results, "per", 1, [0.0, 0.125, 0.25], epoch_s=14.0)
    out = subprocess.run(
        [sys.executable, "recipes/report.py", str(results)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    rows = {line.split(" | ")[0]: line.split(" | ") for line in out.stdout.splitlines()}
    assert "| HER" not in rows
    per = rows["| HER+PER"]
    assert per[2] == "0.250 ± 0.000 @ 3000" and per[8] == "14.0"
    assert per[7] == "–" and per[9] == "–"
    assert rows["| HER+EBP"][8] == "12.0" and rows["| HER+EBP"][9] == "–"


def test_the_tables_efficiency_needs_an_evaluation_of_both_arms_by_their_common_step():
    """HER evaluated at 2000 and 4000 steps, an arm whose run ended at 1000: nothing of HER's
    by 1000, so no ratio ("–", not a crash); against an arm to 4000 the ratio is HER's steps
    to its 0.4 (4000) over the arm's (2000: 0.5), labelled with the step it is read at."""
    sys.path.insert(0, str(ROOT / "recipes"))
    import numpy as np
    from report import efficiency_cell

    def runs(steps, success):
        return [{"steps": np.array(steps, float), "success": np.array(success, float)}]

    her = runs([2000, 4000], [0.1, 0.4])
    assert efficiency_cell(her, runs([1000], [0.3])) == "–"
    assert efficiency_cell(her, runs([2000, 4000], [0.5, 0.9])) == "2.00× (0.400 @ 4000)"


def test_epochs_may_be_given_per_env():
    sys.path.insert(0, str(ROOT / "recipes"))
    from experiments import epochs_per_env

    assert epochs_per_env(["fetch_push", "hand_egg"], ["30"]) == {"fetch_push": 30, "hand_egg": 30}
    assert epochs_per_env(["fetch_push", "hand_egg"], ["fetch_push=30", "hand_egg=10"]) == {
        "fetch_push": 30,
        "hand_egg": 10,
    }
    with pytest.raises(SystemExit, match="ENV=N for each of --env fetch_push hand_egg"):
        epochs_per_env(["fetch_push", "hand_egg"], ["fetch_push=30"])


def test_a_command_is_recorded_when_its_job_starts(tmp_path):
    """A runner killed outright (no export) still leaves every command in summary.json."""
    sys.path.insert(0, str(ROOT / "recipes"))
    from experiments import Job, command_for, record_start

    job = Job("fetch_push", "ebp", 1, 30, runs=tmp_path / "runs", results=tmp_path / "results")
    record_start(job, command_for(job))
    job.epochs = 50
    record_start(job, command_for(job))
    summary = json.loads((job.result_dir / "summary.json").read_text())
    assert summary["status"] == "running"
    assert [command.split()[:2] for command in summary["commands"]] == [
        ["python", "recipes/ddpg_her_ebp.py"]
    ] * 2
    assert "epochs=30" in summary["commands"][0] and "epochs=50" in summary["commands"][1]


def test_a_job_that_dies_before_its_config_is_marked_crashed(tmp_path):
    sys.path.insert(0, str(ROOT / "recipes"))
    from experiments import Job, command_for, export, record_start

    job = Job("fetch_push", "ebp", 1, 30, runs=tmp_path / "runs", results=tmp_path / "results")
    record_start(job, command_for(job))
    export(job, "crashed")  # the recipe failed before writing run_dir/config.yaml
    summary = json.loads((job.result_dir / "summary.json").read_text())
    assert summary["status"] == "crashed" and summary["epochs_done"] == 0
    assert len(summary["commands"]) == 1
    other = Job("fetch_push", "per", 1, 30, runs=tmp_path / "runs", results=tmp_path / "results")
    export(other, "ok")  # never started: nothing is written
    assert not other.result_dir.exists()


def test_algo_is_passed_to_the_recipe_and_picks_default_dirs(tmp_path):
    """``--algo sac`` runs the recipe with ``algo=sac`` (recorded in the summary and the run's
    config); ``algo=`` as a plain override is refused, since the runner picks dirs by it."""
    command = [sys.executable, "recipes/experiments.py", "--algo", "sac", "--env", "fetch_reach"]
    command += ["--arms", "ebp", "--seeds", "1", "--epochs", "1"]
    command += ["--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results"), *TINY]
    out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    result = tmp_path / "results/fetch_reach/ebp/seed1"
    assert json.loads((result / "summary.json").read_text())["commands"][0].count("algo=sac") == 1
    assert "name: sac" in (result / "config.yaml").read_text()
    refused = subprocess.run(
        [*command, "algo=td3"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert refused.returncode != 0 and "pass the learner as --algo NAME" in refused.stderr


def test_report_names_the_learner_and_refuses_to_mix_learners(tmp_path):
    results = tmp_path / "results"
    fake_run(results, "uniform", 1, [0.0, 0.5])
    fake_run(results, "ebp", 1, [0.5, 1.0])
    for arm in ("uniform", "ebp"):
        (results / "push" / arm / "seed1" / "config.yaml").write_text("algo:\n  name: sac\n")

    def report():
        command = [sys.executable, "recipes/report.py", str(results)]
        return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)

    out = report()
    assert out.returncode == 0, out.stderr
    assert "### push (algo=sac)" in out.stdout
    (results / "push" / "ebp" / "seed1" / "config.yaml").write_text("seed: 1\n")  # no algo: ddpg
    out = report()
    assert out.returncode != 0 and "its runs mix learners (ddpg, sac)" in out.stderr


def test_report_scores_the_common_evaluation_set_on_request_and_names_runs_without_it(tmp_path):
    """``--set eval``: the runs' ``eval/success`` (every 5th epoch here: epochs 5 and 10), a score
    = the last evaluation (50 episodes), the set named above the table; a run that never logged
    the set is left out by name. The default still scores ``test/success``."""
    results = tmp_path / "results"
    fake_run(results, "uniform", 1, [0.1] * 10)
    fake_run(results, "ebp", 1, [0.3] * 10)
    fake_run(results, "per", 1, [0.9] * 10)  # an older run: no common set
    for arm, values in (("uniform", (0.06, 0.1)), ("ebp", (0.2, 0.7))):
        for name, rows in (("success", values), ("success_at_reset", (0.06, 0.06))):
            path = results / "push" / arm / "seed1" / "scalars" / "eval" / f"{name}.csv"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(f"5000,{rows[0]}\n10000,{rows[1]}\n")

    def report(*args):
        command = [sys.executable, "recipes/report.py", str(results), *args]
        out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return out.stdout

    text = report("--set", "eval")
    assert "Scored on the common evaluation set (eval/success" in text
    assert "Left out: per/seed1 (no eval/ logs)." in text
    rows = {line.split(" | ")[0]: line.split(" | ") for line in text.splitlines()}
    assert "| HER+PER" not in rows
    assert rows["| HER+EBP"][2] == "0.700 ± 0.000 @ 10000"  # final: the last evaluation
    assert rows["| HER+EBP"][3] == "0.700 ± 0.000"  # the last 1 evaluation
    assert rows["| HER+EBP"][4] == "0.060 (1 runs)"
    assert rows["| HER"][5] == "0.100"  # best of 0.06 and 0.1
    assert "last 1 evaluations" in text
    default = report()
    assert "Scored on each run's own test episodes" in default and "HER+PER" in default
    rows = {line.split(" | ")[0]: line.split(" | ") for line in default.splitlines()}
    assert rows["| HER+EBP"][3] == "0.300 ± 0.000"  # last 5 epochs of test/success
    early = report("--set", "eval", "--epochs", "4")  # before the first evaluation (epoch 5)
    assert "### push\n\nNo run to score on the common evaluation set" in early
    assert (
        "Left out: ebp/seed1 (no eval evaluation in its first 4 epochs), per/seed1 (no eval/ "
        "logs), uniform/seed1 (no eval evaluation in its first 4 epochs)." in early
    )
    (results / "push" / "ebp" / "seed1" / "scalars" / "eval" / "success.csv").write_text(
        "3000,0.25\n5000,0.2\n10000,0.7\n"
    )  # an evaluation at epoch 3 too: ebp is scored on it, uniform left out by name
    early = report("--set", "eval", "--epochs", "4")
    rows = {line.split(" | ")[0]: line.split(" | ") for line in early.splitlines()}
    assert rows["| HER+EBP"][2] == "0.250 ± 0.000 @ 3000" and "| HER" not in rows
    assert "Left out: per/seed1 (no eval/ logs), uniform/seed1 (no eval evaluation in its " in early


def test_report_compares_every_arm_with_the_baseline_arm_on_request(tmp_path):
    """``--baseline bare``: the sample efficiency is the steps the bare arm needs to reach its
    own success at 3000 (0.5, first at 2000) over each arm's (EBP 1000: 2.00×; HER 3000: 0.67×),
    named in the text and the header; an arm the env has no runs of is refused by name."""
    results = tmp_path / "results"
    fake_run(results, "uniform", 1, [0.0, 0.0, 0.5], epoch_s=12.0)
    fake_run(results, "bare", 1, [0.0, 0.5, 0.5], epoch_s=8.0)
    fake_run(results, "ebp", 1, [0.5, 1.0, 1.0])

    def report(*args):
        command = [sys.executable, "recipes/report.py", str(results), *args]
        return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)

    out = report("--baseline", "bare")
    assert out.returncode == 0, out.stderr
    assert "env steps for bare PyTorch DDPG+HER's mean curve to reach its success" in out.stdout
    assert "| sample efficiency vs bare PyTorch DDPG+HER | s / epoch |" in out.stdout
    rows = {line.split(" | ")[0]: line.split(" | ") for line in out.stdout.splitlines()}
    assert rows["| bare PyTorch DDPG+HER"][7] == "1.00× (0.500 @ 3000)"
    assert rows["| HER+EBP"][7] == "2.00× (0.500 @ 3000)"
    assert rows["| HER"][7] == "0.67× (0.500 @ 3000)"
    # s / epoch 12, 8, 10: the epoch time against the bare arm's 8 s
    assert rows["| HER"][9] == "1.50×" and rows["| HER+EBP"][9] == "1.25×"
    default = {line.split(" | ")[0]: line.split(" | ") for line in report().stdout.splitlines()}
    assert default["| HER+EBP"][7] == "3.00× (0.500 @ 3000)"
    assert default["| bare PyTorch DDPG+HER"][7] == "1.50× (0.500 @ 3000)"
    assert default["| bare PyTorch DDPG+HER"][9] == "0.67×"  # against HER's 12 s
    refused = report("--baseline", "per")
    assert refused.returncode != 0 and refused.stdout == ""  # refused before any env is printed
    assert (
        "--baseline per: " in refused.stderr and "its arms: bare, ebp, uniform." in refused.stderr
    )


def test_report_stats_against_a_baseline_and_one_short_of_the_budget(tmp_path):
    """``--stats --baseline bare``: P(arm > bare) in the statistics at 3000 steps, a score the
    mean of a run's evaluations so far (EBP 0.83 beats bare's 0.33: 1.00; HER's 0.17 loses:
    0.00); a bare run short of the budget leaves the statistics
    without that comparison, and the report says so instead of dropping the table silently."""
    pytest.importorskip("rliable")
    results = tmp_path / "results"
    fake_run(results, "uniform", 1, [0.0, 0.0, 0.5])
    fake_run(results, "bare", 1, [0.0, 0.5, 0.5])
    fake_run(results, "ebp", 1, [0.5, 1.0, 1.0])

    def report(*args):
        command = [sys.executable, "recipes/report.py", str(results), "--baseline", "bare"]
        out = subprocess.run(
            [*command, *args], cwd=ROOT, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0, out.stderr
        return out.stdout

    text = report("--stats", "push=3000")
    assert "| P(arm > bare PyTorch DDPG+HER) | @ 3000 |" in text
    assert "| HER+EBP | 1.00 [" in text and "| HER | 0.00 [" in text
    fake_run(results, "uniform", 1, [0.0, 0.0, 0.5, 0.5])  # a fourth epoch: the budget 4000
    fake_run(results, "ebp", 1, [0.5, 1.0, 1.0, 1.0])
    text = report("--stats", "push=4000")
    assert "P(arm > bare" not in text.split("No P(arm")[0]
    assert "short of 4000 env steps: bare PyTorch DDPG+HER seed1 (3000)" in text
    assert "No P(arm > bare PyTorch DDPG+HER) and no sample efficiency against it" in text


# a job that waits to be stopped and exits as the recipe does on Ctrl-C (130); the file it is
# given says that its handler is set
WAITING_JOB = (
    "import signal, sys, time\n"
    "signal.signal(signal.SIGINT, lambda *_: sys.exit(130))\n"
    "open(sys.argv[1], 'w').close()\n"
    "time.sleep(120)\n"
)


def test_a_job_another_runner_finished_meanwhile_is_not_started_again(tmp_path):
    """Two runners (lanes) over the same run dirs: while this one runs ``uniform``, another
    finishes ``ebp`` (stood in for by ``uniform``'s command writing ``ebp``'s last
    checkpoint). ``ebp`` is then reported finished and never started (the recipe refused the
    resume of a finished run, and its summary, a finished run's, read ``crashed`` with one
    command more)."""
    runs, results = tmp_path / "runs", tmp_path / "results"
    finished = runs / "fetch_reach/ebp/seed1"
    summary = {"commands": ["python recipes/ddpg_her_ebp.py env=fetch_reach"], "status": "finished"}
    (results / "fetch_reach/ebp/seed1").mkdir(parents=True)
    (results / "fetch_reach/ebp/seed1/summary.json").write_text(json.dumps(summary))
    finish_other = (
        "import pathlib, sys, torch\n"
        "pathlib.Path(sys.argv[1]).mkdir(parents=True)\n"
        "torch.save({'progress': {'epoch': 3}}, sys.argv[1] + '/checkpoint.pt')\n"
    )
    driver = (
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT / 'recipes')!r})\n"
        "import experiments\n"
        f"experiments.command_for = lambda job: [sys.executable, '-c', {finish_other!r}, "
        f"{str(finished)!r}] if job.arm == 'uniform' else [sys.executable, '-c', 'exit(3)']\n"
        "jobs = [experiments.Job('fetch_reach', arm, 1, 3, "
        f"runs=experiments.Path({str(runs)!r}), results=experiments.Path({str(results)!r})) "
        "for arm in ('uniform', 'ebp')]\n"
        "sys.exit(experiments.run(jobs, parallel=1))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", driver], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert [line.split()[:2] for line in out.stdout.splitlines()] == [
        ["start:", "fetch_reach/uniform/seed1"],
        ["stopped:", "fetch_reach/uniform/seed1"],  # the stand-in left no checkpoint of its own
        ["finished:", "fetch_reach/ebp/seed1"],
    ]
    kept = json.loads((results / "fetch_reach/ebp/seed1/summary.json").read_text())
    assert kept["status"] == "finished" and kept["epochs_done"] == 3
    assert kept["commands"] == summary["commands"]


@pytest.mark.parametrize("signum", [2, 15])  # SIGINT, SIGTERM
def test_a_stopped_runner_stops_its_jobs_starts_no_more_and_exits_non_zero(tmp_path, signum):
    """Stopped while two of three jobs run, the runner passes Ctrl-C to both, starts none of the
    rest and exits 128 + the signal (130, 143), so that ``experiments.py ... && next`` stops
    there (with 0, a campaign's chain went on to its next arms)."""
    import signal
    import time

    driver = (
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT / 'recipes')!r})\n"
        "import experiments\n"
        f"experiments.command_for = lambda job: [sys.executable, '-c', {WAITING_JOB!r}, "
        "str(job.run_dir) + '.ready']\n"
        "jobs = [experiments.Job('fetch_reach', arm, 1, 1, "
        f"runs=experiments.Path({str(tmp_path / 'runs')!r}), "
        f"results=experiments.Path({str(tmp_path / 'results')!r})) "
        "for arm in ('uniform', 'ebp', 'per')]\n"
        "sys.exit(experiments.run(jobs, parallel=2))\n"
    )
    runner = subprocess.Popen(
        [sys.executable, "-u", "-c", driver], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    started = [runner.stdout.readline() for _ in range(2)]
    assert [line.split()[:2] for line in started] == [
        ["start:", "fetch_reach/uniform/seed1"],
        ["start:", "fetch_reach/ebp/seed1"],
    ]
    ready = [tmp_path / "runs/fetch_reach" / arm / "seed1.ready" for arm in ("uniform", "ebp")]
    deadline = time.monotonic() + 120
    while not all(path.exists() for path in ready) and time.monotonic() < deadline:
        time.sleep(0.1)
    runner.send_signal(signal.Signals(signum))
    rest, _ = runner.communicate(timeout=60)
    assert runner.returncode == 128 + signum, rest
    assert sorted(line.split()[1] for line in rest.splitlines() if line.startswith("stopped:")) == [
        "fetch_reach/ebp/seed1",
        "fetch_reach/uniform/seed1",
    ]
    assert "exit 130" in rest and "per/seed1" not in rest
