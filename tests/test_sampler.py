"""The hindsight samplers in stock TorchRL buffers: distribution, buffer handling, hooks, state."""

from __future__ import annotations

import math
import pickle
import warnings

import pytest
import torch
from conftest import chi2
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ListStorage,
    ReplayBuffer,
    TensorDictReplayBuffer,
)

from torchrl_ebp import EnergyPrioritizedSampler, HindsightPERSampler, IndexSelectStorage

EPISODES = [[5, 3, 7, 4], [4, 6, 2], [2, 8, 1, 3]]  # 3 envs, unequal lengths, interleaved


def _rb(
    sampler, capacity=1000, storage=LazyTensorStorage, buffer=TensorDictReplayBuffer, seed=0, **kw
):
    rb = buffer(storage=storage(capacity), sampler=sampler, **kw)
    rb.set_rng(torch.Generator().manual_seed(seed))
    return rb


def _traj(batch):
    return batch["achieved_goal"][:, 0].long()


def _energy_of(energies):
    return lambda i: energies[i]


def _trajectory_frequencies(rb, n_traj, draws=200_000):
    batch = rb.sample(draws)
    return torch.bincount(_traj(batch), minlength=n_traj), batch


# ---- distribution ------------------------------------------------------------------------------
ENERGIES = [3.0, 0.0, 1.0, 7.5, 0.25, 2.0, 0.0, 5.0, 1.5, 4.0, 0.5, 6.0]
EPISODES_12 = [[5, 3, 7, 4], [4, 6, 2, 6], [2, 8, 1, 3]]


@pytest.mark.parametrize(
    "kwargs, priority",
    [
        ({}, lambda e: e),
        ({"alpha": 0.5}, lambda e: e**0.5),
        ({"eps": 0.5}, lambda e: e + 0.5),
        ({"prioritize": False}, lambda e: torch.ones_like(e)),
        # rank 1 = highest energy; the two zero energies share the last ranks
        ({"rank_based": True}, lambda e: 1 / (torch.argsort(torch.argsort(-e, stable=True)) + 1.0)),
    ],
)
def test_trajectory_frequencies(make_frames, reward_fn, kwargs, priority):
    rb = _rb(EnergyPrioritizedSampler(reward_fn, **kwargs))
    rb.extend(make_frames(EPISODES_12, energy=_energy_of(ENERGIES)))
    counts, batch = _trajectory_frequencies(rb, len(ENERGIES))
    probs = priority(torch.tensor(ENERGIES, dtype=torch.float64))
    if kwargs.get("rank_based"):
        zeros = torch.tensor(ENERGIES) == 0
        # which zero-energy trajectory gets which last rank is arbitrary: pool them
        counts = torch.cat([counts[~zeros], counts[zeros].sum(0, keepdim=True)])
        probs = torch.cat([probs[~zeros], probs[zeros].sum(0, keepdim=True)])
    stat, critical = chi2(counts, probs)
    assert stat < critical
    assert (counts[probs == 0] == 0).all()  # zero priority: never drawn
    if not kwargs:
        assert counts[torch.tensor(ENERGIES) == 0].sum() == 0


def test_steps_uniform_within_trajectory(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames([[7, 3], [5]], energy=_energy_of([1.0, 2.0, 4.0])))
    batch = rb.sample(200_000)
    cell = _traj(batch) * 8 + batch["step"]  # (traj, step) cells
    counts = torch.bincount(cell, minlength=24)
    lengths = torch.tensor([7, 5, 3])  # ids in order of start: env 0 -> 0, env 1 -> 1, env 0 -> 2
    energy = torch.tensor([1.0, 2.0, 4.0])
    probs = torch.zeros(24, dtype=torch.float64)
    for i in range(3):
        probs[i * 8 : i * 8 + lengths[i]] = energy[i] / energy.sum() / lengths[i]
    stat, critical = chi2(counts, probs)
    assert stat < critical
    assert (counts[probs == 0] == 0).all()


