"""Storage-slot ↔ trajectory bookkeeping for samplers over a flat ring buffer.

A flat TorchRL storage holds one env step per slot; frames of several envs may be
interleaved and a trajectory may span several writes. :class:`TrajectoryIndex` keeps, with
pure tensor ops, which trajectory ("record") owns each slot, at which step, and which
records are whole. The samplers of :mod:`torchrl_ebp.sampler` draw from it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

__all__ = ["TrajectoryIndex", "WriteResult", "episode_starts", "reused_ids"]


def episode_starts(done: torch.Tensor) -> torch.Tensor:
    """``[..., n]`` bool: which steps of time-ordered ``done`` flags ``[..., n]`` start an episode
    (the first step, and every step after a done)."""
    first = torch.ones_like(done, dtype=torch.bool)
    first[..., 1:] = done[..., :-1]
    return first


def reused_ids(key: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
    """``[r]`` the trajectory ids of one write (``key``, ``done``: ``[n]`` in written order)
    that have rows after one of their own done rows: an id that ends must not go on, so two
    envs share it, or it was given to a new episode. Sorted, unique; empty for a sound write."""
    key, order = torch.sort(key.reshape(-1), stable=True)  # time order kept within an id
    done = done.reshape(-1).index_select(0, order)
    after_done = done[:-1] & (key[1:] == key[:-1])
    return key[1:][after_done].unique()


class WriteResult(NamedTuple):
    """What a write changed in the sampleable set (complete, intact records).

    Attributes:
        completed: ``[c]`` long, record rows that became sampleable.
        removed: ``[r]`` long, storage slots that left the sampleable set.
    """

    completed: torch.Tensor
    removed: torch.Tensor


class TrajectoryIndex:
    """Which trajectory owns each slot of a flat ring buffer of capacity ``N``.

    Per storage slot:

    - ``slot_record`` ``[N]`` long: record row owning the slot, ``-1`` if none;
    - ``slot_step`` ``[N]`` long: step of the slot within its record.

    Per record row (a table of ``K`` rows that grows on demand, rows are recycled):

    - ``record_slots`` ``[K, L]`` long: slot of step ``t`` for ``t < length``, ``-1`` past it
      and in free rows (``L`` grows when a longer trajectory appears);
    - ``length`` ``[K]`` long, ``open`` ``[K]`` bool (its last step is not written yet),
      ``valid`` ``[K]`` bool (no slot of it was overwritten), ``energy`` ``[K]`` float64
      (the energy read at its latest step), ``key`` ``[K]`` long (external trajectory id).

    A record is *sampleable* when ``valid & ~open``. Overwriting any slot of a record
    clears ``valid`` for good. An invalid record that is still open keeps absorbing the
    rest of its trajectory, so that tail is never taken for a new trajectory; its row is
    recycled once it closes.

    A write (:meth:`write`) of ``n`` rows costs ``O(n log n)``, plus ``O(K)`` vector work
    (finding the open and free rows), plus the steps of the records it kills (each record
    dies once, so ``O(n)`` amortised); nothing of size ``N`` is touched.

    Args:
        capacity (int): number of storage slots ``N``.
        device (torch.device, optional): where the tables live (the storage's device).
        records (int, optional): initial number of record rows ``K``.
        max_length (int, optional): initial trajectory length ``L`` of the table.
    """

    def __init__(
        self,
        capacity: int,
        device: torch.device | str | None = None,
        *,
        records: int = 1024,
        max_length: int = 64,
    ):
        self.capacity = int(capacity)
        self.device = torch.device("cpu" if device is None else device)
        self._records = int(records)
        self._max_length = int(max_length)
        self.keyed: bool | None = None
        self.reset()

    def reset(self) -> None:
        """Forgets every record (the storage was emptied)."""
        N, K, L, d = self.capacity, self._records, self._max_length, self.device
        self.slot_record = torch.full((N,), -1, dtype=torch.long, device=d)
        self.slot_step = torch.zeros(N, dtype=torch.long, device=d)
        self.record_slots = torch.full((K, L), -1, dtype=torch.long, device=d)
        self.length = torch.zeros(K, dtype=torch.long, device=d)
        self.open = torch.zeros(K, dtype=torch.bool, device=d)
        self.valid = torch.zeros(K, dtype=torch.bool, device=d)
        self.energy = torch.zeros(K, dtype=torch.float64, device=d)
        self.key = torch.zeros(K, dtype=torch.long, device=d)
        self._n_open = 0  # int(open.sum()), kept on the host
        self._true = torch.ones(1, dtype=torch.bool, device=d)

    # ---- queries ----------------------------------------------------------------------------
    def drawable(self, include_incomplete: bool = False) -> torch.Tensor:
        """``[K]`` bool: the rows that may be drawn (sampleable, or intact and open too)."""
        if include_incomplete:
            return self.valid & (self.length > 0)
        return self.valid > self.open  # valid and closed (a closed record has a step)

    def sampleable(self, include_incomplete: bool = False) -> torch.Tensor:
        """``[M]`` long rows of the records that may be drawn, in row order."""
        return self.drawable(include_incomplete).nonzero().squeeze(-1)

    def slots_of(self, rows: torch.Tensor) -> torch.Tensor:
        """``[sum(length[rows])]`` long, the slots of ``rows`` (``[m]``), row by row."""
        slots = self.record_slots[rows]
        steps = torch.arange(slots.shape[-1], device=self.device)
        return slots[steps < self.length[rows].unsqueeze(-1)]

    def is_sampleable_slot(self, slots: torch.Tensor) -> torch.Tensor:
        """``[n]`` bool: whether each slot belongs to a complete, intact record."""
        record = self.slot_record[slots]
        row = record.clamp_min(0)
        return (record >= 0) & self.valid[row] & ~self.open[row]

    # ---- writes -----------------------------------------------------------------------------
    def invalidate(self, slots: torch.Tensor) -> torch.Tensor:
        """Marks ``slots`` ``[n]`` overwritten; returns the slots that left the sampleable set."""
        owners = self.slot_record.index_select(0, slots).unique()  # sorted: a -1 comes first
        self.slot_record.index_fill_(0, slots, -1)
        if owners.numel() and int(owners[0]) < 0:
            owners = owners[1:]
        if not owners.numel():
            return owners
        # A closed record that still owns slots is intact (one that loses a slot once closed is
        # released at once, one that lost a slot while open is released when it closes), so
        # every closed owner leaves the sampleable set now, with all of its slots.
        dead = owners[~self.open.index_select(0, owners)] if self._n_open else owners
        self.valid.index_fill_(0, owners, False)
        return self._release(dead, check_owner=False)

    def abandon(self, slots: torch.Tensor) -> torch.Tensor:
        """Invalidates ``slots`` whose new content could not be read, and every open record.

        Used when a write fails: the open trajectories may have lost steps in it, so none of
        them may ever become sampleable. Returns the slots that left the sampleable set.
        """
        removed = self.invalidate(slots.to(self.device))
        self.valid &= ~self.open
        return removed

    def write(
        self,
        slots: torch.Tensor,
        done: torch.Tensor,
        key: torch.Tensor | None = None,
        energy: torch.Tensor | None = None,
        *,
        lost_prefix: bool = False,
    ) -> WriteResult:
        """Records ``n`` new rows written at ``slots``.

        Args:
            slots: ``[n]`` long, distinct storage slots, in the order of the written data.
            done: ``[n]`` bool, the step ends its trajectory.
            key: ``[n]`` long trajectory ids, or ``None``: the rows are then one stream in
                time order that continues the previous write's stream.
            energy: ``[n]`` float, the energy to keep for a record when this row is its latest.
            lost_prefix: the rows are the tail of a write that overwrote its own beginning,
                so the first trajectory of a stream (``key is None``) lost its start.

        Returns:
            :class:`WriteResult`.
        """
        d = self.device
        slots = slots.to(d)
        removed = self.invalidate(slots)
        if slots.numel() == 0:
            return WriteResult(torch.zeros(0, dtype=torch.long, device=d), removed)
        slots, done, key, order, start = self._segments(slots, done.to(d), key)
        seg_len = torch.diff(start, append=start.new_full((1,), slots.numel()))
        last = start + seg_len - 1
        record, fresh = self._segment_records(key, start)
        if lost_prefix:
            self.valid[record[0]] = False
        self._place(record, start, seg_len, slots, fresh)
        if energy is not None:
            # energy is in the written order, ``last`` in the grouped one
            at = last if order is None else order.index_select(0, last)
            self.energy.index_copy_(0, record, energy.to(d, torch.float64).index_select(0, at))

        closed = record[done.index_select(0, last)]
        self.open.index_fill_(0, closed, False)
        self._n_open -= closed.numel()
        if fresh and not lost_prefix:  # new records are intact
            return WriteResult(closed, removed)
        intact = self.valid.index_select(0, closed)
        self._release(closed[~intact])
        return WriteResult(closed[intact], removed)

    def _segments(self, slots: torch.Tensor, done: torch.Tensor, key: torch.Tensor | None) -> tuple:
        """Splits a write into segments, the rows of one id up to and including a done.

        Returns ``slots, done, key`` grouped by id (time order kept within an id; ``key`` is
        ``None`` for one stream, which is not reordered), the ``order`` that grouped them
        (``None`` for a stream) and ``start`` ``[S]``, the first row of each segment.
        """
        if key is None:
            order = None
            boundary = torch.cat((self._true, done[:-1]))
        else:
            key, order = torch.sort(key.to(self.device), stable=True)
            slots, done = slots.index_select(0, order), done.index_select(0, order)
            boundary = torch.cat((self._true, (key[1:] != key[:-1]).logical_or_(done[:-1])))
        return slots, done, key, order, boundary.nonzero().view(-1)

    def _segment_records(
        self, key: torch.Tensor | None, start: torch.Tensor
    ) -> tuple[torch.Tensor, bool]:
        """``[S]`` long: the record each segment writes to, an open one it continues or a new
        (emptied, open, valid) one; and whether every segment got a new record."""
        S = start.numel()
        if self._n_open:
            # only the first segment of an id can continue an open record with that id
            if key is None:
                seg_key = torch.zeros_like(start)
                first = torch.zeros(S, dtype=torch.bool, device=self.device)
                first[0] = True
            else:
                seg_key = key.index_select(0, start)
                first = torch.cat((self._true, seg_key[1:] != seg_key[:-1]))
            record = self._continued_records(seg_key, first)
            new = (record < 0).nonzero().view(-1)
            fresh = new.numel() == S
        else:
            fresh = True
        if fresh:  # every segment starts a record
            record = rows = self._allocate(S)
            if key is None:
                self.key.index_fill_(0, rows, 0)
            else:
                self.key.index_copy_(0, rows, key.index_select(0, start))
        elif new.numel():
            rows = self._allocate(new.numel())
            record[new] = rows
            self.key.index_copy_(0, rows, seg_key.index_select(0, new))
        else:
            rows = record[:0]
        if rows.numel():
            self.length.index_fill_(0, rows, 0)
            self.open.index_fill_(0, rows, True)
            self.valid.index_fill_(0, rows, True)
            self._n_open += rows.numel()
        return record, fresh

    def _place(
        self,
        record: torch.Tensor,
        start: torch.Tensor,
        seg_len: torch.Tensor,
        slots: torch.Tensor,
        fresh: bool,
    ) -> None:
        """Appends each segment's ``slots`` to its record: the step of each row is its position
        in the write, shifted per segment (by the record's length where it continues one)."""
        n, d = slots.numel(), self.device
        row = record.repeat_interleave(seg_len, output_size=n)
        if fresh:
            end = seg_len
            step = torch.arange(n, device=d).sub_(start.repeat_interleave(seg_len, output_size=n))
        else:
            base = self.length.index_select(0, record)
            end = base + seg_len
            step = (base - start).repeat_interleave(seg_len, output_size=n)
            step += torch.arange(n, device=d)
        self._ensure_length(int(end.max()))
        width = self.record_slots.shape[1]
        self.record_slots.view(-1).index_copy_(0, row * width + step, slots)
        self.slot_record.index_copy_(0, slots, row)
        self.slot_step.index_copy_(0, slots, step)
        self.length.index_copy_(0, record, end)

    def _continued_records(self, seg_key: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
        """``[S]`` long: the open record each segment continues, ``-1`` for a new one.

        Only the first segment of an id can continue an open record with that id.
        """
        record = torch.full_like(seg_key, -1)
        open_rows = self.open.nonzero().squeeze(-1)
        if open_rows.numel() == 0:
            return record
        open_keys, perm = torch.sort(self.key[open_rows])
        candidates = first.nonzero().squeeze(-1)
        pos = torch.searchsorted(open_keys, seg_key[candidates]).clamp_max(open_keys.numel() - 1)
        hit = open_keys[pos] == seg_key[candidates]
        record[candidates[hit]] = open_rows[perm[pos[hit]]]
        return record

    def _allocate(self, m: int) -> torch.Tensor:
        free = (~(self.open | self.valid)).nonzero().squeeze(-1)
        if free.numel() < m:
            K = self.length.numel()
            self._grow_records(max(2 * K, K + m - free.numel()))
            free = (~(self.open | self.valid)).nonzero().squeeze(-1)
        return free[:m]

    def _release(self, rows: torch.Tensor, *, check_owner: bool = True) -> torch.Tensor:
        """Detaches the slots still owned by dead ``rows`` ``[d]`` so the rows can be recycled;
        returns the slots their records held.

        ``record_slots`` is ``-1`` past each record's length (rows are cleared here), so the
        written steps are the entries ``>= 0``. ``check_owner=False``: the caller knows every
        slot of ``rows`` is owned by its row or already detached.
        """
        if not rows.numel():
            return rows
        table = self.record_slots.index_select(0, rows)  # [d, L]
        written = table >= 0
        slots = table[written]
        if check_owner:
            owner = rows.unsqueeze(-1).expand_as(table)[written]
            mine = slots[self.slot_record.index_select(0, slots) == owner]
            self.slot_record.index_fill_(0, mine, -1)
        else:
            self.slot_record.index_fill_(0, slots, -1)
        self.record_slots.index_fill_(0, rows, -1)
        return slots

    def _grow_records(self, K: int) -> None:
        extra = K - self.length.numel()

        def pad(t: torch.Tensor, value) -> torch.Tensor:
            return torch.cat([t, t.new_full((extra, *t.shape[1:]), value)])

        self.record_slots = pad(self.record_slots, -1)
        self.length = pad(self.length, 0)
        self.open = pad(self.open, False)
        self.valid = pad(self.valid, False)
        self.energy = pad(self.energy, 0)
        self.key = pad(self.key, 0)

    def _ensure_length(self, L: int) -> None:
        current = self.record_slots.shape[1]
        if L <= current:
            return
        L = max(L, 2 * current)
        extra = self.record_slots.new_full((self.record_slots.shape[0], L - current), -1)
        self.record_slots = torch.cat([self.record_slots, extra], 1)

    # ---- checkpointing ----------------------------------------------------------------------
    _TENSORS = (
        "slot_record",
        "slot_step",
        "record_slots",
        "length",
        "open",
        "valid",
        "energy",
        "key",
    )

    def state_dict(self) -> dict[str, Any]:
        state = {name: getattr(self, name).clone() for name in self._TENSORS}
        state.update(capacity=self.capacity, keyed=self.keyed)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["capacity"] != self.capacity:
            raise RuntimeError(
                f"TrajectoryIndex: cannot load the state of a capacity-{state['capacity']} buffer "
                f"into a capacity-{self.capacity} one."
            )
        for name in self._TENSORS:
            setattr(self, name, state[name].to(self.device).clone())
        self.keyed = state["keyed"]
        self._n_open = int(self.open.sum())
        # states written before record_slots was kept -1 past each length and in free rows
        steps = torch.arange(self.record_slots.shape[1], device=self.device)
        unused = steps >= self.length.unsqueeze(-1)
        unused |= ~(self.open | self.valid).unsqueeze(-1)
        self.record_slots[unused] = -1

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(capacity={self.capacity}, records={self.length.numel()}, "
            f"sampleable={self.sampleable().numel()}, open={int(self.open.sum())}, "
            f"device={self.device})"
        )
