"""HER + PER details with hand-computed numbers: the default constants, eps and dtype, small
priorities, the redraw of a draw that lands on a zero-priority slot, p_min after a
trajectory leaves the tree, checkpoints loaded into trees of the other dtype or refused for
another capacity, and the deprecated name's warning."""

from __future__ import annotations

import re

import pytest
import torch
from conftest import chi2
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import PrioritizedSampler

import torchrl_ebp.per
from torchrl_ebp import HERPrioritizedSampler, HindsightPERSampler


def _rb(sampler, capacity, seed=0):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=sampler)
    rb.set_rng(torch.Generator().manual_seed(seed))
    return rb


def _tree(rb, capacity) -> list[float]:
    rb.sampler._flush()
    return rb.sampler._sum_tree[torch.arange(capacity)].tolist()


def test_the_default_alpha_and_beta_are_the_papers(make_frames, reward_fn):
    """Defaults α = 0.6, β = 0.4, eps = 1e-8: |δ| = 4 and 1 give p = 4^0.6 = 2.2974 and 1, and
    the weight of the high-priority steps is (p / p_min)^-β = 4^-0.24 = 0.71696."""
    rb = _rb(HindsightPERSampler(reward_fn, max_capacity=8), 8)
    rb.extend(make_frames([[4, 4]]))  # slots 0-3 and 4-7
    rb.update_priority(torch.arange(8), torch.tensor([4.0] * 4 + [1.0] * 4))
    assert _tree(rb, 8) == pytest.approx([2.2973967] * 4 + [1.0] * 4, rel=1e-6)
    batch = rb.sample(256)
    expected = torch.where(batch["index"] < 4, 0.7169776, 1.0).float()
    torch.testing.assert_close(batch["priority_weight"], expected)


def test_eps_keeps_a_zero_td_error_drawable_at_its_value(make_frames, reward_fn):
    """α = 1, eps = 0.5: |δ| = 0 and 1.5 give p = 0.5 and 2, so the zero-error steps keep
    P = 0.5 / 10 each and get the weight 1, the others (2 / 0.5)^-0.5 = 0.5."""
    sampler = HindsightPERSampler(reward_fn, max_capacity=8, alpha=1.0, beta=0.5, eps=0.5)
    rb = _rb(sampler, 8)
    rb.extend(make_frames([[4, 4]]))
    rb.update_priority(torch.arange(8), torch.tensor([0.0] * 4 + [1.5] * 4))
    assert _tree(rb, 8) == pytest.approx([0.5] * 4 + [2.0] * 4)
    batch = rb.sample(4000)
    expected = torch.where(batch["index"] < 4, 1.0, 0.5).float()
    torch.testing.assert_close(batch["priority_weight"], expected)
    counts = torch.bincount(batch["index"], minlength=8)
    stat, critical = chi2(counts, torch.tensor([0.5] * 4 + [2.0] * 4))
    assert stat < critical, (stat, critical)


def test_float64_trees_keep_float64_priorities(make_frames, reward_fn):
    """dtype=float64, α = 1, eps = 0: |δ| = 1/3 is kept as the float64 1/3 (a float32 tree
    would hold 0.3333333432674408), and an overwritten episode leaves the float64 trees."""
    sampler = HindsightPERSampler(
        reward_fn, max_capacity=8, alpha=1.0, eps=0.0, dtype=torch.float64
    )
    rb = _rb(sampler, 8)
    rb.extend(make_frames([[4, 4]]))
    rb.update_priority(torch.arange(8), torch.tensor([1 / 3] * 8, dtype=torch.float64))
    assert _tree(rb, 8) == [1 / 3] * 8
    rb.extend(make_frames([[3]], first_id=2)[:1])  # slot 0: episode 0 leaves the trees
    assert _tree(rb, 8) == [0.0] * 4 + [1 / 3] * 4
    assert set(rb.sample(200)["index"].tolist()) == {4, 5, 6, 7}


def test_a_float32_tree_takes_float64_priorities(make_frames, reward_fn):
    """|δ| from a float64 critic: α = 1, eps = 0, β = 0.5, |δ| = 4 and 1 are stored as 4 and
    1, with weights (4 / 1)^-0.5 = 0.5 and 1."""
    sampler = HindsightPERSampler(reward_fn, max_capacity=8, alpha=1.0, beta=0.5, eps=0.0)
    rb = _rb(sampler, 8)
    rb.extend(make_frames([[4, 4]]))
    rb.update_priority(torch.arange(8), torch.tensor([4.0] * 4 + [1.0] * 4, dtype=torch.float64))
    assert _tree(rb, 8) == [4.0] * 4 + [1.0] * 4
    batch = rb.sample(256)
    expected = torch.where(batch["index"] < 4, 0.5, 1.0).float()
    torch.testing.assert_close(batch["priority_weight"], expected)


