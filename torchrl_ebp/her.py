"""Hindsight relabeling (SPEC §3) as pure tensor functions, shared by all samplers.

For a sampled step ``t`` of a trajectory of ``T`` steps, a goal source step ``u`` is drawn
and the new goal is ``("next", "achieved_goal")`` of step ``u``, i.e. ``ag_{u+1}``:

- ``"future"``:  ``u ~ U{t, …, T-1}``, so ``g' = ag_{t'}`` with ``t' ~ U{t+1, …, T}``;
- ``"final"``:   ``u = T-1``, ``g' = ag_T``;
- ``"episode"``: ``u ~ U{0, …, T-1}``, ``t' ~ U{1, …, T}``;
- ``"random"``:  a step drawn uniformly from the whole sampleable buffer (the samplers draw it,
  since it needs the buffer).

The reward functions of :mod:`torchrl_ebp.rewards` are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.utils import unravel_key

from torchrl_ebp._compat import set_checked
from torchrl_ebp.rewards import fetch_reward, hand_reward

__all__ = [
    "STRATEGIES",
    "check_her_ratio",
    "check_strategy",
    "fetch_reward",
    "goal_steps",
    "hand_reward",
    "relabel",
    "uniform_int",
    "uniforms",
]

STRATEGIES = ("future", "final", "episode", "random")

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def check_strategy(strategy: str) -> str:
    if strategy not in STRATEGIES:
        raise ValueError(f"Unknown HER strategy {strategy!r}: expected one of {STRATEGIES}.")
    return strategy


def check_her_ratio(her_ratio: float) -> float:
    her_ratio = float(her_ratio)
    if not (math.isfinite(her_ratio) and 0.0 <= her_ratio <= 1.0):
        raise ValueError(
            f"her_ratio must be in [0, 1] (k/(k+1) for k relabeled goals per real one, "
            f"0.8 for k=4); got {her_ratio}."
        )
    return her_ratio


def uniforms(
    shape: tuple[int, ...], generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """``shape`` float64 draws from ``U[0, 1)`` on ``device`` by ``generator`` or the global RNG."""
    if device is None:
        device = torch.device("cpu")
    where = device if generator is None else generator.device
    u = torch.rand(shape, generator=generator, device=where, dtype=torch.float64)
    return u if where == device else u.to(device)


def uniform_int(high: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
    """``[B]`` long, ``floor(uniform * high)``: uniform in ``{0, …, high-1}`` for ``high >= 1``.

    ``uniform`` ``[B]`` float64 in ``[0, 1)`` (:func:`uniforms`); its largest value, 1 - 2^-53,
    times any ``high < 2^52`` rounds below ``high``, so no clamp is needed.
    """
    return (uniform * high).long()


def goal_steps(
    step: torch.Tensor, length: torch.Tensor, strategy: str, uniform: torch.Tensor
) -> torch.Tensor:
    """Step of the goal source within the sampled trajectory.

    Args:
        step: ``[B]`` long, the sampled step ``t`` in ``{0, …, T-1}``.
        length: ``[B]`` long, the trajectory length ``T``.
        strategy: ``"future"``, ``"final"`` or ``"episode"``.
        uniform: ``[B]`` float64 draws from ``U[0, 1)`` (:func:`uniforms`); unused by ``"final"``.

    Returns:
        ``[B]`` long ``u`` in ``{0, …, T-1}``: the goal is ``("next", "achieved_goal")`` of step
        ``u``.
    """
    if strategy == "future":
        return step + uniform_int(length - step, uniform)
    if strategy == "final":
        return length - 1
    if strategy == "episode":
        return uniform_int(length, uniform)
    raise ValueError(
        f"goal_steps: strategy {strategy!r} does not draw within the trajectory; "
        "expected 'future', 'final' or 'episode'."
    )


def _check_reward(reward, B: int, device: torch.device) -> torch.Tensor:
    """``reward_fn``'s output as a tensor of ``B`` finite rewards (an array or a list is taken
    as one); ``TypeError``/``ValueError`` naming ``reward_fn`` otherwise. The finiteness check
    runs on CPU only: on CUDA it would make every batch wait for the device."""
    if not isinstance(reward, torch.Tensor):
        try:
            reward = torch.as_tensor(reward, device=device)
        except (TypeError, ValueError, RuntimeError) as err:
            raise TypeError(
                f"HER relabel: reward_fn must return a tensor of B={B} rewards (an array or a "
                f"list of numbers is converted); got {type(reward).__name__}: {err}"
            ) from err
    if reward.numel() != B:
        raise ValueError(
            f"HER relabel: reward_fn must return one reward per sample ([B] or [B, 1], B={B}); "
            f"got shape {tuple(reward.shape)}."
        )
    if reward.device.type == "cpu" and not bool(torch.isfinite(reward).all()):
        bad = int((~torch.isfinite(reward)).sum())
        raise ValueError(
            f"HER relabel: reward_fn returned {bad} non-finite rewards (NaN or inf) of {B}; "
            "rewards are stored as the critic's targets and must be finite (check the goals "
            "in the buffer and the reward function)."
        )
    return reward


def relabel(
    batch: TensorDictBase,
    goal: torch.Tensor,
    mask: torch.Tensor,
    reward_fn: RewardFn,
    *,
    achieved_goal_key: NestedKey = "achieved_goal",
    desired_goal_key: NestedKey = "desired_goal",
    reward_key: NestedKey = ("next", "reward"),
    relabeled_key: NestedKey = "her_relabeled",
) -> TensorDictBase:
    """Writes the hindsight goals into a sampled batch, in place.

    Rows where ``mask`` is set get ``goal`` as ``desired_goal`` and ``("next", "desired_goal")``;
    the others keep theirs. The reward of *every* row is recomputed as
    ``reward_fn(("next", "achieved_goal"), ("next", "desired_goal"))``, so real and hindsight
    rows are scored by the same function.

    Args:
        batch: ``[B]`` tensordict gathered from storage (a copy: storage is never written).
        goal: ``[B, *G]`` candidate goals, ``*G`` the shape of one goal.
        mask: ``[B]`` bool, which rows take their candidate goal.
        reward_fn: ``(achieved_goal [B, *G], desired_goal [B, *G]) -> [B] or [B, 1]``.

    Returns:
        ``batch``, with ``relabeled_key`` ``[B]`` bool set to ``mask`` and ``reward_key`` shaped
        like the stored reward (``[B, 1]`` when there is none).
    """
    B = batch.batch_size[0]
    next_goal_key = unravel_key(("next", desired_goal_key))
    next_ag_key = unravel_key(("next", achieved_goal_key))
    desired = batch.get(desired_goal_key, None)
    achieved = batch.get(next_ag_key, None)
    for name, value in ((desired_goal_key, desired), (next_ag_key, achieved)):
        if value is None:
            raise KeyError(
                f"HER relabel: {name!r} is missing from the sampled batch; store the goal-env "
                "observations (GymEnv of a goal env gives 'achieved_goal' and 'desired_goal')."
            )
    if goal.shape != desired.shape or achieved.shape != desired.shape:
        raise ValueError(
            f"HER relabel: goal shapes disagree: {next_ag_key!r} {tuple(achieved.shape)}, "
            f"{desired_goal_key!r} {tuple(desired.shape)}, candidate goals {tuple(goal.shape)}."
        )
    if mask.device != desired.device:
        mask = mask.to(desired.device)
    take = mask.view(B, *(1,) * (desired.ndim - 1))
    if goal.device != desired.device or goal.dtype != desired.dtype:
        goal = goal.to(desired.device, desired.dtype)
    new_goal = torch.where(take, goal, desired)
    next_desired = batch.get(next_goal_key, None)
    new_next_goal = new_goal if next_desired is None else torch.where(take, goal, next_desired)
    reward = _check_reward(reward_fn(achieved, new_next_goal), B, desired.device)
    stored = batch.get(reward_key, None)
    reward = (
        reward.reshape(B, 1) if stored is None else reward.reshape(stored.shape).to(stored.dtype)
    )
    locked = batch.is_locked
    if locked:
        batch.unlock_()
    # A flat [B] TensorDict (what the buffers gather) and values of shape [B, ...] on the batch's
    # device (the goals were read from it): set()'s shape and device checks can be skipped.
    fast = (
        type(batch) is TensorDict
        and batch.batch_dims == 1
        and (batch.device is None or batch.device == desired.device == achieved.device)
    )
    for key, value in (
        (desired_goal_key, new_goal),
        (next_goal_key, new_next_goal),
        (reward_key, reward),
        (relabeled_key, mask),
    ):
        if fast:
            set_checked(batch, key, value)
        else:
            batch.set(key, value)
    if locked:
        batch.lock_()
    return batch
