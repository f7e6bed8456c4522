"""A run's state: counters and epoch sums (``Progress``), the run directory, checkpoints
(learner, optimiser, buffer files, RNG states) and a graceful Ctrl-C."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import random
import signal
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import NoReturn

import numpy as np
import torch
from buffer_checkpoint import load_buffer, remove_unlisted, save_buffer
from omegaconf import DictConfig, OmegaConf
from run_lock import lock_run_dir
from tensordict import TensorDictBase
from utils import anneal_updates, episode_success, moved_share

CHECKPOINT = "checkpoint.pt"
# Keys (and groups) a resumed run may change; everything else must match the checkpoint's config.
# Where and how many workers run is among them: a run started locally may continue on a Ray
# cluster, and one that lost a node may continue with fewer workers (from then on each cycle
# collects and updates less: docs/recipe.md, Workers).
RESUMABLE_KEYS = (
    "resume",
    "run_dir",
    "epochs",
    "device",
    "threads",
    "compile",
    "compile_mode",
    "analysis",
    "eval",
    "collector.backend",
    "collector.num_workers",
    "collector.tensor_policy",  # the same actions and draws either way (tensor_policy.py)
    "ray",
)


@dataclasses.dataclass
class Progress:
    """Where the run is (saved in every checkpoint) and the sums of the epoch so far."""

    epoch: int = 0  # completed epochs
    cycle: int = 0  # completed cycles of the current epoch
    env_steps: int = 0
    episodes: int = 0
    updates: int = 0
    elapsed: float = 0.0  # wall time of the previous sessions, seconds
    epoch_sums: dict = dataclasses.field(default_factory=dict)
    anneal_updates: int = 0  # PER's β anneal budget, fixed at the first start (anneal_updates)
    buffer: dict | None = None  # the manifest of the buffer's last checkpoint (buffer_checkpoint)

    def state_dict(self) -> dict:
        """Plain values (sums as floats), loadable on any device with :meth:`from_state`."""
        state = dataclasses.asdict(self)
        state["epoch_sums"] = {
            key: (float(total), count) for key, (total, count) in self.epoch_sums.items()
        }
        return state

    def add(self, **values: float | torch.Tensor) -> None:
        """Adds to the epoch's sums; tensors stay tensors (no device sync per update)."""
        for key, value in values.items():
            if isinstance(value, torch.Tensor):
                value = value.detach()
            total, count = self.epoch_sums.get(key, (0.0, 0))
            self.epoch_sums[key] = (total + value, count + 1)

    def means(self) -> dict[str, float]:
        return {key: float(total) / count for key, (total, count) in self.epoch_sums.items()}

    @classmethod
    def from_state(cls, state: dict) -> Progress:
        """Inverse of :meth:`state_dict`; drops ``episode_energy``, which checkpoints written
        before the buffer's energies were read from the sampler (2026-12-15) still hold."""
        return cls(**{k: v for k, v in state.items() if k != "episode_energy"})

    def add_episodes(self, episodes: TensorDictBase) -> None:
        """Counters, train success and the share of episodes that moved the object (logged as
        ``train/object_moved``) from ``[E·T]`` new frames."""
        done = episodes["next", "done"].reshape(-1)
        count = int(done.sum())  # whole episodes: one done each
        self.env_steps += done.numel()
        self.episodes += count
        moved = moved_share(episodes, count)
        self.add(train_success=episode_success(episodes), object_moved=moved)


