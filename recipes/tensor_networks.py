"""The networks of the DDPG and SAC losses' hot path: the recipe's actors and critics
(``agent.make_actor``, ``agent_sac.make_sac_actor``, ``agent.make_critic``) bound to the loss's
parameters for good (:func:`bind_params`, not swapped in per call) and called as functions of
tensors (:class:`TensorActor`, :class:`TensorGaussianActor`, :class:`TensorCritic`,
:class:`TensorTwinCritics`): the same modules, parameters and products, without the
``TensorDictModule`` dispatches of each ``TensorDictSequential`` call (≈ 0.2 ms a network call
here: docs/benchmarks.md, The tensor path).

The collectors, the checkpoints and every other user keep the ``TensorDictSequential``s; a
network of another layout is refused by name, so a change to ``agent.py`` fails loudly here
(``tests/test_recipe.py`` and ``tests/test_algos.py`` check the losses bit for bit against
``DDPGLoss``'s and ``SACLoss``'s own).
"""

from __future__ import annotations

import copy
import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torch.nn.functional import softplus
from torchrl.modules import MLP, SafeProbabilisticModule, TanhModule, TanhNormal, ValueOperator
from torchrl.modules.distributions.utils import safetanh_noeps


def layout_children(
    network: TensorDictSequential, kinds: tuple, role: str, owner: str = "tensor_networks"
) -> list:
    """The modules of ``network``, checked to be of ``kinds`` in that order (else a TypeError
    naming ``role``, the layout found and the file, ``owner``, to update with ``agent.py``)."""
    children = list(network.module) if isinstance(network, TensorDictSequential) else []
    layout = [type(child).__name__ for child in children]
    if len(children) != len(kinds) or not all(map(isinstance, children, kinds)):
        raise TypeError(
            f"{owner}: the {role} is not agent.py's layout "
            f"({', '.join(k.__name__ for k in kinds)}); got [{', '.join(layout)}]. Update "
            f"{owner}.py with agent.py."
        )
    return children


