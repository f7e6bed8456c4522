"""One process per run directory (``recipes/run_lock.py``): a second process, fresh or resumed,
is refused at once naming the holder; a killed holder leaves no stale lock; ``experiments.py``
skips a job whose run directory is in use."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from test_recipe import ROOT, TINY, compose, scalar

sys.path.insert(0, str(ROOT / "recipes"))
import checkpoints  # noqa: E402
import experiments  # noqa: E402
import run_lock  # noqa: E402

HOLD = """
import sys, time
sys.path.insert(0, {recipes!r})
import run_lock
run_lock.lock_run_dir(__import__("pathlib").Path({run_dir!r}))
print("locked", flush=True)
time.sleep(600)
"""


@pytest.fixture
def holder(tmp_path):
    """Another process that holds ``tmp_path / "run"``'s lock until the test kills it."""
    run_dir = tmp_path / "run"
    code = HOLD.format(recipes=str(ROOT / "recipes"), run_dir=str(run_dir))
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline() == "locked\n"
    yield run_dir, process
    process.kill()
    process.wait()


def test_a_held_run_dir_is_refused_naming_the_holder_and_freed_by_its_death(holder):
    run_dir, process = holder
    assert run_lock.lock_holder(run_dir) == process.pid
    with pytest.raises(run_lock.RunDirInUse, match=rf"in use by process {process.pid} "):
        run_lock.lock_run_dir(run_dir)
    process.send_signal(signal.SIGKILL)  # no handler, no cleanup: the kernel drops the lock
    process.wait()
    assert run_lock.lock_holder(run_dir) is None
    run_lock.lock_run_dir(run_dir)  # taken by this process now
    assert (run_dir / "run.lock").read_text() == f"{os.getpid()}\n"
    assert run_lock.lock_holder(run_dir) == os.getpid()  # flock: one holder, even this process
    os.close(run_lock._HELD.pop(run_dir.resolve()))  # let it go
    assert run_lock.lock_holder(run_dir.parent / "never") is None
    assert not (run_dir.parent / "never").exists()


def test_the_recipe_refuses_a_fresh_run_or_a_resume_beside_a_live_one(holder):
    """The live run is still in its first epoch (a config.yaml, no checkpoint): the second
    start is told who runs there, not sent to delete the directory."""
    run_dir, process = holder
    (run_dir / "config.yaml").write_text("seed: 1\n")
    for overrides in ([f"run_dir={run_dir}"], [f"resume={run_dir}"]):
        with pytest.raises(run_lock.RunDirInUse, match=rf"process {process.pid} .*resume="):
            checkpoints.prepare_run_dir(compose("env=fetch_reach", *overrides))


def test_experiments_skips_a_job_whose_run_dir_is_in_use(tmp_path, capsys):
    job = experiments.Job("fetch_reach", "ebp", 1, 2, runs=tmp_path / "runs", results=tmp_path)
    code = HOLD.format(recipes=str(ROOT / "recipes"), run_dir=str(job.run_dir))
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline() == "locked\n"
        assert experiments.run([job], parallel=1) == 0
    finally:
        process.kill()
        process.wait()
    out = capsys.readouterr().out
    assert f"skipped:  {job.name} (run_dir {job.run_dir} is in use by process {process.pid})" in out
    assert "start:" not in out and not (job.result_dir / "summary.json").exists()


@pytest.mark.slow
def test_two_resumes_of_one_run_started_together_leave_one_run(tmp_path):
    """A chain started twice: exactly one resume runs, the other stops at once naming it, and
    the logs hold each epoch once."""
    run_dir = tmp_path / "run"
    base = [sys.executable, str(ROOT / "recipes" / "ddpg_her_ebp.py"), "env=fetch_reach", *TINY]
    first = subprocess.run([*base, "epochs=1", f"run_dir={run_dir}", "threads=1"], cwd=ROOT,
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    assert first.returncode == 0, first.stderr[-2000:]
    resume = [*base, "epochs=3", f"resume={run_dir}", "threads=1"]
    processes = [
        subprocess.Popen(
            resume, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    outs = [process.communicate(timeout=600) for process in processes]
    codes = sorted(process.returncode for process in processes)
    assert codes == [0, 1], [err[-2000:] for _, err in outs]
    winner = next(p for p in processes if p.returncode == 0)
    loser_err = next(err for p, (_, err) in zip(processes, outs, strict=True) if p.returncode)
    assert f"is in use by process {winner.pid} " in loser_err
    steps = [step for step, _ in scalar(run_dir, "test/success")]
    assert steps == [300, 600, 900]  # 3 cycles * 2 episodes * 50 steps an epoch


@pytest.mark.slow
def test_a_killed_runs_lock_does_not_outlive_it(tmp_path):
    run_dir = tmp_path / "run"
    base = [sys.executable, str(ROOT / "recipes" / "ddpg_her_ebp.py"), "env=fetch_reach", *TINY]
    process = subprocess.Popen([*base, "epochs=50", f"run_dir={run_dir}", "threads=1"], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 300
    while not (run_dir / "checkpoint.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert run_lock.lock_holder(run_dir) == process.pid
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert run_lock.lock_holder(run_dir) is None
    out = subprocess.run([*base, "epochs=3", f"resume={run_dir}", "threads=1"], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert [step for step, _ in scalar(run_dir, "test/success")] == [300, 600, 900]