def prepare_run_dir(cfg: DictConfig) -> tuple[Path, dict | None]:
    """The run directory and, with ``resume=PATH``, its checkpoint, checked against ``cfg``.

    First takes the run directory's lock (:mod:`run_lock`: one process at a time, fresh or
    resumed; another live one is named in :class:`~run_lock.RunDirInUse`). Raises before any
    work when ``resume`` has no checkpoint or a different config, and when a fresh run would
    overwrite one. Writes nothing but the lock file: the run writes ``run_dir/config.yaml``
    once every check has passed, just before it starts.
    """
    if cfg.resume is None:
        run_dir = Path(cfg.run_dir)
        lock_run_dir(run_dir)
        if (run_dir / CHECKPOINT).exists():
            raise FileExistsError(
                f"run_dir={run_dir} already holds a checkpoint: pass resume={run_dir} to continue "
                "it, or choose another run_dir."
            )
        if (run_dir / "config.yaml").exists():
            raise FileExistsError(
                f"run_dir={run_dir} holds the config.yaml of a run that stopped before its first "
                "checkpoint: delete the directory or choose another run_dir."
            )
        return run_dir, None
    run_dir = Path(cfg.resume)
    if run_dir.is_dir():
        lock_run_dir(run_dir)
    if not (run_dir / CHECKPOINT).is_file():
        what = "does not exist" if not run_dir.exists() else f"has no {CHECKPOINT}"
        raise FileNotFoundError(f"resume={run_dir} {what}: pass the run_dir of an earlier run.")
    checkpoint = torch.load(run_dir / CHECKPOINT, map_location="cpu", weights_only=False)
    if "buffer_dir" in checkpoint or "optimizers" in checkpoint:
        raise ValueError(
            f"resume={run_dir}: this checkpoint was written by the recipe before 2026-12-15 (a "
            "whole-buffer dump and two optimizers), which this version does not read. Resume it "
            "with that version (git worktree add ../recipe-old 5811a5f) or start a new run."
        )
    done = checkpoint["progress"]["epoch"]
    if done >= cfg.epochs:
        raise ValueError(
            f"resume={run_dir}: the run has finished its {done} epochs; pass epochs=N > {done} "
            "to extend it."
        )
    saved, now = checkpoint["config"], OmegaConf.to_container(cfg, resolve=True)
    saved = _with_added_keys(saved)
    diff = [
        (key, was, is_)
        for key, was, is_ in _flat_diff(saved, now)
        if not any(key == k or key.startswith(f"{k}.") for k in RESUMABLE_KEYS)
    ]
    if diff:
        lines = [
            f"{key}: {_shown(was)} (checkpoint) != {_shown(is_)} (now)" for key, was, is_ in diff
        ]
        as_ran = [_override(key, was) for key, was, _ in diff]  # e.g. a default changed since
        hint = f"\nTo resume it as it ran, add: {' '.join(as_ran)}" if all(as_ran) else ""
        raise ValueError(
            f"resume={run_dir}: the config does not match the checkpoint's "
            f"({run_dir / 'config.yaml'}); "
            f"only {', '.join(RESUMABLE_KEYS)} may change:\n  " + "\n  ".join(lines) + hint
        )
    return run_dir, checkpoint


_ABSENT = object()  # a key one of two configs does not have


def _shown(value) -> str:
    return "absent" if value is _ABSENT else repr(value)


def _override(key: str, value) -> str | None:
    """The Hydra override setting ``key`` back to a checkpoint's ``value`` (None: none plain)."""
    if value is _ABSENT or isinstance(value, dict):
        return None
    if isinstance(value, str):  # quoted unless Hydra would read it back as this same string
        plain = value and all(c.isalnum() or c in "_-./:" for c in value)
        if plain and value.lower() not in ("true", "false", "null", "none", "nan", "inf"):
            try:
                float(value)
            except ValueError:
                return f"{key}={value}"
        return f"{key}={json.dumps(value)}"
    return f"{key}={json.dumps(value)}"  # true/false, null, numbers, lists


# Keys added to the config after runs were saved, with the value that means what those runs
# did: a checkpoint without one is compared as if it had that value.
ADDED_KEYS = {
    ("collector", "batch_episodes"): False,
    ("collector", "split_cycle"): False,
    ("algo", "name"): "ddpg",
    ("buffer_device",): "cpu",
    ("compile",): False,
    ("compile_mode",): "default",
    ("precision",): "fp32",
    ("network", "init"): "xavier",
}


def _with_added_keys(saved: dict) -> dict:
    saved = copy.deepcopy(saved)
    for path, value in ADDED_KEYS.items():
        node = saved
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node.setdefault(path[-1], value)
    return saved


