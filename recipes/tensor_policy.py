"""The collection policies on the tensor path: ``agent.make_exploration``'s policy (the actor,
its Gaussian noise, its ε-random actions) and the test actors, called by the collectors as one
module that reads ``observation``, ``desired_goal`` and writes ``action``, computed as functions
of tensors over the same modules (:mod:`tensor_networks`), draw for draw.

In a profile of the collection, a policy's ``TensorDictSequential`` took six times as long as its
MLP (its ``TensorDictModule`` dispatches and sub-tensordicts; ``docs/benchmarks.md``, Campaign
mode).
:class:`TensorPolicy` holds the policy as its one submodule, so the collectors' weight sync, the
Ray weight checks and every other user see the same parameters and buffers; the stored frames,
the checkpoints and the random streams are the ``TensorDictSequential``'s
(``tests/test_tensor_policy.py``: actions and frames bit for bit, DDPG, TD3 and SAC).
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensor_networks import TensorActor, TensorGaussianActor, layout_children
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import expand_as_right
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import AdditiveGaussianModule, EGreedyModule, ProbabilisticActor


class TensorPolicy(TensorDictModuleBase):
    """``policy`` (an actor of ``agent.py``/``agent_sac.py``, or ``agent.make_exploration`` of
    one) as ``observation, desired_goal -> action``, honouring ``exploration_type()`` as its
    modules do: ``RANDOM`` (or none set) explores, ``DETERMINISTIC`` acts deterministically
    (a DDPG/TD3 actor is deterministic under any other type too; SAC's ``MEAN``, ``MODE`` are
    refused). A policy of another layout is refused by name (update this file with
    ``agent.py``)."""

    def __init__(self, policy: TensorDictSequential):
        super().__init__()
        self.policy = policy  # registered: weight sync and checks see the policy's own tensors
        actor, exploration = _actor_and_exploration(policy)
        # plain attributes (not submodules): views of ``policy``'s modules, pickled with it
        self.__dict__["_actor"] = _tensor_actor(actor)
        self.__dict__["_exploration"] = exploration
        self._gaussian = isinstance(self._actor, TensorGaussianActor)
        self.in_keys = list(self._actor.in_keys)
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, goal = (tensordict.get(key) for key in self.in_keys)
        kind = exploration_type()
        random = kind in (ExplorationType.RANDOM, None)
        if not random and kind is not ExplorationType.DETERMINISTIC and self._gaussian:
            raise NotImplementedError(
                f"tensor_policy: SAC's actor under ExplorationType.{kind.name}: the tensor path "
                "draws (RANDOM) or acts deterministically (DETERMINISTIC); set "
                "collector.tensor_policy=false."
            )
        tensordict.set(self.out_keys[0], self.act(obs, goal, random))
        return tensordict

    def act(self, obs: torch.Tensor, goal: torch.Tensor, random: bool) -> torch.Tensor:
        """The actor's action (SAC's: its sample where ``random``, else its deterministic
        action), then, for an exploration policy and ``random``, :func:`add_gaussian_noise` and
        :func:`random_actions`, in the modules' order."""
        actor = self._actor
        if self._gaussian:
            action = actor.sample(obs, goal) if random else actor.deterministic(obs, goal)
        else:
            action = actor(obs, goal)
        if random and self._exploration is not None:
            noise, noise_box, egreedy, egreedy_box = self._exploration
            action = add_gaussian_noise(action, noise, noise_box)
            action = random_actions(action, egreedy, egreedy_box)
        return action


def collection_policy(cfg: DictConfig, policy: TensorDictSequential) -> TensorDictModuleBase:
    """``policy`` as the recipe's collectors and evaluations call it: a :class:`TensorPolicy`
    of it with ``collector.tensor_policy=true``, else the ``TensorDictSequential`` itself."""
    return TensorPolicy(policy) if cfg.collector.tensor_policy else policy


def _actor_and_exploration(policy: TensorDictSequential):
    """``(actor, None)`` of an actor; ``(actor, (noise, its box, egreedy, its box))`` of
    ``agent.make_exploration``'s policy."""
    if not _is_exploration(policy):
        return policy, None
    actor, noise, egreedy = layout_children(
        policy,
        (TensorDictSequential, AdditiveGaussianModule, EGreedyModule),
        "exploration policy",
        "tensor_policy",
    )
    if noise.action_key != "action" or egreedy.action_key != "action" or egreedy.action_mask_key:
        raise TypeError("tensor_policy: the exploration modules must act on 'action', unmasked.")
    boxes = [_box(module.spec[module.action_key]) for module in (noise, egreedy)]
    return actor, (noise, boxes[0], egreedy, boxes[1])


def add_gaussian_noise(action: torch.Tensor, noise: AdditiveGaussianModule, box) -> torch.Tensor:
    """``clip(a + σ·N(mean, std²), low, high)``: ``AdditiveGaussianModule``'s draw and its
    spec's projection onto ``box = (low, high)`` (a clamp leaves an action already in bounds
    as it is)."""
    mean, std = noise.mean.expand(action.shape), noise.std.expand(action.shape)
    if not mean.dtype.is_floating_point:
        mean = mean.to(torch.get_default_dtype())
    if not std.dtype.is_floating_point:
        std = std.to(torch.get_default_dtype())
    action = action + torch.normal(mean=mean, std=std).to(action.device) * noise.sigma
    low, high = (bound.to(action.device).expand_as(action) for bound in box)
    return torch.clamp(action, low, high)


def random_actions(action: torch.Tensor, egreedy: EGreedyModule, box) -> torch.Tensor:
    """With probability ``eps`` per step, a uniform action of ``box = (low, high)`` (the
    module's spec) instead of ``action``: ``EGreedyModule``'s draws (the coins, then
    ``Bounded.rand``) in its order."""
    low, high = box
    batch = action.shape[: action.ndim - low.ndim]
    if action.shape[action.ndim - low.ndim :] != low.shape:
        raise ValueError(f"tensor_policy: action shape {action.shape}, spec shape {low.shape}.")
    coin = torch.rand(batch, device=egreedy.eps.device) < egreedy.eps
    uniform = torch.zeros(action.shape, dtype=low.dtype, device=low.device).uniform_()
    uniform = uniform * (high - low) + low
    uniform = torch.where(uniform > high, high, uniform)
    uniform = torch.where(uniform < low, low, uniform)
    return torch.where(expand_as_right(coin, action), uniform.to(action.device), action)


def _box(spec) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` of a continuous ``Bounded`` action spec (fixed: read once)."""
    if not isinstance(spec, Bounded) or not spec.dtype.is_floating_point or -1 in spec.shape:
        raise TypeError(f"tensor_policy: the exploration spec must be a float Bounded; got {spec}.")
    return spec.space.low, spec.space.high


def _tensor_actor(actor: TensorDictSequential) -> TensorActor | TensorGaussianActor:
    if isinstance(actor, ProbabilisticActor):
        return TensorGaussianActor(actor)
    return TensorActor(actor)


def _is_exploration(policy: TensorDictSequential) -> bool:
    """An exploration policy wraps an actor (its first module); an actor starts with its
    normalisers (SAC's: with its network, but it is a ``ProbabilisticActor``)."""
    return (
        isinstance(policy, TensorDictSequential)
        and not isinstance(policy, ProbabilisticActor)
        and isinstance(next(iter(policy.module), None), TensorDictSequential)
    )