def test_all_zero_energies_fall_back_to_uniform_and_warn_once(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames(EPISODES, energy=lambda i: 0.0))  # 11 trajectories
    with pytest.warns(RuntimeWarning, match="zero energy") as record:
        counts, batch = _trajectory_frequencies(rb, 11)
        rb.sample(10)
    assert len([w for w in record if "zero energy" in str(w.message)]) == 1
    assert not torch.isnan(batch["next", "reward"]).any()
    stat, critical = chi2(counts, torch.ones(11))
    assert stat < critical
    # once a trajectory has energy, it gets all the mass
    rb.extend(make_frames([[4]], first_id=20, energy=lambda i: 2.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert (_traj(rb.sample(1000)) == 20).all()


def test_priority_weight(make_frames, reward_fn):
    beta = 0.6
    rb = _rb(EnergyPrioritizedSampler(reward_fn, beta=beta))
    rb.extend(make_frames(EPISODES_12, energy=_energy_of(ENERGIES)))
    batch = rb.sample(5000)
    energy = torch.tensor(ENERGIES, dtype=torch.float64)
    p = energy / energy.sum()
    drawable = p > 0
    # (N P_i)^-β / max over the drawable trajectories
    w = (drawable.sum() * p) ** -beta
    w = w / w[drawable].max()
    assert torch.allclose(batch["priority_weight"].double(), w[_traj(batch)], rtol=1e-5)
    assert batch["priority_weight"].max() <= 1
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames(EPISODES_12))
    assert "priority_weight" not in rb.sample(4).keys()  # no weights unless beta is set


def test_ddpg_loss_reads_the_weight_key():
    from torchrl.objectives import DDPGLoss

    assert DDPGLoss._AcceptedKeys().priority_weight == "priority_weight"


def test_equal_seeds_equal_batches(make_frames, reward_fn):
    batches = []
    for _ in range(2):
        rb = _rb(EnergyPrioritizedSampler(reward_fn), seed=3)
        rb.extend(make_frames(EPISODES))
        batches.append(rb.sample(256))
    assert torch.equal(batches[0]["index"], batches[1]["index"])
    assert torch.equal(batches[0]["desired_goal"], batches[1]["desired_goal"])


# ---- buffer handling ---------------------------------------------------------------------------
def _check_batch(rb, batch):
    """Every sampled step belongs to a trajectory that is whole in storage right now."""
    stored = rb.storage[:].cpu()
    traj, t, length = _traj(batch), batch["step"], batch["length"]
    stored_traj = stored["achieved_goal"][:, 0].long()
    # frames are unique, so T copies of the id in storage = all T steps of the trajectory
    copies = (stored_traj.unsqueeze(0) == traj.unsqueeze(1)).sum(1)
    assert (copies == length).all(), "an overwritten or incomplete trajectory was sampled"
    assert torch.equal(stored["achieved_goal"][batch["index"]], batch["achieved_goal"])
    relabeled = batch["her_relabeled"]
    goal = batch["desired_goal"][relabeled]
    assert (goal[:, 0].long() == traj[relabeled]).all(), "goal from a foreign trajectory"
    g_t = goal[:, 1].long()
    assert ((g_t > t[relabeled]) & (g_t <= length[relabeled])).all()


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    capacity=st.integers(4, 60),
    episodes=st.lists(
        st.lists(st.integers(1, 12), min_size=1, max_size=12), min_size=1, max_size=4
    ),
    chunks=st.lists(st.integers(1, 70), min_size=1, max_size=12),
    keyed=st.booleans(),
    arm=st.sampled_from(["ebp", "uniform", "per"]),
)
def test_buffer_handling(make_frames, reward_fn, capacity, episodes, chunks, keyed, arm):
    """Wrap laps, interleaved envs, trajectories split across extends, extends larger than the
    buffer (done flags only), capacities that are not a multiple of any length."""
    if not keyed:
        episodes = episodes[:1]
    frames = make_frames(episodes)
    if not keyed:
        frames = frames.exclude(("collector", "traj_ids"))
    sampler = {
        "ebp": lambda: EnergyPrioritizedSampler(reward_fn),
        "uniform": lambda: EnergyPrioritizedSampler(reward_fn, prioritize=False),
        "per": lambda: HindsightPERSampler(reward_fn, max_capacity=capacity),
    }[arm]()
    rb = _rb(sampler, capacity)
    position = 0
    for size in chunks * 3:
        if keyed:
            size = min(size, capacity)
        chunk = frames[position : position + size]
        if not chunk.numel():
            break
        position += chunk.numel()
        rb.extend(chunk)
        if rb.storage._storage is None or not sampler._sampleable_count(rb.storage, 1):
            with pytest.raises(RuntimeError, match="no complete trajectory"):
                rb.sample(8)
            continue
        batch = rb.sample(64)
        _check_batch(rb, batch)