def _flat_diff(a: dict, b: dict, prefix: str = ""):
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key, _ABSENT), b.get(key, _ABSENT)
        if isinstance(x, dict) and isinstance(y, dict):
            yield from _flat_diff(x, y, f"{prefix}{key}.")
        elif x != y:
            yield f"{prefix}{key}", x, y


def save_checkpoint(
    run_dir: Path, cfg: DictConfig, progress: Progress, loss, optimizer, rb, logger
) -> None:
    """Learner, optimiser (normaliser stats are loss buffers), buffer, RNG states, counters.

    The buffer's new rows since the last checkpoint, its sampler and its writer go to
    ``run_dir/buffer`` (:mod:`buffer_checkpoint`: every env step is stored once, so the rows
    written are ``progress.env_steps``); ``checkpoint.pt``, which lists them, is replaced
    atomically once they are complete, so a crash while saving leaves the previous checkpoint
    and its files usable.
    """
    progress.buffer = save_buffer(rb, run_dir, progress.env_steps, progress.buffer)
    state = dict(
        config=OmegaConf.to_container(cfg, resolve=True),
        progress=progress.state_dict(),
        loss=loss.state_dict(),
        optimizer=optimizer.state_dict(),
        logger=logger.state_dict(),
        rng=dict(
            torch=torch.get_rng_state(),
            numpy=np.random.get_state(),
            python=random.getstate(),
            cuda=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        ),
    )
    torch.save(state, run_dir / f"{CHECKPOINT}.tmp")
    os.replace(run_dir / f"{CHECKPOINT}.tmp", run_dir / CHECKPOINT)
    remove_unlisted(run_dir, progress.buffer)


def load_checkpoint(run_dir: Path, checkpoint: dict, loss, optimizer, rb) -> Progress:
    """Restores what :func:`save_checkpoint` wrote; returns the progress to continue from."""
    loss.load_state_dict(checkpoint["loss"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    progress = Progress.from_state(checkpoint["progress"])
    if not progress.anneal_updates:  # a checkpoint from before the budget was kept: its config's
        progress.anneal_updates = anneal_updates(OmegaConf.create(checkpoint["config"]))
    load_buffer(rb, run_dir, progress.buffer)
    rng = checkpoint["rng"]
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    if rng["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    return progress


class GracefulInterrupt:
    """Ctrl-C (SIGINT) or SIGTERM asks the run to stop at the end of the current cycle.

    The loop then checkpoints and exits, so a resumed run continues with nothing lost or
    repeated. A second Ctrl-C aborts at once (:func:`abort`: no checkpoint, the last one stays).
    Collector workers are started under :meth:`ignored` so that the terminal's Ctrl-C does not
    kill them mid-batch.
    """

    def __init__(self):
        self.requested = False

    def _handler(self, signum, frame):
        if self.requested:
            abort(signum)
        self.requested = True
        print(
            f"\n{signal.Signals(signum).name}: stopping after this cycle and checkpointing "
            "(Ctrl-C again to abort without a checkpoint).",
            flush=True,
        )

    @contextmanager
    def ignored(self):
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)

    def install(self) -> None:
        signal.signal(signal.SIGINT, self._handler)
        signal.signal(signal.SIGTERM, self._handler)


def abort(signum: int) -> NoReturn:
    """Stops the run now, without a checkpoint: every process this one started (collector
    workers, a local Ray instance) is killed, then this one exits with 130. The run resumes
    from its last checkpoint, whose logs agree with it as after a ``kill -9``."""
    print(
        f"\n{signal.Signals(signum).name} again: aborting without a checkpoint; resume= "
        "continues from the last one.",
        file=sys.stderr,
        flush=True,
    )
    for pid in descendants(os.getpid()):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    os._exit(130)


def descendants(pid: int) -> list[int]:
    """The pids of ``pid``'s children, their children and so on (Linux ``/proc``)."""
    found, todo = [], [pid]
    while todo:
        parent = todo.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except OSError:  # gone meanwhile
                continue
            found += children
            todo += children
    return found
