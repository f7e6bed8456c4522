"""Hindsight samplers for stock TorchRL replay buffers: EBP, uniform HER and HER + PER.

All three share the trajectory bookkeeping (:class:`~torchrl_ebp.trajectories.TrajectoryIndex`)
and the relabel (:mod:`torchrl_ebp.her`); they differ only in how a transition is drawn:

- :class:`EnergyPrioritizedSampler`: a trajectory with ``P ∝ E_traj^α`` (SPEC §2), then a
  uniform step; ``prioritize=False`` gives uniform HER.
- :class:`HindsightPERSampler`: a transition from TorchRL's sum tree of TD-error priorities.

**How they plug into a buffer.** The samplers need no buffer subclass. TorchRL's writers
call ``ReplayBuffer.mark_update(index)`` after every write, which forwards
``sampler.mark_update(index, storage=storage)`` (TorchRL's ``StreamingSliceSampler`` observes
writes the same way). There the new rows are read (the done flag, trajectory id and energy
at the written slots only: one gather per column) and checked, so a bad write raises in the
``extend`` that brings it; the bookkeeping itself is queued and done in one batch
(:meth:`_Hindsight._flush`, one ``TrajectoryIndex.write`` of all queued rows) by the next
``sample``, ``len``-style query or checkpoint. Because the rows are read when written, writes
that lap the ring between two samples lose nothing; a write that touches a slot still in the
queue flushes the queue first, so the queued writes are always disjoint and their
concatenation is recorded exactly as one write after the other would be. The draw tables are
rebuilt lazily, on the first sample after a write (``O(#trajectories)``). ``sample(storage, B)``
draws the slots and the goal source steps, gathers the ``B`` candidate goals and stashes
them in a thread-local (prefetching runs ``_sample`` in worker threads). Both
``ReplayBuffer._sample`` and ``TensorDictReplayBuffer._sample`` then call
``sampler._set_sample_names(batch)`` on the gathered batch, in the same thread and
*before* the buffer's transform; that is where the goals and rewards are written. So a
buffer transform (e.g. a goal normaliser) sees the relabeled goals, and its output is not
overwritten afterwards. The relabeled values are deliberately kept out of ``info``:
``TensorDictReplayBuffer.sample`` copies every ``info`` entry into the batch *after* the
transform, which would clobber what the transform produced. ``info`` carries only
``"priority_weight"`` (when enabled), the key TorchRL losses read.

The batch is a copy: stored data stays raw (goal normalisation belongs to the networks).

**Host syncs (CUDA).** A warm ``EnergyPrioritizedSampler.sample`` and the relabel run no
``.item()``/``int()``: every step is a tensor op over ``B`` rows. After a write, the first
sample flushes the queue (``TrajectoryIndex.write`` sizes its work with ``nonzero`` and an
``int(max)``) and rebuilds the tables (``int`` of the drawable step count, ``float`` of the
priority total): a few syncs once per write, none per batch. ``mark_update`` syncs up to three
times per write (the energy check's min and max, the queued-slot overlap test).
``HindsightPERSampler.sample`` reads the sum tree's total and minimum on the host (TorchRL's
tree API) and syncs once more to check for zero-priority draws.
"""

from __future__ import annotations

import math
import threading
import warnings
from numbers import Integral
from pathlib import Path
from typing import Any, NamedTuple

import torch
from tensordict import NestedKey, TensorDictBase, is_tensor_collection
from tensordict.utils import unravel_key
from torchrl.data.replay_buffers.samplers import PrioritizedSampler, Sampler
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

__all__ = ["EnergyPrioritizedSampler", "HindsightPERSampler", "HERPrioritizedSampler"]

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


