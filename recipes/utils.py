"""Builders and helpers of ``ddpg_her_ebp.py``: env, collectors, replay buffer, agent, loss,
normaliser updates, checkpoints (in the layout of TorchRL's sota-implementations).

Data are flat collector frames, one row per env step (keys: ``docs/DESIGN.md``); ``E`` below is
a number of episodes, ``T`` the horizon, ``B`` a batch size, ``O``/``G``/``A`` the observation,
goal and action sizes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import random
import signal
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import quiet  # noqa: F401  (first: silences gymnasium-robotics' and TorchRL's start-up lines)

# isort: split
# then: it checks MuJoCo before torchrl imports it (an install or GL problem gets a hint)
from torchrl_ebp.envs import UnknownEnvError, make_goal_env

# isort: split
import numpy as np
import torch
from buffer_checkpoint import load_buffer, remove_unlisted, save_buffer
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, AdditiveGaussianModule, EGreedyModule, TanhModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, group_optimizers
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import TD0Estimator

from torchrl_ebp.energy import check_energy_params
from torchrl_ebp.her import goal_steps, uniforms
from torchrl_ebp.normalizers import RunningNormalizer
from torchrl_ebp.per import HindsightPERSampler
from torchrl_ebp.sampler import EnergyPrioritizedSampler
from torchrl_ebp.storage import IndexSelectStorage
from torchrl_ebp.trajectories import episode_starts
from torchrl_ebp.transforms import TrajectoryEnergy

CONFIG_DIR = Path(__file__).parent / "config"
CHECKPOINT = "checkpoint.pt"
# Keys (and groups) a resumed run may change; everything else must match the checkpoint's config.
# Where the workers run is among them: a run started locally may continue on a Ray cluster.
RESUMABLE_KEYS = (
    "resume",
    "run_dir",
    "epochs",
    "device",
    "threads",
    "analysis",
    "collector.backend",
    "ray",
)


def presets(group: str) -> list[str]:
    """The option names of a config group, e.g. ``presets("env")``."""
    return sorted(path.stem for path in (CONFIG_DIR / group).glob("*.yaml"))


def resolve_device(device: str) -> torch.device:
    """``auto`` is CUDA when present, else CPU; an explicit ``cuda`` needs a GPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"device={device} but no CUDA device is available; use device=auto or cpu."
        )
    return device


def seed_everything(seed: int) -> None:
    """Seeds Python's, NumPy's and torch's global RNGs (the envs are seeded per cycle)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# ====================================================================
# Environment
# -----------


def env_maker(env_cfg: DictConfig) -> Callable[[], TransformedEnv]:
    """A picklable :func:`~torchrl_ebp.envs.make_goal_env` for the preset ``env_cfg``, without
    the streaming energy (:func:`make_energy` computes it on the collected episodes).

    Collector processes and Ray actors unpickle it, so it refers to the package only.
    """
    energy = OmegaConf.to_container(env_cfg.energy)
    return functools.partial(make_goal_env, env_cfg.id, energy, stream_energy=False)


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


def make_env(env_cfg: DictConfig) -> TransformedEnv:
    """The preset's env in this process; an unknown ``env.id`` lists the presets."""
    try:
        return env_maker(env_cfg)()
    except UnknownEnvError as err:
        raise ValueError(
            f"env.id={env_cfg.id!r}: {err.__cause__}. "
            f"The presets are env={{{','.join(presets('env'))}}}."
        ) from err


def gym_env(env: TransformedEnv):
    """The unwrapped gymnasium env inside ``make_goal_env``'s env."""
    return env.base_env._env.unwrapped


