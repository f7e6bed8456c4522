"""Sampler state across checkpoints and pickling: priorities, importance weights, the max
priority new trajectories enter at, the sampleable trajectories and the warn-once flag come
back exactly; a sampler that has seen nothing comes back as one. Expected values are worked
out by hand in each test."""

from __future__ import annotations

import pickle
import re
import warnings

import pytest
import torch
from conftest import chi2
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ebp import EnergyPrioritizedSampler, HindsightPERSampler


def _rb(sampler, capacity=20, seed=0):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=sampler)
    rb.set_rng(torch.Generator().manual_seed(seed))
    return rb


def _restore(rb, make_sampler, how, path, capacity=20):
    """A copy of ``rb`` through ``how``: a fresh buffer loading a dump or a state dict, or the
    buffer pickled and unpickled."""
    if how == "pickle":
        return pickle.loads(pickle.dumps(rb))
    copy = _rb(make_sampler(), capacity, seed=99)
    if how == "dumps":
        rb.dumps(path)
        copy.loads(path)
    else:
        copy.load_state_dict(rb.state_dict())
    return copy


def _tree(rb, capacity=20) -> list[float]:
    """The PER priorities of every slot (the queued writes recorded first)."""
    rb.sampler._flush()
    return rb.sampler._sum_tree[torch.arange(capacity)].tolist()


def _sampleable_slots(sampler) -> set[int]:
    index = sampler.trajectory_index
    return set(index.slots_of(index.sampleable()).tolist())


def _traj(batch) -> torch.Tensor:
    return batch["achieved_goal"][:, 0].long()


# ---- HER + PER ---------------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["dumps", "state_dict", "pickle"])
def test_per_priorities_weights_and_max_priority_come_back_exactly(
    make_frames, reward_fn, how, tmp_path
):
    """α = 0.5, β = 0.5, eps = 0, capacity 20; episodes 0, 1, 2 of 4 frames (slots 0-3, 4-7,
    8-11). After 10 frames, |δ| = 9 for episode 0 and 2.25 for episode 1: p = |δ|^0.5 = 3 and
    1.5; the max priority seen is 9. One more frame of episode 2 is still queued when the
    copy is taken. The copy is built with other constants (α = 1, β = 1, eps = 0.25): the
    checkpoint's must win. Then P(slot) = 3/18 or 1.5/18, the weights (p / p_min)^-β are
    2^-0.5 for episode 0 and 1 for episode 1, and episode 2, completed after the copy, enters
    at the max priority 9, p = 3 (it would be 1 if the max were forgotten)."""
    frames = make_frames([[4, 4, 4]])

    def make(alpha=0.5, beta=0.5, eps=0.0):
        return HindsightPERSampler(reward_fn, max_capacity=20, alpha=alpha, beta=beta, eps=eps)

    rb = _rb(make())
    rb.extend(frames[:10])
    rb.update_priority(torch.arange(8), torch.tensor([9.0] * 4 + [2.25] * 4))
    rb.extend(frames[10:11])  # queued: slot 10 of the open episode 2
    copy = _restore(rb, lambda: make(alpha=1.0, beta=1.0, eps=0.25), how, tmp_path / "rb")

    before = [3.0] * 4 + [1.5] * 4 + [0.0] * 12
    assert _tree(copy) == pytest.approx(before, rel=1e-6)
    assert _sampleable_slots(copy.sampler) == set(range(8))
    # the same generator state draws the same batch, with the same weights, from both
    for target in (rb, copy):
        target.set_rng(torch.Generator().manual_seed(5))
    a, b = rb.sample(64), copy.sample(64)
    assert torch.equal(a["index"], b["index"])
    assert torch.equal(a["priority_weight"], b["priority_weight"])
    batch = copy.sample(6000)
    index = batch["index"]
    assert set(index.tolist()) <= set(range(8))
    expected = torch.where(index < 4, 2**-0.5, 1.0).float()
    torch.testing.assert_close(batch["priority_weight"], expected)
    stat, critical = chi2(torch.bincount(index, minlength=8), torch.tensor(before[:8]))
    assert stat < critical, (stat, critical)

    for target in (rb, copy):  # episode 2 completes on both
        target.extend(frames[11:])
    after = [3.0] * 4 + [1.5] * 4 + [3.0] * 4 + [0.0] * 8
    assert _tree(rb) == pytest.approx(after, rel=1e-6)
    assert _tree(copy) == pytest.approx(after, rel=1e-6)
    assert _sampleable_slots(copy.sampler) == set(range(12))
    batch = copy.sample(6000)
    assert set(_traj(batch).tolist()) == {0, 1, 2}
    weight = torch.where((batch["index"] >= 4) & (batch["index"] < 8), 1.0, 2**-0.5).float()
    torch.testing.assert_close(batch["priority_weight"], weight)


