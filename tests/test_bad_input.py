"""Bad input gets a clear error naming what is wrong; nothing is silently wrong (issue 15).

The last test is a property test: random extends, samples and priority updates, with NaN/inf
injections, checked against a model of the ring buffer that is written here independently of
the samplers' bookkeeping.
"""

from __future__ import annotations

import math
import pickle
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ebp import (
    EnergyPrioritizedSampler,
    HindsightPERSampler,
    IndexSelectStorage,
    TrajectoryEnergy,
    transition_energy,
)

ROOT = Path(__file__).resolve().parents[1]


def _rb(sampler, capacity=100, storage=LazyTensorStorage, batch_size=16):
    rb = TensorDictReplayBuffer(storage=storage(capacity), sampler=sampler, batch_size=batch_size)
    rb.set_rng(torch.Generator().manual_seed(0))
    return rb


# ---- energy constants (item 4) ------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(mass=-1.0), "mass must be a finite mass > 0"),
        (dict(mass=float("nan")), "mass must be a finite mass > 0.*nan"),
        (dict(gravity=float("nan")), "gravity must be a finite value >= 0"),
        (dict(gravity=-9.81), "gravity must be a finite value >= 0"),
        (dict(inertia=(1.0, float("nan"), 1.0)), r"inertia\[1\] must be \(I_x, I_y, I_z\)"),
        (dict(inertia=(1.0, 2.0)), r"inertia must be \(I_x, I_y, I_z\).*\[1.0, 2.0\]"),
        (dict(weights=(1.0, -0.5, 1.0)), r"weights\[1\] must be \(potential, kinetic"),
        (dict(dt=True), "dt must be a finite time step > 0"),
        (dict(dt=0.0), "dt must be a finite time step > 0"),
        (dict(clip_max=float("inf")), "clip_max must be None or a finite value >= 0"),
    ],
)
def test_energy_constants_are_validated_naming_the_argument(kwargs, message):
    goals = torch.zeros(2, 4, 3)
    with pytest.raises(ValueError, match=message):
        transition_energy(goals, **kwargs)
    with pytest.raises(ValueError, match=message):  # the env transform, at construction
        TrajectoryEnergy(**kwargs)


def test_numpy_constants_and_integer_goals_give_the_hand_computed_energies():
    """dt, mass, g as NumPy scalars; integer positions (0,0,0) -> (1,0,2) -> (1,1,3).
    m = 2, g = 10, dt = 0.5: E(0) = 0, E(1) = m g 2 + m |(1,0,2)|^2 / (2 dt^2) = 40 + 20,
    E(2) = m g 3 + m |(0,1,1)|^2 / (2 dt^2) = 60 + 8, so e = (60, 8)."""
    goals = torch.tensor([[0, 0, 0], [1, 0, 2], [1, 1, 3]])
    energy = transition_energy(goals, dt=np.float32(0.5), mass=np.int64(2), gravity=np.float64(10))
    assert energy.dtype == torch.get_default_dtype()
    assert energy.tolist() == [60.0, 8.0]


# ---- reward_fn output (item 5) ------------------------------------------------------------


def _relabeled_rewards(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn, prioritize=False))
    rb.extend(make_frames([[5, 4]]))
    return rb.sample()


@pytest.mark.parametrize("as_type", ["numpy", "list"])
def test_reward_fn_may_return_an_array_or_a_list(make_frames, as_type):
    def reward_fn(achieved, desired):
        # -(traj id) - 0.25: a non-unit value the relabel has to carry through unchanged
        reward = -achieved[:, 0].numpy() - 0.25
        return reward if as_type == "numpy" else reward.tolist()

    batch = _relabeled_rewards(make_frames, reward_fn)
    expected = -batch["next", "achieved_goal"][:, 0] - 0.25
    assert torch.equal(batch["next", "reward"].squeeze(-1), expected)


def test_reward_fn_returning_nan_or_no_numbers_is_refused(make_frames):
    def nan_reward(achieved, desired):
        reward = -torch.ones(achieved.shape[0])
        reward[3] = math.nan
        return reward

    with pytest.raises(ValueError, match="reward_fn returned 1 non-finite rewards"):
        _relabeled_rewards(make_frames, nan_reward)
    with pytest.raises(TypeError, match="reward_fn must return a tensor of B=16 rewards.*str"):
        _relabeled_rewards(make_frames, lambda achieved, desired: "reward")


# ---- trajectory ids (item 6) --------------------------------------------------------------