def test_per_samples_when_the_priorities_sum_to_less_than_one(make_frames, reward_fn):
    """α = 1, eps = 0, β = 0.4: |δ| = 0.02 and 0.01 sum to 0.12 over the 8 steps; sampling
    works, with weights (0.02 / 0.01)^-0.4 = 2^-0.4 = 0.757858 and 1."""
    sampler = HindsightPERSampler(reward_fn, max_capacity=8, alpha=1.0, beta=0.4, eps=0.0)
    rb = _rb(sampler, 8)
    rb.extend(make_frames([[4, 4]]))
    rb.update_priority(torch.arange(8), torch.tensor([0.02] * 4 + [0.01] * 4))
    batch = rb.sample(4000)
    expected = torch.where(batch["index"] < 4, 0.757858, 1.0).float()
    torch.testing.assert_close(batch["priority_weight"], expected)
    stat, critical = chi2(
        torch.bincount(batch["index"], minlength=8), torch.tensor([2.0] * 4 + [1.0] * 4)
    )
    assert stat < critical, (stat, critical)


def _forced_redraw_batch(make_frames, reward_fn, monkeypatch, global_seed):
    """Capacity 8: env 0's 5-step episode 0 is open after 4 steps (slots 0, 2, 4, 6: zero
    priority), env 1's episodes 1 (slots 1, 3) and 2 (slots 5, 7) are complete. |δ| = 4 and
    0.25 with α = 0.5 give p = 2 and 0.5. Every draw is forced onto mass 0, which the sum tree
    resolves to slot 0 (zero priority), and the first redraw of them is forced there again:
    all of them are redrawn twice, the second time by the buffer's generator."""
    sampler = HindsightPERSampler(reward_fn, max_capacity=8, alpha=0.5, beta=0.5, eps=0.0)
    rb = _rb(sampler, 8)
    rb.extend(make_frames([[5], [2, 2]])[:8])
    rb.update_priority(torch.tensor([1, 3, 5, 7]), torch.tensor([4.0, 4.0, 0.25, 0.25]))
    draws, uniforms = sampler._draws, torchrl_ebp.per.uniforms
    redraws = []

    def on_mass_zero(batch_size, extra):
        u = draws(batch_size, extra)
        u[0] = 0.0
        return u

    def first_redraw_at_zero(shape, generator=None, device=None):
        u = uniforms(shape, generator, device)
        redraws.append(u.numel())
        return torch.zeros_like(u) if len(redraws) == 1 else u

    monkeypatch.setattr(sampler, "_draws", on_mass_zero)
    monkeypatch.setattr(torchrl_ebp.per, "uniforms", first_redraw_at_zero)
    torch.manual_seed(global_seed)  # the redraws must not depend on the global RNG
    batch = rb.sample(4000)
    assert redraws[:2] == [4000, 4000]
    return batch


def test_draws_on_a_zero_priority_slot_are_redrawn_by_priority(make_frames, reward_fn, monkeypatch):
    """The redrawn batch holds only the complete steps 1, 3, 5, 7, with P = 2/5, 2/5, 1/10,
    1/10 and weights (p / p_min)^-0.5 = 4^-0.5 = 0.5 for steps 1, 3 and 1 for 5, 7; the same
    buffer seed gives the same batch whatever the global seed."""
    batch = _forced_redraw_batch(make_frames, reward_fn, monkeypatch, global_seed=1)
    index = batch["index"]
    assert set(index.tolist()) == {1, 3, 5, 7}
    counts = torch.bincount(index, minlength=8)
    stat, critical = chi2(counts, torch.tensor([0, 2, 0, 2, 0, 0.5, 0, 0.5]))
    assert stat < critical, (stat, critical)
    expected = torch.where((index == 1) | (index == 3), 0.5, 1.0).float()
    torch.testing.assert_close(batch["priority_weight"], expected)
    again = _forced_redraw_batch(make_frames, reward_fn, monkeypatch, global_seed=2)
    assert torch.equal(again["index"], index)


