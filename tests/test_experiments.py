"""recipes/experiments.py resumes runs and exports their logs; recipes/report.py reads them."""

import json
import subprocess
import sys
from pathlib import Path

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


def test_runner_resumes_exports_and_report_reads_the_exports(tmp_path):
    first = experiments(tmp_path, 1)
    assert first.returncode == 0, first.stdout + first.stderr
    assert first.stdout.count("(fresh)") == 2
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
    assert (tmp_path / "results/fetch_reach/curves.png").stat().st_size > 0
