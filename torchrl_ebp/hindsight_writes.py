"""The write side of the hindsight samplers: every write the replay buffer makes is read
(done flags, trajectory ids, energies: checked in the write that brings them), queued, and
recorded in the :class:`~torchrl_ebp.trajectories.TrajectoryIndex` in one batch before anything
reads it. ``docs/DESIGN.md`` tells how it plugs into a buffer."""

from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDictBase, is_tensor_collection
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

from torchrl_ebp._compat import leaf, storage_table
from torchrl_ebp.trajectories import TrajectoryIndex, WriteResult, reused_ids

_ENERGY_HINT = (
    "add torchrl_ebp.TrajectoryEnergy to the env (or apply it to collected batches) so every "
    "frame carries it"
)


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


class _WriteBookkeeping:
    """Writes into the trajectory bookkeeping; mixed into :class:`~torchrl_ebp.hindsight._Hindsight`
    (which sets the keys, ``_index``, ``_tables`` and ``_needs_energy``)."""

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
