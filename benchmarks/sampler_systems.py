"""The workload and the systems of ``sampler_throughput.py``: Fetch-shaped episodes, and every
replay buffer measured (this project's samplers, TorchRL's samplers and ``HERReplayBuffer``,
SB3's ``HerReplayBuffer``, the gather floor), each built full and ready to sample.

Workload: Fetch shapes (observation 25, goals 3, action 4, T = 50), flat frames of consecutive
episodes with ``("collector", "traj_ids")``, done at every 50th step, and the energy keys that
``TrajectoryEnergy`` writes (a quarter of the episodes never move the object: zero energy).
The systems are listed in ``docs/benchmarks.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import (
    HERReplayBuffer,
    LazyTensorStorage,
    PrioritizedSliceSampler,
    RandomSampler,
    SliceSampler,
    TensorDictReplayBuffer,
)

from torchrl_ebp.rewards import fetch_reward

T = 50
OBS_DIM, GOAL_DIM, ACTION_DIM = 25, 3, 4
HER_RATIO = 0.8  # k = 4 future goals per real one
ZERO_ENERGY_FRACTION = 0.25
INSERT_EPISODES = 20  # episodes per timed insert repeat
EPISODE_POOL = 32  # distinct episodes reused (with fresh traj ids) for the timed writes

LABELS = {
    "ebp_her": "EBP+HER (torchrl_ebp)",
    "uniform_her": "uniform HER (torchrl_ebp)",
    "ebp_her_stock": "EBP+HER, stock LazyTensorStorage",
    "tdrb_random": "TDRB+RandomSampler (no HER)",
    "tdrb_index_select": "TDRB+RandomSampler, IndexSelectStorage",
    "slice": "SliceSampler (no HER)",
    "prioritized_slice": "PrioritizedSliceSampler (no HER)",
    "torchrl_her": "TorchRL HERReplayBuffer",
    "sb3_her": "SB3 HerReplayBuffer",
    "gather_floor": "gather floor (8 fields)",
}
PROJECT_SYSTEMS = ("ebp_her", "uniform_her")


class SystemUnavailable(Exception):
    """A system that cannot be built in this environment; it is skipped with this reason."""


# --------------------------------------------------------------------------------------------
# Workload
# --------------------------------------------------------------------------------------------


def make_frames(n_episodes: int, first_traj: int, generator: torch.Generator) -> TensorDict:
    """Flat collector frames of ``n_episodes`` consecutive Fetch-shaped episodes.

    Returns a TensorDict of batch ``[n_episodes * T]`` with observation [25], achieved_goal,
    desired_goal [3], action [4], ("collector", "traj_ids") [], and under "next": observation,
    achieved_goal, desired_goal, reward [1], done / terminated / truncated [1] (bool),
    transition_energy / trajectory_energy [1]. ``("next", "achieved_goal")`` of step t is the
    ``achieved_goal`` of step t + 1; the trajectory energy is the running sum of the transition
    energies, so at the done step it is the episode's E_traj.
    """
    n = n_episodes * T
    rand = lambda *shape: torch.rand(*shape, generator=generator)  # noqa: E731
    moved = rand(n_episodes, 1) >= ZERO_ENERGY_FRACTION
    transition_energy = 0.5 * rand(n_episodes, T) * (rand(n_episodes, T) < 0.3) * moved
    steps = 0.02 * (rand(n_episodes, T, GOAL_DIM) - 0.5) * (transition_energy > 0).unsqueeze(-1)
    start = torch.tensor([1.3, 0.75, 0.42]) + 0.1 * (rand(n_episodes, 1, GOAL_DIM) - 0.5)
    goals = torch.cat((start, start + steps.cumsum(1)), dim=1)  # [n_episodes, T + 1, 3]
    desired = (start + 0.15 * (rand(n_episodes, 1, GOAL_DIM) - 0.5)).expand(-1, T, -1)
    observations = torch.randn(n_episodes, T + 1, OBS_DIM, generator=generator)
    done = torch.zeros(n_episodes, T, 1, dtype=torch.bool)
    done[:, -1] = True
    next_achieved = goals[:, 1:].reshape(n, GOAL_DIM)
    desired = desired.reshape(n, GOAL_DIM)
    return TensorDict(
        {
            "observation": observations[:, :-1].reshape(n, OBS_DIM),
            "achieved_goal": goals[:, :-1].reshape(n, GOAL_DIM),
            "desired_goal": desired,
            "action": 2 * rand(n, ACTION_DIM) - 1,
            ("collector", "traj_ids"): torch.arange(
                first_traj, first_traj + n_episodes
            ).repeat_interleave(T),
            "next": {
                "observation": observations[:, 1:].reshape(n, OBS_DIM),
                "achieved_goal": next_achieved,
                "desired_goal": desired.clone(),
                "reward": fetch_reward(next_achieved, desired).unsqueeze(-1),
                "done": done.reshape(n, 1),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": done.reshape(n, 1).clone(),
                "transition_energy": transition_energy.reshape(n, 1),
                "trajectory_energy": transition_energy.cumsum(1).reshape(n, 1),
            },
        },
        batch_size=[n],
    )


@dataclass
class Episode:
    """One episode to write: its frames ``td`` [T] and the same data as SB3 ``add()`` arrays."""

    td: TensorDict
    sb3_steps: list[tuple]


def _sb3_steps(td: TensorDict) -> list[tuple]:
    """Per-step ``(obs, next_obs, action, reward, done, infos)`` arguments of SB3's ``add()``."""
    td = td.cpu()
    obs = {key: td[key].numpy() for key in ("observation", "achieved_goal", "desired_goal")}
    next_obs = {key: td["next", key].numpy() for key in obs}
    action, reward = td["action"].numpy(), td["next", "reward"][:, 0].numpy()
    done, truncated = td["next", "done"][:, 0].numpy(), td["next", "truncated"][:, 0].tolist()
    return [
        (
            {k: v[t : t + 1] for k, v in obs.items()},
            {k: v[t : t + 1] for k, v in next_obs.items()},
            action[t : t + 1],
            reward[t : t + 1],
            done[t : t + 1],
            [{"TimeLimit.truncated": truncated[t]}],
        )
        for t in range(len(td))
    ]