def test_colliding_ids_of_interleaved_envs_are_refused_and_nothing_is_merged(
    make_frames, reward_fn
):
    rb = _rb(EnergyPrioritizedSampler(reward_fn, prioritize=False), capacity=100)
    frames = make_frames([[7], [7]])  # two envs in lockstep, ids 0 and 1
    frames["collector", "traj_ids"] = torch.zeros_like(frames["collector", "traj_ids"])
    with pytest.raises(ValueError, match=r"Trajectory ids \[0\].*two envs share these ids"):
        rb.extend(frames)
    rb.extend(make_frames([[3], [2]], first_id=10))  # a sound write afterwards
    index = rb.sampler.trajectory_index
    rows = index.sampleable()
    records = zip(index.key[rows].tolist(), index.length[rows].tolist(), strict=True)
    assert sorted(records) == [(10, 3), (11, 2)]


def test_an_id_reused_for_a_new_episode_in_one_write_is_refused(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn, prioritize=False))
    frames = make_frames([[4, 3]])
    frames["collector", "traj_ids"] = torch.full_like(frames["collector", "traj_ids"], 5)
    with pytest.raises(ValueError, match=r"Trajectory ids \[5\].*reused for a new episode"):
        rb.extend(frames)


# ---- draws of extreme energies (item 9), batch sizes (item 10) ------------------------------


def _two_trajectories(make_frames, energies, dtype=torch.float32):
    frames = make_frames([[4, 4]])  # ids 0 and 1, 4 steps each
    energy = torch.tensor(energies, dtype=dtype)[frames["collector", "traj_ids"]]
    frames["next", "trajectory_energy"] = energy.unsqueeze(-1)
    return frames


def test_huge_energies_and_a_huge_alpha_still_draw_by_energy(make_frames, reward_fn):
    # E = 1e308 and 5e307 (float64): P = 2/3 and 1/3; importance weights (P/P_min)^-1 = 1/2, 1
    rb = _rb(EnergyPrioritizedSampler(reward_fn, beta=1.0))
    rb.extend(_two_trajectories(make_frames, [1e308, 5e307], torch.float64))
    batch = rb.sample(6000)
    traj = batch["achieved_goal"][:, 0].long()
    share = (traj == 0).double().mean().item()
    assert abs(share - 2 / 3) < 5 * math.sqrt(2 / 9 / 6000), share
    assert torch.equal(batch["priority_weight"], torch.where(traj == 0, 0.5, 1.0))

    # alpha = 1000, E = 10 and 9: (9/10)^1000 ~ 1.7e-46, so every draw is trajectory 0
    rb = _rb(EnergyPrioritizedSampler(reward_fn, alpha=1000.0))
    rb.extend(_two_trajectories(make_frames, [10.0, 9.0]))
    assert set(rb.sample(2000)["achieved_goal"][:, 0].long().tolist()) == {0}


@pytest.mark.parametrize("batch_size", [0, -1, 2.5])
def test_a_bad_batch_size_names_batch_size(make_frames, reward_fn, batch_size):
    for sampler in (
        EnergyPrioritizedSampler(reward_fn),
        HindsightPERSampler(reward_fn, max_capacity=100),
    ):
        rb = _rb(sampler)
        rb.extend(make_frames([[4, 4]]))
        with pytest.raises(ValueError, match=re.escape(f"batch_size={batch_size!r}: expected")):
            rb.sample(batch_size)


# ---- the relabel hook guard (item 11) -----------------------------------------------------


class BufferWithoutTheHook(TensorDictReplayBuffer):
    """What a TorchRL change that stopped calling ``_set_sample_names`` would look like."""

    def _sample(self, batch_size):
        index, info = self._sampler.sample(self._storage, batch_size)
        info["index"] = index
        return self._storage.get(index), info


def test_a_buffer_that_never_calls_the_relabel_hook_fails_on_the_next_sample(
    make_frames, reward_fn
):
    rb = BufferWithoutTheHook(
        storage=LazyTensorStorage(100),
        sampler=EnergyPrioritizedSampler(reward_fn, her_ratio=1.0),
        batch_size=8,
    )
    rb.extend(make_frames([[5, 4]]))
    first = rb.sample()
    assert "her_relabeled" not in first.keys()  # what would leave unrelabeled
    with pytest.raises(RuntimeError, match="never relabeled.*_set_sample_names"):
        rb.sample()
    stock = _rb(EnergyPrioritizedSampler(reward_fn, her_ratio=1.0))  # the stock buffer: fine
    stock.extend(make_frames([[5, 4]]))
    for _ in range(3):
        assert stock.sample()["her_relabeled"].all()