def test_per_trees_of_another_capacity_are_refused_naming_both(reward_fn, tmp_path):
    HindsightPERSampler(reward_fn, max_capacity=20).dumps(tmp_path / "s")
    other = HindsightPERSampler(reward_fn, max_capacity=30)
    message = "Cannot load the trees of a capacity-20 sampler into a capacity-30 one."
    with pytest.raises(RuntimeError, match=re.escape(message)):
        other.loads(tmp_path / "s")


# ---- both arms -----------------------------------------------------------------------------
def _make(arm, reward_fn):
    if arm == "per":
        return lambda: HindsightPERSampler(reward_fn, max_capacity=20)
    return lambda: EnergyPrioritizedSampler(reward_fn)


@pytest.mark.parametrize("arm", ["ebp", "per"])
@pytest.mark.parametrize("how", ["dumps", "state_dict"])
def test_a_checkpoint_of_a_sampler_that_saw_nothing_loads_back_as_one(
    make_frames, reward_fn, arm, how, tmp_path
):
    """A used sampler (episodes 0, 1 in slots 0-7) loads the state of one that has seen no
    write: it forgets everything (nothing can be sampled), then records the next write from
    scratch: episode 5, written at slots 8-10, is all that can be sampled."""
    make = _make(arm, reward_fn)
    blank = make()
    rb = _rb(make())
    assert not rb.sampler.can_sample(rb.storage, 1)  # nothing written yet
    rb.extend(make_frames([[4, 4]]))
    assert rb.sampler.can_sample(rb.storage, 1)
    if how == "dumps":
        blank.dumps(tmp_path / "blank")
        rb.sampler.loads(tmp_path / "blank")
    else:
        rb.sampler.load_state_dict(blank.state_dict())
    assert rb.sampler.trajectory_index is None
    assert not rb.sampler.can_sample(rb.storage, 1)
    with pytest.raises(RuntimeError, match="has not seen the data in this storage"):
        rb.sample(4)
    rb.extend(make_frames([[3]], first_id=5))
    assert _sampleable_slots(rb.sampler) == {8, 9, 10}
    assert set(_traj(rb.sample(200)).tolist()) == {5}


@pytest.mark.parametrize("arm", ["ebp", "per"])
def test_dumps_makes_missing_folders_and_overwrites_an_earlier_dump(
    make_frames, reward_fn, arm, tmp_path
):
    """A periodic checkpoint dumps into the same folder again, and a sampler may be dumped
    into folders that do not exist yet; either loads the latest state (episodes 0 and 1,
    slots 0-6)."""
    make = _make(arm, reward_fn)
    rb = _rb(make())
    rb.extend(make_frames([[4]]))
    rb.dumps(tmp_path / "ckpt")
    rb.extend(make_frames([[3]], first_id=1))
    rb.dumps(tmp_path / "ckpt")
    rb.sampler.dumps(tmp_path / "deep" / "er" / "sampler")
    copy = _rb(make())
    copy.loads(tmp_path / "ckpt")
    assert _sampleable_slots(copy.sampler) == set(range(7))
    sampler = make()
    sampler.loads(tmp_path / "deep" / "er" / "sampler")
    assert _sampleable_slots(sampler) == set(range(7))


@pytest.mark.parametrize("how", ["dumps", "state_dict", "pickle"])
def test_the_all_zero_energy_warning_is_given_once_across_a_checkpoint(
    make_frames, reward_fn, how, tmp_path
):
    """Every energy is zero: EBP draws uniformly and warns once. A copy taken after the
    warning does not warn again; one taken before it warns on its first sample."""
    make = lambda: EnergyPrioritizedSampler(reward_fn)  # noqa: E731
    rb = _rb(make())
    rb.extend(make_frames([[3, 4]], energy=lambda i: 0.0))
    early = _restore(rb, make, how, tmp_path / "early")
    with pytest.warns(RuntimeWarning, match="every sampleable trajectory has zero energy"):
        rb.sample(8)
    late = _restore(rb, make, how, tmp_path / "late")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert set(_traj(late.sample(400)).tolist()) == {0, 1}
    with pytest.warns(RuntimeWarning, match="every sampleable trajectory has zero energy"):
        early.sample(8)