def check_env(env: TransformedEnv, env_cfg: DictConfig, reward_fn: Callable) -> None:
    """Checks the preset ``env_cfg`` against the live env before any training work.

    Goal size, horizon and ``dt`` must match, the energy slices must fit the goal, and
    ``reward_fn`` must reproduce the env's own ``compute_reward`` on the goals of a random
    episode, on hindsight goals a few steps ahead and on goals moved 1 mm to 1 m away (so
    successes and failures on both sides of the thresholds are compared).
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
    unwrapped = gym_env(env)
    if abs(unwrapped.dt - env_cfg.energy.dt) > 1e-9:
        raise ValueError(
            f"{env_cfg.id} has dt={unwrapped.dt} but env.energy.dt={env_cfg.energy.dt}: {hint}."
        )
    horizon = env.base_env._env.spec.max_episode_steps
    if horizon != env_cfg.horizon:
        raise ValueError(
            f"{env_cfg.id} has episodes of {horizon} steps but env.horizon={env_cfg.horizon}: "
            f"{hint}."
        )
    rollout = env.rollout(env_cfg.horizon, break_when_any_done=False)
    achieved = rollout["next", "achieved_goal"]  # [T, G]
    # the real goals, hindsight goals 1, 2, 4, ... steps ahead, and goals moved away from the
    # achieved position by 1 mm to 1 m: distances on both sides of every threshold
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
    its storage is ``LazyTensorStorage`` reading batches with ``index_select``.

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
    return TensorDictReplayBuffer(
        storage=IndexSelectStorage(cfg.buffer_size), sampler=sampler, batch_size=cfg.batch_size
    )


def _int_at_least(low: int):
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= low, f"an int >= {low}"


def _real_in(low: float, high: float, open_low: bool = False):
    def ok(v) -> bool:
        real = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        return real and (v > low if open_low else v >= low) and v <= high

    if high == math.inf:
        return ok, f"a finite number {'>' if open_low else '>='} {low}"
    return ok, f"a number in {'(' if open_low else '['}{low}, {high}]"


_POSITIVE, _FRACTION = _real_in(0, math.inf, open_low=True), _real_in(0, 1)
_CONFIG_RANGES = {  # key: (predicate, what it expects)
    "seed": _int_at_least(0),
    "epochs": _int_at_least(1),
    "cycles": _int_at_least(1),
    "episodes_per_cycle": _int_at_least(1),
    "batches": _int_at_least(1),
    "eval_episodes": _int_at_least(1),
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
}


def check_config(cfg: DictConfig) -> None:
    """The schedule, HER, optimiser, exploration and normaliser keys, checked before any work:
    a bad value raises ``ValueError`` naming the key and its allowed range."""
    for key, (valid, expected) in _CONFIG_RANGES.items():
        value = OmegaConf.select(cfg, key)
        if not valid(value):
            raise ValueError(f"{key}={value!r}: expected {expected}.")
    hidden = cfg.network.hidden
    if not (len(hidden) and all(_int_at_least(1)[0](width) for width in hidden)):
        raise ValueError(f"network.hidden={list(hidden)!r}: expected a list of ints >= 1.")
    cycle = cfg.collector.num_workers * cfg.episodes_per_cycle * cfg.env.horizon
    if cfg.buffer_size < cycle:
        raise ValueError(
            f"buffer_size={cfg.buffer_size}: smaller than one cycle's {cycle} frames "
            f"(collector.num_workers × episodes_per_cycle × T = {cfg.collector.num_workers} × "
            f"{cfg.episodes_per_cycle} × {cfg.env.horizon}); a cycle would overwrite itself."
        )


def updates_per_cycle(cfg: DictConfig) -> int:
    """DDPG updates per cycle: ``batches`` per worker (each of the authors' workers ran 40 a
    cycle, SPEC §4), or ``collector.utd_ratio`` × the cycle's env steps when that is set."""
    workers = cfg.collector.num_workers
    if cfg.collector.utd_ratio is None:
        return cfg.batches * workers
    steps = workers * cfg.episodes_per_cycle * cfg.env.horizon
    return max(1, round(cfg.collector.utd_ratio * steps))


def anneal_updates(cfg: DictConfig) -> int:
    """The updates PER's β anneal spans: those of ``epochs`` when the run first starts (kept in
    the checkpoint, so a resume with a larger ``epochs`` does not stretch or restart it)."""
    return cfg.epochs * cfg.cycles * updates_per_cycle(cfg)


