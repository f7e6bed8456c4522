"""SAC + HER (``algo=sac``): TorchRL's ``SACLoss`` (v2: twin critics, no value network) with a
tanh-Gaussian actor and automatic entropy tuning, the normalisers of ``agent.py`` and the PER
weighting of ``losses.py`` (``docs/recipe.md``, Algorithms)."""

from __future__ import annotations

import torch
from agent import make_critic, make_exploration, make_mlp, make_normalizers, normalize_modules
from losses import HERLossMixin, make_loss_optimizer
from omegaconf import DictConfig
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torchrl.envs import TransformedEnv
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import SACLoss


class HERSACLoss(HERLossMixin, SACLoss):
    """``SACLoss`` (v2) with the squared-error critic loss (``loss_function="l2"``) and PER's
    importance weights on the critics only, as ``mean(w·δ²)`` (:class:`losses.HERLossMixin`);
    the actor and the temperature losses ignore them.

    No target clip: the soft value ``min Q' − α·log π`` holds an entropy bonus of either sign,
    so ``[-1/(1-γ), 0]`` is not the range of its returns. The critics read the actor's
    normaliser statistics (:class:`agent.ReadNormalizer`); SAC has no target actor.
    ``td_error`` is ``|δ|``, the max over the critics, ``[B]``.
    """

    def __init__(self, actor_network, qvalue_network, **kwargs):
        super().__init__(actor_network, qvalue_network, loss_function="l2", **kwargs)
        self._weigh_critic = False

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


def make_sac_actor(cfg: DictConfig, env: TransformedEnv, normalizers, device) -> ProbabilisticActor:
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
    return ProbabilisticActor(
        net,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    ).to(device)


def make_sac(cfg: DictConfig, env: TransformedEnv, device):
    """Actor, twin critics, the exploration policy (the actor's own samples, plus DDPG's noise
    and random actions where ``exploration.*`` > 0; the preset sets both to 0), the loss and one
    grouped Adam (actor, critics, ``log α``).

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
