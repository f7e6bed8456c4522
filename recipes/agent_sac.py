"""SAC + HER (``algo=sac``): TorchRL's ``SACLoss`` (v2: twin critics, no value network) with a
tanh-Gaussian actor and automatic entropy tuning, the normalisers of ``agent.py``, the PER
weighting of ``losses.py`` and a tensor path like DDPG's (``docs/recipe.md``, Algorithms)."""

from __future__ import annotations

import torch
from agent import make_critic, make_exploration, make_mlp, make_normalizers, normalize_modules
from losses import HERLossMixin, make_loss_optimizer
from omegaconf import DictConfig
from tensor_networks import TensorGaussianActor, TensorTwinCritics, bind_params, read
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import SACLoss
from torchrl.objectives.utils import distance_loss


class HERSACLoss(HERLossMixin, SACLoss):
    """``SACLoss`` (v2) with the squared-error critic loss (``loss_function="l2"``) and PER's
    importance weights on the critics only, as ``mean(w·δ²)`` (:class:`losses.HERLossMixin`);
    the actor and the temperature losses ignore them.

    No target clip: the soft value ``min Q' − α·log π`` holds an entropy bonus of either sign,
    so ``[-1/(1-γ), 0]`` is not the range of its returns. The critics read the actor's
    normaliser statistics (:class:`agent.ReadNormalizer`); SAC has no target actor.
    ``td_error`` is ``|δ|``, the max over the critics, ``[B]``.

    :meth:`forward` runs ``SACLoss.forward``'s steps and draws, in its order, on the networks
    as functions of tensors (:mod:`tensor_networks`: the actor bound to its parameters, the
    twin critics as batched products), without the ``TensorDict`` dispatch of each network call;
    ``tests/test_algos.py`` checks it against ``SACLoss.forward``, bit for bit. The other
    methods (``qvalue_v2_loss``: the energy-TD analysis) are ``SACLoss``'s own, and so is the
    forward on a batch of more than one dimension or with ``skip_done_states``, a ``reduction``
    other than ``"mean"`` or ``average_rewards`` (:meth:`_tensor_path_applies`).
    """

    def __init__(self, actor_network, qvalue_network, **kwargs):
        super().__init__(actor_network, qvalue_network, loss_function="l2", **kwargs)
        self._weigh_critic = False
        self._bind()

    def _bind(self) -> None:
        """The actor holding its parameters and the tensor functions (``_paths``) of both
        networks; redone after ``to()`` and ``load_state_dict`` (:class:`losses.HERLossMixin`)."""
        actor = TensorGaussianActor(
            bind_params(self.actor_network, self.actor_network_params, trained=True)
        )
        critics = TensorTwinCritics(self.qvalue_network)
        if critics.in_keys[:2] != actor.in_keys:
            raise TypeError(
                f"HERSACLoss: the critics read {critics.in_keys[:2]} where the actor reads "
                f"{actor.in_keys}; the tensor path passes the actor's inputs to both."
            )
        self.__dict__["_paths"] = {"actor": actor, "critics": critics}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._tensor_path_applies(tensordict):
            return super().forward(tensordict)  # SACLoss's own steps, e.g. on a [T, B] batch
        actor, critics = self._paths["actor"], self._paths["critics"]
        obs, goal, action = read(tensordict, critics.in_keys)
        target = self._soft_td_target(tensordict)  # SACLoss draws a' first, then ã
        pred = critics(self.qvalue_network_params, obs, goal, action).squeeze(-1)  # [K, B]
        td_error = abs(pred - target)
        loss_qvalue = distance_loss(
            pred, target.expand_as(pred), loss_function=self.loss_function
        ).sum(0)
        weights = super()._maybe_get_priority_weight(tensordict)  # the critics' only
        loss_qvalue = self._reduce_loss(loss_qvalue, tensordict, weights=weights)

        new_action, log_prob = actor(obs, goal)
        q = critics(self._cached_detached_qvalue_params, obs, goal, new_action)
        loss_actor = self._reduce_loss(self._alpha * log_prob - q.min(0)[0].squeeze(-1), tensordict)
        log_prob = log_prob.detach()
        loss_alpha = self._reduce_loss(self._alpha_loss(log_prob), tensordict)
        tensordict.set(self.tensor_keys.priority, td_error.detach().max(0)[0])
        out = {"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "loss_alpha": loss_alpha}
        out.update(alpha=self._alpha, entropy=(-log_prob).mean())
        return TensorDict(out, batch_size=[])

    def _tensor_path_applies(self, tensordict: TensorDictBase) -> bool:
        """The tensor path reproduces ``SACLoss.forward`` on a flat ``[B]`` batch with the
        recipe's settings; any other batch shape or option runs ``SACLoss``'s own forward."""
        return (
            tensordict.ndim == 1
            and not self.skip_done_states
            and self.reduction == "mean"
            and not getattr(self.value_estimator, "average_rewards", False)
        )

    @torch.no_grad()
    def _soft_td_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``r + γ·min_k (Q'_k(s', a') − α·log π(a'|s'))``, ``a' ~ π(·|s')``: ``[B]``."""
        actor, critics = self._paths["actor"], self._paths["critics"]
        next_obs = read(tensordict, actor.in_keys, next_step=True)
        next_action, next_log_prob = actor(*next_obs)
        next_q = critics(self.target_qvalue_network_params, *next_obs, next_action)
        next_value = (next_q - self._alpha * next_log_prob.unsqueeze(-1)).min(0)[0]
        return self.value_estimator.value_estimate(tensordict, next_value=next_value).squeeze(-1)

    def _maybe_get_priority_weight(self, tensordict):
        if not self._weigh_critic:
            return None
        return super()._maybe_get_priority_weight(tensordict)

    def qvalue_v2_loss(self, tensordict):
        self._weigh_critic = True
        try:
            return super().qvalue_v2_loss(tensordict)
        finally:
            self._weigh_critic = False


def make_sac_actor(cfg: DictConfig, env: EnvBase, normalizers, device) -> ProbabilisticActor:
    """``a = max_u·tanh(u)``, ``u ~ N(μ(ô, ĝ), σ(ô, ĝ)²)``: one MLP gives ``[μ, σ]``
    (``NormalParamExtractor``: σ by a biased softplus). Deterministic (test) actions are
    ``max_u·tanh(μ)``."""
    spec = env.action_spec_unbatched.to(device)  # the bounds of TanhNormal, on the device
    action_dim = spec.shape[-1]
    net = TensorDictSequential(
        *normalize_modules(normalizers),
        TensorDictModule(
            make_mlp(sum(n.size for n in normalizers), 2 * action_dim, cfg),
            in_keys=["observation_norm", "desired_goal_norm"],
            out_keys=["loc_scale"],
        ),
        TensorDictModule(NormalParamExtractor(), in_keys=["loc_scale"], out_keys=["loc", "scale"]),
    )
    actor = ProbabilisticActor(
        net,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    )
    # as DDPG's actor: a call writes the action only (the collectors store what it writes)
    return actor.select_out_keys(*actor.module[-1].out_keys).to(device)


def make_sac(cfg: DictConfig, env: EnvBase, device):
    """Actor, twin critics, the exploration policy (the actor's own samples, plus DDPG's noise
    and random actions where ``exploration.*`` > 0; the preset: 30 % random actions), the loss
    and one grouped Adam (actor, critics, ``log α``).

    Returns:
        ``actor, exploration_policy, normalizers, loss, optimizer`` (``make_learner`` adds the
        ``SoftUpdate``).
    """
    normalizers = make_normalizers(cfg, env)
    actor = make_sac_actor(cfg, env, normalizers, device)
    critic = make_critic(cfg, env, normalizers, device, own_stats=False)
    target_entropy = cfg.algo.target_entropy
    loss = HERSACLoss(
        actor,
        critic,
        num_qvalue_nets=2,
        alpha_init=cfg.algo.alpha_init,
        target_entropy=target_entropy if target_entropy == "auto" else float(target_entropy),
        action_spec=env.action_spec_unbatched.to(device),
    )
    loss.make_value_estimator(gamma=cfg.env.gamma)
    alpha_optimizer = torch.optim.Adam([loss.log_alpha], lr=cfg.algo.alpha_lr, fused=True)
    optimizer = make_loss_optimizer(cfg, loss, alpha_optimizer)
    exploration_policy = make_exploration(cfg, env, actor, device)
    return actor, exploration_policy, normalizers, loss, optimizer