@pytest.mark.parametrize("keyed", [True, False])
def test_add_one_step_at_a_time(make_frames, reward_fn, keyed):
    frames = make_frames(EPISODES[:1] if not keyed else EPISODES)
    if not keyed:
        frames = frames.exclude(("collector", "traj_ids"))
    rb = _rb(EnergyPrioritizedSampler(reward_fn), capacity=13)
    for frame in frames.unbind(0):
        rb.add(frame)
        if rb._sampler._sampleable_count(rb.storage, 1):
            _check_batch(rb, rb.sample(32))


def _sampleable(sampler):
    """The sampleable trajectories as ``{(slots...): energy}`` (row numbering left out)."""
    sampler._flush()
    index = sampler._index
    return {
        tuple(index.record_slots[r, : index.length[r]].tolist()): index.energy[r].item()
        for r in index.sampleable().tolist()
    }


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    capacity=st.integers(4, 40),
    episodes=st.lists(st.lists(st.integers(1, 9), min_size=1, max_size=10), min_size=1, max_size=3),
    chunks=st.lists(st.integers(1, 50), min_size=1, max_size=10),
    sample_every=st.integers(1, 6),
    keyed=st.booleans(),
    arm=st.sampled_from(["ebp", "per"]),
)
def test_writes_queued_between_samples(
    make_frames, reward_fn, capacity, episodes, chunks, sample_every, keyed, arm
):
    """Many writes between two samples, lapping the ring: the queued bookkeeping ends where
    recording every write at once ends (same trajectories, energies and PER priorities), and no
    overwritten, foreign or incomplete trajectory is returned."""
    if not keyed:
        episodes = episodes[:1]
    frames = make_frames(episodes)
    if not keyed:
        frames = frames.exclude(("collector", "traj_ids"))
    make = {
        "ebp": lambda: EnergyPrioritizedSampler(reward_fn),
        "per": lambda: HindsightPERSampler(reward_fn, max_capacity=capacity),
    }[arm]
    queued, eager = make(), make()
    rb, reference = _rb(queued, capacity), _rb(eager, capacity)
    position = 0
    for i, size in enumerate(chunks * 3):
        if keyed:
            size = min(size, capacity)
        chunk = frames[position : position + size]
        if not chunk.numel():
            break
        position += chunk.numel()
        rb.extend(chunk)
        reference.extend(chunk)
        eager._flush()  # the reference records every write at once
        if i % sample_every:
            continue
        assert _sampleable(queued) == _sampleable(eager)
        if arm == "per":
            every = torch.arange(capacity)
            assert torch.equal(queued._sum_tree[every], eager._sum_tree[every])
        if queued._sampleable_count(rb.storage, 1):
            _check_batch(rb, rb.sample(64))


def test_queued_writes_survive_a_failed_write(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames([[3, 4]]))
    rb.extend(make_frames([[2]], first_id=2))
    with pytest.raises(ValueError, match="finite and >= 0"):
        rb.extend(make_frames([[3]], first_id=3, energy=lambda i: float("nan")))
    assert set(_traj(rb.sample(500)).tolist()) == {0, 1, 2}


def test_trajectory_index_records_queued_writes(make_frames, reward_fn):
    sampler = EnergyPrioritizedSampler(reward_fn)
    rb = _rb(sampler)
    assert sampler.trajectory_index is None
    rb.extend(make_frames([[3, 4]]))
    rb.extend(make_frames([[2]], first_id=2))
    assert sampler.trajectory_index.sampleable().numel() == 3


def test_oversized_extend_after_queued_writes(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn), capacity=12)
    rb.extend(make_frames([[3]], first_id=10).exclude(("collector", "traj_ids")))
    rb.extend(make_frames([[3, 5, 4, 6]]).exclude(("collector", "traj_ids")))  # 18 frames
    batch = rb.sample(2000)
    assert set(_traj(batch).tolist()) == {2, 3}
    _check_batch(rb, batch)


