"""The learner of ``ddpg_her_ebp.py`` for each ``algo``: DDPG (``agent.py``, ``losses.py``), TD3
(``agent_td3.py``) or SAC (``agent_sac.py``), and the update rule each applies to a relabeled
batch. Every rule returns the same things: the logged means and ``|δ|`` per row (PER's new
priorities). ``compile`` and ``precision`` apply to the rules here (docs/recipe.md, Compile
and precision)."""

from __future__ import annotations

import contextlib
import dataclasses

import torch
from agent import make_agent, max_action
from agent_sac import make_sac
from agent_td3 import make_td3
from losses import make_loss, make_optimizers
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule, SoftUpdate


@dataclasses.dataclass
class Learner:
    """What the loop needs of an algorithm: the loss (its parameters, buffers and targets are
    what a checkpoint saves), the grouped optimiser, the target updater and the update rule."""

    algo: str
    loss_module: LossModule
    optimizer: torch.optim.Optimizer
    target_updater: SoftUpdate
    policy_delay: int = 1  # TD3: the actor is updated on every policy_delay-th update
    precision: str = "fp32"  # bf16: the losses' forward under bfloat16 autocast
    compile: bool = False  # torch.compile of the update rule
    compile_mode: str = "default"

    def __post_init__(self):
        rule = UPDATES[self.algo]
        self._rule = torch.compile(rule, mode=self.compile_mode) if self.compile else rule

    def update(self, batch: TensorDictBase, step: int) -> tuple[dict, torch.Tensor]:
        """One gradient step on ``batch`` ``[B]``, the ``step``-th of the run.

        Returns ``(metrics, abs_td_error [B])`` in float32; metrics are tensors (no host sync).
        """
        metrics, abs_td_error = self._rule(self, batch, step % self.policy_delay == 0)
        if self.precision == "fp32":
            return metrics, abs_td_error
        return {k: v.float() for k, v in metrics.items()}, abs_td_error.float()

    def autocast(self):
        """The context of the losses' forward: bfloat16 autocast on the learner's device with
        ``precision=bf16`` (the parameters, the backward and Adam stay float32)."""
        if self.precision == "fp32":
            return contextlib.nullcontext()
        device = next(self.loss_module.parameters()).device
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)

    @torch.no_grad()
    def abs_td_error(self, batch: TensorDictBase) -> torch.Tensor:
        """``|δ|`` per row of ``batch`` (the max over the critics), for the energy-TD analysis."""
        batch = batch.to(next(self.loss_module.parameters()).device)
        if self.algo == "ddpg":
            return self.loss_module.loss_value(batch)[1]["td_error"].sqrt().reshape(-1)
        if self.algo == "td3":
            return self.loss_module.value_loss(batch)[1]["td_error"].max(0).values.sqrt()
        return self.loss_module.qvalue_v2_loss(batch)[1]["td_error"]


def ddpg_update(learner: Learner, batch, update_actor: bool):
    with learner.autocast():
        loss = learner.loss_module(batch)
    learner.optimizer.zero_grad()
    (loss["loss_actor"] + loss["loss_value"]).backward()
    learner.optimizer.step()
    metrics = dict(
        loss_actor=loss["loss_actor"],
        loss_critic=loss["loss_value"],
        action_l2=loss["action_penalty"],
        q_mean=loss["pred_value"].mean(),
    )
    return metrics, loss["td_error"].sqrt()  # DDPGLoss's td_error is δ²


def td3_update(learner: Learner, batch, update_actor: bool):
    with learner.autocast():
        loss_critic, critic_out = learner.loss_module.value_loss(batch)  # twin critics, clipped
    metrics = dict(loss_critic=loss_critic.detach(), q_mean=critic_out["pred_value"].mean())
    total = loss_critic
    if update_actor:  # delayed: every policy_delay-th update
        with learner.autocast():
            loss_actor, actor_out = learner.loss_module.actor_loss(batch)
        total = total + loss_actor
        metrics.update(loss_actor=loss_actor.detach(), action_l2=actor_out["action_penalty"])
    learner.optimizer.zero_grad()  # the actor's grads stay None between its updates: Adam skips it
    total.backward()
    learner.optimizer.step()
    return metrics, critic_out["td_error"].detach().max(0).values.sqrt()  # δ² per critic


def sac_update(learner: Learner, batch, update_actor: bool):
    with learner.autocast():  # writes |δ| (max over the critics) to batch["td_error"]
        loss = learner.loss_module(batch)
    learner.optimizer.zero_grad()
    (loss["loss_actor"] + loss["loss_qvalue"] + loss["loss_alpha"]).backward()
    learner.optimizer.step()
    metrics = dict(
        loss_actor=loss["loss_actor"].detach(),
        loss_critic=loss["loss_qvalue"].detach(),
        alpha=loss["alpha"],
        entropy=loss["entropy"],
    )
    return metrics, batch["td_error"]


UPDATES = {"ddpg": ddpg_update, "td3": td3_update, "sac": sac_update}


def make_learner(cfg: DictConfig, env: EnvBase, device):
    """The ``cfg.algo.name`` learner, its networks and the normalisers they share.

    Returns:
        ``actor`` (deterministic: test episodes), ``exploration_policy`` (training episodes),
        ``normalizers`` (obs, goal), ``learner``.
    """
    name = cfg.algo.name
    if name == "ddpg":
        actor, critic, exploration_policy, normalizers = make_agent(cfg, env, device)
        loss, target_updater = make_loss(cfg, actor, critic, max_action(env))
        optimizer = make_optimizers(cfg, actor, critic)  # actor and critic Adam, grouped
    elif name in ("td3", "sac"):
        make = make_td3 if name == "td3" else make_sac
        actor, exploration_policy, normalizers, loss, optimizer = make(cfg, env, device)
        target_updater = SoftUpdate(loss, eps=cfg.optim.polyak)
    else:
        raise ValueError(f"algo.name={name!r}: expected one of {sorted(UPDATES)}.")
    delay = cfg.algo.policy_delay if name == "td3" else 1
    learner = Learner(
        name,
        loss,
        optimizer,
        target_updater,
        delay,
        precision=cfg.precision,
        compile=cfg.compile,
        compile_mode=cfg.compile_mode,
    )
    return actor, exploration_policy, normalizers, learner