# ---- the recipe's config (items 8, 10) ----------------------------------------------------


@pytest.fixture(scope="module")
def recipe_utils():
    sys.path.insert(0, str(ROOT / "recipes"))
    import utils

    return utils


def _compose(*overrides):
    sys.path.insert(0, str(ROOT / "recipes"))
    import utils

    return utils.compose_config(*overrides)


@pytest.mark.parametrize(
    "override, message",
    [
        ("epochs=0", "epochs=0: expected an int >= 1"),
        ("epochs=-1", "epochs=-1: expected an int >= 1"),
        ("cycles=0", "cycles=0: expected an int >= 1"),
        ("batches=0", "batches=0: expected an int >= 1"),
        ("eval_episodes=0", "eval_episodes=0: expected an int >= 1"),
        ("episodes_per_cycle=0", "episodes_per_cycle=0: expected an int >= 1"),
        ("buffer_size=0", "buffer_size=0: expected an int >= 1"),
        ("batch_size=0", "batch_size=0: expected an int >= 1"),
        ("buffer_size=99", r"buffer_size=99: smaller than one cycle's 100 frames"),
        ("her.ratio=1.5", r"her.ratio=1.5: expected a number in \[0, 1\]"),
        ("optim.polyak=-0.1", r"optim.polyak=-0.1: expected a number in \[0, 1\]"),
        ("optim.actor_lr=0", "optim.actor_lr=0: expected a finite number > 0"),
        ("seed=1.5", "seed=1.5: expected an int >= 0"),
        ("network.hidden=[256,0]", r"network.hidden=\[256, 0\]: expected a list of ints"),
        ("network.init=glorot", "network.init='glorot': expected one of xavier, default"),
        (
            "sampler=per sampler.beta_init=1.5",
            r"sampler.beta_init=1.5: expected a number in \[0, 1\]",
        ),
        ("sampler=per sampler.eps=0", "sampler.eps=0: expected a finite number > 0"),
        ("sampler=per sampler.alpha=-0.6", "sampler.alpha=-0.6: expected a finite number >= 0"),
        ("sampler=ebp sampler.eps=-1", "sampler.eps=-1: expected a finite number >= 0"),
        ("sampler=ebp sampler.rank_based=1", "sampler.rank_based=1: expected true or false"),
    ],
)
def test_the_recipe_config_is_checked_naming_the_key_and_range(recipe_utils, override, message):
    with pytest.raises(ValueError, match=message):
        recipe_utils.check_config(_compose("env=fetch_reach", *override.split()))


def test_the_default_config_and_every_preset_pass_the_check(recipe_utils):
    for env in ("fetch_reach", "fetch_push", "hand_block"):
        for sampler in ("ebp", "uniform", "per"):
            recipe_utils.check_config(_compose(f"env={env}", f"sampler={sampler}"))


# ---- property test: random writes, draws and priority updates ---------------------------


class RingModel:
    """Slot contents of a round-robin ring of ``capacity`` and which trajectories are whole.

    A trajectory is sampleable when all its steps are in the ring and none of them came with a
    refused write (the storage holds a refused write's rows, the sampler must never draw them
    nor take the rest of their trajectory for a whole one). A write larger than the ring keeps
    its last ``capacity`` rows: the trajectory of the first of them may have lost its start
    there (done flags cannot tell), so it is not sampleable; such a write refused also gives up
    every trajectory that was unfinished before it.
    """

    def __init__(self, capacity: int):
        self.capacity, self.cursor = capacity, 0
        self.slots: dict[int, tuple[int, int]] = {}  # slot -> (traj, t)
        self.length: dict[int, int] = {}
        self.poisoned: set[int] = set()
        self.unfinished: set[int] = set()

    def write(self, traj, step, length, refused: bool) -> None:
        oversized = len(traj) > self.capacity
        if oversized:
            self.poisoned.add(traj[-self.capacity])
            if refused:
                self.poisoned |= self.unfinished
        for k, (i, t, T) in enumerate(zip(traj, step, length, strict=True)):
            self.slots[(self.cursor + k) % self.capacity] = (i, t)
            self.length[i] = T
            if refused:
                self.poisoned.add(i)
            if t == T - 1:
                self.unfinished.discard(i)
            else:
                self.unfinished.add(i)
        self.cursor = (self.cursor + len(traj)) % self.capacity

    def sampleable(self) -> set[int]:
        present: dict[int, set[int]] = {}
        for i, t in self.slots.values():
            present.setdefault(i, set()).add(t)
        return {
            i for i, ts in present.items() if len(ts) == self.length[i] and i not in self.poisoned
        }