def per_beta(cfg: DictConfig, updates: int, total: int) -> float:
    """PER's importance exponent: linear from ``beta_init`` to ``beta_final`` over the first
    ``total`` updates (:func:`anneal_updates`), then ``beta_final``."""
    frac = min(1.0, updates / total)
    return cfg.sampler.beta_init + frac * (cfg.sampler.beta_final - cfg.sampler.beta_init)


# ====================================================================
# Agent
# -----


class Rescale(nn.Module):
    """``x / scale``: the critic reads actions in [-1, 1], as the baselines feed ``u / max_u``."""

    def __init__(self, scale: float):
        super().__init__()
        self.scale = scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x / self.scale


def make_mlp(in_features: int, out_features: int, cfg: DictConfig) -> MLP:
    """ReLU MLP with Glorot-uniform weights and zero biases (TF's dense layers in the baselines)."""
    mlp = MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(cfg.network.hidden),
        activation_class=nn.ReLU,
    )
    for layer in mlp.modules():
        if isinstance(layer, nn.Linear):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
    return mlp


def max_action(env: TransformedEnv) -> float:
    """``max_u`` of an action space ``[-max_u, max_u]^A`` (the baselines assume that shape)."""
    low, high = env.action_spec_unbatched.space.low, env.action_spec_unbatched.space.high
    max_u = float(high.max())
    if not (torch.all(high == max_u) and torch.all(low == -max_u)):
        raise ValueError(
            f"the action space must be [-max_u, max_u] in every dimension; got [{low}, {high}]."
        )
    return max_u


def make_agent(cfg: DictConfig, env: TransformedEnv, device: torch.device):
    """Actor, critic and the exploration policy, all reading raw ``observation``/``desired_goal``.

    - actor  ``π(o, g) = max_u·tanh(MLP([ô, ĝ]))``: ``[B, O], [B, G] -> action [B, A]``;
    - critic ``Q(o, g, a) = MLP([ô, ĝ, a/max_u])``: ``-> state_action_value [B, 1]``;
    - exploration: ``π + N(0, (noise_eps·max_u)²)`` clipped to the action bounds, then with
      probability ``random_eps`` a uniform random action (``EGreedyModule`` on a continuous spec).

    ``ô``, ``ĝ`` are :class:`~torchrl_ebp.normalizers.RunningNormalizer` outputs; the two
    normalisers are shared by actor and critic (and, through the loss, their targets).

    Returns:
        ``actor, critic, exploration_policy, (obs_normalizer, goal_normalizer)``.
    """
    action_spec, max_u = env.action_spec_unbatched, max_action(env)
    obs_dim = env.observation_spec["observation"].shape[-1]
    goal_dim = env.observation_spec["desired_goal"].shape[-1]
    action_dim = action_spec.shape[-1]
    norm = dict(
        eps=cfg.normalizer.eps,
        clip_range=cfg.normalizer.clip_range,
        clip_input=cfg.normalizer.clip_obs,
    )
    obs_normalizer, goal_normalizer = (
        RunningNormalizer(obs_dim, **norm),
        RunningNormalizer(goal_dim, **norm),
    )
    normalize = [
        TensorDictModule(obs_normalizer, in_keys=["observation"], out_keys=["observation_norm"]),
        TensorDictModule(goal_normalizer, in_keys=["desired_goal"], out_keys=["desired_goal_norm"]),
    ]
    actor = TensorDictSequential(
        *normalize,
        TensorDictModule(
            make_mlp(obs_dim + goal_dim, action_dim, cfg),
            in_keys=["observation_norm", "desired_goal_norm"],
            out_keys=["action_param"],
        ),
        TanhModule(in_keys=["action_param"], out_keys=["action"], spec=action_spec),
        selected_out_keys=["action"],
    ).to(device)
    critic = TensorDictSequential(
        *normalize,
        TensorDictModule(Rescale(max_u), in_keys=["action"], out_keys=["action_rescaled"]),
        ValueOperator(
            make_mlp(obs_dim + goal_dim + action_dim, 1, cfg),
            in_keys=["observation_norm", "desired_goal_norm", "action_rescaled"],
            out_keys=["state_action_value"],
        ),
        selected_out_keys=["state_action_value"],
    ).to(device)
    exploration_policy = TensorDictSequential(
        actor,
        AdditiveGaussianModule(
            action_spec.to(device),
            sigma_init=1.0,
            sigma_end=1.0,
            std=cfg.exploration.noise_eps * max_u,
            device=device,
        ),
        EGreedyModule(
            action_spec,
            eps_init=float(cfg.exploration.random_eps),
            eps_end=float(cfg.exploration.random_eps),
            device=device,
        ),
    )
    return actor, critic, exploration_policy, (obs_normalizer, goal_normalizer)