def test_p_min_leaves_with_the_overwritten_trajectory(make_frames, reward_fn):
    """Capacity 11, α = 1, β = 0.5, eps = 0: episodes 0 (slots 0-3), 1 (4-7), 2 (8-10) with
    |δ| = 0.25, 1 and 4. The first 2 steps of episode 3 (5 steps) overwrite slots 0 and 1:
    episode 0 leaves both trees and episode 3, still open, has no priority yet. p_min is then
    1 (episode 1), not 0.25: weights 1 for episode 1 and (4 / 1)^-0.5 = 0.5 for episode 2,
    P ∝ 1 and 4."""
    sampler = HindsightPERSampler(reward_fn, max_capacity=11, alpha=1.0, beta=0.5, eps=0.0)
    rb = _rb(sampler, 11)
    rb.extend(make_frames([[4, 4, 3]]))
    rb.update_priority(torch.arange(11), torch.tensor([0.25] * 4 + [1.0] * 4 + [4.0] * 3))
    rb.extend(make_frames([[5]], first_id=3)[:2])
    assert _tree(rb, 11) == pytest.approx([0.0] * 4 + [1.0] * 4 + [4.0] * 3)
    batch = rb.sample(6000)
    index = batch["index"]
    assert set(index.tolist()) == set(range(4, 11))
    expected = torch.where(index < 8, 1.0, 0.5).float()
    torch.testing.assert_close(batch["priority_weight"], expected)
    counts = torch.bincount(index, minlength=11)
    stat, critical = chi2(counts, torch.tensor([0.0] * 4 + [1.0] * 4 + [4.0] * 3))
    assert stat < critical, (stat, critical)


def test_the_old_name_warns_at_the_callers_line_with_the_new_name(reward_fn):
    with pytest.warns(DeprecationWarning) as record:
        HERPrioritizedSampler(reward_fn, max_capacity=8)
    assert len(record) == 1
    assert str(record[0].message) == (
        "HERPrioritizedSampler is now HindsightPERSampler (HER + PER); the old name will be "
        "removed in a later release."
    )
    assert record[0].filename == __file__


@pytest.mark.parametrize("how", ["dumps", "state_dict"])
def test_a_checkpoint_loads_into_trees_of_the_other_dtype(make_frames, reward_fn, how, tmp_path):
    """α = 1, β = 0.5, eps = 0, capacity 8, episodes 0 (slots 0-3) and 1 (slots 4-7). A float32
    checkpoint with |δ| = 4 and 1 loads into float64 trees as 4 and 1 (weights (4 / 1)^-0.5 =
    0.5 and 1), which then keep a float64 |δ| = 1/3 exactly; that float64 checkpoint loads
    back into float32 trees as the float32 1/3, 0.3333333432674408 (TorchRL's C++ trees take
    no other dtype), and the max priority 4 comes along: a new episode enters at 4."""

    def make(dtype):
        return HindsightPERSampler(
            reward_fn, max_capacity=8, alpha=1.0, beta=0.5, eps=0.0, dtype=dtype
        )

    def restore(rb, dtype, seed):
        copy = _rb(make(dtype), 8, seed=seed)
        if how == "dumps":
            rb.dumps(tmp_path / str(seed))
            copy.loads(tmp_path / str(seed))
        else:
            copy.load_state_dict(rb.state_dict())
        return copy

    rb = _rb(make(torch.float32), 8)
    rb.extend(make_frames([[4, 4]]))
    rb.update_priority(torch.arange(8), torch.tensor([4.0] * 4 + [1.0] * 4))
    wide = restore(rb, torch.float64, seed=1)
    assert _tree(wide, 8) == [4.0] * 4 + [1.0] * 4
    assert wide.sampler._min_tree.query(0, 8) == 1.0
    batch = wide.sample(256)
    assert set(batch["index"].tolist()) == set(range(8))
    expected = torch.where(batch["index"] < 4, 0.5, 1.0).double()  # the trees' dtype
    torch.testing.assert_close(batch["priority_weight"], expected)
    wide.update_priority(torch.arange(4), torch.tensor([1 / 3] * 4, dtype=torch.float64))
    assert _tree(wide, 8) == [1 / 3] * 4 + [1.0] * 4
    narrow = restore(wide, torch.float32, seed=2)
    assert _tree(narrow, 8) == [0.3333333432674408] * 4 + [1.0] * 4
    assert narrow.sampler._min_tree.query(0, 8) == 0.3333333432674408
    narrow.extend(make_frames([[4]], first_id=2))  # episode 2 over episode 0's slots 0-3
    assert _tree(narrow, 8) == [4.0] * 4 + [1.0] * 4