class EnergyPrioritizedSampler(_Hindsight, Sampler):
    """Energy-Based Prioritization of hindsight experience (Zhao & Tresp, CoRL 2018).

    Draws a trajectory ``i`` with ``P(i) = p_i / Σ_j p_j`` over the complete, intact
    trajectories of the buffer, ``p_i = (E_i + eps)^α`` (or ``(1/rank(E_i + eps))^α`` with
    ``rank_based``: rank 1 for the highest energy, ties by record row), then a step uniformly
    within it, then relabels its goal (module :mod:`torchrl_ebp.her`). With every sampleable
    energy zero it draws uniformly and warns once. ``prioritize=False`` is uniform HER
    (uniform trajectory, uniform step) through the same code path.

    ``E_i`` is ``energy_key`` at the trajectory's last step, read once when that step is
    written; the learner never changes it. A trajectory is sampleable from its last step
    (``done_key`` True) on, and leaves the distribution the moment any of its slots is
    overwritten; it is then never returned again, not even as a goal source.

    Trajectories are told apart by ``traj_key`` when the data holds it (TorchRL collectors
    write ``("collector", "traj_ids")``; frames of many envs may then be interleaved).
    Otherwise by ``done_key`` alone: the frames of every write are then **one env's stream in
    time order**, and a trajectory still open at the end of a write continues in the next.
    An extend larger than the capacity keeps its last ``N`` rows (what the writer leaves in
    storage); with done flags its first trajectory is dropped (its start cannot be seen),
    with trajectory ids it raises (the cut trajectories cannot be identified).

    Each sampled batch gets (before the buffer's transform, see the module doc):
    ``desired_goal`` and ``("next", "desired_goal")`` (the hindsight goal in relabeled rows),
    ``("next", "reward")`` recomputed for **every** row as
    ``reward_fn(("next", "achieved_goal"), ("next", "desired_goal"))`` (one reward function
    for real and hindsight rows; it equals the stored reward when ``reward_fn`` is the env's),
    and ``her_relabeled`` ``[B]`` bool. Storage is never written.

    Args:
        reward_fn: ``(achieved_goal [B, *G], desired_goal [B, *G]) -> [B] or [B, 1]``, e.g.
            :func:`torchrl_ebp.her.fetch_reward` or ``torchrl_ebp.her.hand_reward(...)``.
        strategy (str): ``"future"`` (default), ``"final"``, ``"episode"`` or ``"random"``.
        her_ratio (float): probability to relabel each sample, ``k/(k+1)``; 0.8 (k=4).

    Keyword Args:
        prioritize (bool): draw trajectories by energy (default) or uniformly (HER).
        alpha (float): priority exponent, 1 as in the paper.
        rank_based (bool): priorities from the energy rank instead of its value.
        eps (float): floor added to every energy (0: a zero-energy trajectory is never drawn).
        beta (float, optional): if set, ``info["priority_weight"]`` = ``(M·P(i))^-β`` divided by
            its max over the drawable trajectories (``M`` of them); TorchRL's losses read it.
        include_incomplete (bool): also draw trajectories still being written (their energy and
            goals so far). Defaults to ``False``.
        energy_key, traj_key, done_key, achieved_goal_key, desired_goal_key, reward_key,
            relabeled_key: the data keys (defaults in the signature). Goals are read from
            ``("next", achieved_goal_key)``.

    Examples:
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(1_000_000),
        ...     sampler=EnergyPrioritizedSampler(her.fetch_reward, "future", 0.8),
        ...     batch_size=256,
        ... )
        >>> rb.extend(collector_batch.reshape(-1))  # energy from TrajectoryEnergy
        >>> batch = rb.sample()
    """

    def __init__(
        self,
        reward_fn,
        strategy: str = "future",
        her_ratio: float = 0.8,
        *,
        prioritize: bool = True,
        alpha: float = 1.0,
        rank_based: bool = False,
        eps: float = 0.0,
        beta: float | None = None,
        include_incomplete: bool = False,
        energy_key: NestedKey = ("next", "trajectory_energy"),
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        achieved_goal_key: NestedKey = "achieved_goal",
        desired_goal_key: NestedKey = "desired_goal",
        reward_key: NestedKey = ("next", "reward"),
        relabeled_key: NestedKey = "her_relabeled",
    ):
        for name, value in (
            ("alpha", alpha),
            ("eps", eps),
            ("beta", 0.0 if beta is None else beta),
        ):
            if not (value >= 0 and float(value) < float("inf")):
                raise ValueError(f"{name} must be finite and >= 0; got {value}.")
        self.prioritize = bool(prioritize)
        self.alpha = float(alpha)
        self.rank_based = bool(rank_based)
        self.eps = float(eps)
        self.beta = None if beta is None else float(beta)
        self._needs_energy = self.prioritize
        self._setup(
            reward_fn,
            strategy,
            her_ratio,
            include_incomplete=include_incomplete,
            energy_key=energy_key,
            traj_key=traj_key,
            done_key=done_key,
            achieved_goal_key=achieved_goal_key,
            desired_goal_key=desired_goal_key,
            reward_key=reward_key,
            relabeled_key=relabeled_key,
        )

    def _priorities(self, drawable: torch.Tensor) -> torch.Tensor:
        if not self.prioritize:
            return drawable.double()
        energy = self._index.energy
        if self.eps:
            energy = energy + self.eps
        if self.rank_based:
            order = torch.argsort(
                torch.where(drawable, energy, -torch.inf), descending=True, stable=True
            )
            rank = torch.empty_like(energy)
            rank[order] = torch.arange(
                1, energy.numel() + 1, dtype=energy.dtype, device=energy.device
            )
            energy = rank.reciprocal()
        # P ∝ E^α is scale-free: dividing by the largest drawable E first keeps E^α within
        # [0, 1] for any finite energies and α (1e308 or α = 1000 would overflow to inf)
        energy = torch.where(drawable, energy, 0.0)
        energy = energy / energy.max().clamp_min(torch.finfo(energy.dtype).tiny)
        return energy if self.alpha == 1 else energy.pow(self.alpha)

    def _weight_exponent(self) -> float | None:
        return self.beta

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        table, tables = self._check_sampleable(storage, batch_size)
        if tables.uniform and not self._warned_uniform:
            self._warned_uniform = True
            warnings.warn(
                f"EnergyPrioritizedSampler: every sampleable trajectory has zero energy "
                f"({self.energy_key!r}); sampling uniformly until one has energy.",
                RuntimeWarning,
                stacklevel=2,
            )
        # one op per step, each over [B] (or [4, B]) only; no host sync
        u_row, u_step, u_goal, u_coin = self._draws(batch_size, 2).unbind(0)
        row = torch.searchsorted(tables.cdf, u_row, right=True)
        length = self._index.length.index_select(0, row)
        step = uniform_int(length, u_step)
        slots = self._stash_relabel(
            table, tables, row, step, length, u_goal, u_coin, with_slots=True
        )
        info = {}
        if tables.weight is not None:
            info["priority_weight"] = tables.weight.index_select(0, row)
        return slots, info

    def _empty(self) -> None:
        self._empty_hindsight()

    def state_dict(self) -> dict[str, Any]:
        return self._hindsight_state()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._load_hindsight_state(state_dict)

    def dumps(self, path) -> None:
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "hindsight_sampler.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path).absolute() / "hindsight_sampler.pt"))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(strategy={self.strategy!r}, her_ratio={self.her_ratio}, "
            f"prioritize={self.prioritize}, alpha={self.alpha}, rank_based={self.rank_based}, "
            f"eps={self.eps}, beta={self.beta}, include_incomplete={self.include_incomplete})"
        )