@torch.no_grad()
def update_normalizers(normalizers, episodes: TensorDictBase, cfg: DictConfig) -> None:
    """Adds the relabeled transitions of new episodes to the obs and goal statistics.

    As ``store_episode`` in the authors' ``baselines/her/ddpg.py``: ``E·T`` transitions are
    drawn uniformly with replacement from the ``[E·T]`` new episodes, their goals relabeled
    with the training strategy and ratio (``"random"`` draws its goals from the new episodes),
    and ``observation`` and the relabeled ``desired_goal`` update the normalisers.
    """
    obs_normalizer, goal_normalizer = normalizers
    done = episodes["next", "done"].reshape(-1)
    n = done.numel()
    first = episode_starts(done)
    rows = torch.arange(n)
    start = torch.cummax(
        torch.where(first, rows, 0), 0
    ).values  # [n] first row of each row's episode
    end = torch.flip(torch.cummin(torch.flip(torch.where(done, rows, n), (0,)), 0).values, (0,))
    drawn = torch.randint(n, (n,))
    step, length = drawn - start[drawn], (end - start + 1)[drawn]
    coin, uniform = uniforms((2, n))
    if cfg.her.strategy == "random":
        source = torch.randint(n, (n,))
    else:
        source = start[drawn] + goal_steps(step, length, cfg.her.strategy, uniform)
    goal = torch.where(
        (coin < cfg.her.ratio).unsqueeze(-1),
        episodes["next", "achieved_goal"][source],
        episodes["desired_goal"][drawn],
    )
    obs_normalizer.update(episodes["observation"][drawn])
    goal_normalizer.update(goal)


# ====================================================================
# Loss
# ----


class ClippedTD0Estimator(TD0Estimator):
    """TD(0) target ``r + γ·Q'(s', π'(s'))`` clipped to ``[clip_min, clip_max]``.

    The HER baselines clip the critic target to ``[-1/(1-γ), 0]``, the range of returns of
    rewards in {-1, 0}. TorchRL's estimators do not clip; overriding ``value_estimate`` keeps
    the rest of ``TD0Estimator`` (keys, target params, terminal masking) as it is.
    """

    def __init__(self, *, clip_min: float, clip_max: float, **kwargs):
        super().__init__(**kwargs)
        self.clip_min, self.clip_max = clip_min, clip_max

    def value_estimate(self, tensordict, target_params=None, next_value=None, **kwargs):
        target = super().value_estimate(
            tensordict, target_params=target_params, next_value=next_value, **kwargs
        )
        return target.clamp(self.clip_min, self.clip_max)