@st.composite
def scenarios(draw):
    keyed = draw(st.booleans())  # trajectory ids, or done flags only (one env's stream)
    envs = draw(st.integers(1, 3)) if keyed else 1
    episodes = [draw(st.lists(st.integers(1, 6), min_size=1, max_size=6)) for _ in range(envs)]
    capacity = draw(st.integers(8, 40))
    ops = draw(
        st.lists(
            st.tuples(
                st.sampled_from(["extend", "extend", "sample", "priority"]),
                st.integers(1, 48),  # extend: frames; sample: B
                st.sampled_from([None, None, math.nan, math.inf, -1.0]),  # injection
            ),
            min_size=1,
            max_size=25,
        )
    )
    return keyed, episodes, capacity, ops


def _check_batch(batch, model: RingModel, sampleable: set[int]) -> None:
    traj = batch["achieved_goal"][:, 0].long()
    assert set(traj.tolist()) <= sampleable
    t = batch["achieved_goal"][:, 1].long()
    T = torch.tensor([model.length[i] for i in traj.tolist()])
    assert ((t >= 0) & (t < T)).all()
    goal, relabeled = batch["desired_goal"], batch["her_relabeled"]
    later = (goal[:, 0] == traj) & (goal[:, 1] > t) & (goal[:, 1] <= T) & (goal[:, 2] == 0)
    original = (goal[:, 0] == traj) & (goal[:, 1] == -1) & (goal[:, 2] == 7)
    assert torch.where(relabeled, later, original).all()
    assert torch.equal(batch["next", "desired_goal"], goal)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scenario=scenarios(),
    kind=st.sampled_from(["ebp", "ebp", "uniform", "per"]),  # EBP: energy injections
    storage=st.sampled_from([LazyTensorStorage, IndexSelectStorage]),
)
def test_random_write_sample_update_sequences_keep_every_guarantee(
    make_frames, reward_fn, scenario, kind, storage
):
    keyed, episodes, capacity, ops = scenario
    frames = make_frames(episodes)
    if not keyed:
        frames = frames.exclude(("collector", "traj_ids"))
    if kind == "per":
        sampler = HindsightPERSampler(reward_fn, max_capacity=capacity, alpha=0.6, beta=0.4)
    else:
        sampler = EnergyPrioritizedSampler(reward_fn, prioritize=kind == "ebp")
    rb = _rb(sampler, capacity, storage, batch_size=None)
    model, position, last = RingModel(capacity), 0, None
    for op, size, injection in ops:
        if op == "extend" and position < frames.shape[0]:
            # with ids an extend larger than the buffer is refused by design: at most N there
            chunk = frames[position : position + (size if not keyed else min(size, capacity))]
            chunk = chunk.clone()
            position += chunk.shape[0]
            refused = injection is not None and kind == "ebp"  # only EBP reads the energy
            if refused:
                chunk["next", "trajectory_energy"][-1] = injection
                with pytest.raises(ValueError, match="must be finite and >= 0"):
                    rb.extend(chunk)
            else:
                rb.extend(chunk)
            traj = chunk["achieved_goal"][:, 0].long().tolist()  # the frames' provenance
            model.write(traj, chunk["step"].tolist(), chunk["length"].tolist(), refused)
        elif op == "sample":
            sampleable = model.sampleable()
            index = rb.sampler.trajectory_index
            if index is not None:  # every whole trajectory is sampleable, nothing else
                slots = index.slots_of(index.sampleable())
                stored = rb.storage.get(slots)["achieved_goal"][:, 0].long()
                assert set(stored.tolist()) == sampleable
                lengths = index.length[index.sampleable()].tolist()
                assert sorted(lengths) == sorted(model.length[i] for i in sampleable)
            if not sampleable:
                with pytest.raises(RuntimeError, match="empty replay buffer|no complete traj"):
                    rb.sample(size)
                continue
            last = rb.sample(size)
            _check_batch(last, model, sampleable)
        elif op == "priority" and kind == "per" and last is not None:
            priority = torch.rand(last.shape[0]) + 0.1
            if injection is None:
                rb.update_priority(last["index"], priority)
            else:
                priority[0] = injection
                with pytest.raises(ValueError, match="priorit"):
                    rb.update_priority(last["index"], priority)


# ---- refused and oversized writes ---------------------------------------------------------


def _make_arm(arm, reward_fn, capacity):
    if arm == "per":
        return HindsightPERSampler(reward_fn, max_capacity=capacity)
    return EnergyPrioritizedSampler(reward_fn)


