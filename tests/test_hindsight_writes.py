"""The write bookkeeping of the hindsight samplers (``hindsight_writes.py``): what a write is
refused for and what its error names, and the index forms ``rb.mark_update`` takes.

Every expected value is worked out by hand from the frames written (``conftest.goal_frames``:
one env's episodes fill the slots in order, ids in order of start).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from torchrl.data import LazyTensorStorage, ListStorage, ReplayBuffer, TensorDictReplayBuffer

from torchrl_ebp import EnergyPrioritizedSampler, HindsightPERSampler

IDS = ("collector", "traj_ids")


def _rb(sampler, capacity=10, storage=LazyTensorStorage, buffer=TensorDictReplayBuffer):
    rb = buffer(storage=storage(capacity), sampler=sampler)
    rb.set_rng(torch.Generator().manual_seed(0))
    return rb


def _make_arm(arm, reward_fn, capacity=10):
    if arm == "per":
        return HindsightPERSampler(reward_fn, max_capacity=capacity)
    return EnergyPrioritizedSampler(reward_fn)


def _trajectories(sampler) -> set[tuple[int, ...]]:
    """The slots of every sampleable trajectory, in step order (row numbering left out)."""
    index = sampler.trajectory_index
    return {tuple(index.slots_of(row.view(1)).tolist()) for row in index.sampleable()}


# ---- the storage and the call ---------------------------------------------------------------


@pytest.mark.parametrize(
    "storage, data, name",
    [
        (ListStorage, "frames", "ListStorage"),
        # a TensorStorage, but of plain tensors (a ReplayBuffer fed tensors): no columns to read
        (LazyTensorStorage, torch.zeros(4, 3), "LazyTensorStorage"),
    ],
)
def test_a_storage_that_is_not_one_of_tensordicts_is_refused_naming_its_type(
    make_frames, reward_fn, storage, data, name
):
    rb = _rb(EnergyPrioritizedSampler(reward_fn), storage=storage, buffer=ReplayBuffer)
    data = make_frames([[3]]) if isinstance(data, str) else data
    with pytest.raises(
        TypeError,
        match=re.escape(f"LazyMemmapStorage); got {name}."),
    ):
        rb.extend(data)


def test_a_storage_of_items_that_are_not_single_steps_names_the_item_shape(make_frames, reward_fn):
    """A [2, 3] batch extended into a flat storage: each slot holds an item of shape [3]."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    with pytest.raises(ValueError, match=re.escape("items of shape (3,) (storage ndim=1)")):
        rb.extend(make_frames([[3, 3]]).reshape(2, 3))


@pytest.mark.parametrize("arm", ["ebp", "per"])
def test_mark_update_without_the_storage_names_the_sampler(reward_fn, arm):
    sampler = _make_arm(arm, reward_fn)
    name = type(sampler).__name__
    with pytest.raises(RuntimeError, match=re.escape(f"{name}.mark_update needs the storage")):
        sampler.mark_update(torch.arange(3))
    assert sampler.trajectory_index is None


def test_a_tuple_write_index_is_refused_saying_why(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames([[3]]))
    with pytest.raises(ValueError, match=r"(?i)flat storage \(one-dimensional write indices\)"):
        rb.mark_update((torch.tensor([0, 1]),))
    assert _trajectories(rb.sampler) == {(0, 1, 2)}


def test_a_first_write_without_done_flags_names_the_key_and_what_it_is(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    with pytest.raises(
        KeyError,
        match=r"\('next', 'done'\) is not in the replay buffer's storage: .*"
        r"(?i:frames need torchrl's done flag)",
    ):
        rb.extend(make_frames([[3]]).exclude(("next", "done")))


# ---- index forms of rb.mark_update ----------------------------------------------------------


@pytest.mark.parametrize(
    "index",
    [
        [3, 4],
        np.array([3, 4]),
        torch.tensor([3, 4], dtype=torch.int32),
        torch.tensor([[3, 4]]),  # 2-D: flattened
        torch.tensor([3, 4]),
    ],
    ids=["list", "numpy", "int32", "2-d", "long"],
)
def test_mark_update_after_a_direct_write_takes_any_index_form(make_frames, reward_fn, index):
    """Episodes 0 (slots 0-2) and 1 (slots 3-7) fill a capacity-8 storage. Slots 3, 4 are then
    written directly (``rb[...] = ...``, which tells no sampler) with a whole 2-step episode,
    id 2, and the buffer is told with ``rb.mark_update(index)``: episode 1 lost two steps and
    leaves, episode 2 (slots 3, 4) enters, for every index form TorchRL accepts."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn), capacity=8)
    rb.extend(make_frames([[3, 5]]))
    rb[[3, 4]] = make_frames([[2]], first_id=2)
    rb.mark_update(index)
    assert _trajectories(rb.sampler) == {(0, 1, 2), (3, 4)}
    assert set(rb.sample(256)["achieved_goal"][:, 0].long().tolist()) == {0, 2}


@pytest.mark.parametrize(
    "index",
    [3, np.int64(3), torch.tensor(3), torch.tensor(3, dtype=torch.int32)],
    ids=["int", "numpy-scalar", "0-d", "0-d-int32"],
)
def test_mark_update_of_a_single_slot_takes_any_scalar_form(make_frames, reward_fn, index):
    """As above, with a 1-step episode (id 2) written directly at slot 3 only."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn), capacity=8)
    rb.extend(make_frames([[3, 5]]))
    rb[3] = make_frames([[1]], first_id=2)[0]
    rb.mark_update(index)
    assert _trajectories(rb.sampler) == {(0, 1, 2), (3,)}


# ---- the checks of a write's rows -----------------------------------------------------------


def test_an_id_reused_within_a_write_of_two_frames_is_refused(make_frames, reward_fn):
    """Id 1 ends at the write's first frame and goes on in its second (slots 3, 4): refused,
    and neither frame is ever sampleable; episode 0 (slots 0-2) is untouched."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames([[3]]))
    bad = make_frames([[1, 1]], first_id=1)  # two 1-step episodes ...
    bad[IDS] = torch.tensor([1, 1])  # ... given one id
    with pytest.raises(ValueError, match=r"Trajectory ids \[1\] \(\('collector', 'traj_ids'\)\)"):
        rb.extend(bad)
    assert _trajectories(rb.sampler) == {(0, 1, 2)}


def test_the_reused_id_error_names_the_first_five_ids(make_frames, reward_fn):
    """Six ids (0-5) each end and go on within one write: the message lists ids 0-4 only."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn), capacity=20)
    bad = make_frames([[1] * 12])  # twelve 1-step episodes ...
    bad[IDS] = torch.arange(6).repeat_interleave(2)  # ... two per id
    with pytest.raises(
        ValueError,
        match=re.escape("Trajectory ids [0, 1, 2, 3, 4] (('collector', 'traj_ids')) go on after"),
    ):
        rb.extend(bad)


def test_a_negative_energy_is_refused_naming_the_energy_key_and_the_slot(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames([[3]]))
    with pytest.raises(
        ValueError,
        match=re.escape(
            "('next', 'trajectory_energy') must be finite and >= 0 (E_traj is a sum of clipped "
            "energy increases); got -1.0 at storage slot 3."
        ),
    ):
        rb.extend(make_frames([[2]], first_id=1, energy=lambda i: -1.0))
    assert _trajectories(rb.sampler) == {(0, 1, 2)}