class HERDDPGLoss(DDPGLoss):
    """``DDPGLoss`` with the three differences of the DDPG in the HER baselines.

    1. The critic target is clipped to ``[-1/(1-γ), 0]``: :meth:`make_value_estimator` installs
       a :class:`ClippedTD0Estimator` (still called as ``loss.make_value_estimator(gamma=γ)``).
    2. The actor loss is ``-mean Q(s, π(s)) + action_l2·mean((π(s)/max_u)²)``.
       ``DDPGLoss.loss_actor`` does not expose the action, so it is rewritten (same steps).
    3. PER's importance weights ``w`` weight the critic loss only, as ``mean(w·δ²)`` like the
       authors' PER code (TorchRL's weighted mean is ``Σ w·δ² / Σ w``); the actor loss ignores them.
    4. The target networks read the online networks' buffers, i.e. the normaliser statistics,
       as the baselines' target networks share the online ``o_stats``/``g_stats``.
       ``SoftUpdate`` averages parameters only, so unshared target buffers would keep their
       initial values for ever.

    Output keys: those of ``DDPGLoss`` plus ``action_penalty`` (the penalty before its
    factor; no ``loss_`` prefix: summing every ``loss_*`` key, TorchRL's idiom, counts it once).
    """

    def __init__(
        self, actor_network, value_network, *, action_l2: float, max_action: float, **kwargs
    ):
        super().__init__(actor_network, value_network, delay_actor=True, delay_value=True, **kwargs)
        self.action_l2, self.max_action = action_l2, max_action
        for name in ("actor_network", "value_network"):
            online, target = getattr(self, f"{name}_params"), self._modules[f"target_{name}_params"]
            for key, value in online.items(include_nested=True, leaves_only=True):
                if not isinstance(value, nn.Parameter):
                    target.set(key, value)

    def make_value_estimator(self, value_type=None, **hyperparams):
        if value_type not in (None, ValueEstimators.TD0):
            raise NotImplementedError(
                f"{type(self).__name__} clips TD(0) targets only; got {value_type}."
            )
        gamma = hyperparams["gamma"]
        estimator = ClippedTD0Estimator(
            value_network=self.actor_critic,
            clip_min=-1.0 / (1.0 - gamma),
            clip_max=0.0,
            **hyperparams,
        )
        super().make_value_estimator(estimator)
        self._forward_value_estimator_keys()
        return self

    def _reduce_loss(self, loss, tensordict=None, *, mask=None, reduction=None, weights=None):
        if weights is None:
            return super()._reduce_loss(loss, tensordict, mask=mask, reduction=reduction)
        return (loss * weights).mean()

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        td = tensordict.select(
            *self.actor_in_keys, *self.value_exclusive_keys, strict=False
        ).detach()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        action = td.get(self.actor_network.out_keys[0])
        with self._cached_detached_value_params.to_module(
            self.value_network, preserve_module_state=False
        ):
            td = self.value_network(td)
        penalty = (action / self.max_action).pow(2).mean()
        loss = -td.get(self.tensor_keys.state_action_value).mean() + self.action_l2 * penalty
        return loss, {"action_penalty": penalty.detach()}


def make_loss(cfg: DictConfig, actor, critic, max_action: float):
    """``HERDDPGLoss`` with ``γ`` of the env preset, and its ``SoftUpdate`` (polyak)."""
    loss = HERDDPGLoss(actor, critic, action_l2=cfg.optim.action_l2, max_action=max_action)
    loss.make_value_estimator(gamma=cfg.env.gamma)
    return loss, SoftUpdate(loss, eps=cfg.optim.polyak)


def make_optimizers(cfg: DictConfig, actor, critic) -> torch.optim.Optimizer:
    """Adam on the actor's and on the critic's parameters (the normaliser buffers are not
    trained), as one optimizer (``group_optimizers``): one ``zero_grad`` and one fused step per
    update."""
    return group_optimizers(
        torch.optim.Adam(actor.parameters(), lr=cfg.optim.actor_lr, fused=True),
        torch.optim.Adam(critic.parameters(), lr=cfg.optim.critic_lr, fused=True),
    )


def resolve_threads(threads) -> int:
    """``threads``: ``auto`` is every core this process may run on (collector workers wait
    while the learner updates, so the updates get them all); an int >= 1 is taken as it is."""
    if threads == "auto":
        return len(os.sched_getaffinity(0))
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads={threads!r}: expected auto or an int >= 1.")
    return threads