def test_oversized_extend_with_ids_raises(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn), capacity=10)
    rb.extend(make_frames([[4, 4]]))
    with pytest.raises(ValueError, match="overflowed the storage"):
        rb.extend(make_frames([[6, 6]], first_id=2))
    with pytest.raises(RuntimeError, match="no complete trajectory"):
        rb.sample(4)


def test_oversized_extend_with_done_flags(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn), capacity=12)
    frames = make_frames([[3, 5, 4, 6]]).exclude(("collector", "traj_ids"))  # 18 frames
    rb.extend(frames)
    # the last 12 frames land: 2 steps of trajectory 1 (dropped: its start is gone), then 2, 3
    batch = rb.sample(2000)
    assert set(_traj(batch).tolist()) == {2, 3}
    _check_batch(rb, batch)


def test_incomplete_trajectories(make_frames, reward_fn):
    frames = make_frames([[6], [4]])  # ids 0 (6 steps), 1 (4 steps), interleaved
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(frames[:6])  # 3 steps of each
    with pytest.raises(RuntimeError, match="no complete trajectory"):
        rb.sample(4)
    rb_open = _rb(EnergyPrioritizedSampler(reward_fn, include_incomplete=True))
    rb_open.extend(frames[:6])
    batch = rb_open.sample(2000)
    assert set(_traj(batch).tolist()) == {0, 1}
    relabeled = batch["her_relabeled"]
    assert (batch["desired_goal"][relabeled, 1] <= 3).all()  # goals within the written part
    rb.extend(frames[6:9])  # traj 1 ends
    assert set(_traj(rb.sample(500)).tolist()) == {1}


@pytest.mark.parametrize("buffer", [TensorDictReplayBuffer, ReplayBuffer])
@pytest.mark.parametrize("storage", [LazyTensorStorage, LazyMemmapStorage, IndexSelectStorage])
@pytest.mark.parametrize("arm", ["ebp", "per"])
def test_stock_buffers_and_storages(make_frames, reward_fn, buffer, storage, arm, tmp_path):
    make_storage = (
        storage if storage is not LazyMemmapStorage else lambda n: storage(n, scratch_dir=tmp_path)
    )
    if arm == "ebp":
        sampler = EnergyPrioritizedSampler(reward_fn)
    else:
        sampler = HindsightPERSampler(reward_fn, max_capacity=64)
    rb = _rb(sampler, 64, storage=make_storage, buffer=buffer, batch_size=32)
    frames = make_frames(EPISODES)
    for start in range(0, frames.numel(), 7):
        rb.extend(frames[start : start + 7])
    batch, info = rb.sample(return_info=True)
    assert batch.batch_size == (32,) and batch["her_relabeled"].dtype == torch.bool
    batch.set("index", info["index"])
    _check_batch(rb, batch)
    # storage stays raw
    stored = rb.storage[:]
    assert (stored["desired_goal"][:, 1:] == torch.tensor([-1.0, 7.0])).all()


class _GoalScaler:
    """A buffer transform that records what it sees and rewrites the goal."""

    def __init__(self):
        self.seen = []

    def __call__(self, td):
        self.seen.append((td["desired_goal"].clone(), td["her_relabeled"].clone()))
        td["desired_goal"] = td["desired_goal"] * 10
        return td


@pytest.mark.parametrize("buffer", [TensorDictReplayBuffer, ReplayBuffer])
def test_buffer_transform_sees_relabeled_goals(make_frames, reward_fn, buffer):
    transform = _GoalScaler()
    rb = _rb(EnergyPrioritizedSampler(reward_fn, her_ratio=1.0), buffer=buffer, transform=transform)
    rb.extend(make_frames(EPISODES))
    batch = rb.sample(256)
    ((goal, relabeled),) = transform.seen
    assert relabeled.all()
    assert (goal[:, 1] >= 1).all()  # relabeled goals (traj, t' >= 1), not the stored (traj, -1)
    # the transform's output is what the batch holds: nothing overwrote it after the transform
    assert torch.equal(batch["desired_goal"], goal * 10)