class EpisodeSource:
    """Hands out episodes to write, each with a fresh trajectory id (as a collector would).

    The pool is reused, so at most ``EPISODE_POOL`` episodes may be held before writing them.
    """

    def __init__(self, first_traj: int, generator: torch.Generator, device: torch.device):
        frames = make_frames(EPISODE_POOL, first_traj, generator)
        self._pool = [
            Episode(frames[i * T : (i + 1) * T].to(device), _sb3_steps(frames[i * T : (i + 1) * T]))
            for i in range(EPISODE_POOL)
        ]
        self._next_traj = first_traj
        self._count = 0

    def __call__(self) -> Episode:
        episode = self._pool[self._count % EPISODE_POOL]
        episode.td["collector", "traj_ids"].fill_(self._next_traj)
        self._next_traj += 1
        self._count += 1
        return episode


# --------------------------------------------------------------------------------------------
# Systems
# --------------------------------------------------------------------------------------------


@dataclass
class System:
    """A filled buffer: ``sample(batch_size)`` and ``write(episode)`` as its users call them."""

    sample: Callable[[int], object]
    write: Callable[[Episode], object] | None  # None: not a buffer (the gather floor)
    storage_bytes: int
    config: str
    crashes_after_write: bool = False  # known failure, measured and reported instead of raised


def _td_nbytes(td: TensorDict) -> int:
    return sum(t.nbytes for t in td.values(include_nested=True, leaves_only=True))


def _tdrb(
    sampler,
    data: TensorDict,
    config: str,
    rb_cls=TensorDictReplayBuffer,
    storage=LazyTensorStorage,
    **kwargs,
) -> System:
    rb = rb_cls(storage=storage(len(data), device=data.device), sampler=sampler, **kwargs)
    rb.extend(data)
    return System(
        sample=lambda b: rb.sample(b),
        write=lambda ep: rb.extend(ep.td),
        storage_bytes=_td_nbytes(rb.storage._storage),
        config=config,
    )


def _project_sampler(**kwargs):
    try:
        from torchrl_ebp.sampler import EnergyPrioritizedSampler
    except ImportError as err:
        raise SystemUnavailable(f"torchrl_ebp.sampler is not available yet ({err})") from err
    return EnergyPrioritizedSampler(
        reward_fn=fetch_reward, strategy="future", her_ratio=HER_RATIO, **kwargs
    )


