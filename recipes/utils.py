"""Builders and helpers of ``ddpg_her_ebp.py``: env, replay buffer, config checks and the update
schedule (in the layout of TorchRL's sota-implementations). The learner is in ``learners.py``, a
run's state and checkpoints in ``checkpoints.py``, the collectors in ``workers.py``.

Data are flat collector frames, one row per env step (keys: ``docs/DESIGN.md``); ``E`` below is
a number of episodes, ``T`` the horizon, ``B`` a batch size, ``O``/``G``/``A`` the observation,
goal and action sizes.
"""

from __future__ import annotations

import functools
import math
import os
import random
from collections.abc import Callable
from pathlib import Path

import quiet  # noqa: F401  (first: silences gymnasium-robotics' and TorchRL's start-up lines)

# isort: split
# then: it checks MuJoCo before torchrl imports it (an install or GL problem gets a hint)
from torchrl_ebp.envs import UnknownEnvError, make_goal_env

# isort: split
import numpy as np
import torch
from agent import INITS
from evaluation import object_moved
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase

from torchrl_ebp.energy import check_energy_params
from torchrl_ebp.per import HindsightPERSampler
from torchrl_ebp.rewards import gymnasium_env, unwrapped_env
from torchrl_ebp.sampler import EnergyPrioritizedSampler
from torchrl_ebp.storage import IndexSelectStorage
from torchrl_ebp.trajectories import episode_starts
from torchrl_ebp.transforms import TrajectoryEnergy

CONFIG_DIR = Path(__file__).parent / "config"
AG_KEYS = ("achieved_goal", ("next", "achieved_goal"))


def compose_config(*overrides: str) -> DictConfig:
    """The recipe's config with Hydra overrides, as ``ddpg_her_ebp.py key=value ...`` composes it
    (for tests and benchmarks that build the recipe's pieces in-process)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def presets(group: str) -> list[str]:
    """The option names of a config group, e.g. ``presets("env")``."""
    return sorted(path.stem for path in (CONFIG_DIR / group).glob("*.yaml"))


def resolve_device(device: str, key: str = "device") -> torch.device:
    """``auto`` is CUDA when present, else CPU; an explicit ``cuda`` needs a GPU. ``key`` names
    the config key in the errors."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"{key}={device!r}: expected auto, cpu, cuda or cuda:N ({err}).") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{key}={device} but no CUDA device is available; use {key}=auto or cpu.")
    return device


def seed_everything(seed: int) -> None:
    """Seeds Python's, NumPy's and torch's global RNGs (the envs are seeded per cycle)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# ====================================================================
# Environment
# -----------


def env_maker(env_cfg: DictConfig, num_envs: int = 1) -> Callable[[], EnvBase]:
    """A picklable :func:`~torchrl_ebp.envs.make_goal_env` for the preset ``env_cfg``, without
    the streaming energy (:func:`make_energy` computes it on the collected episodes);
    ``num_envs > 1``: that many copies of the task stepping together in one vector env.

    Collector processes and Ray actors unpickle it, so it refers to the package only.
    """
    energy = OmegaConf.to_container(env_cfg.energy)
    return functools.partial(
        make_goal_env, env_cfg.id, energy, stream_energy=False, num_envs=num_envs
    )


def make_reward_fn(env_cfg: DictConfig) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The preset's ``env.reward``; a ``_partial_: true`` one as a plain ``functools.partial``.

    Hydra 1.3.8 returns a partial that re-checks its target policy on every call (0.6 ms of a
    0.9 ms ``rb.sample()`` here, which calls it once per batch); the target was resolved from
    the config when it was instantiated, and the plain partial calls that same function.
    """
    fn = instantiate(env_cfg.reward)
    if isinstance(fn, functools.partial):
        return functools.partial(fn.func, *fn.args, **fn.keywords)
    return fn


def make_energy(env_cfg: DictConfig) -> TrajectoryEnergy:
    """The preset's trajectory energy, for collected episodes: ``make_energy(cfg.env)(batch)``
    writes ``("next", "transition_energy")`` and ``("next", "trajectory_energy")`` ``[n, 1]``
    of flat whole episodes told apart by ``("collector", "traj_ids")``."""
    return TrajectoryEnergy(**OmegaConf.to_container(env_cfg.energy))


def make_env(env_cfg: DictConfig) -> EnvBase:
    """The preset's env in this process; an unknown ``env.id`` lists the presets."""
    try:
        return env_maker(env_cfg)()
    except UnknownEnvError as err:
        raise ValueError(
            f"env.id={env_cfg.id!r}: {err.__cause__}. "
            f"The presets are env={{{','.join(presets('env'))}}}."
        ) from err