def test_prefetch_threads(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn), batch_size=64, prefetch=3)
    rb.extend(make_frames(EPISODES))
    for _ in range(10):
        batch = rb.sample()
        batch.set("index", batch["index"])
        _check_batch(rb, batch)


def test_empty_resets(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames(EPISODES))
    rb.empty()
    with pytest.raises(RuntimeError, match="empty replay buffer"):
        rb.sample(4)
    rb.extend(make_frames([[3]], first_id=50))
    assert set(_traj(rb.sample(100)).tolist()) == {50}


def test_pickle(make_frames, reward_fn):
    sampler = EnergyPrioritizedSampler(reward_fn)
    rb = _rb(sampler)
    rb.extend(make_frames(EPISODES))
    rb.sample(4)
    clone = pickle.loads(pickle.dumps(sampler))
    assert torch.equal(clone._index.record_slots, sampler._index.record_slots)
    assert clone._set_sample_names("untouched") == "untouched"


# ---- checkpoints -------------------------------------------------------------------------------
def _arms(reward_fn, capacity):
    return {
        "ebp": lambda: EnergyPrioritizedSampler(reward_fn, beta=0.4),
        "uniform": lambda: EnergyPrioritizedSampler(reward_fn, "random", prioritize=False),
        "per": lambda: HindsightPERSampler(reward_fn, "episode", max_capacity=capacity),
    }


@pytest.mark.parametrize("arm", ["ebp", "uniform", "per"])
@pytest.mark.parametrize("how", ["dumps", "state_dict"])
def test_round_trip(make_frames, reward_fn, arm, how, tmp_path):
    capacity = 40
    make = _arms(reward_fn, capacity)[arm]
    rb = _rb(make(), capacity, storage=LazyMemmapStorage, seed=7)
    frames = make_frames(EPISODES + [[9, 2, 5]], energy=lambda i: 1.0 + (i * 7) % 4)
    rb.extend(frames[:30])
    rb.extend(frames[30:55])  # wraps, leaves open trajectories
    if arm == "per":
        batch = rb.sample(16)
        rb.update_priority(
            batch["index"], torch.rand(16, generator=torch.Generator().manual_seed(1))
        )
    rb.sample(16)
    fresh = _rb(make(), capacity, storage=LazyMemmapStorage, seed=99)
    if how == "dumps":
        rb.dumps(tmp_path / "rb")
        fresh.loads(tmp_path / "rb")
    else:
        fresh.load_state_dict(rb.state_dict())
    for target in (rb, fresh):
        target.extend(frames[55:])  # the open trajectories complete on both
    a, b = rb.sample(64), fresh.sample(64)
    for key in ("index", "desired_goal", "her_relabeled", ("next", "reward")):
        assert torch.equal(a[key], b[key]), key
    if arm != "uniform":
        assert torch.equal(a["priority_weight"], b["priority_weight"])


# ---- HER + PER ---------------------------------------------------------------------------------
def test_per_priorities(make_frames, reward_fn):
    capacity = 30
    sampler = HindsightPERSampler(reward_fn, max_capacity=capacity, alpha=1.0, beta=0.4)
    rb = _rb(sampler, capacity)
    frames = make_frames([[5, 5, 5, 5, 5, 5, 5, 5]])  # 40 frames, ids 0..7
    rb.extend(frames[:12])  # 0, 1 complete, 2 open
    batch = rb.sample(4000)
    assert set(_traj(batch).tolist()) == {0, 1}
    # new transitions enter at the max priority: uniform over the 10 complete steps
    stat, critical = chi2(torch.bincount(batch["index"], minlength=10), torch.ones(10))
    assert stat < critical
    assert torch.allclose(batch["priority_weight"], torch.ones(4000))
    # the learner's priorities change the distribution; updates to open slots are ignored
    rb.update_priority(torch.tensor([3, 10, 11]), torch.tensor([9.0, 100.0, 100.0]))
    counts = torch.bincount(rb.sample(20_000)["index"], minlength=12)
    probs = torch.ones(12)
    probs[3], probs[10:] = 9.0, 0.0
    stat, critical = chi2(counts, probs)
    assert stat < critical and counts[10:].sum() == 0
    # traj 2 completes at the max priority seen (100 was rejected, so 9)
    rb.extend(frames[12:15])
    counts = torch.bincount(rb.sample(20_000)["index"], minlength=15)
    probs = torch.ones(15)
    probs[3], probs[10:15] = 9.0, 9.0
    stat, critical = chi2(counts, probs)
    assert stat < critical
    # wrapping over slots 0-9 removes trajectories 0 and 1 for good
    rb.extend(frames[15:40])
    for _ in range(5):
        _check_batch(rb, rb.sample(256))
    assert set(_traj(rb.sample(2000)).tolist()) == {2, 3, 4, 5, 6, 7}


