"""The networks of the DDPG + HER learner of ``ddpg_her_ebp.py``: actor and critic with their
normalisers, the exploration policy and the normaliser update (the HER baselines' choices on
TorchRL's modules; the losses are in ``losses.py``; ``docs/recipe.md``)."""

from __future__ import annotations

import quiet  # noqa: F401  (first: silences gymnasium-robotics' and TorchRL's start-up lines)

# isort: split
# then: it checks MuJoCo before torchrl imports it (an install or GL problem gets a hint)
import torchrl_ebp.envs  # noqa: F401

# isort: split
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MLP, AdditiveGaussianModule, EGreedyModule, TanhModule, ValueOperator

from torchrl_ebp.her import goal_steps, uniforms
from torchrl_ebp.normalizers import RunningNormalizer
from torchrl_ebp.trajectories import episode_starts


class Rescale(nn.Module):
    """``x / scale``: the critic reads actions in [-1, 1], as the baselines feed ``u / max_u``."""

    def __init__(self, scale: float):
        super().__init__()
        self.scale = scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x / self.scale


INITS = ("xavier", "default")


def make_mlp(in_features: int, out_features: int, cfg: DictConfig) -> MLP:
    """ReLU MLP; ``network.init=xavier``: Glorot-uniform weights and zero biases, every layer
    (TF's dense layers in the baselines); ``default``: PyTorch's ``nn.Linear`` init, as the
    public PyTorch ports keep (weights about 1.7× smaller, small random biases)."""
    init = cfg.network.get("init", "xavier")
    if init not in INITS:
        raise ValueError(f"network.init={init!r}: expected one of {', '.join(INITS)}.")
    mlp = MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(cfg.network.hidden),
        activation_class=nn.ReLU,
    )
    if init == "xavier":
        for layer in mlp.modules():
            if isinstance(layer, nn.Linear):
                nn.init.xavier_uniform_(layer.weight)
                nn.init.zeros_(layer.bias)
    return mlp


def max_action(env: EnvBase) -> float:
    """``max_u`` of an action space ``[-max_u, max_u]^A`` (the baselines assume that shape)."""
    low, high = env.action_spec_unbatched.space.low, env.action_spec_unbatched.space.high
    max_u = float(high.max())
    if not (torch.all(high == max_u) and torch.all(low == -max_u)):
        raise ValueError(
            f"the action space must be [-max_u, max_u] in every dimension; got [{low}, {high}]."
        )
    return max_u


def make_normalizers(cfg: DictConfig, env: EnvBase) -> tuple[RunningNormalizer, ...]:
    """The obs and goal :class:`~torchrl_ebp.normalizers.RunningNormalizer` of ``env``."""
    norm = dict(
        eps=cfg.normalizer.eps,
        clip_range=cfg.normalizer.clip_range,
        clip_input=cfg.normalizer.clip_obs,
    )
    obs_dim = env.observation_spec["observation"].shape[-1]
    goal_dim = env.observation_spec["desired_goal"].shape[-1]
    return RunningNormalizer(obs_dim, **norm), RunningNormalizer(goal_dim, **norm)


class ReadNormalizer(nn.Module):
    """Applies a normaliser that another module (the actor) owns, without registering it.

    TD3Loss and SACLoss keep one stacked copy of the critic's parameters *and buffers* per
    critic; normaliser statistics copied that way would never see a later update. A critic
    built with ``own_stats=False`` reads the live statistics through this instead.
    """

    def __init__(self, normalizer: RunningNormalizer):
        super().__init__()
        self.__dict__["normalizer"] = normalizer  # a plain attribute: not a submodule

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalizer(x)


def normalize_modules(normalizers, *, own_stats: bool = True) -> list[TensorDictModule]:
    """``observation -> observation_norm``, ``desired_goal -> desired_goal_norm``."""
    obs_normalizer, goal_normalizer = (
        normalizers if own_stats else [ReadNormalizer(n) for n in normalizers]
    )
    return [
        TensorDictModule(obs_normalizer, in_keys=["observation"], out_keys=["observation_norm"]),
        TensorDictModule(goal_normalizer, in_keys=["desired_goal"], out_keys=["desired_goal_norm"]),
    ]


def make_actor(cfg: DictConfig, env: EnvBase, normalizers, device) -> TensorDictSequential:
    """``π(o, g) = max_u·tanh(MLP([ô, ĝ]))``: ``[B, O], [B, G] -> action [B, A]``."""
    action_spec = env.action_spec_unbatched
    in_features = sum(n.size for n in normalizers)
    return TensorDictSequential(
        *normalize_modules(normalizers),
        TensorDictModule(
            make_mlp(in_features, action_spec.shape[-1], cfg),
            in_keys=["observation_norm", "desired_goal_norm"],
            out_keys=["action_param"],
        ),
        TanhModule(in_keys=["action_param"], out_keys=["action"], spec=action_spec),
        selected_out_keys=["action"],
    ).to(device)


def make_critic(
    cfg: DictConfig, env: EnvBase, normalizers, device, *, own_stats: bool = True
) -> TensorDictSequential:
    """``Q(o, g, a) = MLP([ô, ĝ, a/max_u])``: ``-> state_action_value [B, 1]``.

    ``own_stats=False`` (TD3, SAC): the normalisers are read, not registered
    (:class:`ReadNormalizer`), so the critic's only state is its MLP.
    """
    in_features = sum(n.size for n in normalizers) + env.action_spec_unbatched.shape[-1]
    return TensorDictSequential(
        *normalize_modules(normalizers, own_stats=own_stats),
        TensorDictModule(
            Rescale(max_action(env)), in_keys=["action"], out_keys=["action_rescaled"]
        ),
        ValueOperator(
            make_mlp(in_features, 1, cfg),
            in_keys=["observation_norm", "desired_goal_norm", "action_rescaled"],
            out_keys=["state_action_value"],
        ),
        selected_out_keys=["state_action_value"],
    ).to(device)


def make_exploration(cfg: DictConfig, env: EnvBase, actor, device) -> TensorDictSequential:
    """``actor + N(0, (noise_eps·max_u)²)`` clipped to the action bounds, then with probability
    ``random_eps`` a uniform random action (``EGreedyModule`` on a continuous spec)."""
    action_spec = env.action_spec_unbatched
    return TensorDictSequential(
        actor,
        AdditiveGaussianModule(
            action_spec.to(device),
            sigma_init=1.0,
            sigma_end=1.0,
            std=cfg.exploration.noise_eps * max_action(env),
            device=device,
        ),
        EGreedyModule(
            action_spec,
            eps_init=float(cfg.exploration.random_eps),
            eps_end=float(cfg.exploration.random_eps),
            device=device,
        ),
    )


def make_agent(cfg: DictConfig, env: EnvBase, device, *, own_stats: bool = True):
    """Actor, critic and the exploration policy, all reading raw ``observation``/``desired_goal``
    (:func:`make_actor`, :func:`make_critic`, :func:`make_exploration`).

    ``ô``, ``ĝ`` are :class:`~torchrl_ebp.normalizers.RunningNormalizer` outputs; the two
    normalisers are shared by actor and critic (and, through the loss, their targets).

    Returns:
        ``actor, critic, exploration_policy, (obs_normalizer, goal_normalizer)``.
    """
    normalizers = make_normalizers(cfg, env)
    actor = make_actor(cfg, env, normalizers, device)
    critic = make_critic(cfg, env, normalizers, device, own_stats=own_stats)
    return actor, critic, make_exploration(cfg, env, actor, device), normalizers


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