def evaluation_scores(test: TensorDictBase, reward_fn: Callable) -> tuple[float, float]:
    """``(success, success_at_reset)`` of ``[E·T]`` test frames (whole episodes): the share of
    episodes with ``is_success`` at their last step, and of those that start at their goal
    (reward 0 at the first step: what a policy that never moves the object scores; about 5 %
    of FetchPush's resets place the object there)."""
    first = episode_starts(test["next", "done"].reshape(-1))
    start = reward_fn(test["achieved_goal"][first], test["desired_goal"][first])
    return episode_success(test).item(), (start.reshape(-1) == 0).double().mean().item()


def episode_success(frames: TensorDictBase) -> torch.Tensor:
    """The share of the whole episodes in ``[E·T]`` frames with ``is_success`` at their last
    step (a float64 tensor: no host sync)."""
    done = frames["next", "done"].reshape(-1)
    return frames["next", "is_success"].reshape(-1)[done].double().mean()


def moved_share(frames: TensorDictBase, episodes: int) -> torch.Tensor:
    """The share of the ``episodes`` whole episodes in ``[E·T]`` frames (their count: the done
    flags, which the caller has summed) that moved their object by more than 1 cm
    (:func:`evaluation.object_moved`; a float64 tensor)."""
    episode = episode_starts(frames["next", "done"].reshape(-1)).long().cumsum(0) - 1
    goals = [frames[key].reshape(episode.shape[0], -1) for key in AG_KEYS]
    return object_moved(*goals, episode, episodes).double().mean()


def check_env(env: EnvBase, env_cfg: DictConfig, reward_fn: Callable) -> None:
    """Checks the preset ``env_cfg`` against the live env before any training work.

    Goal size, horizon and ``dt`` must match, the energy slices must fit the goal, and
    ``reward_fn`` must reproduce the env's own ``compute_reward`` (:func:`check_reward_fn`).
    """
    hint = (
        f"env={env_cfg.name} is the preset for {env_cfg.id}; pick the preset of your task "
        f"(env={{{','.join(presets('env'))}}}) or override the mismatching key"
    )
    goal_dim = env.observation_spec["desired_goal"].shape[-1]
    if goal_dim != env_cfg.goal_dim:
        raise ValueError(
            f"{env_cfg.id} has {goal_dim}-dim goals but the preset expects env.goal_dim="
            f"{env_cfg.goal_dim}: {hint}."
        )
    try:
        check_energy_params(goal_dim, **OmegaConf.to_container(env_cfg.energy))
    except ValueError as err:
        raise ValueError(f"env.energy does not fit {env_cfg.id}: {err} {hint}.") from err
    unwrapped = unwrapped_env(env)
    if abs(unwrapped.dt - env_cfg.energy.dt) > 1e-9:
        raise ValueError(
            f"{env_cfg.id} has dt={unwrapped.dt} but env.energy.dt={env_cfg.energy.dt}: {hint}."
        )
    horizon = gymnasium_env(env).spec.max_episode_steps  # its TimeLimit
    if horizon != env_cfg.horizon:
        raise ValueError(
            f"{env_cfg.id} has episodes of {horizon} steps but env.horizon={env_cfg.horizon}: "
            f"{hint}."
        )
    check_reward_fn(env, env_cfg, reward_fn, hint)


def check_reward_fn(env: EnvBase, env_cfg: DictConfig, reward_fn: Callable, hint: str):
    """``reward_fn`` against the env's own ``compute_reward`` on the goals of a random episode,
    on hindsight goals 1, 2, 4, ... steps ahead and on goals moved 1 mm to 1 m away from the
    achieved position: distances on both sides of every threshold."""
    rollout = env.rollout(env_cfg.horizon, break_when_any_done=False)
    achieved = rollout["next", "achieved_goal"]  # [T, G]
    moved = achieved.clone()
    pos = slice(*env_cfg.energy.pos)
    direction = torch.nn.functional.normalize(torch.randn_like(moved[:, pos]), dim=-1)
    moved[:, pos] += torch.logspace(-3, 0, len(moved)).unsqueeze(-1) * direction
    pairs = [(achieved, rollout["next", "desired_goal"]), (achieved, moved)] + [
        (achieved[: len(achieved) - k], achieved[k:])
        for k in (1, 2, 4, 8, 16, 32)
        if k < len(achieved)
    ]
    achieved, goal = (torch.cat(column) for column in zip(*pairs, strict=True))
    ours = reward_fn(achieved, goal).reshape(-1)
    unwrapped = unwrapped_env(env)
    theirs = torch.as_tensor(
        np.array(
            [
                unwrapped.compute_reward(a, g, {})
                for a, g in zip(achieved.double().numpy(), goal.double().numpy(), strict=True)
            ]
        ),
        dtype=ours.dtype,
    )
    if not torch.equal(ours, theirs):
        raise ValueError(
            f"env.reward ({OmegaConf.to_container(env_cfg.reward)}) disagrees with {env_cfg.id}'s "
            f"compute_reward on {int((ours != theirs).sum())} of {ours.numel()} (achieved, "
            f"desired) goal pairs of a random episode: {hint}."
        )