def test_per_tensordict_priority_update(make_frames, reward_fn):
    rb = _rb(HindsightPERSampler(reward_fn, max_capacity=100), 100, batch_size=32)
    rb.extend(make_frames(EPISODES))
    batch = rb.sample()
    batch.set("td_error", torch.rand(32))
    rb.update_tensordict_priority(batch)
    assert "priority_weight" in rb.sample().keys()


def test_per_refuses_a_tree_smaller_than_its_storage(make_frames, reward_fn):
    """max_capacity 10 under a 100-slot storage: refused at the first write, naming the fix,
    instead of sum-tree writes past slot 9 (a crash or heap corruption in TorchRL's C++ tree)."""
    rb = _rb(HindsightPERSampler(reward_fn, max_capacity=10), 100)
    with pytest.raises(ValueError, match=r"max_capacity=10\).*100 slots.*max_capacity=100"):
        rb.extend(make_frames([[5, 5, 5]]))


@pytest.mark.parametrize("bad", [float("inf"), float("nan"), -1.0])
def test_per_refuses_priorities_that_are_not_finite_and_nonnegative(make_frames, reward_fn, bad):
    rb = _rb(HindsightPERSampler(reward_fn, max_capacity=100), 100, batch_size=32)
    rb.extend(make_frames([[5, 5, 5, 5]]))
    before = torch.bincount(rb.sample(4000)["index"], minlength=20)
    with pytest.raises(ValueError, match="1 of 3 priorities are inf, NaN or negative"):
        rb.update_priority(torch.tensor([0, 1, 2]), torch.tensor([2.0, bad, 3.0]))
    # nothing was applied: still uniform over the 20 steps, and sampling goes on
    after = torch.bincount(rb.sample(4000)["index"], minlength=20)
    assert (after > 0).all() and (before > 0).all()
    stat, critical = chi2(after, torch.ones(20))
    assert stat < critical


# ---- errors ------------------------------------------------------------------------------------
def test_errors(make_frames, reward_fn):
    with pytest.raises(ValueError, match="her_ratio"):
        EnergyPrioritizedSampler(reward_fn, her_ratio=1.2)
    with pytest.raises(ValueError, match="Unknown HER strategy"):
        HindsightPERSampler(reward_fn, "later", max_capacity=4)
    with pytest.raises(ValueError, match="alpha"):
        EnergyPrioritizedSampler(reward_fn, alpha=-1)
    with pytest.raises(TypeError, match="reward_fn"):
        EnergyPrioritizedSampler("fetch")
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    with pytest.raises(RuntimeError, match="empty replay buffer"):
        rb.sample(4)
    frames = make_frames(EPISODES)
    with pytest.raises(KeyError, match="TrajectoryEnergy"):
        rb.extend(frames.exclude(("next", "trajectory_energy")))
    with pytest.raises(RuntimeError, match="no complete trajectory"):
        rb.sample(4)  # the rows that failed are never sampled
    for bad in (-1.0, float("nan"), float("inf")):
        rb = _rb(EnergyPrioritizedSampler(reward_fn))
        with pytest.raises(ValueError, match="finite and >= 0"):
            rb.extend(make_frames([[3]], energy=lambda i, bad=bad: bad))
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(frames.exclude(("next", "achieved_goal")))
    with pytest.raises(KeyError, match="achieved_goal"):
        rb.sample(4)
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(frames.set("desired_goal", torch.zeros(frames.numel(), 2)))
    with pytest.raises(ValueError, match="goal shapes disagree"):
        rb.sample(4)


