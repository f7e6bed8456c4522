"""TrajectoryIndex: slot <-> trajectory bookkeeping of a flat ring buffer, on plain tensors."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_ebp.trajectories import TrajectoryIndex


def _t(*values):
    return torch.tensor(values, dtype=torch.long)


def _done(*values):
    return torch.tensor(values, dtype=torch.bool)


def _trajectories(index: TrajectoryIndex) -> list[tuple[int, list[int]]]:
    """Sorted (key, slots) of every sampleable record."""
    rows = index.sampleable().tolist()
    return sorted(
        (int(index.key[r]), index.record_slots[r, : index.length[r]].tolist()) for r in rows
    )


def test_stream_split_across_writes():
    index = TrajectoryIndex(10)
    result = index.write(_t(0, 1, 2), _done(False, True, False))
    assert result.completed.numel() == 1
    assert _trajectories(index) == [(0, [0, 1])]
    # the open trajectory (slot 2) continues in the next write
    index.write(_t(3, 4), _done(False, True))
    assert _trajectories(index) == [(0, [0, 1]), (0, [2, 3, 4])]
    assert index.slot_step[_t(2, 3, 4)].tolist() == [0, 1, 2]


def test_interleaved_ids():
    index = TrajectoryIndex(10)
    index.write(_t(0, 1, 2, 3), _done(False, False, False, True), key=_t(7, 8, 7, 8))
    assert _trajectories(index) == [(8, [1, 3])]
    index.write(_t(4, 5), _done(True, False), key=_t(7, 9))
    assert _trajectories(index) == [(7, [0, 2, 4]), (8, [1, 3])]
    assert index.open.sum() == 1  # id 9


def test_overwrite_removes_and_poisons():
    index = TrajectoryIndex(6)
    index.write(_t(0, 1, 2, 3), _done(False, True, False, False))  # [0, 1] closed, [2, 3] open
    removed = index.invalidate(_t(0))
    assert removed.tolist() == [0, 1]  # the whole trajectory leaves
    assert _trajectories(index) == []
    index.invalidate(_t(2))  # the open one loses its first step ...
    result = index.write(_t(4, 5), _done(True, False))  # ... so its end does not complete it
    assert result.completed.numel() == 0
    assert _trajectories(index) == []
    # the next trajectory starts clean and the dead rows are recycled
    index.write(_t(0, 1), _done(False, True))
    assert _trajectories(index) == [(0, [5, 0, 1])]
    assert (index.slot_record[_t(2, 3, 4)] == -1).all()


def test_lost_prefix_drops_the_first_trajectory():
    index = TrajectoryIndex(4)
    index.write(_t(2, 3, 0, 1), _done(True, False, False, True), lost_prefix=True)
    assert _trajectories(index) == [(0, [3, 0, 1])]


def test_abandon_poisons_open_records():
    index = TrajectoryIndex(8)
    index.write(_t(0, 1, 2), _done(False, False, False), key=_t(1, 2, 1))
    index.abandon(_t(3, 4))
    index.write(_t(5, 6), _done(True, True), key=_t(1, 2))
    assert _trajectories(index) == []


def test_growth_and_energy():
    index = TrajectoryIndex(300, records=2, max_length=2)
    slots = torch.arange(300)
    done = slots % 30 == 29
    index.write(slots, done, energy=slots.double())
    rows = index.sampleable()
    assert rows.numel() == 10
    assert index.length[rows].tolist() == [30] * 10
    assert sorted(index.energy[rows].tolist()) == [30.0 * k + 29 for k in range(10)]
    assert index.record_slots.shape[1] >= 30


def test_state_dict_round_trip():
    index = TrajectoryIndex(10)
    index.write(_t(0, 1, 2), _done(False, True, False), key=_t(4, 4, 5))
    other = TrajectoryIndex(10)
    other.load_state_dict(index.state_dict())
    other.write(_t(3), _done(True), key=_t(5))
    assert _trajectories(other) == [(4, [0, 1]), (5, [2, 3])]
    with pytest.raises(RuntimeError, match="capacity"):
        TrajectoryIndex(11).load_state_dict(index.state_dict())


def _stream(episodes: list[list[int]]) -> list[tuple[int, int, int]]:
    """(traj, step, length) of envs stepping in lockstep, ids in order of episode start."""
    starts = sorted(
        (sum(lengths[:k]), env, k)
        for env, lengths in enumerate(episodes)
        for k in range(len(lengths))
    )
    ids = {(env, k): i for i, (_, env, k) in enumerate(starts)}
    per_env = [
        [(ids[env, k], t, T) for k, T in enumerate(lengths) for t in range(T)]
        for env, lengths in enumerate(episodes)
    ]
    return [s[tick] for tick in range(max(map(len, per_env))) for s in per_env if tick < len(s)]


@settings(max_examples=60, deadline=None)
@given(
    capacity=st.integers(3, 40),
    episodes=st.lists(st.lists(st.integers(1, 9), min_size=1, max_size=14), min_size=1, max_size=4),
    chunks=st.lists(st.integers(1, 40), min_size=1, max_size=30),
    keyed=st.booleans(),
)
def test_matches_a_mirror_of_the_ring(capacity, episodes, chunks, keyed):
    """After every round-robin write, the sampleable set is exactly the intact trajectories.

    Except, after an extend larger than the ring (done flags only), its first kept trajectory:
    the step before it was overwritten in the same write, so its start cannot be seen.
    """
    if not keyed:
        episodes = episodes[:1]  # done flags alone: one env's stream in time order
    frames = _stream(episodes)
    index = TrajectoryIndex(capacity, records=2, max_length=2)
    mirror: list[tuple[int, int, int] | None] = [None] * capacity
    cursor = position = 0
    unseen_start = set()  # trajectories whose first kept step may not be their start
    for size in chunks * 4:
        if keyed:
            size = min(size, capacity)  # an oversized extend raises with ids (sampler test)
        batch = frames[position : position + size]
        if not batch:
            break
        position += len(batch)
        slots = (cursor + torch.arange(len(batch))) % capacity
        cursor = (cursor + len(batch)) % capacity
        for slot, frame in zip(slots.tolist(), batch, strict=True):
            mirror[slot] = frame
        lost = len(batch) > capacity
        kept = batch[-capacity:]
        traj, step, length = torch.tensor(kept).unbind(-1)
        if lost:
            unseen_start.add(kept[0][0])
        index.write(
            slots[-capacity:],
            step == length - 1,
            key=traj if keyed else None,
            lost_prefix=lost,
        )
        present: dict[int, dict[int, int]] = {}
        for slot, frame in enumerate(mirror):
            if frame is not None:
                present.setdefault(frame[0], {})[frame[1]] = slot
        lengths = {f[0]: f[2] for f in frames}
        intact = sorted(
            (traj, [steps[t] for t in range(lengths[traj])])
            for traj, steps in present.items()
            if len(steps) == lengths[traj] and traj not in unseen_start
        )
        rows = index.sampleable().tolist()
        found = sorted(
            (
                mirror[int(index.record_slots[r, 0])][0],
                index.record_slots[r, : index.length[r]].tolist(),
            )
            for r in rows
        )
        assert found == intact
        _check_invariants(index)


def _check_invariants(index: TrajectoryIndex) -> None:
    """``record_slots`` is -1 past each length and in free rows; the host-side open count."""
    steps = torch.arange(index.record_slots.shape[1])
    unused = (steps >= index.length.unsqueeze(-1)) | ~(index.open | index.valid).unsqueeze(-1)
    assert (index.record_slots[unused] == -1).all()
    assert index._n_open == int(index.open.sum())


def test_load_state_cleans_stale_record_slots():
    index = TrajectoryIndex(8)
    index.write(_t(0, 1, 2), _done(False, True, False), key=_t(4, 4, 5))
    state = index.state_dict()
    # a state whose free rows and tails still hold old slots (as older versions left them)
    state["record_slots"][state["record_slots"] < 0] = 7
    other = TrajectoryIndex(8)
    other.load_state_dict(state)
    _check_invariants(other)
    assert _trajectories(other) == _trajectories(index) == [(4, [0, 1])]
    other.write(_t(3, 0), _done(True, True), key=_t(5, 6))  # overwrites traj 4
    assert _trajectories(other) == [(5, [2, 3]), (6, [0])]
    _check_invariants(other)


def test_episode_starts_of_flat_and_batched_done_flags():
    from torchrl_ebp.trajectories import episode_starts

    done = _done(False, False, True, False, True, True)
    assert episode_starts(done).tolist() == [True, False, False, True, False, True]
    batched = torch.stack([done, _done(True, False, False, False, True, False)])
    assert episode_starts(batched).tolist() == [
        [True, False, False, True, False, True],
        [True, True, False, False, False, True],
    ]
    assert episode_starts(done).dtype == torch.bool


def test_reused_ids_names_only_the_ids_that_go_on_after_their_done():
    """Ids 3 and 7 interleaved: 7 ends at its second row and goes on, 3 is sound."""
    from torchrl_ebp.trajectories import reused_ids

    key, done = _t(3, 7, 3, 7, 7), _done(False, True, False, False, True)
    assert reused_ids(key, done).tolist() == [7]
    assert reused_ids(_t(3, 7, 3, 7), _done(False, False, True, True)).tolist() == []
    assert reused_ids(_t(4, 4, 9, 9, 4), _done(True, False, False, True, True)).tolist() == [4]


def test_an_invalidated_slot_is_owned_by_no_record():
    index = TrajectoryIndex(6)
    index.write(_t(0, 1, 2), _done(False, False, True), key=_t(5, 5, 5))
    index.write(_t(3, 4), _done(False, True), key=_t(8, 8))
    removed = index.invalidate(_t(1))
    assert sorted(removed.tolist()) == [0, 1, 2]
    assert index.slot_record[_t(0, 1, 2)].tolist() == [-1, -1, -1]
    assert index.is_sampleable_slot(_t(0, 1, 2, 3, 4)).tolist() == [False] * 3 + [True] * 2
    assert _trajectories(index) == [(8, [3, 4])]


def test_drawable_with_incomplete_trajectories():
    """include_incomplete: an open one-step record may be drawn, an open record that lost a
    slot may not; a closed intact record may always be."""
    index = TrajectoryIndex(8)
    index.write(_t(0, 1), _done(False, True), key=_t(1, 1))  # closed
    index.write(_t(2), _done(False), key=_t(2))  # open, one step
    index.write(_t(3, 4), _done(False, False), key=_t(3, 3))  # open
    index.invalidate(_t(3))  # ... and overwritten
    keys = lambda rows: sorted(index.key[rows].tolist())  # noqa: E731
    assert keys(index.sampleable()) == [1]
    assert keys(index.sampleable(include_incomplete=True)) == [1, 2]


def test_an_empty_write_changes_nothing():
    index = TrajectoryIndex(4)
    index.write(_t(0, 1), _done(False, True))
    result = index.write(_t(), _done())
    assert result.completed.dtype == torch.long and result.completed.numel() == 0
    assert result.removed.numel() == 0
    assert _trajectories(index) == [(0, [0, 1])]


def test_a_slot_overwritten_under_an_open_record_points_nowhere():
    """Rows 0 and 1 are closed records; an open record (row 2) loses its slot 5: slot 5 must
    belong to no record (not to row 1 or any other), and the open record is no longer intact."""
    index = TrajectoryIndex(8)
    index.write(_t(0, 1, 2), _done(False, False, True), key=_t(5, 5, 5))
    index.write(_t(3, 4), _done(False, True), key=_t(8, 8))
    index.write(_t(5), _done(False), key=_t(9))
    assert index.invalidate(_t(5)).numel() == 0  # nothing sampleable was lost
    assert index.slot_record[5].item() == -1
    assert index.is_sampleable_slot(_t(5)).tolist() == [False]
    assert _trajectories(index) == [(5, [0, 1, 2]), (8, [3, 4])]
    index.write(_t(6), _done(True), key=_t(9))  # the rest of it: never sampleable
    assert _trajectories(index) == [(5, [0, 1, 2]), (8, [3, 4])]
