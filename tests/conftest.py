"""Shared fixtures: synthetic goal-env frames whose goals encode where they come from."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict


def goal_frames(episodes: list[list[int]], *, first_id: int = 0, energy=None) -> TensorDict:
    """Flat frames of ``len(episodes)`` envs stepping in lockstep, time-major (interleaved).

    ``episodes[e]`` lists the episode lengths of env ``e``; trajectory ids are handed out in
    order of episode start, as TorchRL collectors do. Every frame carries its provenance:
    ``achieved_goal`` = ``(traj, t, 0)``, ``("next", "achieved_goal")`` = ``(traj, t + 1, 0)``,
    ``desired_goal`` = ``(traj, -1, 7)``, ``"step"`` = ``t`` and ``"length"`` = ``T``. The
    energy of trajectory ``i`` is ``energy(i)`` (default ``1 + i % 5``) at every step.
    """
    energy = energy or (lambda i: 1.0 + i % 5)
    streams = []  # per env: list of (traj, t, T) in time order
    starts = []  # (tick, env, index in env) of every episode start
    for env, lengths in enumerate(episodes):
        tick = 0
        for k, T in enumerate(lengths):
            starts.append((tick, env, k))
            tick += T
        streams.append([])
    ids = {(env, k): first_id + i for i, (_, env, k) in enumerate(sorted(starts))}
    for env, lengths in enumerate(episodes):
        for k, T in enumerate(lengths):
            streams[env] += [(ids[env, k], t, T) for t in range(T)]
    rows = []
    for tick in range(max(len(s) for s in streams)):
        rows += [s[tick] for s in streams if tick < len(s)]
    traj, step, length = torch.tensor(rows, dtype=torch.long).reshape(-1, 3).unbind(-1)
    n = traj.numel()
    zero = torch.zeros(n)
    desired = torch.stack([traj.float(), -torch.ones(n), 7 + zero], -1)
    return TensorDict(
        {
            "achieved_goal": torch.stack([traj.float(), step.float(), zero], -1),
            "desired_goal": desired,
            "step": step,
            "length": length,
            ("collector", "traj_ids"): traj,
            ("next", "achieved_goal"): torch.stack([traj.float(), step.float() + 1, zero], -1),
            ("next", "desired_goal"): desired.clone(),
            ("next", "done"): (step == length - 1).unsqueeze(-1),
            ("next", "reward"): -torch.ones(n, 1),
            ("next", "trajectory_energy"): torch.tensor(
                [energy(int(i)) for i in traj], dtype=torch.float32
            ).unsqueeze(-1),
        },
        [n],
    )


def goal_reward(achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
    """Fetch's sparse reward, local to the tests."""
    return -(torch.linalg.norm(achieved_goal - desired_goal, dim=-1) > 0.05).float()


@pytest.fixture(scope="session")
def make_frames():
    return goal_frames


@pytest.fixture(scope="session")
def reward_fn():
    return goal_reward
