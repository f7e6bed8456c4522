"""HER relabel (SPEC §3): the pure functions, then their effect through a sampler."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import LazyStackedTensorDict, TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ebp import EnergyPrioritizedSampler, HindsightPERSampler, her, rewards


def _draws(n, seed=0):
    return her.uniforms((n,), torch.Generator().manual_seed(seed))


def test_rewards_are_reexported():
    assert her.fetch_reward is rewards.fetch_reward
    assert her.hand_reward is rewards.hand_reward


def test_uniforms_and_uniform_int():
    u = her.uniforms((3, 5), torch.Generator().manual_seed(1))
    assert u.shape == (3, 5) and u.dtype == torch.float64 and ((u >= 0) & (u < 1)).all()
    # the largest float64 below 1 still maps below `high`
    top = torch.full((4,), 1 - 2**-53, dtype=torch.float64)
    high = torch.tensor([1, 3, 50, 2**40])
    assert (her.uniform_int(high, top) == high - 1).all()
    assert (her.uniform_int(high, torch.zeros(4, dtype=torch.float64)) == 0).all()


@pytest.mark.parametrize(
    "strategy, support",
    [
        ("future", lambda t, T: range(t, T)),
        ("final", lambda t, T: [T - 1]),
        ("episode", lambda t, T: range(T)),
    ],
)
def test_goal_steps_support(strategy, support):
    T, n = 6, 60_000
    step = torch.arange(n) % T
    length = torch.full((n,), T)
    u = her.goal_steps(step, length, strategy, _draws(n))
    for t in range(T):
        drawn = u[step == t]
        values, counts = drawn.unique(return_counts=True)
        assert values.tolist() == list(support(t, T))
        # uniform over the support: each count within 5 sigma of n_t / |support|
        mean = drawn.numel() / len(values)
        assert (counts - mean).abs().max() < 5 * math.sqrt(mean)


def test_goal_steps_rejects_other_strategies():
    for strategy in ("random", "nope"):
        with pytest.raises(ValueError, match="strategy"):
            her.goal_steps(
                torch.zeros(1, dtype=torch.long),
                torch.ones(1, dtype=torch.long),
                strategy,
                _draws(1),
            )


def test_checks():
    assert her.check_strategy("final") == "final"
    assert her.check_her_ratio(1) == 1.0
    with pytest.raises(ValueError, match="Unknown HER strategy"):
        her.check_strategy("futur")
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="her_ratio"):
            her.check_her_ratio(bad)


def _batch(B=4):
    ag_next = torch.arange(B * 3, dtype=torch.float32).reshape(B, 3)
    return TensorDict(
        {
            "desired_goal": torch.full((B, 3), 9.0),
            ("next", "desired_goal"): torch.full((B, 3), 8.0),
            ("next", "achieved_goal"): ag_next,
            ("next", "reward"): torch.full((B, 1), 5.0),
        },
        [B],
    )


def test_relabel_writes_goals_and_rewards(reward_fn):
    batch = _batch()
    goal = batch["next", "achieved_goal"].clone()
    goal[1] += 1.0  # row 1 gets a goal it does not reach
    mask = torch.tensor([True, True, False, False])
    out = her.relabel(batch, goal, mask, reward_fn)
    assert out is batch
    assert torch.equal(out["desired_goal"][:2], goal[:2])
    assert torch.equal(out[("next", "desired_goal")][:2], goal[:2])
    assert (out["desired_goal"][2:] == 9).all() and (out["next", "desired_goal"][2:] == 8).all()
    # every reward is recomputed from ("next", "achieved_goal") and ("next", "desired_goal")
    assert out["next", "reward"].shape == (4, 1)
    assert out["next", "reward"].squeeze(-1).tolist() == [0.0, -1.0, -1.0, -1.0]
    assert torch.equal(out["her_relabeled"], mask)


def test_relabel_on_locked_batch_and_missing_reward(reward_fn):
    batch = _batch().exclude(("next", "reward")).lock_()
    her.relabel(batch, batch["next", "achieved_goal"], torch.ones(4, dtype=torch.bool), reward_fn)
    assert batch.is_locked
    assert batch["next", "reward"].shape == (4, 1) and (batch["next", "reward"] == 0).all()


def test_relabel_errors(reward_fn):
    mask = torch.ones(4, dtype=torch.bool)
    with pytest.raises(KeyError, match="desired_goal"):
        her.relabel(_batch().exclude("desired_goal"), torch.zeros(4, 3), mask, reward_fn)
    with pytest.raises(KeyError, match="achieved_goal"):
        her.relabel(_batch().exclude(("next", "achieved_goal")), torch.zeros(4, 3), mask, reward_fn)
    with pytest.raises(ValueError, match="goal shapes disagree"):
        her.relabel(_batch(), torch.zeros(4, 2), mask, reward_fn)
    with pytest.raises(ValueError, match="one reward per sample"):
        her.relabel(_batch(), torch.zeros(4, 3), mask, lambda ag, g: ag)


# ---- through a sampler ------------------------------------------------------------------------
def _buffer(make_frames, sampler, episodes, capacity=1000):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=sampler)
    rb.set_rng(torch.Generator().manual_seed(0))
    rb.extend(make_frames(episodes))
    return rb


def _samplers(reward_fn, strategy, her_ratio=0.8):
    return [
        EnergyPrioritizedSampler(reward_fn, strategy, her_ratio),
        EnergyPrioritizedSampler(reward_fn, strategy, her_ratio, prioritize=False),
        HindsightPERSampler(reward_fn, strategy, her_ratio, max_capacity=1000),
    ]


@pytest.mark.parametrize("arm", range(3))
@pytest.mark.parametrize("strategy", ["future", "final", "episode", "random"])
def test_goal_provenance(make_frames, reward_fn, strategy, arm):
    episodes = [[5, 3, 7], [4, 6], [2, 8, 1]]
    sampler = _samplers(reward_fn, strategy)[arm]
    batch = _buffer(make_frames, sampler, episodes).sample(20_000)
    traj, t = batch["achieved_goal"][:, 0].long(), batch["achieved_goal"][:, 1].long()
    T = batch["length"]
    relabeled = batch["her_relabeled"]
    goal = batch["desired_goal"]
    assert torch.equal(goal, batch["next", "desired_goal"])
    # non-relabeled rows keep their stored goal (traj, -1, 7)
    assert (goal[~relabeled, 0].long() == traj[~relabeled]).all()
    assert (goal[~relabeled, 1:] == torch.tensor([-1.0, 7.0])).all()
    g_traj, g_t = goal[relabeled, 0].long(), goal[relabeled, 1].long()
    t, T, traj = t[relabeled], T[relabeled], traj[relabeled]
    if strategy == "random":
        lengths = {
            int(i): int(n)
            for i, n in zip(batch["achieved_goal"][:, 0].long(), batch["length"], strict=True)
        }
        assert all(
            1 <= gt <= lengths[gi] for gi, gt in zip(g_traj.tolist(), g_t.tolist(), strict=True)
        )
        assert (g_traj != traj).float().mean() > 0.5  # 8 trajectories: mostly another one
        assert set(g_traj.tolist()) == set(lengths)
        return
    assert (g_traj == traj).all()
    low = {"future": t + 1, "final": T, "episode": torch.ones_like(t)}[strategy]
    assert ((g_t >= low) & (g_t <= T)).all()
    if strategy != "final":  # every goal step of the support is reached
        for ti, Ti in {(int(a), int(b)) for a, b in zip(t, T, strict=True)}:
            rows = (t == ti) & (T == Ti)
            expected = set(range(ti + 1 if strategy == "future" else 1, Ti + 1))
            assert set(g_t[rows].tolist()) == expected


@pytest.mark.parametrize("her_ratio", [0.0, 0.3, 0.8, 1.0])
def test_relabeled_fraction_and_rewards(make_frames, reward_fn, her_ratio):
    sampler = EnergyPrioritizedSampler(reward_fn, "future", her_ratio)
    n = 40_000
    batch = _buffer(make_frames, sampler, [[5, 3, 7], [4, 6]]).sample(n)
    fraction = batch["her_relabeled"].float().mean().item()
    assert abs(fraction - her_ratio) <= 5 * math.sqrt(her_ratio * (1 - her_ratio) / n) + 1e-12
    expected = reward_fn(batch["next", "achieved_goal"], batch["next", "desired_goal"])
    assert torch.equal(batch["next", "reward"], expected.unsqueeze(-1))
    # a future goal of the last step is its own next achieved goal: reward 0
    last = batch["her_relabeled"] & (batch["step"] == batch["length"] - 1)
    assert (batch["next", "reward"][last] == 0).all()
    assert (batch["next", "reward"][~batch["her_relabeled"]] == -1).all()


def test_rewards_are_scored_against_the_next_desired_goal():
    """Rows kept (no relabel) score ("next", "achieved_goal") against ("next", "desired_goal"),
    not against "desired_goal": here the next goal is reached and the current one is not, and
    the library's own fetch_reward scores them."""
    ag_next = torch.tensor([[1.0, 2.0, 3.0], [0.5, 0.5, 0.5]])
    batch = TensorDict(
        {
            "desired_goal": ag_next + 1.0,  # 1.7 m away
            ("next", "desired_goal"): ag_next + 0.01,  # 1.7 cm away: reached
            ("next", "achieved_goal"): ag_next,
            ("next", "reward"): torch.full((2, 1), 5.0),
        },
        [2],
    )
    out = her.relabel(batch, torch.zeros(2, 3), torch.zeros(2, dtype=torch.bool), her.fetch_reward)
    assert out["next", "reward"].squeeze(-1).tolist() == [0.0, 0.0]


