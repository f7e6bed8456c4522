"""energy_td_correlation: plumbing against a by-hand computation, and pearson_r."""

import pytest
import torch
from conftest import goal_frames, goal_reward
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import DDPGLoss

from torchrl_ebp import EnergyPrioritizedSampler
from torchrl_ebp.analysis import energy_td_correlation, pearson_r


def test_pearson_r_matches_numpy_and_rejects_bad_shapes():
    torch.manual_seed(0)
    x, y = torch.randn(50), torch.randn(50)
    expected = torch.corrcoef(torch.stack([x, y]))[0, 1].double()
    torch.testing.assert_close(pearson_r(x, y), expected)
    torch.testing.assert_close(pearson_r(x, 3 * x + 1), torch.tensor(1.0, dtype=torch.float64))
    with pytest.raises(ValueError, match="pearson_r"):
        pearson_r(x, y[:10])


def ddpg_loss():
    actor = TensorDictModule(
        torch.nn.Sequential(MLP(in_features=6, out_features=2, num_cells=[16]), torch.nn.Tanh()),
        in_keys=["observation"],
        out_keys=["action"],
    )

    class Critic(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = MLP(in_features=8, out_features=1, num_cells=[16])

        def forward(self, observation, action):
            return self.net(torch.cat([observation, action], -1))

    critic = ValueOperator(Critic(), in_keys=["observation", "action"])
    loss = DDPGLoss(actor, critic)
    loss.make_value_estimator(gamma=0.98)
    return loss


def test_energy_td_correlation_matches_a_by_hand_computation():
    torch.manual_seed(0)
    frames = goal_frames([[7, 5, 9], [6, 8, 4]], energy=lambda i: 0.5 + i)  # distinct energies
    n = frames.numel()
    frames["observation"] = torch.cat([frames["achieved_goal"], frames["desired_goal"]], -1)
    frames["next", "observation"] = torch.cat(
        [frames["next", "achieved_goal"], frames["next", "desired_goal"]], -1
    )
    frames["action"] = torch.rand(n, 2) * 2 - 1
    frames["next", "terminated"] = torch.zeros(n, 1, dtype=torch.bool)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), sampler=EnergyPrioritizedSampler(goal_reward)
    )
    rb.extend(frames)
    loss = ddpg_loss()
    out = energy_td_correlation(rb, loss)
    assert out["trajectories"] == 6
    # by hand: trajectory by trajectory from the original frames
    energies, tds = [], []
    for traj in frames["collector", "traj_ids"].unique():
        rows = frames[frames["collector", "traj_ids"] == traj]
        energies.append(rows["next", "trajectory_energy"][-1].item())
        tds.append(loss.loss_value(rows.clone())[1]["td_error"].sqrt().mean().item())
    by_hand = dict(zip(energies, tds, strict=True))
    assert sorted(out["energy"].tolist()) == sorted(energies)
    for e, td in zip(out["energy"].tolist(), out["abs_td_error"].tolist(), strict=True):
        assert td == pytest.approx(by_hand[e], rel=1e-5)
    expected = torch.tensor(energies, dtype=torch.float64)
    r = pearson_r(expected, torch.tensor(tds, dtype=torch.float64)).item()
    assert out["pearson_r"] == pytest.approx(r, rel=1e-5)


def test_energy_td_correlation_needs_a_hindsight_sampler_with_trajectories():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    with pytest.raises(ValueError, match="hindsight sampler"):
        energy_td_correlation(rb, ddpg_loss())


def test_energy_td_correlation_takes_a_scoring_function_and_leaves_the_rng_alone():
    """Any ``|δ|`` function scores (TD3's and SAC's losses draw noise while scoring): the
    result is that function's per-trajectory mean, and the caller's RNG stream is untouched."""
    frames = goal_frames([[7, 5, 9], [6, 8, 4]], energy=lambda i: 0.5 + i)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), sampler=EnergyPrioritizedSampler(goal_reward)
    )
    rb.extend(frames)

    def noisy_score(td):  # |δ| = 3 × the frame's step in its trajectory; draws noise it ignores
        return 3.0 * td["step"].float() + 0 * torch.rand(td.numel())

    torch.manual_seed(5)
    expected_next = torch.rand(3)
    torch.manual_seed(5)
    out = energy_td_correlation(rb, noisy_score, generator=torch.Generator().manual_seed(0))
    assert torch.equal(torch.rand(3), expected_next)  # scoring drew from a forked RNG
    energy = frames["next", "trajectory_energy"].reshape(-1).tolist()
    lengths = dict(zip(energy, frames["length"].tolist(), strict=True))  # energy -> T
    assert sorted(lengths.values()) == [4, 5, 6, 7, 8, 9]
    for e, td in zip(out["energy"].tolist(), out["abs_td_error"].tolist(), strict=True):
        assert td == pytest.approx(3.0 * (lengths[e] - 1) / 2)  # mean of 3·{0, …, n-1}
    with pytest.raises(TypeError, match="td_error must be a DDPGLoss or a function"):
        energy_td_correlation(rb, torch.nn.Linear(2, 2))