# ====================================================================
# Bookkeeping, logging, checkpoints
# ---------------------------------


@dataclasses.dataclass
class Progress:
    """Where the run is (saved in every checkpoint) and the sums of the epoch so far."""

    epoch: int = 0  # completed epochs
    cycle: int = 0  # completed cycles of the current epoch
    env_steps: int = 0
    episodes: int = 0
    updates: int = 0
    elapsed: float = 0.0  # wall time of the previous sessions, seconds
    # energy E_traj of every episode collected so far that is still in the buffer
    episode_energy: torch.Tensor = dataclasses.field(default_factory=lambda: torch.zeros(0))
    epoch_sums: dict = dataclasses.field(default_factory=dict)
    anneal_updates: int = 0  # PER's β anneal budget, fixed at the first start (anneal_updates)
    buffer: dict | None = None  # the manifest of the buffer's last checkpoint (buffer_checkpoint)

    def state_dict(self) -> dict:
        """Plain values (sums as floats), loadable on any device with ``Progress(**state)``."""
        state = dataclasses.asdict(self)
        state["epoch_sums"] = {
            key: (float(total), count) for key, (total, count) in self.epoch_sums.items()
        }
        return state

    def add(self, **values: float | torch.Tensor) -> None:
        """Adds to the epoch's sums; tensors stay tensors (no device sync per update)."""
        for key, value in values.items():
            if isinstance(value, torch.Tensor):
                value = value.detach()
            total, count = self.epoch_sums.get(key, (0.0, 0))
            self.epoch_sums[key] = (total + value, count + 1)

    def means(self) -> dict[str, float]:
        return {key: float(total) / count for key, (total, count) in self.epoch_sums.items()}

    def add_episodes(self, episodes: TensorDictBase, buffer_episodes: int) -> None:
        """Counters, train success and buffer energies from ``[E·T]`` new frames.

        The buffer is a FIFO of whole episodes of ``T`` steps, so it holds the last
        ``buffer_episodes = buffer_size // T`` of them.
        """
        done = episodes["next", "done"].reshape(-1)
        self.env_steps += done.numel()
        self.episodes += int(done.sum())
        self.add(train_success=episodes["next", "is_success"].reshape(-1)[done].double().mean())
        energy = episodes["next", "trajectory_energy"].reshape(-1)[done]
        self.episode_energy = torch.cat([self.episode_energy, energy])[-buffer_episodes:]


def prepare_run_dir(cfg: DictConfig) -> tuple[Path, dict | None]:
    """The run directory and, with ``resume=PATH``, its checkpoint, checked against ``cfg``.

    Raises before any work when ``resume`` has no checkpoint or a different config, and when a
    fresh run would overwrite one. Writes nothing: the run writes ``run_dir/config.yaml`` once
    every check has passed, just before it starts.
    """
    if cfg.resume is None:
        run_dir = Path(cfg.run_dir)
        if (run_dir / CHECKPOINT).exists():
            raise FileExistsError(
                f"run_dir={run_dir} already holds a checkpoint: pass resume={run_dir} to continue "
                "it, or choose another run_dir."
            )
        if (run_dir / "config.yaml").exists():
            raise FileExistsError(
                f"run_dir={run_dir} holds the config.yaml of a run that stopped before its first "
                "checkpoint: delete the directory or choose another run_dir."
            )
        return run_dir, None
    run_dir = Path(cfg.resume)
    if not (run_dir / CHECKPOINT).is_file():
        what = "does not exist" if not run_dir.exists() else f"has no {CHECKPOINT}"
        raise FileNotFoundError(f"resume={run_dir} {what}: pass the run_dir of an earlier run.")
    checkpoint = torch.load(run_dir / CHECKPOINT, map_location="cpu", weights_only=False)
    if "buffer_dir" in checkpoint or "optimizers" in checkpoint:
        raise ValueError(
            f"resume={run_dir}: this checkpoint was written by the recipe before 2026-12-15 (a "
            "whole-buffer dump and two optimizers), which this version does not read. Resume it "
            "with that version (git worktree add ../recipe-old 5811a5f) or start a new run."
        )
    done = checkpoint["progress"]["epoch"]
    if done >= cfg.epochs:
        raise ValueError(
            f"resume={run_dir}: the run has finished its {done} epochs; pass epochs=N > {done} "
            "to extend it."
        )
    saved, now = checkpoint["config"], OmegaConf.to_container(cfg, resolve=True)
    diff = [
        f"{key}: {saved_value!r} (checkpoint) != {now_value!r} (now)"
        for key, saved_value, now_value in _flat_diff(saved, now)
        if not any(key == k or key.startswith(f"{k}.") for k in RESUMABLE_KEYS)
    ]
    if diff:
        raise ValueError(
            f"resume={run_dir}: the config does not match the checkpoint's "
            f"({run_dir / 'config.yaml'}); "
            f"only {', '.join(RESUMABLE_KEYS)} may change:\n  " + "\n  ".join(diff)
        )
    return run_dir, checkpoint