class HindsightPERSampler(_Hindsight, PrioritizedSampler):
    """HER + PER: TD-error priorities per transition in TorchRL's sum tree, then HER relabel.

    The paper's PER baseline. A transition enters the tree at the max priority seen so far
    once its trajectory is complete; slots of incomplete or overwritten trajectories have
    zero probability (and are skipped by :meth:`update_priority`). After each loss step call
    ``rb.update_priority(batch["index"], abs_td_error)`` with ``|δ|``: TorchRL's ``DDPGLoss``
    writes ``td_error`` = ``δ²``, so pass ``loss["td_error"].sqrt()`` (as the recipe does), not
    ``rb.update_tensordict_priority(batch)``, which would read ``δ²``; anneal ``beta`` yourself
    (``sampler.beta = ...``).
    ``info["priority_weight"]`` = ``(p_i / p_min)^-β``, the weight TorchRL losses read.

    Trajectory bookkeeping and relabel are those of :class:`EnergyPrioritizedSampler` (see it
    for the keys, how trajectories are told apart and what a batch holds).

    Args:
        reward_fn, strategy, her_ratio: as for :class:`EnergyPrioritizedSampler`.

    Keyword Args:
        max_capacity (int): the storage capacity (size of the sum tree).
        alpha (float): priority exponent, 0.6. beta (float): importance exponent, 0.4.
        eps (float): added to every priority, 1e-8. dtype: the trees' dtype.
        traj_key, done_key, achieved_goal_key, desired_goal_key, reward_key, relabeled_key:
            the data keys.
    """

    def __init__(
        self,
        reward_fn,
        strategy: str = "future",
        her_ratio: float = 0.8,
        *,
        max_capacity: int,
        alpha: float = 0.6,
        beta: float = 0.4,
        eps: float = 1e-8,
        dtype: torch.dtype = torch.float,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        achieved_goal_key: NestedKey = "achieved_goal",
        desired_goal_key: NestedKey = "desired_goal",
        reward_key: NestedKey = ("next", "reward"),
        relabeled_key: NestedKey = "her_relabeled",
    ):
        PrioritizedSampler.__init__(self, max_capacity, alpha, beta, eps=eps, dtype=dtype)
        self._setup(
            reward_fn,
            strategy,
            her_ratio,
            include_incomplete=False,
            energy_key=("next", "trajectory_energy"),
            traj_key=traj_key,
            done_key=done_key,
            achieved_goal_key=achieved_goal_key,
            desired_goal_key=desired_goal_key,
            reward_key=reward_key,
            relabeled_key=relabeled_key,
        )

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        if storage is not None:
            self._maybe_init_from_storage(storage)
            if storage.max_size > self._max_capacity:  # the C++ trees do not check their bounds
                raise ValueError(
                    f"HindsightPERSampler(max_capacity={self._max_capacity}) is smaller than "
                    f"its storage ({storage.max_size} slots): the sum tree would be written past "
                    f"its end. Pass max_capacity={storage.max_size}, the storage's size."
                )
        super().mark_update(index, storage=storage)

    def _apply(self, result: WriteResult) -> None:
        super()._apply(result)
        device = self.device
        removed = result.removed.to(device)
        if removed.numel():
            self._sum_tree[removed] = torch.zeros(removed.numel(), dtype=self.dtype, device=device)
            self._min_tree[removed] = torch.full(
                (removed.numel(),), torch.finfo(self.dtype).max, dtype=self.dtype, device=device
            )
        if result.completed.numel():
            slots = self._index.slots_of(result.completed).to(device)
            PrioritizedSampler.update_priority(self, slots, self.default_priority)

    @torch.no_grad()
    def update_priority(self, index, priority, *, storage: Storage | None = None) -> None:
        """Sets the priorities of the slots that still hold a complete, intact trajectory."""
        if self._index is None:
            return
        self._flush()
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        priority = torch.as_tensor(priority)
        bad = ~torch.isfinite(priority) | (priority < 0)
        if bool(bad.any()):
            raise ValueError(
                f"update_priority: {int(bad.sum())} of {priority.numel()} priorities are inf, NaN "
                "or negative (e.g. the |TD error| of a diverged critic); priorities must be "
                "finite and >= 0."
            )
        keep = self._index.is_sampleable_slot(index.to(self._index.device)).to(index.device)
        if priority.numel() > 1:
            priority = priority.reshape(-1)[keep.to(priority.device)]
        if keep.any():
            PrioritizedSampler.update_priority(self, index[keep], priority, storage=storage)

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        table, tables = self._check_sampleable(storage, batch_size)
        index, device = self._index, self.device
        n = len(storage)
        if device.type == "cuda":
            bounds = (
                torch.zeros((), dtype=torch.long, device=device),
                torch.full((), n, device=device),
            )
        else:
            bounds = (0, n)
        p_sum = float(self._sum_tree.query(*bounds))
        p_min = float(self._min_tree.query(*bounds))
        if not p_sum > 0:
            raise RuntimeError(
                "HindsightPERSampler: every priority is zero; keep eps > 0 so that a zero "
                "TD error leaves a transition drawable."
            )
        u_slot, u_goal, u_coin = self._draws(batch_size, 1).unbind(0)
        slot, priority = self._scan(u_slot.to(device) * p_sum, p_sum, n)
        weight = (priority / p_min).pow(-self._beta)
        slot = slot.to(index.device)
        row, step = index.slot_record.index_select(0, slot), index.slot_step.index_select(0, slot)
        length = index.length.index_select(0, row)
        self._stash_relabel(table, tables, row, step, length, u_goal, u_coin)
        return slot, {"priority_weight": weight}

    def _scan(self, mass: torch.Tensor, p_sum: float, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B]`` slots drawn from the sum tree at ``mass`` ``[B]`` in ``[0, p_sum)``, and their
        priorities."""
        device = self.device

        def scan(mass):
            slot = torch.as_tensor(
                self._sum_tree.scan_lower_bound(mass.to(self.dtype)), device=device
            )
            return slot.reshape(-1).clamp_max_(n - 1)

        slot = scan(mass)
        priority = torch.as_tensor(self._sum_tree[slot], device=device)
        redraw = priority <= 0
        while redraw.any():
            # rounding in the tree can land a draw on a zero-priority slot: draw those again
            todo = redraw.nonzero().squeeze(-1)
            slot[todo] = scan(uniforms((todo.numel(),), self._rng, device) * p_sum)
            priority = torch.as_tensor(self._sum_tree[slot], device=device)
            redraw = priority <= 0
        return slot, priority

    def _empty(self) -> None:
        PrioritizedSampler._empty(self)
        self._empty_hindsight()

    def state_dict(self) -> dict[str, Any]:
        self._flush()  # the trees take the queued writes first
        return {**PrioritizedSampler.state_dict(self), **self._hindsight_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        PrioritizedSampler.load_state_dict(self, state_dict)
        self._load_hindsight_state(state_dict)

    def dumps(self, path) -> None:
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        self._flush()
        every = torch.arange(self._max_capacity, device=self.device)
        state = {
            **self._hindsight_state(),
            "sum_tree": torch.as_tensor(self._sum_tree[every]).cpu(),
            "min_tree": torch.as_tensor(self._min_tree[every]).cpu(),
            "alpha": self._alpha,
            "beta": self._beta,
            "eps": self._eps,
            "max_priority": self._max_priority,
        }
        torch.save(state, path / "her_prioritized_sampler.pt")

    def loads(self, path) -> None:
        state = torch.load(Path(path).absolute() / "her_prioritized_sampler.pt")
        if state["sum_tree"].numel() != self._max_capacity:
            raise RuntimeError(
                f"Cannot load the trees of a capacity-{state['sum_tree'].numel()} sampler into a "
                f"capacity-{self._max_capacity} one."
            )
        every = torch.arange(self._max_capacity, device=self.device)
        self._sum_tree[every] = state["sum_tree"].to(self.device, self.dtype)
        self._min_tree[every] = state["min_tree"].to(self.device, self.dtype)
        self._alpha, self._beta, self._eps = state["alpha"], state["beta"], state["eps"]
        self._max_priority = state["max_priority"]
        self._load_hindsight_state(state)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(strategy={self.strategy!r}, her_ratio={self.her_ratio}, "
            f"alpha={self._alpha}, beta={self._beta}, eps={self._eps})"
        )


class HERPrioritizedSampler(HindsightPERSampler):
    """Deprecated: the old name of :class:`HindsightPERSampler` (it did not say PER)."""

    def __init__(self, *args, **kwargs):
        warnings.warn(
            "HERPrioritizedSampler is now HindsightPERSampler (HER + PER); the old name will be "
            "removed in a later release.",
            DeprecationWarning,
            stacklevel=2,
        )
        super().__init__(*args, **kwargs)
