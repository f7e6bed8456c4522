"""Ctrl-C as a user types it: in a real terminal (a pty), with the output through a pipe that
the same Ctrl-C kills (``| tee``), into a file, or into a pipe that closes early (``| head``).
Every time the run checkpoints, stops its workers and exits; a second Ctrl-C aborts at once."""

from __future__ import annotations

import io
import os
import pty
import select
import signal
import subprocess
import sys
import time

import pytest
import torch
from test_recipe import RECIPE, ROOT, TINY

sys.path.insert(0, str(ROOT / "recipes"))
from checkpoints import descendants  # noqa: E402
from safe_output import SafeStream  # noqa: E402


def closed_pipe() -> io.TextIOWrapper:
    read_end, write_end = os.pipe()
    os.close(read_end)
    return io.TextIOWrapper(os.fdopen(write_end, "wb", buffering=0), write_through=True)


def test_a_stream_whose_reader_is_gone_drops_output_instead_of_raising():
    with pytest.raises(BrokenPipeError):  # what the recipe's progress bar met before
        closed_pipe().write("progress 1/50\n")
    raw = closed_pipe()
    stream = SafeStream(raw)
    assert stream.write("progress 1/50\n") == len("progress 1/50\n")  # EPIPE: silenced
    assert stream.broken
    assert stream.write("x" * 100_000) == 100_000
    stream.flush()
    os.write(raw.fileno(), b"at exit")  # the descriptor now points at /dev/null: no EPIPE
    assert stream.fileno() == raw.fileno()  # everything else is the wrapped stream's


def in_terminal(command: str, *, ready, ctrl_c: int, timeout: float = 300) -> None:
    """Runs ``bash -c command`` on a new pty; once ``ready(screen)`` is true, types Ctrl-C
    ``ctrl_c`` times (half a second apart) and waits for every process on the terminal to end
    (fails if that takes more than ``timeout`` seconds from the start)."""
    pid, fd = pty.fork()
    if pid == 0:  # the shell, its pipeline and the recipe's workers: the terminal's process group
        os.chdir(ROOT)
        os.execvp("bash", ["bash", "-c", command])
    screen, typed, start = b"", [], time.monotonic()
    while True:
        if time.monotonic() - start > timeout:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail(f"still running {timeout} s after the start; terminal: {screen[-2000:]!r}")
        due = not typed or time.monotonic() - typed[-1] > 0.5
        if len(typed) < ctrl_c and due and ready(screen):
            os.write(fd, b"\x03")
            typed.append(time.monotonic())
        if select.select([fd], [], [], 0.2)[0]:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # EIO: every process of the terminal has closed it
                chunk = b""
            if not chunk:
                break
            screen += chunk
    os.waitpid(pid, 0)
    assert len(typed) == ctrl_c, f"never ready: {screen[-2000:]!r}"


def recipe_command(run_dir, *overrides: str, epochs: int = 20, cycles: int = 10) -> str:
    args = [f"{sys.executable} {RECIPE} env=fetch_reach", *TINY, "threads=1", *overrides]
    return " ".join([*args, f"epochs={epochs} cycles={cycles} run_dir={run_dir}"])


def shows(text: str):
    return lambda screen: text.encode() in screen


WORKERS = {
    "one": [],
    "two": ["collector.num_workers=2", "collector.split_cycle=true"],
    "ray": ["collector.num_workers=2", "collector.backend=ray", "collector.split_cycle=true"],
}


@pytest.mark.slow
@pytest.mark.parametrize(
    "output, workers",
    [
        ("| tee", "two"),
        pytest.param("| tee", "ray", marks=pytest.mark.xdist_group("ray")),  # as test_workers
        ("> file", "one"),
    ],
    ids=["tee-local-workers", "tee-ray", "file"],
)
def test_ctrl_c_checkpoints_and_exits_whatever_stdout_is(tmp_path, output, workers):
    """``| tee``: the terminal's Ctrl-C kills tee with the recipe, so the recipe's next write
    meets a closed pipe (before: it hung for ever in the workers' join, with no checkpoint)."""
    run_dir, log, rc = tmp_path / "run", tmp_path / "run.log", tmp_path / "rc"
    redirect = f"2>&1 | tee {log}" if output == "| tee" else f"> {log} 2>&1"
    recipe = recipe_command(run_dir, *WORKERS[workers])
    command = f"{recipe} {redirect}; echo ${{PIPESTATUS[0]}} > {rc}"
    if output == "| tee":
        ready = shows(" 2/")  # the progress bar at its second cycle
    else:
        ready = lambda _: log.is_file() and " 2/" in log.read_text()  # noqa: E731
    in_terminal(command, ready=ready, ctrl_c=1)
    assert rc.read_text().strip() == "130"
    progress = torch.load(run_dir / "checkpoint.pt", weights_only=False)["progress"]
    assert progress["cycle"] >= 2 and progress["epoch"] == 0
    if output == "> file":
        assert f"checkpoint saved at epoch 0, cycle {progress['cycle']}" in log.read_text()


@pytest.mark.slow
def test_a_second_ctrl_c_aborts_at_once_and_leaves_no_process(tmp_path):
    """The second Ctrl-C comes half a second after the first, inside a cycle of 200 updates:
    no checkpoint, exit 130 (before: a KeyboardInterrupt, exit 1), no worker left behind."""
    run_dir, rc = tmp_path / "run", tmp_path / "rc"
    recipe = recipe_command(run_dir, *WORKERS["two"], "batches=200")
    before = set(descendants(os.getpid()))
    in_terminal(f"{recipe} 2>&1 | tee /dev/null; echo ${{PIPESTATUS[0]}} > {rc}",
                ready=shows(" 1/"), ctrl_c=2)  # fmt: skip
    assert rc.read_text().strip() == "130"
    assert not (run_dir / "checkpoint.pt").exists()
    assert set(descendants(os.getpid())) <= before  # every worker went with it


@pytest.mark.slow
def test_a_pipe_that_closes_early_does_not_stop_the_run(tmp_path):
    run_dir, rc = tmp_path / "run", tmp_path / "rc"
    recipe = recipe_command(run_dir, epochs=1, cycles=3)
    command = f"{recipe} 2>&1 | head -c 100 > /dev/null; echo ${{PIPESTATUS[0]}} > {rc}"
    assert subprocess.run(["bash", "-c", command], timeout=600).returncode == 0
    assert rc.read_text().strip() == "0"
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["progress"]["epoch"] == 1
