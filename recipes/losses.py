"""The losses of ``ddpg_her_ebp.py``: what the HER losses share (the clipped TD(0) target, PER's
weighting, targets that read the online normalisers), the DDPG loss (``HERDDPGLoss``) and the
optimisers (the HER baselines' tricks on TorchRL's losses; ``docs/recipe.md``)."""

from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensor_networks import TensorActor, TensorCritic, bind_params, read
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import DDPGLoss, SoftUpdate, group_optimizers
from torchrl.objectives.utils import ValueEstimators, distance_loss
from torchrl.objectives.value import TD0Estimator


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
    unshared target buffers would keep their initial values for ever. A loss with a tensor path
    (``_bind`` sets ``_paths``: :mod:`tensor_networks`) binds it again after ``to()`` and
    ``load_state_dict``."""

    def _share_target_buffers(self, *names: str) -> None:
        for name in names:
            online, target = getattr(self, f"{name}_params"), self._modules[f"target_{name}_params"]
            for key, value in online.items(include_nested=True, leaves_only=True):
                if not isinstance(value, nn.Parameter):
                    target.set(key, value)

    def _apply(self, *args, **kwargs):
        out = super()._apply(*args, **kwargs)
        if "_paths" in self.__dict__:  # a loss with a tensor path, after its TorchRL __init__
            self._bind()
        return out

    def load_state_dict(self, *args, **kwargs):
        out = super().load_state_dict(*args, **kwargs)
        if "_paths" in self.__dict__:
            self._bind()
        return out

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
    """``DDPGLoss`` with the four differences of the DDPG in the HER baselines.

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
        losses call. Redone after ``to()`` and ``load_state_dict`` (:class:`HERLossMixin`); moving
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
        """The target parameters, in the layout of ``DDPGLoss._cached_target_params`` (not
        cached). Read from the module registry, as ``_share_target_buffers`` reads them:
        ``__init__`` binds them before :func:`make_loss` associates the ``SoftUpdate``, and
        ``LossModule.__getattr__`` would warn at every run's start that no updater is
        associated yet."""
        actor, value = (
            self._modules[f"target_{n}_params"] for n in ("actor_network", "value_network")
        )
        return TensorDict({"module": {"0": actor, "1": value}}, batch_size=actor.batch_size)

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