def test_storage_errors(make_frames, reward_fn):
    frames = make_frames(EPISODES)
    rb = ReplayBuffer(storage=ListStorage(100), sampler=EnergyPrioritizedSampler(reward_fn))
    with pytest.raises(TypeError, match="TensorStorage"):
        rb.extend(frames)
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    with pytest.raises(ValueError, match="flat storage"):
        rb.extend(frames[:12].reshape(3, 4))
    rb = _rb(EnergyPrioritizedSampler(reward_fn), storage=lambda n: LazyTensorStorage(n, ndim=2))
    with pytest.raises(ValueError, match="flat storage"):
        rb.extend(frames[:12].reshape(3, 4))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("arm", ["ebp", "per"])
@pytest.mark.parametrize("storage", [LazyTensorStorage, IndexSelectStorage])
def test_cuda_storage(make_frames, reward_fn, arm, storage):
    capacity = 64
    sampler = _arms(reward_fn, capacity)[arm]()
    rb = TensorDictReplayBuffer(storage=storage(capacity, device="cuda"), sampler=sampler)
    rb.set_rng(torch.Generator().manual_seed(0))
    frames = make_frames(EPISODES)
    for start in range(0, frames.numel(), 9):
        rb.extend(frames[start : start + 9])
    batch = rb.sample(128)
    assert batch.device.type == "cuda" and batch["index"].device.type == "cuda"
    _check_batch(rb, batch.cpu())


def test_per_weights_and_draws_follow_the_updated_priorities(make_frames, reward_fn):
    """Priorities |δ| = 3 for every step of trajectory 0 and 0.75 for trajectory 1, α = 0.5,
    β = 0.5: p = (|δ| + eps)^α gives p_0 / p_1 = 2, so P(trajectory 0) = 2/3 and the weights
    (p / p_min)^-β are 2^-0.5 = 0.7071 for its steps and 1 for the others."""
    eps = 1e-6
    sampler = HindsightPERSampler(reward_fn, max_capacity=20, alpha=0.5, beta=0.5, eps=eps)
    rb = _rb(sampler, 20)
    rb.extend(make_frames([[4, 4]]))  # ids 0 (slots 0-3) and 1 (slots 4-7)
    rb.update_priority(torch.arange(8), torch.tensor([3.0] * 4 + [0.75] * 4))
    batch = rb.sample(6000)
    traj = _traj(batch)
    share = (traj == 0).double().mean().item()
    assert abs(share - 2 / 3) < 5 * math.sqrt(2 / 9 / 6000), share
    ratio = ((3.0 + eps) / (0.75 + eps)) ** 0.5
    expected = torch.where(traj == 0, ratio**-0.5, 1.0).float()
    torch.testing.assert_close(batch["priority_weight"], expected)
    assert ratio**-0.5 == pytest.approx(2**-0.5, rel=1e-6)


def _sampleable_trajectories(rb) -> set[int]:
    """Trajectory ids (from the frames' provenance) of every slot of every sampleable record."""
    index = rb.sampler.trajectory_index
    slots = index.slots_of(index.sampleable())
    return set(rb.storage.get(slots)["achieved_goal"][:, 0].long().tolist())


