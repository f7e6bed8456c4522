"""TD3 + HER (``algo=td3``): TorchRL's ``TD3Loss`` with the HER baselines' tricks of ``agent.py``
and ``losses.py`` (normalisers inside the networks, shared with the targets; the target clip to
``[-1/(1-γ), 0]``; the action penalty; PER weights on the critics only), twin critics, target
smoothing noise and delayed actor updates (``docs/recipe.md``, Algorithms)."""

from __future__ import annotations

import torch
from agent import make_agent, max_action
from losses import HERLossMixin, make_loss_optimizer
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.objectives import TD3Loss


class HERTD3Loss(HERLossMixin, TD3Loss):
    """``TD3Loss`` (two critics, ``min`` of the twin targets, clipped target-policy noise) with:

    1. the critic target clipped to ``[-1/(1-γ), 0]`` (:func:`losses.clipped_td0`; rewards are in
       {-1, 0}, so the clip is sound for the min of the twin targets too);
    2. the actor loss ``-mean Q1(s, π(s)) + action_l2·mean((π(s)/max_u)²)``, reading the first
       critic only (``TD3Loss.actor_loss`` evaluates both and keeps the first);
    3. the squared-error critic loss (``loss_function="l2"``, as DDPG), summed over the critics,
       with PER's weights as ``mean(w·δ²)``; the actor loss ignores them;
    4. the target actor reading the actor's normaliser statistics. The critics read theirs
       through :class:`agent.ReadNormalizer` (built with ``own_stats=False``): TD3Loss stacks a
       copy of the critic's buffers per critic, which a later normaliser update would not reach.

    ``value_loss`` and ``actor_loss`` are called separately by the update (the actor every
    ``policy_delay`` critic updates) on the same critic weights and summed into one step, as the
    DDPG of the HER baselines steps both at once (Fujimoto's TD3 steps the critics first and
    then reads the stepped critic in the actor loss); ``td_error`` is ``δ²`` per critic, ``[2, B]``.
    """

    def __init__(self, actor_network, qvalue_network, *, action_l2: float, **kwargs):
        super().__init__(actor_network, qvalue_network, loss_function="l2", **kwargs)
        self.action_l2 = action_l2
        self._share_target_buffers("actor_network")

    def make_value_estimator(self, value_type=None, **hyperparams):
        return self._make_clipped_td0(value_type, hyperparams, None)  # next value: min of twins

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        td = tensordict.select(*self.actor_network.in_keys, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        action = td.get(self.tensor_keys.action)
        first_critic = self._cached_detach_qvalue_network_params[0]
        with first_critic.to_module(self.qvalue_network, preserve_module_state=False):
            q = self.qvalue_network(td).get(self.tensor_keys.state_action_value)
        penalty = (action / self.max_action).pow(2).mean()
        return -q.mean() + self.action_l2 * penalty, {"action_penalty": penalty.detach()}


def make_td3(cfg: DictConfig, env: EnvBase, device):
    """Actor, twin critics (one module, stacked by the loss), DDPG's exploration, the loss and
    one grouped Adam (actor, critics).

    Returns:
        ``actor, exploration_policy, normalizers, loss, optimizer`` (``make_learner`` adds the
        ``SoftUpdate``).
    """
    actor, critic, exploration_policy, normalizers = make_agent(cfg, env, device, own_stats=False)
    max_u = max_action(env)
    loss = HERTD3Loss(
        actor,
        critic,
        action_l2=cfg.optim.action_l2,
        action_spec=env.action_spec_unbatched.to(device),
        num_qvalue_nets=2,
        policy_noise=cfg.algo.policy_noise * max_u,
        noise_clip=cfg.algo.noise_clip * max_u,
    )
    loss.make_value_estimator(gamma=cfg.env.gamma)
    optimizer = make_loss_optimizer(cfg, loss)
    return actor, exploration_policy, normalizers, loss, optimizer