def _sampleable_slots(sampler) -> set[int]:
    index = sampler.trajectory_index
    return set(index.slots_of(index.sampleable()).tolist())


@pytest.mark.parametrize("arm", ["ebp", "per"])
def test_a_refused_write_leaves_another_envs_open_trajectory_whole(make_frames, reward_fn, arm):
    """Env 0's episode 0 (5 steps) and env 1's episode 1 (2 steps), interleaved: the first 5
    frames leave episode 0 open in slots 0, 2, 4. A refused write of other ids (id 2 reused
    after its done, slots 5-8) must not give episode 0 up: its last 2 steps (slots 9, 10)
    complete it, and exactly episodes 0 and 1 can be sampled."""
    rb = _rb(_make_arm(arm, reward_fn, 20), capacity=20, batch_size=64)
    frames = make_frames([[5], [2]])
    rb.extend(frames[:5])
    bad = make_frames([[2, 2]], first_id=2)
    bad["collector", "traj_ids"] = torch.full((4,), 2)
    with pytest.raises(ValueError, match=r"Trajectory ids \[2\]"):
        rb.extend(bad)
    rb.extend(frames[5:])
    assert _sampleable_slots(rb.sampler) == {0, 1, 2, 3, 4, 9, 10}
    drawn = torch.cat([rb.sample()["index"] for _ in range(20)])
    assert set(drawn.tolist()) == {0, 1, 2, 3, 4, 9, 10}


@pytest.mark.parametrize("arm", ["ebp", "per"])
def test_an_oversized_keyed_write_names_the_lost_frames_and_its_trajectories_stay_out(
    make_frames, reward_fn, arm
):
    """Capacity 10, one env, episodes 0 (4 steps), 1 (10) and 2 (3). An extend of the first 12
    frames overwrote its own first 12 - 10 = 2 frames and is refused. Episode 1 began in it
    (slots 4-9, 0, 1): when its last 2 steps come (slots 2, 3), it must still not be
    sampleable; episode 2 (slots 4-6) is all that can be sampled."""
    rb = _rb(_make_arm(arm, reward_fn, 10), capacity=10, batch_size=64)
    frames = make_frames([[4, 10, 3]])
    message = (
        "An extend of 12 frames overflowed the storage (capacity 10): the writer overwrote its "
        "first 2 frames within the same write, and with trajectory ids (('collector', "
        "'traj_ids')) the sampler cannot tell which kept trajectories began there. Use a "
        "storage larger than one extend (e.g. than the collector's frames_per_batch) or extend "
        "in smaller chunks."
    )
    with pytest.raises(ValueError, match=re.escape(message)):
        rb.extend(frames[:12])
    rb.extend(frames[12:])
    assert _sampleable_slots(rb.sampler) == {4, 5, 6}
    batch = rb.sample()
    assert set(batch["achieved_goal"][:, 0].long().tolist()) == {2}


@pytest.mark.parametrize("arm", ["ebp", "per"])
def test_a_first_write_with_two_done_flags_per_step_names_the_done_key(make_frames, reward_fn, arm):
    """Done flags of shape [6, 2] (not one per step) in the first write: the error names the
    key and the shape, for PER too (whose trees are updated while the write is refused), and
    the 6 stored rows are never sampled."""
    rb = _rb(_make_arm(arm, reward_fn, 20), capacity=20)
    frames = make_frames([[3, 3]])
    done = frames["next", "done"]
    frames["next", "done"] = torch.cat([done, done], -1)
    with pytest.raises(
        ValueError,
        match=re.escape(
            "('next', 'done') must hold one value per step (shape [N] or [N, 1]); got "
            "per-step shape (2,)."
        ),
    ):
        rb.extend(frames)
    with pytest.raises(RuntimeError, match="holds 6 steps but no complete trajectory"):
        rb.sample(4)


def test_a_sampler_pickled_before_the_hook_guard_still_guards(make_frames, reward_fn):
    """A pickle from before ``_hook_seen`` existed: unpickled, the guard starts unarmed, so
    a buffer that never calls the relabel hook fails on its second sample, as a new one does."""
    rb = BufferWithoutTheHook(
        storage=LazyTensorStorage(100),
        sampler=EnergyPrioritizedSampler(reward_fn, her_ratio=1.0),
        batch_size=8,
    )
    rb.extend(make_frames([[5, 4]]))
    del rb.sampler._hook_seen  # what an older version pickled
    old = pickle.loads(pickle.dumps(rb))
    old.sample()
    with pytest.raises(RuntimeError, match="never relabeled.*_set_sample_names"):
        old.sample()