class TensorActor:
    """``π(o, g) = low + (high − low)·(tanh(MLP(ô, ĝ)) + 1)/2``: TanhModule's steps."""

    def __init__(self, actor: TensorDictSequential):
        obs, goal, mlp, tanh = layout_children(
            actor, (TensorDictModule, TensorDictModule, TensorDictModule, TanhModule), "actor"
        )
        if not isinstance(mlp.module, MLP) or tanh.clamp or len(tanh.out_keys) != 1:
            raise TypeError("tensor_networks: the actor's MLP or TanhModule is not agent.py's.")
        self.in_keys = (obs.in_keys[0], goal.in_keys[0])
        self.out_key = tanh.out_keys[0]
        self._obs, self._goal, self._mlp, self._tanh = obs.module, goal.module, mlp.module, tanh
        self._bounds = f"{self.out_key}_low", f"{self.out_key}_high"  # read per call, as TanhModule
        self._rescale = bool(tanh.non_trivial)  # TanhModule tests the dict: always rescales

    def __call__(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        action = self._mlp(self._obs(obs), self._goal(goal)).tanh()
        if self._rescale:
            low, high = (getattr(self._tanh, name) for name in self._bounds)
            action = low + (high - low) * (action + 1) / 2
        return action


class TensorCritic:
    """``Q(o, g, a) = MLP(ô, ĝ, a / max_u)``: ``[B, 1]``."""

    def __init__(self, critic: TensorDictSequential):
        obs, goal, rescale, value = layout_children(
            critic,
            (TensorDictModule, TensorDictModule, TensorDictModule, ValueOperator),
            "critic",
        )
        if not isinstance(value.module, MLP):
            raise TypeError("tensor_networks: the critic's MLP is not agent.py's.")
        self.in_keys = (obs.in_keys[0], goal.in_keys[0], rescale.in_keys[0])
        self._obs, self._goal, self._rescale = obs.module, goal.module, rescale.module
        self.mlp = value.module

    def inputs(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The MLP's input ``[ô, ĝ, a / max_u]``: ``[B, obs + goal + action]``."""
        return torch.cat([self._obs(obs), self._goal(goal), self._rescale(action)], -1)

    def __call__(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor):
        return self.mlp(self.inputs(obs, goal, action))


def tanh_normal_rsample_and_log_prob(loc, scale, bounds=None):
    """``a = mid + half·tanh(u)``, ``u = μ + σ·ε``, ``ε ~ N(0, 1)``, and ``log π(a) = Σ log N(u; μ,
    σ) − Σ log|da/du|``: ``TanhNormal(μ, σ, low, high).rsample_and_log_prob()`` (what
    ``SACLoss`` calls) written out, op for op, without building the distribution. ``bounds``:
    ``(low, high)`` on ``loc``'s device where they are not ``[-1, 1]`` (its affine part, with
    ``mid``, ``half`` computed as it computes them), else None.
    ``tests/test_tensor_networks.py`` checks the draw, the log-prob and their gradients against
    ``TanhNormal``'s own, bit for bit."""
    u = normal_rsample(loc, scale)
    action = tanh_squash(u, bounds)
    log_normal = -((u - loc) ** 2) / (2 * scale**2) - scale.log() - math.log(math.sqrt(2 * math.pi))
    log_det = 2.0 * (math.log(2.0) - u - softplus(-2.0 * u))  # TanhTransform's
    if bounds is not None:
        log_det = log_det + torch.abs(affine_of(bounds)[1]).log().expand(u.shape)
    return action, log_normal.sum(-1) - log_det.sum(-1)


def normal_rsample(loc, scale):
    """``μ + σ·ε``, ``ε ~ N(0, 1)``: ``Normal(μ, σ).rsample()``, draw for draw."""
    return loc + torch.empty(loc.shape, dtype=loc.dtype, device=loc.device).normal_() * scale


def tanh_squash(u, bounds=None):
    """``mid + half·tanh(u)``: the transforms of a ``TanhNormal`` (``SafeTanhTransform``, then
    ``AffineTransform(loc=(high + low) / 2, scale=(high - low) / 2)`` where ``bounds`` are not
    ``[-1, 1]``, else None). Of a draw ``u``: its sample; of ``loc``: its
    ``deterministic_sample``."""
    action = safetanh_noeps(u)
    if bounds is None:
        return action
    mid, half = affine_of(bounds)
    return mid + half * action


def affine_of(bounds: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mid, half) = ((high + low) / 2, (high - low) / 2)`` of ``bounds = (low, high)``: the
    ``AffineTransform`` of a ``TanhNormal`` with bounds, as it computes them."""
    low, high = bounds
    return (high + low) / 2, (high - low) / 2


class TensorGaussianActor:
    """SAC's ``a ~ π(·|o, g)`` and ``log π(a|o, g)``: ``[μ, σ]`` of the MLP by the
    ``NormalParamExtractor``, then one reparameterised draw of the actor's ``TanhNormal`` with
    its bounds, scored as ``SACLoss`` scores it (:func:`tanh_normal_rsample_and_log_prob`): the
    same draw for the same random state. Whether the bounds are ``[-1, 1]`` (no affine part) is
    read once, here: no host sync a call."""

    def __init__(self, actor: TensorDictSequential):
        net, prob = layout_children(
            actor, (TensorDictSequential, SafeProbabilisticModule), "SAC actor"
        )
        obs, goal, mlp, extract = layout_children(
            net, (TensorDictModule,) * 4, "SAC actor's network"
        )
        if not isinstance(mlp.module, MLP) or not isinstance(extract.module, NormalParamExtractor):
            raise TypeError(
                "tensor_networks: the SAC actor's MLP or its extractor is not agent_sac.py's."
            )
        kwargs = dict(prob.distribution_kwargs)
        names = [k[-1] if isinstance(k, tuple) else k for k in prob.dist_keys]
        if prob.distribution_class is not TanhNormal or not set(kwargs) <= {"low", "high"}:
            raise TypeError(
                "tensor_networks: the SAC actor's distribution is not agent_sac.py's TanhNormal "
                f"with bounds only; got {prob.distribution_class.__name__}({sorted(kwargs)})."
            )
        if list(prob.in_keys) != list(extract.out_keys) or names != ["loc", "scale"]:
            raise TypeError(
                f"tensor_networks: the SAC actor's distribution reads {prob.in_keys} as "
                f"{names}, its network writes {extract.out_keys}."
            )
        self.in_keys = (obs.in_keys[0], goal.in_keys[0])
        self._obs, self._goal, self._mlp, self._extract = (
            obs.module,
            goal.module,
            mlp.module,
            extract.module,
        )
        self._kwargs = prob.distribution_kwargs  # the bounds, read per call as get_dist does
        low, high = _bounds(self._kwargs, torch.device("cpu"))
        if not (high > low).all():
            raise ValueError(f"tensor_networks: the SAC actor's bounds {low} .. {high} are empty.")
        self._affine = bool((high != 1.0).any() or (low != -1.0).any())  # TanhNormal's test, once

    def __call__(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self._loc_scale(obs, goal)
        return tanh_normal_rsample_and_log_prob(loc, scale, self._bounds(loc))

    def sample(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The actor's ``ExplorationType.RANDOM`` action (its ``TanhNormal``'s ``rsample``): the
        action of :meth:`__call__` without its log-prob, from the same draw."""
        loc, scale = self._loc_scale(obs, goal)
        return tanh_squash(normal_rsample(loc, scale), self._bounds(loc))

    def deterministic(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The actor's ``ExplorationType.DETERMINISTIC`` action (``deterministic_sample``):
        ``mid + half·tanh(μ)``."""
        loc, _ = self._loc_scale(obs, goal)
        return tanh_squash(loc, self._bounds(loc))

    def _loc_scale(self, obs, goal) -> tuple[torch.Tensor, torch.Tensor]:
        return self._extract(self._mlp(self._obs(obs), self._goal(goal)))

    def _bounds(self, loc: torch.Tensor):
        return _bounds(self._kwargs, loc.device) if self._affine else None  # as TanhNormal


def _bounds(kwargs: dict, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``low, high`` of a ``TanhNormal``'s kwargs (its defaults -1, 1) on ``device``."""
    return tuple(
        torch.as_tensor(kwargs.get(key, default)).to(device)
        for key, default in (("low", -1.0), ("high", 1.0))
    )


class TensorTwinCritics:
    """``Q_k(o, g, a)`` for every set ``k`` of the stacked critic parameters ``params`` ``[K]``:
    ``[K, B, 1]``. The critic's MLP runs as one batched ``matmul`` plus bias a layer over the
    ``K`` weight sets: what ``SACLoss``'s ``vmap`` of the ``TensorDictSequential`` computes,
    forward and backward, bit for bit (``tests/test_algos.py``; a fused ``baddbmm``, or the input
    expanded to ``[K, B, in]`` first, differ in the last bit of the gradients), without its
    per-call dispatch and parameter swap."""

    def __init__(self, critic: TensorDictSequential):
        self._critic = TensorCritic(critic)
        self.in_keys = self._critic.in_keys
        mlp = self._critic.mlp
        prefix = next(name for name, module in critic.named_modules() if module is mlp)
        self._layers = []  # (weight key, bias key) of a Linear, or a layer without state
        for index, layer in enumerate(mlp):
            if isinstance(layer, nn.Linear) and layer.bias is not None:
                key = (*prefix.split("."), str(index))
                self._layers.append(((*key, "weight"), (*key, "bias")))
            elif next(iter(layer.state_dict()), None) is None:
                self._layers.append(layer)
            else:
                raise TypeError(
                    f"tensor_networks: the critic's MLP holds a {type(layer).__name__}; the twin "
                    "critics run Linear layers with biases and stateless activations only."
                )
        if mlp._reshape_out:
            raise TypeError("tensor_networks: the critic's MLP reshapes its output.")

    def __call__(self, params: TensorDictBase, obs, goal, action) -> torch.Tensor:
        # [B, in]: matmul broadcasts it against the K weights, as vmap does
        h = self._critic.inputs(obs, goal, action)
        for layer in self._layers:
            if isinstance(layer, tuple):
                weight, bias = params.get(layer[0]), params.get(layer[1])
                h = torch.matmul(h, weight.transpose(-1, -2))
                if h.dtype == bias.dtype:  # in place: the same sums, one [K, B, out] less
                    h += bias.unsqueeze(-2)
                else:  # bf16 autocast: the sum promotes to the bias's fp32, as vmap's does
                    h = h + bias.unsqueeze(-2)
            elif type(layer) is nn.ReLU:
                h = torch.relu_(h)  # in place, as above (the sum's backward does not read it)
            else:
                h = layer(h)
        return h


def read(batch: TensorDictBase, keys: tuple, *, next_step: bool = False) -> list[torch.Tensor]:
    """``batch[key]`` (or ``batch["next", key]``) for each of ``keys``, detached (as
    ``DDPGLoss`` detaches its inputs: a batch that carries a graph does not train through it)."""
    values = [batch.get(("next", key) if next_step else key) for key in keys]
    missing = [key for key, value in zip(keys, values, strict=True) if value is None]
    if missing:
        where = 'batch["next"]' if next_step else "batch"
        raise KeyError(  # no single quotes: KeyError shows the repr of its message
            f"the loss reads {', '.join(keys)} from {where}: {', '.join(missing)} missing "
            "(the replay buffer stores what the collector returns: check the observation keys "
            "of the env)"
        )
    return [value.detach() for value in values]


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
