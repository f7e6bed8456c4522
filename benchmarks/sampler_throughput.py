"""Replay sampling throughput for goal-conditioned RL: this project's samplers and their peers.

Usage::

    .venv/bin/python benchmarks/sampler_throughput.py                 # 1e5 and 1e6, B 256 / 4096
    .venv/bin/python benchmarks/sampler_throughput.py --quick --out /tmp/bench   # CI smoke size
    .venv/bin/python benchmarks/sampler_throughput.py --device cuda

Systems, all measured in one process:

- ``ebp_her``      this project: ``EnergyPrioritizedSampler`` (EBP + future HER, k = 4) in a stock
                   ``TensorDictReplayBuffer`` on the project's ``IndexSelectStorage`` (recipe's)
- ``uniform_her``  this project: the same sampler with ``prioritize=False`` (uniform HER)
- ``ebp_her_stock`` ``ebp_her`` on the stock ``LazyTensorStorage``: what the storage buys
- ``tdrb_random``  ``TensorDictReplayBuffer`` + ``RandomSampler`` on ``LazyTensorStorage``: no HER,
                   the reference
- ``tdrb_index_select`` the reference on ``IndexSelectStorage``: the samplers' own cost on the
                   same storage
- ``slice``        ``SliceSampler(slice_len=1, cache_values=True)``: trajectory-aware, no HER
- ``prioritized_slice`` ``PrioritizedSliceSampler(slice_len=1, cache_values=True)``, no HER
- ``torchrl_her``  TorchRL ``HERReplayBuffer`` (future, 0.8)
- ``sb3_her``      stable-baselines3 ``HerReplayBuffer`` (future, n_sampled_goal=4); the
                   ``[bench]`` extra
- ``gather_floor`` ``index_select`` of B random rows of the 8 fields a HER batch needs: the
                   memory-bound minimum every sampler is timed against

Workload: Fetch shapes (observation 25, goals 3, action 4, T = 50), flat frames of consecutive
episodes with ``("collector", "traj_ids")``, done at every 50th step, and the energy keys that
``TrajectoryEnergy`` writes (a quarter of the episodes never move the object: zero energy).

Each buffer is filled to capacity by one ``extend`` (memory: RSS delta of the build, and the
bytes of its storage). Then, per batch size, the sampling time: median of ``--repeats`` rounds,
a round timing every system in turn, each followed by the gather floor, so that all comparisons
are made within seconds of each other on a noisy machine. Last, system by system: the first
sample right after writing one episode against the sample that follows it, and the insert rate
(episodes/s, one episode per write, on the full buffer) against a plain
``TensorDictReplayBuffer`` + ``RandomSampler`` extend, interleaved the same way. Timings use one
torch thread unless ``--threads`` says otherwise.

TorchRL's ``HERReplayBuffer`` raises on the first sample after a write once its storage is full
(its episode-cache key compares ``_last_cursor`` tensors), so it is measured on the full buffer
before any further write; the after-write measurement records the error it raises.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from machine import machine_info, output_dir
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
            ("collector", "traj_ids"): torch.arange(first_traj, first_traj + n_episodes)
            .repeat_interleave(T),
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
    return [({k: v[t : t + 1] for k, v in obs.items()},
             {k: v[t : t + 1] for k, v in next_obs.items()},
             action[t : t + 1], reward[t : t + 1], done[t : t + 1],
             [{"TimeLimit.truncated": truncated[t]}]) for t in range(len(td))]


class EpisodeSource:
    """Hands out episodes to write, each with a fresh trajectory id (as a collector would).

    The pool is reused, so at most ``EPISODE_POOL`` episodes may be held before writing them.
    """

    def __init__(self, first_traj: int, generator: torch.Generator, device: torch.device):
        frames = make_frames(EPISODE_POOL, first_traj, generator)
        self._pool = [Episode(frames[i * T : (i + 1) * T].to(device),
                              _sb3_steps(frames[i * T : (i + 1) * T]))
                      for i in range(EPISODE_POOL)]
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


def _tdrb(sampler, data: TensorDict, config: str, rb_cls=TensorDictReplayBuffer,
          storage=LazyTensorStorage, **kwargs) -> System:
    rb = rb_cls(storage=storage(len(data), device=data.device), sampler=sampler, **kwargs)
    rb.extend(data)
    return System(sample=lambda b: rb.sample(b), write=lambda ep: rb.extend(ep.td),
                  storage_bytes=_td_nbytes(rb.storage._storage), config=config)


def _project_sampler(**kwargs):
    try:
        from torchrl_ebp.sampler import EnergyPrioritizedSampler
    except ImportError as err:
        raise SystemUnavailable(f"torchrl_ebp.sampler is not available yet ({err})") from err
    return EnergyPrioritizedSampler(reward_fn=fetch_reward, strategy="future", her_ratio=HER_RATIO,
                                    **kwargs)


def _index_select_storage():
    try:
        from torchrl_ebp.storage import IndexSelectStorage
    except ImportError as err:
        raise SystemUnavailable(f"torchrl_ebp.storage is not available ({err})") from err
    return IndexSelectStorage


def build_ebp_her(data: TensorDict) -> System:
    config = ("EnergyPrioritizedSampler(reward_fn=fetch_reward, strategy='future', "
              "her_ratio=0.8), IndexSelectStorage")
    return _tdrb(_project_sampler(), data, config, storage=_index_select_storage())


def build_uniform_her(data: TensorDict) -> System:
    config = ("EnergyPrioritizedSampler(prioritize=False, reward_fn=fetch_reward, "
              "strategy='future', her_ratio=0.8), IndexSelectStorage")
    return _tdrb(_project_sampler(prioritize=False), data, config,
                 storage=_index_select_storage())


def build_ebp_her_stock(data: TensorDict) -> System:
    config = ("EnergyPrioritizedSampler(reward_fn=fetch_reward, strategy='future', "
              "her_ratio=0.8), LazyTensorStorage")
    return _tdrb(_project_sampler(), data, config)


def build_tdrb_random(data: TensorDict) -> System:
    return _tdrb(RandomSampler(), data,
                 "TensorDictReplayBuffer(LazyTensorStorage, RandomSampler())")


def build_tdrb_index_select(data: TensorDict) -> System:
    return _tdrb(RandomSampler(), data,
                 "TensorDictReplayBuffer(IndexSelectStorage, RandomSampler())",
                 storage=_index_select_storage())


def build_slice(data: TensorDict) -> System:
    sampler = SliceSampler(slice_len=1, end_key=("next", "done"), cache_values=True)
    return _tdrb(sampler, data,
                 "SliceSampler(slice_len=1, end_key=('next','done'), cache_values=True)")


def build_prioritized_slice(data: TensorDict) -> System:
    sampler = PrioritizedSliceSampler(len(data), alpha=0.6, beta=0.4, slice_len=1,
                                      end_key=("next", "done"), cache_values=True)
    return _tdrb(sampler, data, "PrioritizedSliceSampler(N, alpha=0.6, beta=0.4, slice_len=1, "
                                "end_key=('next','done'), cache_values=True)")


def _torchrl_her_reward(td: TensorDict) -> torch.Tensor:
    return fetch_reward(td["next", "achieved_goal"], td["desired_goal"]).unsqueeze(-1)


def build_torchrl_her(data: TensorDict) -> System:
    system = _tdrb(RandomSampler(), data, "HERReplayBuffer(fetch_reward, strategy='future', "
                   "her_ratio=0.8, LazyTensorStorage)", rb_cls=HERReplayBuffer,
                   reward_fn=_torchrl_her_reward, her_ratio=HER_RATIO, strategy="future")
    system.crashes_after_write = True
    return system


def _sb3_buffer(buffer_size: int, device: torch.device):
    """An empty SB3 HerReplayBuffer with float32 Fetch-shaped spaces and a FetchPush-v4 env."""
    try:
        from stable_baselines3 import HerReplayBuffer
        from stable_baselines3.common.vec_env import DummyVecEnv
    except ImportError as err:
        raise SystemUnavailable(
            f"stable-baselines3 is not installed (the [bench] extra): {err}") from err
    import gymnasium as gym
    import gymnasium_robotics
    from gymnasium import spaces

    gym.register_envs(gymnasium_robotics)
    box = lambda dim: spaces.Box(-np.inf, np.inf, (dim,), np.float32)  # noqa: E731
    observation_space = spaces.Dict({"observation": box(OBS_DIM), "achieved_goal": box(GOAL_DIM),
                                     "desired_goal": box(GOAL_DIM)})
    action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
    env = DummyVecEnv([lambda: gym.make("FetchPush-v4")])  # its compute_reward relabels
    return HerReplayBuffer(buffer_size, observation_space, action_space, env=env, device=device,
                           n_sampled_goal=4, goal_selection_strategy="future")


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
    for name in ("actions", "rewards", "dones", "timeouts", "ep_start", "ep_length",
                 "_current_ep_start"):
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

    arrays = [*buffer.observations.values(), *buffer.next_observations.values(), buffer.actions,
              buffer.rewards, buffer.dones, buffer.timeouts, buffer.ep_start, buffer.ep_length]
    return System(sample=buffer.sample, write=write, storage_bytes=sum(a.nbytes for a in arrays),
                  config="HerReplayBuffer(n_sampled_goal=4, goal_selection_strategy='future', "
                         "env=DummyVecEnv([FetchPush-v4])), filled by direct array writes "
                         "(checked against add() on 4 episodes)")


FLOOR_KEYS = ("observation", ("next", "observation"), "action", ("next", "reward"),
              ("next", "done"), "achieved_goal", ("next", "achieved_goal"), "desired_goal")


def gather_floor(data: TensorDict) -> Callable[[int], list[torch.Tensor]]:
    """``floor(B)``: B random row indices, then one ``index_select`` per HER field."""
    fields = [data[key].contiguous() for key in FLOOR_KEYS]
    n, device = len(data), data.device
    return lambda b: [f.index_select(0, torch.randint(n, (b,), device=device)) for f in fields]


def build_gather_floor(data: TensorDict) -> System:
    floor = gather_floor(data)
    fields = [data[key] for key in FLOOR_KEYS]
    return System(sample=floor, write=None, storage_bytes=sum(f.nbytes for f in fields),
                  config="index_select of B random rows of " + ", ".join(map(str, FLOOR_KEYS)))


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


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


class Timer:
    """Wall-clock seconds per call of a function, synchronising the GPU when there is one."""

    def __init__(self, device: torch.device, min_time: float):
        self.sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
        self.min_time = min_time

    def per_call(self, fn: Callable[[], object], calls: int) -> float:
        self.sync()
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        self.sync()
        return (time.perf_counter() - start) / calls

    def calls_for(self, fn: Callable[[], object]) -> int:
        """How many calls make one repeat last about ``min_time`` (after a warm-up call)."""
        fn()
        return max(1, min(10_000, math.ceil(self.min_time / self.per_call(fn, 1))))


def measure_sampling(systems: dict[str, System], floor, batch_size: int, timer: Timer,
                     repeats: int) -> dict[str, dict]:
    """Median sampling time of every system over ``repeats`` rounds.

    Each round times every system in turn, each followed by the gather floor, so that systems
    and floor are compared within the same few seconds of a noisy machine.
    """
    gather = lambda: floor(batch_size)  # noqa: E731
    samples = {name: (lambda s=system: s.sample(batch_size)) for name, system in systems.items()}
    calls = {name: timer.calls_for(sample) for name, sample in samples.items()}
    floor_calls = timer.calls_for(gather)
    times = {name: [] for name in systems}
    floor_times = {name: [] for name in systems}
    for _ in range(repeats):
        for name, sample in samples.items():
            times[name].append(timer.per_call(sample, calls[name]))
            floor_times[name].append(timer.per_call(gather, floor_calls))
    return {
        name: {
            "transitions_per_s": batch_size / statistics.median(times[name]),
            "sample_ms": 1e3 * statistics.median(times[name]),
            "floor_transitions_per_s": batch_size / statistics.median(floor_times[name]),
            "time_ratio_to_floor": statistics.median(
                t / f for t, f in zip(times[name], floor_times[name], strict=True)),
            "calls_per_repeat": calls[name],
        }
        for name in systems
    }


def measure_after_write(system: System, episodes: EpisodeSource, batch_size: int, timer: Timer,
                        repeats: int) -> dict:
    """The first sample right after writing one episode vs the sample right after it."""
    sample = lambda: system.sample(batch_size)  # noqa: E731
    first, warm = [], []
    for _ in range(repeats):
        system.write(episodes())
        if system.crashes_after_write:
            try:
                first.append(timer.per_call(sample, 1))
            except Exception as err:  # the known failure is the measurement
                return {"error": f"{type(err).__name__}: {err}"}
        else:
            first.append(timer.per_call(sample, 1))
        warm.append(timer.per_call(sample, 1))
    return {"first_ms": 1e3 * statistics.median(first), "warm_ms": 1e3 * statistics.median(warm),
            "first_to_warm": statistics.median(f / w for f, w in zip(first, warm, strict=True))}


def measure_insert(system: System, reference: System, episodes: EpisodeSource, timer: Timer,
                   repeats: int) -> dict:
    """Episodes/s of one-episode writes on the full buffer, interleaved with a plain extend."""
    def writes(target: System) -> Callable[[], None]:
        batch = [episodes() for _ in range(INSERT_EPISODES)]
        return lambda: [target.write(ep) for ep in batch]

    times, reference_times = [], []
    for _ in range(repeats):
        times.append(timer.per_call(writes(system), 1))
        reference_times.append(timer.per_call(writes(reference), 1))
    return {
        "episodes_per_s": INSERT_EPISODES / statistics.median(times),
        "plain_extend_episodes_per_s": INSERT_EPISODES / statistics.median(reference_times),
        "ratio_to_plain_extend": statistics.median(
            r / t for t, r in zip(times, reference_times, strict=True)),
    }


def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return None


def _device_bytes(device: torch.device) -> int | None:
    return torch.cuda.memory_allocated(device) if device.type == "cuda" else _rss_bytes()


def build_system(name: str, data: TensorDict) -> tuple[System | None, dict]:
    """Builds and fills one system; returns it (None if unavailable) and its record so far."""
    gc.collect()
    before = _device_bytes(data.device)
    start = time.perf_counter()
    try:
        system = BUILDERS[name](data)
    except SystemUnavailable as reason:
        print(f"  {LABELS[name]}: skipped, {reason}")
        return None, {"skipped": str(reason)}
    fill_s = time.perf_counter() - start
    after = _device_bytes(data.device)
    memory_key = "rss_delta_bytes" if data.device.type == "cpu" else "cuda_delta_bytes"
    print(f"  {LABELS[name]}: filled in {fill_s:.1f}s")
    return system, {
        "config": system.config,
        "fill_s": fill_s,
        "memory": {"storage_bytes": system.storage_bytes,
                   memory_key: None if before is None else after - before},
        "batches": {},
    }


def measure_writes(name: str, system: System, record: dict, reference: System,
                   episodes: EpisodeSource, batch_sizes: list[int], timer: Timer,
                   repeats: int) -> None:
    """Adds the after-write samples (per batch size) and the insert rate to ``record``."""
    for b in batch_sizes:
        after_write = measure_after_write(system, episodes, b, timer, repeats)
        record["batches"][str(b)]["after_write"] = after_write
        if "error" in after_write:
            print(f"  {LABELS[name]}: sampling after a write raised {after_write['error'][:100]}")
            break
    record["insert"] = measure_insert(system, reference, episodes, timer, repeats)
    if system.crashes_after_write:
        record["note"] = ("sampling timed on the full buffer before any further write: "
                          "sampling after a write on a full buffer raises (see after_write)")


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def _get(results: dict, system: str, n: int, *path):
    value = results.get(system, {}).get(str(n), {})
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def evaluate_targets(results: dict, n: int, small_b: int, large_b: int) -> list[dict]:
    """The issue's targets, for each of the project's systems, at buffer n."""
    def tput(system, b):
        return _get(results, system, n, "batches", str(b), "transitions_per_s")

    def ratio(a, b):
        return None if a is None or b is None else a / b

    targets = []
    for system in PROJECT_SYSTEMS:
        label = LABELS[system]
        rows = [
            (f"{label} N={n} B={small_b}: throughput vs TorchRL HERReplayBuffer", ">=", 2.0,
             ratio(tput(system, small_b), tput("torchrl_her", small_b))),
            (f"{label} N={n} B={small_b}: throughput vs SB3 HerReplayBuffer", ">=", 10.0,
             ratio(tput(system, small_b), tput("sb3_her", small_b))),
            (f"{label} N={n} B={small_b}: throughput vs TDRB+RandomSampler", ">=", 0.8,
             ratio(tput(system, small_b), tput("tdrb_random", small_b))),
            (f"{label} N={n} B={small_b}: throughput vs TDRB+RandomSampler on the same storage",
             "info", None, ratio(tput(system, small_b), tput("tdrb_index_select", small_b))),
            (f"{label} N={n} B={large_b}: sample time vs gather floor", "<=", 3.0,
             _get(results, system, n, "batches", str(large_b), "time_ratio_to_floor")),
            (f"{label} N={n} B={small_b}: first sample after a write vs warm", "<=", 2.0,
             _get(results, system, n, "batches", str(small_b), "after_write", "first_to_warm")),
            (f"{label} N={n}: insert rate vs plain TDRB extend", ">=", 0.8,
             _get(results, system, n, "insert", "ratio_to_plain_extend")),
        ]
        for target, op, threshold, value in rows:
            if threshold is None:
                status = "info"  # no target: shown beside the targets
            elif value is None:
                status = "N/A"
            else:
                met = value >= threshold if op == ">=" else value <= threshold
                status = "PASS" if met else "MISS"
            targets.append({"target": target, "op": op, "threshold": threshold, "value": value,
                            "status": status})
    return targets


def print_tables(results: dict, sizes: list[int], batch_sizes: list[int], targets: list[dict]):
    header = (f"{'system':34s} {'N':>8s} {'B':>5s} {'trans/s':>10s} {'xfloor':>7s} {'ms':>8s} "
              f"{'1st/wrt':>8s} {'warm':>7s} {'ins ep/s':>9s} {'xplain':>7s} {'RSS MB':>7s}")
    print("\n" + header + "\n" + "-" * len(header))
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    for n in sizes:
        for name, label in LABELS.items():
            record = results.get(name, {}).get(str(n), {})
            if "skipped" in record:
                print(f"{label:34s} {n:8d} skipped: {record['skipped']}")
                continue
            memory = record.get("memory", {})
            mem = memory.get("rss_delta_bytes", memory.get("cuda_delta_bytes"))
            for b in batch_sizes:
                row = record.get("batches", {}).get(str(b), {})
                after = row.get("after_write", {})
                insert = record.get("insert", {})
                print(f"{label:34s} {n:8d} {b:5d} {fmt(row.get('transitions_per_s'), '10.3g')} "
                      f"{fmt(row.get('time_ratio_to_floor'), '7.2f')} "
                      f"{fmt(row.get('sample_ms'), '8.3f')} "
                      f"{'   crash' if 'error' in after else fmt(after.get('first_ms'), '8.3f')} "
                      f"{fmt(after.get('warm_ms'), '7.3f')} "
                      f"{fmt(insert.get('episodes_per_s'), '9.4g')} "
                      f"{fmt(insert.get('ratio_to_plain_extend'), '7.2f')} "
                      f"{fmt(None if mem is None else mem / 2**20, '7.0f')}")
    print("\ntrans/s: sampled transitions per second (median); xfloor: sample time / gather-floor "
          "time;\n1st/wrt: first sample after writing one episode (ms); warm: the next sample (ms);"
          "\nins ep/s: one-episode writes per second on the full buffer; xplain: vs TDRB extend.")
    print(f"\n{'target':82s} {'value':>8s} {'need':>8s} status")
    for t in targets:
        need = "-" if t["threshold"] is None else t["op"] + format(t["threshold"], "g")
        print(f"{t['target']:82s} {fmt(t['value'], '8.2f')} {need:>8s} {t['status']}")


def plot(results: dict, sizes: list[int], batch_sizes: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(sizes), len(batch_sizes), squeeze=False,
                             figsize=(5.5 * len(batch_sizes), 4.2 * len(sizes)))
    names = list(LABELS)
    colors = ["tab:red" if n in PROJECT_SYSTEMS else "tab:gray" if n == "gather_floor"
              else "tab:blue" for n in names]
    for row, n in enumerate(sizes):
        for col, b in enumerate(batch_sizes):
            ax = axes[row][col]
            values = [_get(results, name, n, "batches", str(b), "transitions_per_s") or 0.0
                      for name in names]
            bars = ax.barh(range(len(names)), values, color=colors)
            for bar, name, value in zip(bars, names, values, strict=True):
                ratio = _get(results, name, n, "batches", str(b), "time_ratio_to_floor")
                text = " not measured" if not value else f" {value:.3g}/s, {ratio:.1f}x floor time"
                ax.text(bar.get_width(), bar.get_y() + bar.get_height() / 2, text, va="center",
                        fontsize=7)
            ax.set_yticks(range(len(names)), [LABELS[name] for name in names], fontsize=8)
            ax.invert_yaxis()
            ax.set_title(f"buffer {n:.0e} transitions, batch {b}", fontsize=10)
            ax.set_xlabel("sampled transitions / s (median)")
            ax.set_xlim(0, 1.7 * max(values) if max(values) > 0 else 1)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def metadata(args, device: torch.device) -> dict:
    return {
        **machine_info(),
        "device": str(device),
        "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        "quick": args.quick,
        "repeats": args.repeats,
        "min_time_s": args.min_time,
    }


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="tiny sizes for a smoke test (N=2000, B=64/256, short repeats)")
    parser.add_argument("--sizes", type=float, nargs="+", default=[1e5, 1e6],
                        help="buffer sizes in transitions (multiples of 50)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 4096])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--min-time", type=float, default=0.2,
                        help="seconds per timed repeat (sets the calls per repeat)")
    parser.add_argument("--systems", nargs="+", choices=list(BUILDERS), default=list(BUILDERS))
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (0: torch's default). 1 by default: on a "
                             "small shared machine the thread pool's wake-ups make sample times "
                             "of a few hundred rows jump from 0.2 ms to 5-50 ms at random")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for sampler_throughput.json and .png (default: "
                             "benchmarks/results; with --quick a temporary folder)")
    args = parser.parse_args(argv)
    args.out = output_dir(args.out, args.quick, "sampler_throughput")
    if args.quick:
        args.sizes, args.batch_sizes, args.min_time = [2000], [64, 256], 0.005
    args.sizes = [int(n) for n in args.sizes]
    if any(n % T for n in args.sizes):
        parser.error(f"buffer sizes must be multiples of T={T}")
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: no CUDA device is available "
                     f"(torch {torch.__version__}, torch.cuda.is_available() is False)")
    return args


def run_size(n: int, args, timer: Timer, device: torch.device) -> dict[str, dict]:
    """Every system on a buffer of ``n`` transitions; returns their records by name.

    All systems are built first and live together (about 0.3 GB each at 1e6), so that the
    sampling rounds interleave them; the writes (after-write samples, insert rate) come last,
    one system at a time.
    """
    generator = torch.Generator().manual_seed(args.seed)
    data = make_frames(n // T, 0, generator).to(device)
    episodes = EpisodeSource(n // T, generator, device)
    floor = gather_floor(data)
    reference = build_tdrb_random(data)
    systems, records = {}, {}
    for name in args.systems:
        system, records[name] = build_system(name, data)
        if system is not None:
            systems[name] = system
    for b in args.batch_sizes:
        timer.per_call(lambda b=b: (reference.sample(b), floor(b)), 3)  # warm-up
        start = time.perf_counter()
        for name, row in measure_sampling(systems, floor, b, timer, args.repeats).items():
            records[name]["batches"][str(b)] = row
        print(f"  sampling B={b}: {time.perf_counter() - start:.1f}s")
    for name, system in systems.items():
        if system.write is not None:
            measure_writes(name, system, records[name], reference, episodes, args.batch_sizes,
                           timer, args.repeats)
    return records


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    timer = Timer(device, args.min_time)
    report = {"meta": metadata(args, device),
              "workload": {"T": T, "obs_dim": OBS_DIM, "goal_dim": GOAL_DIM,
                           "action_dim": ACTION_DIM, "her_ratio": HER_RATIO,
                           "zero_energy_fraction": ZERO_ENERGY_FRACTION,
                           "buffer_sizes": args.sizes, "batch_sizes": args.batch_sizes,
                           "insert_episodes_per_repeat": INSERT_EPISODES},
              "systems": {name: LABELS[name] for name in args.systems},
              "results": {name: {} for name in args.systems}}
    print(f"torch {torch.__version__} threads={torch.get_num_threads()} device={device} "
          f"cpu={report['meta']['cpu_model']}")
    for n in args.sizes:
        print(f"\nbuffer {n} transitions ({n // T} episodes)")
        for name, record in run_size(n, args, timer, device).items():
            report["results"][name][str(n)] = record
    report["targets"] = evaluate_targets(report["results"], max(args.sizes),
                                         min(args.batch_sizes), max(args.batch_sizes))
    print_tables(report["results"], args.sizes, args.batch_sizes, report["targets"])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sampler_throughput.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(report["results"], args.sizes, args.batch_sizes, args.out / "sampler_throughput.png")
    print(f"\nwrote {args.out / 'sampler_throughput.json'} and sampler_throughput.png")


if __name__ == "__main__":
    main()