def test_a_state_dict_of_another_capacity_is_refused_naming_both(make_frames, reward_fn):
    """As ``loads`` does: the C++ trees do not check their bounds, so a capacity-12 sampler
    holding capacity-8 trees would write its slots 8-11 past their end. The refused sampler
    keeps its own trees (episodes 0 and 1, |δ| = 2, α = 1, eps = 0: p = 2 in slots 0-7)."""
    small = _rb(HindsightPERSampler(reward_fn, max_capacity=8), 8)
    small.extend(make_frames([[4, 4]]))
    sampler = HindsightPERSampler(reward_fn, max_capacity=12, alpha=1.0, eps=0.0)
    rb = _rb(sampler, 12)
    rb.extend(make_frames([[4, 4]]))
    rb.update_priority(torch.arange(8), torch.full((8,), 2.0))
    message = "Cannot load the trees of a capacity-8 sampler into a capacity-12 one."
    with pytest.raises(RuntimeError, match=re.escape(message)):
        sampler.load_state_dict(small.sampler.state_dict())
    assert _tree(rb, 12) == [2.0] * 8 + [0.0] * 4


@pytest.mark.parametrize("how", ["dumps", "state_dict"])
def test_priorities_loaded_before_the_trees_move_to_the_storages_device_are_kept(
    make_frames, reward_fn, how, tmp_path, monkeypatch
):
    """TorchRL moves the trees to a CUDA storage's device at the first write by making new,
    empty ones; a resumed run loads its priorities before that write. Stood in for on the CPU
    by a storage whose tree device is ``cpu:0`` (!= the trees' ``cpu``, the same branch). α = 1,
    eps = 0, capacity 12: |δ| = 3 for episode 0 (slots 0-3) and 0.5 for episode 1 (4-7), then
    episode 2 (8-11) enters at the max priority 3, in the run and in its resumed copy alike
    (without the carry-over the copy held 0 for slots 0-7 and 1 for 8-11)."""
    monkeypatch.setattr(
        PrioritizedSampler,
        "_tree_device_from_storage",
        lambda self, storage: None if storage is None else torch.device("cpu:0"),
    )

    def make():
        sampler = HindsightPERSampler(reward_fn, max_capacity=12, alpha=1.0, beta=0.5, eps=0.0)
        return _rb(sampler, 12)

    rb = make()
    rb.extend(make_frames([[4, 4]]))
    rb.update_priority(torch.arange(8), torch.tensor([3.0] * 4 + [0.5] * 4))
    resumed = make()
    if how == "dumps":
        rb.dumps(tmp_path)
        resumed.loads(tmp_path)
    else:
        resumed.load_state_dict(rb.state_dict())
    for buffer in (rb, resumed):
        buffer.extend(make_frames([[4]], first_id=2))
        assert _tree(buffer, 12) == [3.0] * 4 + [0.5] * 4 + [3.0] * 4
        assert buffer.sampler._min_tree.query(0, 12) == 0.5
    assert resumed.sampler.device == torch.device("cpu:0")  # moved once, then left be
    assert set(resumed.sample(256)["index"].tolist()) == set(range(12))


def test_the_trees_move_once_though_they_name_their_device_another_way(
    make_frames, reward_fn, monkeypatch
):
    """A tree built for ``cuda`` may name its device ``cuda:0``; stood in for by trees on
    ``cpu:0`` (asked for by the storage) that report ``cpu``. The trees move at the first
    write and are left be after it: five writes, one rebuild, and the priorities fed back
    between the writes are kept (a rebuild at every write copied the whole tree each time)."""
    monkeypatch.setattr(
        PrioritizedSampler,
        "_tree_device_from_storage",
        lambda self, storage: None if storage is None else torch.device("cpu:0"),
    )
    monkeypatch.setattr(PrioritizedSampler, "device", property(lambda self: torch.device("cpu")))
    rebuilds = []
    rebuild = HindsightPERSampler._rebuild_trees
    monkeypatch.setattr(
        HindsightPERSampler, "_rebuild_trees", lambda self: rebuilds.append(1) or rebuild(self)
    )
    sampler = HindsightPERSampler(reward_fn, max_capacity=20, alpha=1.0, beta=0.5, eps=0.0)
    rb = _rb(sampler, 20)
    rb.extend(make_frames([[4]]))
    rb.update_priority(torch.arange(4), torch.tensor([0.25, 0.5, 0.75, 2.0]))
    for episode in range(1, 5):
        rb.extend(make_frames([[4]], first_id=episode))
    assert len(rebuilds) == 1
    assert _tree(rb, 20) == [0.25, 0.5, 0.75, 2.0] + [2.0] * 16  # later episodes at the max
