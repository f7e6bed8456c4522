"""The parts the hindsight samplers share: reading writes into the trajectory bookkeeping,
the draw tables, and the HER relabel written in TorchRL's relabel hook.

:class:`~torchrl_ebp.sampler.EnergyPrioritizedSampler` (EBP, uniform HER) and
:class:`~torchrl_ebp.per.HindsightPERSampler` (HER + PER) are built on it; how it plugs into a
buffer (the write hook, the lazy flush, the relabel hook, the host syncs) is in
``docs/DESIGN.md``.
"""

from __future__ import annotations

import math
import threading
from numbers import Integral
from typing import Any, NamedTuple

import torch
from tensordict import NestedKey, TensorDictBase, is_tensor_collection
from tensordict.utils import unravel_key
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

from torchrl_ebp._compat import leaf, storage_table
from torchrl_ebp.her import (
    check_her_ratio,
    check_strategy,
    goal_steps,
    relabel,
    uniform_int,
    uniforms,
)
from torchrl_ebp.trajectories import TrajectoryIndex, WriteResult, reused_ids

_ENERGY_HINT = (
    "add torchrl_ebp.TrajectoryEnergy to the env (or apply it to collected batches) so every "
    "frame carries it"
)


class _Tables(NamedTuple):
    """Draw tables over the ``K`` record rows, rebuilt after writes (``O(K)``, no gathers).

    Rows that may not be drawn have zero width in the cumulative tables, so
    ``searchsorted(cdf, u, right=True)`` with ``u`` in ``[0, 1)`` lands on a drawable row.
    """

    steps_cdf: torch.Tensor | None  # [K] long, cumulative lengths of drawable rows ("random")
    steps_total: int  # number of drawable steps
    cdf: torch.Tensor | None  # [K] float64, cumulative probabilities, cdf[-1] == 1
    weight: torch.Tensor | None  # [K] float32, importance weights
    uniform: bool  # every priority was zero: uniform fallback


def _storage_table(storage: Storage) -> TensorDictBase:
    """The storage's ``[N]`` tensordict (views of its columns, nothing is copied)."""
    table = storage_table(storage)
    if not isinstance(storage, TensorStorage) or not is_tensor_collection(table):
        raise TypeError(
            "Hindsight samplers need a TensorStorage of tensordicts (LazyTensorStorage or "
            f"LazyMemmapStorage); got {type(storage).__name__}."
        )
    if storage.ndim != 1 or table.batch_dims != 1:
        raise ValueError(
            "Hindsight samplers need a flat storage, one env step per slot; this one holds "
            f"items of shape {tuple(table.batch_size[1:])} (storage ndim={storage.ndim}). Write "
            "flat frames, e.g. rb.extend(batch.reshape(-1)), into a storage with ndim=1."
        )
    return table


def _column(table: TensorDictBase, key: NestedKey, hint: str) -> torch.Tensor:
    column = leaf(table, key)  # keys are unravelled
    if column is None:
        raise KeyError(f"{key!r} is not in the replay buffer's storage: {hint}.")
    return column


def _per_step(table: TensorDictBase, key: NestedKey, hint: str) -> torch.Tensor:
    """The ``[N]`` or ``[N, 1]`` column of a per-step scalar ``key``."""
    column = _column(table, key, hint)
    if math.prod(column.shape[1:]) != 1:
        raise ValueError(
            f"{key!r} must hold one value per step (shape [N] or [N, 1]); got per-step shape "
            f"{tuple(column.shape[1:])}. The storage must be flat, one env step per slot."
        )
    return column


def _check_energy(energy: torch.Tensor, slots: torch.Tensor, key: NestedKey) -> None:
    bad = ~torch.isfinite(energy) | (energy < 0)
    if bad.any():
        where = bad.nonzero()[0, 0]
        raise ValueError(
            f"{key!r} must be finite and >= 0 (E_traj is a sum of clipped energy increases); "
            f"got {energy[where].item()} at storage slot {slots[where].item()}. Compute it "
            "with torchrl_ebp.TrajectoryEnergy."
        )