def test_uniforms_draw_from_the_given_generator():
    """The same seed gives the same draws as torch.rand on that generator, whatever the global
    RNG does in between; without a generator they come from the global RNG."""
    torch.manual_seed(123)
    expected = torch.rand((2, 5), generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    got = her.uniforms((2, 5), torch.Generator().manual_seed(7))
    assert torch.equal(got, expected) and got.device.type == "cpu"
    torch.manual_seed(9)
    first = her.uniforms((3,))
    torch.manual_seed(9)
    assert torch.equal(first, torch.rand(3, dtype=torch.float64))


def test_relabel_keeps_the_stored_dtypes_and_shapes():
    """float64 candidate goals into a float32 batch stay float32; a stored float64 reward of
    shape [B] keeps that shape and dtype; a batch without ("next", "desired_goal") gets the new
    goal there too."""
    batch = _batch()
    batch["next", "reward"] = torch.full((4,), 5.0, dtype=torch.float64)
    goal = batch["next", "achieved_goal"].double() + 0.25
    mask = torch.tensor([True, False, True, False])
    out = her.relabel(batch, goal, mask, her.fetch_reward)
    assert out["desired_goal"].dtype == torch.float32
    assert torch.equal(out["desired_goal"][mask], goal[mask].float())
    assert out["next", "reward"].shape == (4,) and out["next", "reward"].dtype == torch.float64
    assert out["next", "reward"].tolist() == [-1.0, -1.0, -1.0, -1.0]  # 0.43 m and 16 m away
    no_next = _batch().exclude(("next", "desired_goal"))
    out = her.relabel(no_next, goal, mask, her.fetch_reward)
    assert torch.equal(out["next", "desired_goal"], out["desired_goal"])


def test_relabel_of_a_lazily_stacked_batch_equals_the_plain_one():
    """A batch that is not a plain TensorDict takes the checked set() path: same result."""
    plain = _batch()
    lazy = LazyStackedTensorDict(*_batch().unbind(0), stack_dim=0)
    assert type(lazy) is not TensorDict
    goal = plain["next", "achieved_goal"].clone()
    mask = torch.tensor([True, False, False, True])
    a = her.relabel(plain, goal, mask, her.fetch_reward)
    b = her.relabel(lazy, goal, mask, her.fetch_reward)
    for key in ("desired_goal", ("next", "desired_goal"), ("next", "reward"), "her_relabeled"):
        assert torch.equal(a[key], b[key]), key


def test_a_reward_fn_returning_no_numbers_is_named_by_type(reward_fn):
    with pytest.raises(TypeError, match=r"got str: "):
        her.relabel(_batch(), torch.zeros(4, 3), torch.ones(4, dtype=torch.bool), lambda a, g: "r")