def _index_select_storage():
    try:
        from torchrl_ebp.storage import IndexSelectStorage
    except ImportError as err:
        raise SystemUnavailable(f"torchrl_ebp.storage is not available ({err})") from err
    return IndexSelectStorage


def build_ebp_her(data: TensorDict) -> System:
    config = (
        "EnergyPrioritizedSampler(reward_fn=fetch_reward, strategy='future', "
        "her_ratio=0.8), IndexSelectStorage"
    )
    return _tdrb(_project_sampler(), data, config, storage=_index_select_storage())


def build_uniform_her(data: TensorDict) -> System:
    config = (
        "EnergyPrioritizedSampler(prioritize=False, reward_fn=fetch_reward, "
        "strategy='future', her_ratio=0.8), IndexSelectStorage"
    )
    return _tdrb(_project_sampler(prioritize=False), data, config, storage=_index_select_storage())


def build_ebp_her_stock(data: TensorDict) -> System:
    config = (
        "EnergyPrioritizedSampler(reward_fn=fetch_reward, strategy='future', "
        "her_ratio=0.8), LazyTensorStorage"
    )
    return _tdrb(_project_sampler(), data, config)


def build_tdrb_random(data: TensorDict) -> System:
    return _tdrb(
        RandomSampler(), data, "TensorDictReplayBuffer(LazyTensorStorage, RandomSampler())"
    )


def build_tdrb_index_select(data: TensorDict) -> System:
    return _tdrb(
        RandomSampler(),
        data,
        "TensorDictReplayBuffer(IndexSelectStorage, RandomSampler())",
        storage=_index_select_storage(),
    )


def build_slice(data: TensorDict) -> System:
    sampler = SliceSampler(slice_len=1, end_key=("next", "done"), cache_values=True)
    return _tdrb(
        sampler, data, "SliceSampler(slice_len=1, end_key=('next','done'), cache_values=True)"
    )


def build_prioritized_slice(data: TensorDict) -> System:
    sampler = PrioritizedSliceSampler(
        len(data), alpha=0.6, beta=0.4, slice_len=1, end_key=("next", "done"), cache_values=True
    )
    return _tdrb(
        sampler,
        data,
        "PrioritizedSliceSampler(N, alpha=0.6, beta=0.4, slice_len=1, "
        "end_key=('next','done'), cache_values=True)",
    )


def _torchrl_her_reward(td: TensorDict) -> torch.Tensor:
    return fetch_reward(td["next", "achieved_goal"], td["desired_goal"]).unsqueeze(-1)


def build_torchrl_her(data: TensorDict) -> System:
    system = _tdrb(
        RandomSampler(),
        data,
        "HERReplayBuffer(fetch_reward, strategy='future', her_ratio=0.8, LazyTensorStorage)",
        rb_cls=HERReplayBuffer,
        reward_fn=_torchrl_her_reward,
        her_ratio=HER_RATIO,
        strategy="future",
    )
    system.crashes_after_write = True
    return system


def _sb3_buffer(buffer_size: int, device: torch.device):
    """An empty SB3 HerReplayBuffer with float32 Fetch-shaped spaces and a FetchPush-v4 env."""
    try:
        from stable_baselines3 import HerReplayBuffer
        from stable_baselines3.common.vec_env import DummyVecEnv
    except ImportError as err:
        raise SystemUnavailable(
            f"stable-baselines3 is not installed (the [bench] extra): {err}"
        ) from err
    import gymnasium as gym
    import gymnasium_robotics
    from gymnasium import spaces

    gym.register_envs(gymnasium_robotics)
    box = lambda dim: spaces.Box(-np.inf, np.inf, (dim,), np.float32)  # noqa: E731
    observation_space = spaces.Dict(
        {"observation": box(OBS_DIM), "achieved_goal": box(GOAL_DIM), "desired_goal": box(GOAL_DIM)}
    )
    action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
    env = DummyVecEnv([lambda: gym.make("FetchPush-v4")])  # its compute_reward relabels
    return HerReplayBuffer(
        buffer_size,
        observation_space,
        action_space,
        env=env,
        device=device,
        n_sampled_goal=4,
        goal_selection_strategy="future",
    )


