"""One process per run directory: an exclusive ``flock`` on ``run_dir/run.lock``, held for the
life of the process and released by the kernel when it ends, however it ends (``kill -9``
included: no stale lock to clean up)."""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

LOCK = "run.lock"
_HELD: dict[Path, int] = {}  # run dir -> the open lock file of this process (never closed)


class RunDirInUse(RuntimeError):
    """Another live process holds the run directory's lock."""


def lock_run_dir(run_dir: Path) -> None:
    """Takes ``run_dir``'s lock for this process (creating the directory), or raises
    :class:`RunDirInUse` naming the process that holds it. Taking it twice is a no-op."""
    run_dir = Path(run_dir)
    if run_dir.resolve() in _HELD:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    for attempt in range(20):  # a holder without a pid is lock_holder probing: it lets go at once
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            holder = _pid_in(fd)
            if holder is None and attempt < 19:
                time.sleep(0.05)
                continue
            os.close(fd)
            raise RunDirInUse(
                f"run_dir={run_dir} is in use by process {holder} (it holds {run_dir / LOCK}): "
                f"one process at a time may run there. Wait for it to end, or stop it (kill "
                f"-INT {holder} checkpoints it), then resume={run_dir}."
            ) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _HELD[run_dir.resolve()] = fd


def lock_holder(run_dir: Path) -> int | None:
    """The pid of the live process that holds ``run_dir``'s lock (0 while it has not written
    it yet), or ``None`` (no lock file, or nobody holds it). Takes nothing: a shared lock probes
    and is released at once."""
    path = Path(run_dir) / LOCK
    if not path.is_file():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _pid_in(fd) or 0
    finally:
        os.close(fd)  # closing the file releases a lock taken just now
    return None


def _pid_in(fd: int) -> int | None:
    text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return int(text) if text.isdigit() else None