# ====================================================================
# Replay buffer and schedule
# --------------------------


def make_replay_buffer(cfg: DictConfig, reward_fn: Callable) -> TensorDictReplayBuffer:
    """A stock TorchRL buffer whose sampler draws (EBP, uniform or PER) and relabels (HER);
    its storage is ``LazyTensorStorage`` reading batches with ``index_select``, on
    ``buffer_device``.

    ``rb.sample()`` ``[B]`` has ``desired_goal``, ``("next", "desired_goal")`` and
    ``("next", "reward")`` relabeled, plus ``her_relabeled``, ``index`` and, for PER,
    ``priority_weight``.
    """
    her = dict(reward_fn=reward_fn, strategy=cfg.her.strategy, her_ratio=cfg.her.ratio)
    name = cfg.sampler.name
    if name == "per":
        sampler = HindsightPERSampler(
            **her,
            max_capacity=cfg.buffer_size,
            alpha=cfg.sampler.alpha,
            beta=cfg.sampler.beta_init,
            eps=cfg.sampler.eps,
        )
    elif name == "ebp":
        sampler = EnergyPrioritizedSampler(
            **her, alpha=cfg.sampler.alpha, rank_based=cfg.sampler.rank_based, eps=cfg.sampler.eps
        )
    elif name == "uniform":
        sampler = EnergyPrioritizedSampler(**her, prioritize=False)
    else:
        raise ValueError(f"sampler.name={name!r}: expected one of {presets('sampler')}.")
    storage = IndexSelectStorage(
        cfg.buffer_size, device=resolve_device(cfg.buffer_device, "buffer_device")
    )
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=cfg.batch_size)


def _int_at_least(low: int):
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= low, f"an int >= {low}"


def _real_in(low: float, high: float, open_low: bool = False):
    def ok(v) -> bool:
        real = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        return real and (v > low if open_low else v >= low) and v <= high

    if high == math.inf:
        return ok, f"a finite number {'>' if open_low else '>='} {low}"
    return ok, f"a number in {'(' if open_low else '['}{low}, {high}]"


def _one_of(*allowed: str):
    return (lambda v: v in allowed), "one of " + ", ".join(allowed)


_POSITIVE, _FRACTION = _real_in(0, math.inf, open_low=True), _real_in(0, 1)
_CONFIG_RANGES = {  # key: (predicate, what it expects)
    "seed": _int_at_least(0),
    "epochs": _int_at_least(1),
    "cycles": _int_at_least(1),
    "episodes_per_cycle": _int_at_least(1),
    "batches": _int_at_least(1),
    "eval_episodes": _int_at_least(1),
    "eval.fixed_seeds": _int_at_least(0),
    "eval.every": _int_at_least(1),
    "batch_size": _int_at_least(1),
    "buffer_size": _int_at_least(1),
    "her.ratio": _FRACTION,
    "optim.actor_lr": _POSITIVE,
    "optim.critic_lr": _POSITIVE,
    "optim.polyak": _FRACTION,
    "optim.action_l2": _real_in(0, math.inf),
    "exploration.noise_eps": _real_in(0, math.inf),
    "exploration.random_eps": _FRACTION,
    "analysis.energy_td_every": _int_at_least(0),
    "analysis.trajectories": _int_at_least(1),
    "normalizer.clip_obs": _POSITIVE,
    "normalizer.clip_range": _POSITIVE,
    "normalizer.eps": _POSITIVE,
    "compile": (lambda v: isinstance(v, bool), "true or false"),
    "compile_mode": _one_of(
        "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"
    ),
    "precision": _one_of("fp32", "bf16"),
    "network.init": _one_of(*INITS),
}


_SAMPLER_RANGES = {  # the keys of each sampler preset (config/sampler/)
    "uniform": {},
    "ebp": {
        "sampler.alpha": _real_in(0, math.inf),
        "sampler.eps": _real_in(0, math.inf),
        "sampler.rank_based": (lambda v: isinstance(v, bool), "true or false"),
    },
    "per": {
        "sampler.alpha": _real_in(0, math.inf),
        "sampler.beta_init": _FRACTION,
        "sampler.beta_final": _FRACTION,
        # p = (|δ| + eps)^α: with eps = 0 a transition of |δ| = 0 is never drawn again
        "sampler.eps": _POSITIVE,
    },
}


