"""The DDPG + HER learner of ``ddpg_her_ebp.py``: actor and critic with their normalisers,
the normaliser update, the clipped-target DDPG loss and its optimiser (the HER baselines' tricks
on TorchRL's ``DDPGLoss``; ``docs/recipe.md``)."""

from __future__ import annotations

import quiet  # noqa: F401  (first: silences gymnasium-robotics' and TorchRL's start-up lines)

# isort: split
# then: it checks MuJoCo before torchrl imports it (an install or GL problem gets a hint)
import torchrl_ebp.envs  # noqa: F401

# isort: split
import copy

import torch
from omegaconf import DictConfig
from tensor_networks import TensorActor, TensorCritic, read
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, AdditiveGaussianModule, EGreedyModule, TanhModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, group_optimizers
from torchrl.objectives.utils import ValueEstimators, distance_loss
from torchrl.objectives.value import TD0Estimator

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


def make_normalizers(cfg: DictConfig, env: TransformedEnv) -> tuple[RunningNormalizer, ...]:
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


def make_actor(cfg: DictConfig, env: TransformedEnv, normalizers, device) -> TensorDictSequential:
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
    cfg: DictConfig, env: TransformedEnv, normalizers, device, *, own_stats: bool = True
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


def make_exploration(cfg: DictConfig, env: TransformedEnv, actor, device) -> TensorDictSequential:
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


def make_agent(cfg: DictConfig, env: TransformedEnv, device, *, own_stats: bool = True):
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


class HERLossMixin:
    """What every HER loss here shares: PER's importance weights ``w`` as ``mean(w·loss)`` (the
    authors' PER code; TorchRL's weighted mean is ``Σ w·loss / Σ w``), and target networks that
    read the online networks' buffers (the normaliser statistics), as the baselines' targets
    share the online ``o_stats``/``g_stats``: ``SoftUpdate`` averages parameters only, so
    unshared target buffers would keep their initial values for ever."""

    def _share_target_buffers(self, *names: str) -> None:
        for name in names:
            online, target = getattr(self, f"{name}_params"), self._modules[f"target_{name}_params"]
            for key, value in online.items(include_nested=True, leaves_only=True):
                if not isinstance(value, nn.Parameter):
                    target.set(key, value)

    def _reduce_loss(self, loss, tensordict=None, *, mask=None, reduction=None, weights=None):
        if weights is None:
            return super()._reduce_loss(loss, tensordict, mask=mask, reduction=reduction)
        return (loss * weights).mean()

    def _make_clipped_td0(self, value_type, hyperparams: dict, value_network):
        """``make_value_estimator``'s body for the clipped TD(0) target of the baselines."""
        if value_type not in (None, ValueEstimators.TD0):
            raise NotImplementedError(
                f"{type(self).__name__} clips TD(0) targets only; got {value_type}."
            )
        hyperparams = dict(hyperparams)
        super().make_value_estimator(clipped_td0(hyperparams.pop("gamma"), value_network))
        if hyperparams:
            raise TypeError(
                f"{type(self).__name__}.make_value_estimator: unexpected {hyperparams}."
            )
        self._forward_value_estimator_keys()
        return self


def clipped_td0(gamma: float, value_network) -> ClippedTD0Estimator:
    """TD(0) with the baselines' clip of the target to ``[-1/(1-γ), 0]``."""
    return ClippedTD0Estimator(
        value_network=value_network, clip_min=-1.0 / (1.0 - gamma), clip_max=0.0, gamma=gamma
    )