def _flat_diff(a: dict, b: dict, prefix: str = ""):
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            yield from _flat_diff(x, y, f"{prefix}{key}.")
        elif x != y:
            yield f"{prefix}{key}", x, y


def save_checkpoint(
    run_dir: Path, cfg: DictConfig, progress: Progress, loss, optimizer, rb, logger
) -> None:
    """Learner, optimiser (normaliser stats are loss buffers), buffer, RNG states, counters.

    The buffer's new rows since the last checkpoint, its sampler and its writer go to
    ``run_dir/buffer`` (:mod:`buffer_checkpoint`: every env step is stored once, so the rows
    written are ``progress.env_steps``); ``checkpoint.pt``, which lists them, is replaced
    atomically once they are complete, so a crash while saving leaves the previous checkpoint
    and its files usable.
    """
    progress.buffer = save_buffer(rb, run_dir, progress.env_steps, progress.buffer)
    state = dict(
        config=OmegaConf.to_container(cfg, resolve=True),
        progress=progress.state_dict(),
        loss=loss.state_dict(),
        optimizer=optimizer.state_dict(),
        logger=logger.state_dict(),
        rng=dict(
            torch=torch.get_rng_state(),
            numpy=np.random.get_state(),
            python=random.getstate(),
            cuda=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        ),
    )
    torch.save(state, run_dir / f"{CHECKPOINT}.tmp")
    os.replace(run_dir / f"{CHECKPOINT}.tmp", run_dir / CHECKPOINT)
    remove_unlisted(run_dir, progress.buffer)


def load_checkpoint(run_dir: Path, checkpoint: dict, loss, optimizer, rb) -> Progress:
    """Restores what :func:`save_checkpoint` wrote; returns the progress to continue from."""
    loss.load_state_dict(checkpoint["loss"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    progress = Progress(**checkpoint["progress"])
    if not progress.anneal_updates:  # a checkpoint from before the budget was kept: its config's
        progress.anneal_updates = anneal_updates(OmegaConf.create(checkpoint["config"]))
    load_buffer(rb, run_dir, progress.buffer)
    rng = checkpoint["rng"]
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    if rng["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    return progress


class GracefulInterrupt:
    """Ctrl-C (SIGINT) or SIGTERM asks the run to stop at the end of the current cycle.

    The loop then checkpoints and exits, so a resumed run continues with nothing lost or
    repeated. A second Ctrl-C aborts at once (without a checkpoint). Collector workers are
    started under :meth:`ignored` so that the terminal's Ctrl-C does not kill them mid-batch.
    """

    def __init__(self):
        self.requested = False

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            f"\n{signal.Signals(signum).name}: stopping after this cycle and checkpointing "
            "(Ctrl-C again to abort without a checkpoint).",
            flush=True,
        )

    @contextmanager
    def ignored(self):
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)

    def install(self) -> None:
        signal.signal(signal.SIGINT, self._handler)
        signal.signal(signal.SIGTERM, self._handler)