_ALGO_RANGES = {  # the keys of each algo preset (config/algo/)
    "ddpg": {},
    "td3": {
        "algo.policy_noise": _real_in(0, math.inf),
        "algo.noise_clip": _real_in(0, math.inf),
        "algo.policy_delay": _int_at_least(1),
    },
    "sac": {
        "algo.alpha_init": _POSITIVE,
        "algo.alpha_lr": _POSITIVE,
        "optim.action_l2": (
            lambda v: v == 0,
            "0: SAC's actor loss has no action penalty (its entropy term regularises the actions)",
        ),
        "algo.target_entropy": (
            lambda v: v == "auto" or _real_in(-math.inf, math.inf)[0](v),
            "auto or a finite number",
        ),
    },
}


def check_config(cfg: DictConfig) -> None:
    """The schedule, HER, optimiser, exploration, normaliser, sampler and algo keys, checked
    before any work: a bad value raises ``ValueError`` naming the key and its allowed range."""
    algo = OmegaConf.select(cfg, "algo.name")
    if algo not in _ALGO_RANGES:
        raise ValueError(f"algo.name={algo!r}: expected one of {presets('algo')}.")
    sampler = OmegaConf.select(cfg, "sampler.name")
    if sampler not in _SAMPLER_RANGES:
        raise ValueError(f"sampler.name={sampler!r}: expected one of {presets('sampler')}.")
    ranges = {**_CONFIG_RANGES, **_ALGO_RANGES[algo], **_SAMPLER_RANGES[sampler]}
    for key, (valid, expected) in ranges.items():
        value = OmegaConf.select(cfg, key)
        if not valid(value):
            raise ValueError(f"{key}={value!r}: expected {expected}.")
    hidden = cfg.network.hidden
    if not (len(hidden) and all(_int_at_least(1)[0](width) for width in hidden)):
        raise ValueError(f"network.hidden={list(hidden)!r}: expected a list of ints >= 1.")
    cycle = cycle_steps(cfg)
    if cfg.buffer_size < cycle:
        raise ValueError(
            f"buffer_size={cfg.buffer_size}: smaller than one cycle's {cycle} frames "
            f"({cycle_episodes(cfg)} episodes of the workers × T = {cfg.env.horizon}); a cycle "
            "would overwrite itself."
        )


def worker_episodes(cfg: DictConfig, key: str) -> int:
    """Episodes each worker collects for ``key`` (``episodes_per_cycle``: a cycle's training
    episodes, ``eval_episodes``: an epoch's test episodes): the key's value, or its share of the
    workers with ``collector.split_cycle=true``."""
    split = cfg.collector.split_cycle
    return cfg[key] // cfg.collector.num_workers if split else cfg[key]


def cycle_episodes(cfg: DictConfig, key: str = "episodes_per_cycle") -> int:
    """Episodes of ``key`` that all workers together collect (see :func:`worker_episodes`)."""
    return worker_episodes(cfg, key) * cfg.collector.num_workers


def cycle_steps(cfg: DictConfig) -> int:
    """Env steps of a cycle, all workers together (whole episodes of ``env.horizon`` steps)."""
    return cycle_episodes(cfg) * cfg.env.horizon


def updates_per_cycle(cfg: DictConfig) -> int:
    """DDPG updates per cycle: ``batches`` per worker (each of the authors' workers ran 40 a
    cycle, SPEC §4), ``batches`` in all with ``collector.split_cycle=true``, or
    ``collector.utd_ratio`` × the cycle's env steps when that is set."""
    if cfg.collector.utd_ratio is None:
        return cfg.batches * (1 if cfg.collector.split_cycle else cfg.collector.num_workers)
    return max(1, round(cfg.collector.utd_ratio * cycle_steps(cfg)))


def anneal_updates(cfg: DictConfig) -> int:
    """The updates PER's β anneal spans: those of ``epochs`` when the run first starts (kept in
    the checkpoint, so a resume with a larger ``epochs`` does not stretch or restart it)."""
    return cfg.epochs * cfg.cycles * updates_per_cycle(cfg)


def per_beta(cfg: DictConfig, updates: int, total: int) -> float:
    """PER's importance exponent: linear from ``beta_init`` to ``beta_final`` over the first
    ``total`` updates (:func:`anneal_updates`), then ``beta_final``."""
    frac = min(1.0, updates / total)
    return cfg.sampler.beta_init + frac * (cfg.sampler.beta_final - cfg.sampler.beta_init)


def resolve_threads(threads) -> int:
    """``threads``: ``auto`` is every core this process may run on (collector workers wait
    while the learner updates, so the updates get them all); an int >= 1 is taken as it is."""
    if threads == "auto":
        return len(os.sched_getaffinity(0))
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads={threads!r}: expected auto or an int >= 1.")
    return threads