class HERDDPGLoss(HERLossMixin, DDPGLoss):
    """``DDPGLoss`` with the three differences of the DDPG in the HER baselines.

    1. The critic target is clipped to ``[-1/(1-γ), 0]``: :meth:`make_value_estimator` installs
       a :class:`ClippedTD0Estimator` (still called as ``loss.make_value_estimator(gamma=γ)``).
    2. The actor loss is ``-mean Q(s, π(s)) + action_l2·mean((π(s)/max_u)²)``.
       ``DDPGLoss.loss_actor`` does not expose the action, so it is rewritten (same steps).
    3. PER's importance weights ``w`` weight the critic loss only, as ``mean(w·δ²)``
       (:class:`HERLossMixin`); the actor loss ignores them.
    4. The target networks read the online networks' normaliser statistics (:class:`HERLossMixin`).

    ``loss_value`` and ``loss_actor`` run the same steps as ``DDPGLoss``'s on networks bound to
    their parameters for good (:func:`bind_params`) instead of swapping the parameters in and
    out on every call (5 % of an update at 1 thread here, 10 % at 2: ``update_paths.py``), and
    call those networks as functions of tensors (:mod:`tensor_networks`: no ``TensorDictModule``
    dispatch); ``tests/test_recipe.py`` checks them against ``DDPGLoss``'s own, bit for bit.

    Output keys: those of ``DDPGLoss`` plus ``action_penalty`` (the penalty before its
    factor; no ``loss_`` prefix: summing every ``loss_*`` key, TorchRL's idiom, counts it once).
    """

    def __init__(
        self, actor_network, value_network, *, action_l2: float, max_action: float, **kwargs
    ):
        super().__init__(actor_network, value_network, delay_actor=True, delay_value=True, **kwargs)
        self.action_l2, self.max_action = action_l2, max_action
        self._share_target_buffers("actor_network", "value_network")
        self._bind()

    def _bind(self) -> None:
        """The four networks an update runs, each holding its parameters (not submodules: the
        state dict stays ``DDPGLoss``'s), and their tensor functions (``_paths``), which the
        losses call. Redone after ``to()`` and ``load_state_dict``; moving
        the loss alone leaves the actor and critic modules (the collectors' policy, the
        normalisers' updates) behind, as with ``DDPGLoss``: build the networks on the device."""
        bound = self.__dict__
        bound["_actor"] = bind_params(self.actor_network, self.actor_network_params, trained=True)
        bound["_critic"] = bind_params(self.value_network, self.value_network_params, trained=True)
        bound["_detached_critic"] = bind_params(
            self.value_network, self.value_network_params.detach(), trained=False
        )
        bound["_target_actor_critic"] = bind_params(
            self.actor_critic, self._target_params(), trained=False
        )
        target_actor, target_critic = bound["_target_actor_critic"].module
        bound["_paths"] = {  # the same networks as functions of tensors (tensor_networks.py)
            "actor": TensorActor(bound["_actor"]),
            "critic": TensorCritic(bound["_critic"]),
            "detached_critic": TensorCritic(bound["_detached_critic"]),
            "target_actor": TensorActor(target_actor),
            "target_critic": TensorCritic(target_critic),
        }

    def _target_params(self) -> TensorDictBase:
        return TensorDict(  # the layout of DDPGLoss._cached_target_params, not cached
            {
                "module": {
                    "0": self.target_actor_network_params,
                    "1": self.target_value_network_params,
                }
            },
            batch_size=self.target_actor_network_params.batch_size,
        )

    def _apply(self, *args, **kwargs):
        out = super()._apply(*args, **kwargs)
        if "_actor" in self.__dict__:  # not during DDPGLoss.__init__
            self._bind()
        return out

    def load_state_dict(self, *args, **kwargs):
        out = super().load_state_dict(*args, **kwargs)
        self._bind()
        return out

    def make_value_estimator(self, value_type=None, **hyperparams):
        return self._make_clipped_td0(value_type, hyperparams, self.actor_critic)

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        weights = self._maybe_get_priority_weight(tensordict)
        paths = self._paths
        critic, target_actor = paths["critic"], paths["target_actor"]
        pred_value = critic(*read(tensordict, critic.in_keys)).squeeze(-1)
        next_obs = read(tensordict, target_actor.in_keys, next_step=True)
        next_value = paths["target_critic"](*next_obs, target_actor(*next_obs))
        target_value = self.value_estimator.value_estimate(
            tensordict, next_value=next_value
        ).squeeze(-1)
        loss = distance_loss(pred_value, target_value, loss_function=self.loss_function)
        td_error = (pred_value - target_value).pow(2).detach()
        tensordict.set(self.tensor_keys.priority, td_error, inplace=True)
        with torch.no_grad():
            metadata = {
                "td_error": td_error,
                "pred_value": pred_value,
                "target_value": target_value,
                "target_value_max": target_value.max(),
                "pred_value_max": pred_value.max(),
            }
        return self._reduce_loss(loss, tensordict, weights=weights), metadata

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        actor = self._paths["actor"]
        obs = read(tensordict, actor.in_keys)
        action = actor(*obs)
        q = self._paths["detached_critic"](*obs, action)
        penalty = (action / self.max_action).pow(2).mean()
        loss = -q.mean() + self.action_l2 * penalty
        return loss, {"action_penalty": penalty.detach()}