def test_an_extend_that_laps_the_buffer_keeps_every_intact_trajectory(make_frames, reward_fn):
    """Capacity 12, done flags only, episodes of 7, 4 and 7 frames in one extend of 18: the
    last 12 frames land (the last step of episode 0, then 1 and 2 whole), so exactly {1, 2}
    can be sampled, each with its own length."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn, prioritize=False), capacity=12)
    rb.extend(make_frames([[7, 4, 7]]).exclude(("collector", "traj_ids")))
    assert _sampleable_trajectories(rb) == {1, 2}
    index = rb.sampler.trajectory_index
    assert sorted(index.length[index.sampleable()].tolist()) == [4, 7]
    assert set(_traj(rb.sample(500)).tolist()) == {1, 2}


def test_the_old_per_name_still_works_and_warns(make_frames, reward_fn):
    from torchrl_ebp import HERPrioritizedSampler

    with pytest.warns(DeprecationWarning, match="now HindsightPERSampler"):
        old = HERPrioritizedSampler(reward_fn, max_capacity=40)
    assert isinstance(old, HindsightPERSampler)
    rb = _rb(old, 40)
    rb.extend(make_frames([[5, 5]]))
    assert rb.sample(8)["priority_weight"].shape == (8,)


@pytest.mark.parametrize("arm", ["ebp", "uniform", "per"])
def test_trajectory_energies_are_the_stored_last_step_energies_of_the_intact_ones(
    make_frames, reward_fn, arm
):
    """Capacity 12; episodes of 5, 3 and 6 frames (ids 0-2, written as 8 + 6), then 2 frames
    of a 4-frame episode (id 3). Frames 12-13 lap onto slots 0-1, so episode 0 is broken and
    episode 3 is still open: only 1 and 2 count, each with the energy stored at its last step
    (t = 2 and 5), for every arm (the uniform one never reads energies on writes)."""
    rb = _rb(_arms(reward_fn, 12)[arm](), capacity=12)
    empty = rb.sampler.trajectory_energies(rb.storage)
    assert empty.shape == (0,) and empty.dtype == torch.float64
    first = make_frames([[5, 3, 6]])
    for frames in (first[:8], first[8:], make_frames([[4]], first_id=3)[:2]):
        traj, step = frames["achieved_goal"][:, 0], frames["step"].double()
        frames["next", "trajectory_energy"] = (0.5 * (10 * traj + step) + 0.125).unsqueeze(-1)
        rb.extend(frames)
    energies = rb.sampler.trajectory_energies(rb.storage)
    assert energies.dtype == torch.float64
    assert sorted(energies.tolist()) == [0.5 * 12 + 0.125, 0.5 * 25 + 0.125]


def test_trajectory_energies_without_the_energy_key_name_it_and_the_transform(
    make_frames, reward_fn
):
    """The uniform arm stores frames without energies; asking for them names the key and the
    transform that writes it."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn, prioritize=False))
    rb.extend(make_frames([[3, 4]]).exclude(("next", "trajectory_energy")))
    with pytest.raises(KeyError, match=r"'trajectory_energy'.*add torchrl_ebp.TrajectoryEnergy"):
        rb.sampler.trajectory_energies(rb.storage)


def test_a_bad_energy_is_reported_at_its_own_slot_after_zero_energies(make_frames, reward_fn):
    """Zero energies are valid (an object that never moved): in a write of a zero-energy
    episode (slots 0-2) and one with a NaN energy (slots 3-5), the error names slot 3."""
    frames = make_frames([[3, 3]], energy=lambda i: [0.0, float("nan")][i])
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    with pytest.raises(
        ValueError,
        match=r"got nan at storage slot 3\. Compute it with torchrl_ebp\.TrajectoryEnergy\.",
    ):
        rb.extend(frames)


def test_per_with_every_priority_zero_asks_for_eps(make_frames, reward_fn):
    rb = _rb(HindsightPERSampler(reward_fn, max_capacity=20, eps=0.0), 20, batch_size=8)
    rb.extend(make_frames([[5, 5]]))
    rb.update_priority(torch.arange(10), torch.zeros(10))
    with pytest.raises(
        RuntimeError,
        match="^HindsightPERSampler: every priority is zero; keep eps > 0 so that a zero TD error "
        "leaves a transition drawable.$",
    ):
        rb.sample()


def test_a_refused_write_takes_what_it_overwrote_out_of_the_per_tree(make_frames, reward_fn):
    """PER, capacity 12: episodes 0 (5 frames) and 1 (4) in slots 0-8, then a refused write of
    6 frames (id 2 reused after its done) in slots 9-11 and 0-2. It breaks episode 0: from then
    on PER draws only episode 1's 4 slots, never episode 0's remaining slots 3-4 nor the
    refused rows."""
    rb = _rb(HindsightPERSampler(reward_fn, max_capacity=12), 12, batch_size=64)
    rb.extend(make_frames([[5, 4]]))
    bad = make_frames([[3, 3]], first_id=2)
    bad["collector", "traj_ids"] = torch.full((6,), 2)
    with pytest.raises(ValueError, match=r"Trajectory ids \[2\]"):
        rb.extend(bad)
    drawn = torch.cat([rb.sample()["index"] for _ in range(50)])
    assert set(drawn.tolist()) == {5, 6, 7, 8}