class _Hindsight:
    """The parts the hindsight samplers share: bookkeeping on writes and the relabel hook."""

    _needs_energy = False

    def _setup(
        self,
        reward_fn,
        strategy: str,
        her_ratio: float,
        *,
        include_incomplete: bool,
        energy_key: NestedKey,
        traj_key: NestedKey,
        done_key: NestedKey,
        achieved_goal_key: NestedKey,
        desired_goal_key: NestedKey,
        reward_key: NestedKey,
        relabeled_key: NestedKey,
    ) -> None:
        if not callable(reward_fn):
            raise TypeError(
                "reward_fn must be a callable (achieved_goal, desired_goal) -> reward, e.g. "
                f"torchrl_ebp.her.fetch_reward; got {type(reward_fn).__name__}."
            )
        self.reward_fn = reward_fn
        self.strategy = check_strategy(strategy)
        self.her_ratio = check_her_ratio(her_ratio)
        self.include_incomplete = bool(include_incomplete)
        self.energy_key = unravel_key(energy_key)
        self.traj_key = unravel_key(traj_key)
        self.done_key = unravel_key(done_key)
        self.achieved_goal_key = unravel_key(achieved_goal_key)
        self.desired_goal_key = unravel_key(desired_goal_key)
        self.reward_key = unravel_key(reward_key)
        self.relabeled_key = unravel_key(relabeled_key)
        self._next_achieved_goal_key = unravel_key(("next", self.achieved_goal_key))
        self._index: TrajectoryIndex | None = None
        self._tables: _Tables | None = None
        self._reset_pending()
        self._warned_uniform = False
        self._local = threading.local()
        self._hook_seen = False  # the buffer has called _set_sample_names with a stash

    # ---- writes -----------------------------------------------------------------------------
    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        """Called by the buffer after every write, with the written slots and the storage.

        The write is checked here (storage, keys, shapes, energies: the errors are raised by
        the write that brings the bad data) and queued; :meth:`_flush` records the queued
        writes in the trajectory index, in one batch, before anything reads it.
        """
        if storage is None:
            raise RuntimeError(
                f"{type(self).__name__}.mark_update needs the storage; the replay buffer passes "
                "it on every write, so write through rb.extend / rb.add."
            )
        table = _storage_table(storage)
        if isinstance(index, tuple):
            raise ValueError(
                "Hindsight samplers need a flat storage (one-dimensional write indices)."
            )
        if not (type(index) is torch.Tensor and index.dtype is torch.long and index.ndim == 1):
            index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        slots = index
        if self._index is None:
            device = _column(table, self.done_key, "frames need TorchRL's done flag").device
            self._index = TrajectoryIndex(storage.max_size, device)
        traj_index = self._index
        if traj_index.keyed is None:
            traj_index.keyed = self.traj_key in table.keys(include_nested=True, leaves_only=True)
        self._tables = None
        if slots.numel() > traj_index.capacity:
            # the writer wrapped this write onto itself: recorded at once, on its own
            self._flush()
            self._apply(self._ingest_oversized(slots, table))
            return
        slots = slots.to(traj_index.device)
        try:
            rows = self._read_rows(table, slots)
        except Exception:
            self._refuse(table, slots)
            raise
        if not slots.numel():
            return
        mask = self._pending_mask
        if mask is None:
            mask = self._pending_mask = torch.zeros(
                traj_index.capacity, dtype=torch.bool, device=traj_index.device
            )
        elif self._pending and bool(mask.index_select(0, slots).any()):  # a host sync
            # this write overwrites queued slots: record the queue first (queued writes must
            # be disjoint to be recorded as one)
            self._flush()
        mask.index_fill_(0, slots, True)
        self._pending.append((slots, *rows))

    def _flush(self) -> None:
        """Records the queued writes in the trajectory index (one :meth:`TrajectoryIndex.write`).

        Each queued write holds the rows read when it was written. The queued writes are
        pairwise disjoint (a write that touches a queued slot flushes the queue first), so
        their concatenation, in write order, is recorded exactly as the writes one after the
        other would be.
        """
        pending = self._pending
        if not pending:
            return
        self._pending = []
        if len(pending) == 1:
            slots, done, key, energy = pending[0]
        else:
            slots, done, key, energy = (
                None if parts[0] is None else torch.cat(parts)
                for parts in zip(*pending, strict=True)
            )
        self._pending_mask.index_fill_(0, slots, False)
        self._apply(self._write(slots, done, key, energy))

    def _refuse(self, table: TensorDictBase, slots: torch.Tensor, lost_prefix=False) -> None:
        """Records a write the sampler refused: the storage holds its rows, none may be drawn.

        When their done flags and ids can be read, the rows are recorded and then marked
        overwritten: their trajectories are never sampleable, and one still unfinished keeps
        absorbing its later steps (so its tail is never taken for a whole trajectory), while
        other envs' trajectories are untouched. Otherwise, or when the write overwrote its own
        first rows (``lost_prefix``: steps of any open trajectory may be among them), every open
        trajectory is given up too.
        """
        self._flush()
        index = self._index
        try:
            done, key, _ = self._read_rows(table, slots, check=False)
        except Exception:  # no done flags or ids: no open trajectory can be trusted
            self._apply(WriteResult(slots[:0], index.abandon(slots)))
            return
        written = self._write(slots, done, key, None, lost_prefix=lost_prefix)
        removed = [written.removed, index.invalidate(slots)]
        if lost_prefix:
            removed.append(index.abandon(slots[:0]))
        self._apply(WriteResult(written.completed[:0], torch.cat(removed)))

    def _read_rows(self, table: TensorDictBase, slots: torch.Tensor, *, check: bool = True):
        """``(done, key, energy)`` of the rows written at ``slots`` ``[n]``, as stored (``key``,
        ``energy`` ``None`` when not used). Raises for rows the sampler cannot record; with
        ``check=False`` reads the done flags and ids only, unchecked.

        One gather per column; the energy check is one reduction and one host sync.
        """
        done = _per_step(table, self.done_key, "frames need TorchRL's done flag")
        if done.device != slots.device:  # the index lives on the storage's device
            slots = slots.to(done.device)
        done = done.index_select(0, slots)
        key = None
        if self._index.keyed:
            key = _per_step(table, self.traj_key, "trajectory ids").index_select(0, slots)
            reused = reused_ids(key, done) if check and slots.numel() > 1 else key[:0]
            if reused.numel():
                raise ValueError(
                    f"Trajectory ids {reused[:5].tolist()} ({self.traj_key!r}) go on after "
                    "their episode's done in one write: two envs share these ids, or an id was "
                    "reused for a new episode, and their steps would be merged into one "
                    "trajectory. Give every episode its own id (TorchRL's collectors do; for "
                    "frames of several envs, e.g. env_index * 10**9 + episode)."
                )
        energy = None
        if self._needs_energy and check:
            energy = _per_step(table, self.energy_key, _ENERGY_HINT).index_select(0, slots)
            if slots.numel():
                low, high = torch.aminmax(energy)  # NaN propagates to both
                if not (float(low) >= 0 and float(high) < math.inf):
                    _check_energy(energy.reshape(-1).double(), slots, self.energy_key)
        return done, key, energy

    def _write(self, slots, done, key, energy, lost_prefix: bool = False) -> WriteResult:
        return self._index.write(
            slots,
            done.reshape(-1).bool(),
            None if key is None else key.reshape(-1).long(),
            None if energy is None else energy.reshape(-1).double(),
            lost_prefix=lost_prefix,
        )

    def _ingest_oversized(self, slots: torch.Tensor, table: TensorDictBase) -> WriteResult:
        """Records a write of more rows than the capacity: only its last ``N`` rows landed."""
        traj_index = self._index
        written = slots.numel()
        slots = slots[-traj_index.capacity :].to(traj_index.device)
        try:
            if traj_index.keyed:
                raise ValueError(
                    f"An extend of {written} frames overflowed the storage (capacity "
                    f"{traj_index.capacity}): the writer overwrote its first "
                    f"{written - traj_index.capacity} frames within the same write, and with "
                    f"trajectory ids ({self.traj_key!r}) the sampler cannot tell which kept "
                    "trajectories began there. Use a storage larger than one extend (e.g. than "
                    "the collector's frames_per_batch) or extend in smaller chunks."
                )
            rows = self._read_rows(table, slots)
        except Exception:
            self._refuse(table, slots, lost_prefix=True)
            raise
        return self._write(slots, *rows, lost_prefix=True)

    def _reset_pending(self) -> None:
        """Forgets the queued writes (the index they would go to is replaced)."""
        # the queued writes, in order: (slots [n], done, key, energy as read at the write)
        self._pending: list[tuple[torch.Tensor, ...]] = []
        self._pending_mask: torch.Tensor | None = None  # [N] bool, the queued slots

    def _apply(self, result: WriteResult) -> None:
        self._tables = None

    # ---- draw tables ------------------------------------------------------------------------
    def _priorities(self, drawable: torch.Tensor) -> torch.Tensor | None:
        """``[K]`` float64 priorities of the record rows (0 where not ``drawable``), or ``None``."""
        return None

    def _weight_exponent(self) -> float | None:
        """``β`` of the ``priority_weight`` output, ``None`` for no weights."""
        return None

    def _build_tables(self) -> _Tables:
        index = self._index
        drawable = index.drawable(self.include_incomplete)
        lengths = torch.where(drawable, index.length, 0)
        steps_cdf = lengths.cumsum(0) if self.strategy == "random" else None
        steps_total = int(lengths.sum())
        priority = self._priorities(drawable)
        if priority is None or not steps_total:
            return _Tables(steps_cdf, steps_total, None, None, False)
        cdf = priority.cumsum(0)
        total = float(cdf[-1])
        uniform = not total > 0
        if uniform:
            priority = drawable.double()
            cdf = priority.cumsum(0)
            total = float(cdf[-1])
        weight = None
        beta = self._weight_exponent()
        if beta is not None:
            # (M P_i)^-β / max_j (M P_j)^-β = (p_i / p_min)^-β, p_min over the drawable rows
            positive = priority > 0
            p_min = torch.where(positive, priority, torch.inf).min()
            ratio = (priority.log() - p_min.log()).mul_(-beta).exp_()  # no overflow of p/p_min
            weight = torch.where(positive, ratio, 0.0).float()
        # cdf[-1] / cdf[-1] == 1 exactly and u < 1, so searchsorted needs no clamp
        return _Tables(steps_cdf, steps_total, cdf.div_(total), weight, uniform)

    def _sampleable_tables(self) -> _Tables:
        if self._tables is None:
            self._tables = self._build_tables()
        return self._tables

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        if self._index is None:
            return 0
        self._flush()
        return self._sampleable_tables().steps_total

    def _check_sampleable(self, storage: Storage, batch_size) -> tuple[TensorDictBase, _Tables]:
        if isinstance(batch_size, bool) or not isinstance(batch_size, Integral) or batch_size < 1:
            raise ValueError(
                f"batch_size={batch_size!r}: expected an int >= 1 (the sampled transitions), "
                "passed as rb.sample(batch_size) or ReplayBuffer(batch_size=...)."
            )
        if len(storage) == 0:
            raise RuntimeError(
                "Cannot sample from an empty replay buffer: extend it with collected frames first."
            )
        if self._index is None:
            raise RuntimeError(
                f"{type(self).__name__} has not seen the data in this storage: it reads new "
                "frames when the replay buffer writes them, so write through rb.extend / rb.add "
                "of the buffer that holds this sampler (or restore its state with rb.loads)."
            )
        table = _storage_table(storage)
        self._flush()
        tables = self._sampleable_tables()
        if not tables.steps_total:
            raise RuntimeError(
                f"The replay buffer holds {len(storage)} steps but no complete trajectory: a "
                f"trajectory can be sampled once its last step ({self.done_key!r} True) is "
                "written, and leaves the buffer as soon as one of its steps is overwritten. "
                "Collect whole episodes before sampling (EnergyPrioritizedSampler also takes "
                "include_incomplete=True)."
            )
        return table, tables

    # ---- relabel ----------------------------------------------------------------------------
    def _draws(self, batch_size: int, extra: int) -> torch.Tensor:
        """``[extra + 2, B]`` float64 uniforms: ``extra`` for the arm, then the goal's, the coin."""
        return uniforms((extra + 2, batch_size), self._rng, self._index.device)

    def _stash_relabel(
        self,
        table: TensorDictBase,
        tables: _Tables,
        row: torch.Tensor,
        step: torch.Tensor,
        length: torch.Tensor,
        u_goal: torch.Tensor,
        u_coin: torch.Tensor,
        *,
        with_slots: bool = False,
    ) -> torch.Tensor | None:
        """Picks the goal source of each sample and stashes ``(goal [B, *G], mask [B])``.

        ``row``, ``step``, ``length``: ``[B]`` long, the sampled record rows, steps and lengths;
        ``u_goal``, ``u_coin``: ``[B]`` uniforms for the goal source and the relabel coin.
        With ``with_slots``, the storage slots of the sampled steps are looked up in the same
        gather as the goal sources' and returned (``[B]`` long); otherwise ``None``.
        """
        index = self._index
        width = index.record_slots.shape[1]
        position = torch.mul(row, width)  # flat position of each row's step 0 in record_slots
        if self.strategy == "random":
            # a uniform step among all drawable steps: the u-th of the cumulative table
            u = uniform_int(tables.steps_total, u_goal)
            goal_row = torch.searchsorted(tables.steps_cdf, u, right=True)
            # u - (steps before goal_row) = u - steps_cdf[goal_row] + length[goal_row]
            goal_position = (
                torch.mul(goal_row, width)
                .add_(u)
                .sub_(tables.steps_cdf.index_select(0, goal_row))
                .add_(index.length.index_select(0, goal_row))
            )
        else:
            goal_position = goal_steps(step, length, self.strategy, u_goal).add_(position)
        flat = index.record_slots.view(-1)
        if with_slots:
            both = flat.index_select(0, torch.cat((position.add_(step), goal_position)))
            slots, goal_slots = both[: row.numel()], both[row.numel() :]  # views, no split()
        else:
            slots, goal_slots = None, flat.index_select(0, goal_position)
        achieved = _column(
            table,
            self._next_achieved_goal_key,
            "the storage must hold the goal env's achieved goals",
        )
        if goal_slots.device != achieved.device:
            goal_slots = goal_slots.to(achieved.device)
        goal = achieved.index_select(0, goal_slots)
        if getattr(self._local, "pending", None) is not None and not self._hook_seen:
            raise RuntimeError(
                f"{type(self).__name__}: the previous sample's batch was never relabeled: the "
                "replay buffer did not pass it to the sampler's _set_sample_names hook (TorchRL's "
                "ReplayBuffer._sample calls it in torchrl 0.15). Batches would leave with their "
                "stored goals. Sample through rb.sample() of a TorchRL ReplayBuffer (torchrl "
                "0.15.x); if that is what you did, this TorchRL version changed the hook."
            )
        self._local.pending = (goal, u_coin < self.her_ratio)
        return slots

    def _set_sample_names(self, data):
        pending = getattr(self._local, "pending", None)
        if pending is None:
            return data
        self._local.pending = None
        self._hook_seen = True  # the buffer calls the hook: a stale stash is a failed sample
        goal, mask = pending
        if not is_tensor_collection(data) or data.batch_size[:1] != goal.shape[:1]:
            raise RuntimeError(
                f"{type(self).__name__}: the gathered batch does not match the {goal.shape[0]} "
                "sampled steps (a sample unit or collate_fn reshaped it); hindsight samplers "
                "need the flat [B] tensordict batch."
            )
        return relabel(
            data,
            goal,
            mask,
            self.reward_fn,
            achieved_goal_key=self.achieved_goal_key,
            desired_goal_key=self.desired_goal_key,
            reward_key=self.reward_key,
            relabeled_key=self.relabeled_key,
        )

    @property
    def trajectory_index(self) -> TrajectoryIndex | None:
        """The slot ↔ trajectory bookkeeping (read-only use, e.g. :mod:`torchrl_ebp.analysis`);
        ``None`` before the first write. Queued writes are recorded first."""
        self._flush()
        return self._index

    def trajectory_energies(self, storage: Storage) -> torch.Tensor:
        """``[M]`` float64: ``energy_key`` at the last step of every sampleable trajectory
        (complete and intact), in record-row order, read from ``storage``; empty before the
        first write. What the buffer holds, for any arm: the uniform sampler reads the key
        here only (``O(M)``, e.g. once an epoch for logging), never on writes."""
        traj_index = self.trajectory_index
        if traj_index is None:
            return torch.zeros(0, dtype=torch.float64)
        rows = traj_index.sampleable()
        last = traj_index.record_slots[rows, traj_index.length[rows] - 1]
        column = _per_step(_storage_table(storage), self.energy_key, _ENERGY_HINT)
        return column.reshape(-1).index_select(0, last.to(column.device)).double()

    # ---- checkpointing ----------------------------------------------------------------------
    def _hindsight_state(self) -> dict[str, Any]:
        self._flush()
        return {
            "index": None if self._index is None else self._index.state_dict(),
            "warned_uniform": self._warned_uniform,
        }

    def _load_hindsight_state(self, state: dict[str, Any]) -> None:
        index = state["index"]
        self._index = None
        self._reset_pending()
        if index is not None:
            self._index = TrajectoryIndex(index["capacity"], index["slot_record"].device)
            self._index.load_state_dict(index)
        self._warned_uniform = state["warned_uniform"]
        self._tables = None

    def _empty_hindsight(self) -> None:
        self._index = None
        self._tables = None
        self._reset_pending()

    def __getstate__(self):
        self._flush()
        state = super().__getstate__()
        state.pop("_local", None)
        state["_tables"] = None
        state["_pending_mask"] = None  # all False after the flush; rebuilt on the next write
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self.__dict__.setdefault("_hook_seen", False)  # pickled before the hook guard
        self._local = threading.local()