def bind_params(module: nn.Module, params: TensorDictBase, *, trained: bool) -> nn.Module:
    """``module`` holding exactly the tensors of ``params`` (TorchRL's functional layout): the
    module itself where it already holds them, else a copy of it with them swapped in for good
    (``trained=False``: a copy whose parameters never require grad, e.g. the targets). In-place
    changes of those tensors (Adam, ``SoftUpdate``, the normaliser updates, a loaded state dict)
    are seen by the bound module."""
    own = TensorDict.from_module(module)
    if set(params.keys(True, True)) == set(own.keys(True, True)) and all(
        _same_tensor(own.get(key), value) for key, value in params.items(True, True)
    ):
        return module
    unregistered = [
        f"{name}.{key}" if name else key
        for name, sub in module.named_modules()
        for key, value in vars(sub).items()
        if isinstance(value, (nn.Module, torch.Tensor)) and not key.startswith("_")
    ]
    if unregistered:  # a copy would freeze them (e.g. a ReadNormalizer's statistics)
        raise ValueError(
            f"bind_params: {type(module).__name__} holds {unregistered} outside its parameters "
            "and buffers; a bound copy would not see their updates. Register them, or build "
            "the critic with own_stats=True."
        )
    bound = copy.deepcopy(module)
    params.to_module(bound)  # no context manager: the swap stays
    if not trained:
        bound.requires_grad_(False)
        return bound
    held = TensorDict.from_module(bound)
    if any(_trained(p) and held.get(key) is not p for key, p in params.items(True, True)):
        raise RuntimeError(  # the optimiser's parameters must be the ones that get the grads
            f"bind_params: a copy of {type(module).__name__} did not take the trained parameters."
        )
    return bound


def _trained(tensor: torch.Tensor) -> bool:
    return isinstance(tensor, nn.Parameter) and tensor.requires_grad


def _same_tensor(held: torch.Tensor, wanted: torch.Tensor) -> bool:
    """A trained parameter must be the very object (the optimiser's); a buffer or a detached
    tensor may be another view of the same memory."""
    if held is wanted or _trained(held) or _trained(wanted):
        return held is wanted
    return (held.data_ptr(), held.shape, held.stride(), held.dtype) == (
        wanted.data_ptr(),
        wanted.shape,
        wanted.stride(),
        wanted.dtype,
    )


def make_loss(cfg: DictConfig, actor, critic, max_action: float):
    """``HERDDPGLoss`` with ``γ`` of the env preset, and its ``SoftUpdate`` (polyak)."""
    loss = HERDDPGLoss(actor, critic, action_l2=cfg.optim.action_l2, max_action=max_action)
    loss.make_value_estimator(gamma=cfg.env.gamma)
    return loss, SoftUpdate(loss, eps=cfg.optim.polyak)


def make_loss_optimizer(cfg: DictConfig, loss, *more: torch.optim.Optimizer):
    """One grouped fused Adam over a TD3Loss's or SACLoss's actor and (stacked) critics, plus
    ``more`` (SAC's temperature): the critics' trained parameters are the loss's stacked copies,
    not the critic module's; the losses' buffers (normaliser statistics, bounds) are left out."""

    def trained(params):
        return [p for p in params.values(True, True) if isinstance(p, nn.Parameter)]

    return group_optimizers(
        torch.optim.Adam(trained(loss.actor_network_params), lr=cfg.optim.actor_lr, fused=True),
        torch.optim.Adam(trained(loss.qvalue_network_params), lr=cfg.optim.critic_lr, fused=True),
        *more,
    )


def make_optimizers(cfg: DictConfig, actor, critic) -> torch.optim.Optimizer:
    """Adam on the actor's and on the critic's parameters (the normaliser buffers are not
    trained), as one optimizer (``group_optimizers``): one ``zero_grad`` and one fused step per
    update."""
    return group_optimizers(
        torch.optim.Adam(actor.parameters(), lr=cfg.optim.actor_lr, fused=True),
        torch.optim.Adam(critic.parameters(), lr=cfg.optim.critic_lr, fused=True),
    )