def _sb3_fill(buffer, data: TensorDict) -> None:
    """Writes ``data`` (whole episodes, exactly ``buffer_size`` frames) straight into the arrays
    that ``add()`` maintains, leaving the buffer as a step-by-step ``add()`` of it would."""
    n = len(data)
    assert n == buffer.buffer_size and n % T == 0
    data = data.cpu()
    for key in buffer.observations:
        buffer.observations[key][:, 0] = data[key].numpy()
        buffer.next_observations[key][:, 0] = data["next", key].numpy()
    buffer.actions[:, 0] = data["action"].numpy()
    buffer.rewards[:, 0] = data["next", "reward"][:, 0].numpy()
    buffer.dones[:, 0] = data["next", "done"][:, 0].numpy()
    buffer.timeouts[:, 0] = data["next", "truncated"][:, 0].numpy()
    buffer.ep_start[:, 0] = np.arange(n) // T * T
    buffer.ep_length[:, 0] = T
    buffer._current_ep_start[:] = 0
    buffer.pos, buffer.full = 0, True


def check_sb3_fill(device: torch.device) -> None:
    """The direct fill leaves an SB3 buffer exactly as ``add()`` does (4 episodes)."""
    data = make_frames(4, 0, torch.Generator().manual_seed(1))
    by_add, direct = _sb3_buffer(len(data), device), _sb3_buffer(len(data), device)
    for i in range(4):
        for step in _sb3_steps(data[i * T : (i + 1) * T]):
            by_add.add(*step)
    _sb3_fill(direct, data)
    for name in (
        "actions",
        "rewards",
        "dones",
        "timeouts",
        "ep_start",
        "ep_length",
        "_current_ep_start",
    ):
        assert np.array_equal(getattr(by_add, name), getattr(direct, name)), name
    for key in by_add.observations:
        assert np.array_equal(by_add.observations[key], direct.observations[key]), key
        assert np.array_equal(by_add.next_observations[key], direct.next_observations[key]), key
    assert (by_add.pos, by_add.full) == (direct.pos, direct.full)


def build_sb3_her(data: TensorDict) -> System:
    check_sb3_fill(data.device)
    buffer = _sb3_buffer(len(data), data.device)
    _sb3_fill(buffer, data)

    def write(episode: Episode) -> None:
        for step in episode.sb3_steps:
            buffer.add(*step)

    arrays = [
        *buffer.observations.values(),
        *buffer.next_observations.values(),
        buffer.actions,
        buffer.rewards,
        buffer.dones,
        buffer.timeouts,
        buffer.ep_start,
        buffer.ep_length,
    ]
    return System(
        sample=buffer.sample,
        write=write,
        storage_bytes=sum(a.nbytes for a in arrays),
        config="HerReplayBuffer(n_sampled_goal=4, goal_selection_strategy='future', "
        "env=DummyVecEnv([FetchPush-v4])), filled by direct array writes "
        "(checked against add() on 4 episodes)",
    )


FLOOR_KEYS = (
    "observation",
    ("next", "observation"),
    "action",
    ("next", "reward"),
    ("next", "done"),
    "achieved_goal",
    ("next", "achieved_goal"),
    "desired_goal",
)


def gather_floor(data: TensorDict) -> Callable[[int], list[torch.Tensor]]:
    """``floor(B)``: B random row indices, then one ``index_select`` per HER field."""
    fields = [data[key].contiguous() for key in FLOOR_KEYS]
    n, device = len(data), data.device
    return lambda b: [f.index_select(0, torch.randint(n, (b,), device=device)) for f in fields]


def build_gather_floor(data: TensorDict) -> System:
    floor = gather_floor(data)
    fields = [data[key] for key in FLOOR_KEYS]
    return System(
        sample=floor,
        write=None,
        storage_bytes=sum(f.nbytes for f in fields),
        config="index_select of B random rows of " + ", ".join(map(str, FLOOR_KEYS)),
    )


BUILDERS: dict[str, Callable[[TensorDict], System]] = {
    "ebp_her": build_ebp_her,
    "uniform_her": build_uniform_her,
    "ebp_her_stock": build_ebp_her_stock,
    "tdrb_random": build_tdrb_random,
    "tdrb_index_select": build_tdrb_index_select,
    "slice": build_slice,
    "prioritized_slice": build_prioritized_slice,
    "torchrl_her": build_torchrl_her,
    "sb3_her": build_sb3_her,
    "gather_floor": build_gather_floor,
}
