"""Sparse goal rewards, torch-native, equal to gymnasium-robotics 1.4.2 ``compute_reward``.

A reward function maps ``(achieved_goal, desired_goal)`` of shape ``[..., D]`` to a reward
of shape ``[...]`` in the goals' dtype (SPEC §3). The hindsight samplers call it on the
relabeled batch, so it must be vectorised and must never leave torch.

- Fetch (``FetchEnv.compute_reward``): ``-(‖ag − g‖ > distance_threshold)``.
- Hand (``ManipulateEnv.compute_reward`` with ``reward_type="sparse"``):
  ``success − 1`` with ``success = (d_pos < distance_threshold) & (d_rot < rotation_threshold)``;
  goals are 7-d, position (x, y, z) then a quaternion in MuJoCo order (w, x, y, z).

A Fetch distance equal to the threshold is a success, a Hand one is not (as in
gymnasium-robotics). Pen's ``ignore_z_target_rotation`` on a batch: docs/library.md (Rewards).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = [
    "HAND_TASKS",
    "HandReward",
    "fetch_reward",
    "gymnasium_env",
    "hand_reward",
    "reward_fn_for_env",
    "reward_fn_for_id",
    "unwrapped_env",
]

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

TARGET_POSITIONS = ("ignore", "fixed", "random")
TARGET_ROTATIONS = ("ignore", "fixed", "xyz", "z", "parallel")

# gymnasium-robotics' rotations.py: quat2mat and mat2euler use float64 epsilons.
_FLOAT_EPS = float(np.finfo(np.float64).eps)
_EPS4 = 4.0 * _FLOAT_EPS

# The sparse-reward parameters of the standard ShadowHand manipulation tasks, as registered in
# gymnasium_robotics/__init__.py (target_position, target_rotation) and set by the env classes
# (the Pen classes pass distance_threshold=0.05 and ignore_z_target_rotation=True).
_PEN = {"distance_threshold": 0.05, "ignore_z_target_rotation": True}
HAND_TASKS: dict[str, dict[str, Any]] = {
    "HandManipulateBlock": {"target_position": "random", "target_rotation": "xyz"},
    "HandManipulateBlockFull": {"target_position": "random", "target_rotation": "xyz"},
    "HandManipulateBlockRotateZ": {"target_position": "ignore", "target_rotation": "z"},
    "HandManipulateBlockRotateXYZ": {"target_position": "ignore", "target_rotation": "xyz"},
    "HandManipulateBlockRotateParallel": {
        "target_position": "ignore",
        "target_rotation": "parallel",
    },
    "HandManipulateEgg": {"target_position": "random", "target_rotation": "xyz"},
    "HandManipulateEggFull": {"target_position": "random", "target_rotation": "xyz"},
    "HandManipulateEggRotate": {"target_position": "ignore", "target_rotation": "xyz"},
    "HandManipulatePen": {"target_position": "random", "target_rotation": "xyz", **_PEN},
    "HandManipulatePenFull": {"target_position": "random", "target_rotation": "xyz", **_PEN},
    "HandManipulatePenRotate": {"target_position": "ignore", "target_rotation": "xyz", **_PEN},
}
FETCH_TASKS = ("FetchReach", "FetchPush", "FetchSlide", "FetchPickAndPlace")
_FETCH_DISTANCE_THRESHOLD = 0.05  # every Fetch task class passes 0.05


def _check_goals(
    achieved_goal: torch.Tensor, desired_goal: torch.Tensor, *, goal_dim: int | None, min_dim: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validates two goal tensors of equal shape ``[..., D]`` and casts them to one float dtype.

    Fast path (what the samplers pass every batch): two tensors of one floating dtype, device
    and shape; only the shape checks run then, no tensor op.
    """
    if (
        type(achieved_goal) is torch.Tensor
        and type(desired_goal) is torch.Tensor
        and achieved_goal.dtype is desired_goal.dtype
        and achieved_goal.dtype.is_floating_point
        and achieved_goal.shape == desired_goal.shape
        and achieved_goal.ndim
        and achieved_goal.shape[-1] >= min_dim
        and (goal_dim is None or achieved_goal.shape[-1] == goal_dim)
        and achieved_goal.device == desired_goal.device
    ):
        return achieved_goal, desired_goal
    achieved_goal = torch.as_tensor(achieved_goal)
    desired_goal = torch.as_tensor(desired_goal, device=achieved_goal.device)
    for name, goal in (("achieved_goal", achieved_goal), ("desired_goal", desired_goal)):
        if goal.ndim == 0:
            raise ValueError(f"{name} must have a goal dimension, got a scalar")
        if goal_dim is not None and goal.shape[-1] != goal_dim:
            raise ValueError(f"{name} must have last dim {goal_dim}, got shape {tuple(goal.shape)}")
        if goal.shape[-1] < min_dim:
            raise ValueError(
                f"{name} must have last dim >= {min_dim}, got shape {tuple(goal.shape)}"
            )
    if achieved_goal.shape != desired_goal.shape:
        raise ValueError(
            f"desired_goal shape {tuple(desired_goal.shape)} disagrees with achieved_goal shape "
            f"{tuple(achieved_goal.shape)}"
        )
    dtype = torch.result_type(achieved_goal, desired_goal)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    if achieved_goal.dtype != dtype or desired_goal.dtype != dtype:
        achieved_goal, desired_goal = achieved_goal.to(dtype), desired_goal.to(dtype)
    return achieved_goal, desired_goal


def fetch_reward(
    achieved_goal: torch.Tensor, desired_goal: torch.Tensor, *, distance_threshold: float = 0.05
) -> torch.Tensor:
    """Fetch's sparse reward ``-(‖ag − g‖ > distance_threshold)``.

    Args:
        achieved_goal: ``[..., D]`` with D >= 3 (3 for Fetch).
        desired_goal: same shape as ``achieved_goal``.
        distance_threshold: metres; 0.05 in every Fetch task.

    Returns:
        ``[...]`` rewards in {-1, 0}, in the goals' dtype.
    """
    achieved_goal, desired_goal = _check_goals(
        achieved_goal, desired_goal, goal_dim=None, min_dim=3
    )
    distance = torch.linalg.vector_norm(achieved_goal - desired_goal, dim=-1)
    return -(distance > distance_threshold).to(achieved_goal.dtype)


def _rotation_cosine(q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
    """``[...]``: the w of ``q0 ⊗ conj(q1)`` for ``[..., 4]`` quaternions (w, x, y, z), the only
    part of rotations.quat_mul(q0, quat_conjugate(q1)) the rotation distance reads."""
    w0, x0, y0, z0 = q0.unbind(-1)
    w1, x1, y1, z1 = q1.unbind(-1)
    return w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1


def _quat2euler(quat: torch.Tensor) -> torch.Tensor:
    """``[..., 4]`` -> ``[..., 3]``, as rotations.quat2euler (= mat2euler(quat2mat(quat)))."""
    w, x, y, z = quat.unbind(-1)
    nq = (quat * quat).sum(-1)
    s = 2.0 / nq
    X, Y, Z = x * s, y * s, z * s
    wX, wY, wZ = w * X, w * Y, w * Z
    xX, xY, xZ = x * X, x * Y, x * Z
    yY, yZ, zZ = y * Y, y * Z, z * Z
    valid = nq > _FLOAT_EPS  # quat2mat returns the identity for a ~zero quaternion
    one, zero = torch.ones_like(w), torch.zeros_like(w)
    m00 = torch.where(valid, 1.0 - (yY + zZ), one)
    m01 = torch.where(valid, xY - wZ, zero)
    m02 = torch.where(valid, xZ + wY, zero)
    m10 = torch.where(valid, xY + wZ, zero)
    m11 = torch.where(valid, 1.0 - (xX + zZ), one)
    m12 = torch.where(valid, yZ - wX, zero)
    m22 = torch.where(valid, 1.0 - (xX + yY), one)

    cy = torch.sqrt(m22 * m22 + m12 * m12)
    regular = cy > _EPS4
    ez = torch.where(regular, -torch.atan2(m01, m00), -torch.atan2(-m10, m11))
    ey = -torch.atan2(-m02, cy)
    ex = torch.where(regular, -torch.atan2(m12, m22), zero)
    return torch.stack((ex, ey, ez), dim=-1)


def _euler2quat(euler: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` -> ``[..., 4]``, as rotations.euler2quat."""
    ai, aj, ak = euler[..., 2] / 2, -euler[..., 1] / 2, euler[..., 0] / 2
    si, sj, sk = torch.sin(ai), torch.sin(aj), torch.sin(ak)
    ci, cj, ck = torch.cos(ai), torch.cos(aj), torch.cos(ak)
    cc, cs = ci * ck, ci * sk
    sc, ss = si * ck, si * sk
    return torch.stack(
        (cj * cc + sj * ss, cj * cs - sj * sc, -(cj * ss + sj * cc), cj * sc - sj * cs), dim=-1
    )


@dataclass(frozen=True)
class HandReward:
    """ShadowHand manipulation sparse reward; build it with :func:`hand_reward`.

    Call with ``achieved_goal``, ``desired_goal`` of shape ``[..., 7]``; returns ``[...]``
    rewards in {-1, 0}. A dataclass rather than a closure so that it pickles (collectors,
    multiprocessing) and prints its parameters.
    """

    target_position: str = "random"
    target_rotation: str = "xyz"
    distance_threshold: float = 0.01
    rotation_threshold: float = 0.1
    ignore_z_target_rotation: bool = False

    def __post_init__(self):
        if self.target_position not in TARGET_POSITIONS:
            raise ValueError(
                f"target_position must be one of {TARGET_POSITIONS}, got {self.target_position!r}"
            )
        if self.target_rotation not in TARGET_ROTATIONS:
            raise ValueError(
                f"target_rotation must be one of {TARGET_ROTATIONS}, got {self.target_rotation!r}"
            )

    def goal_distance(
        self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(d_pos, d_rot)``, each ``[...]``: ManipulateEnv._goal_distance, goal by goal.

        An ignored component is 0. The rotation distance is ``2·arccos(clip(w, -1, 1))`` of
        ``q_a ⊗ conj(q_b)``, as in gymnasium-robotics: no ``|w|``, so it lies in [0, 2π] and a
        quaternion and its negation are not treated as the same rotation.
        """
        achieved_goal, desired_goal = _check_goals(
            achieved_goal, desired_goal, goal_dim=7, min_dim=7
        )
        d_pos = torch.zeros_like(achieved_goal[..., 0])
        d_rot = torch.zeros_like(achieved_goal[..., 0])
        if self.target_position != "ignore":
            d_pos = torch.linalg.vector_norm(achieved_goal[..., :3] - desired_goal[..., :3], dim=-1)
        if self.target_rotation != "ignore":
            quat_a, quat_b = achieved_goal[..., 3:], desired_goal[..., 3:]
            if self.ignore_z_target_rotation:
                euler_a, euler_b = _quat2euler(quat_a), _quat2euler(quat_b)
                euler_a = torch.cat((euler_a[..., :2], euler_b[..., 2:]), dim=-1)
                quat_a = _euler2quat(euler_a)
            d_rot = 2 * torch.arccos(_rotation_cosine(quat_a, quat_b).clamp(-1.0, 1.0))
        return d_pos, d_rot

    def __call__(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        d_pos, d_rot = self.goal_distance(achieved_goal, desired_goal)
        success = (d_pos < self.distance_threshold) & (d_rot < self.rotation_threshold)
        return success.to(d_pos.dtype) - 1.0


def hand_reward(
    *,
    target_position: str = "random",
    target_rotation: str = "xyz",
    distance_threshold: float = 0.01,
    rotation_threshold: float = 0.1,
    ignore_z_target_rotation: bool = False,
) -> HandReward:
    """The sparse reward of a ShadowHand manipulation task with these settings.

    Args:
        target_position: "ignore" (position not scored), "fixed" or "random".
        target_rotation: "ignore" (rotation not scored), "fixed", "xyz", "z" or "parallel";
            all but "ignore" score the full rotation distance, as gymnasium-robotics does.
        distance_threshold: metres (0.01; 0.05 for the Pen tasks).
        rotation_threshold: radians (0.1).
        ignore_z_target_rotation: drop the rotation about z from the distance (the Pen tasks).

    Returns:
        A callable ``(achieved_goal [..., 7], desired_goal [..., 7]) -> reward [...]``.
        See :data:`HAND_TASKS` or :func:`reward_fn_for_id` for the standard tasks.
    """
    return HandReward(
        target_position=target_position,
        target_rotation=target_rotation,
        distance_threshold=distance_threshold,
        rotation_threshold=rotation_threshold,
        ignore_z_target_rotation=ignore_z_target_rotation,
    )


_ID_PATTERN = re.compile(
    r"^(?P<task>[A-Za-z]+?)(?:_BooleanTouchSensors|_ContinuousTouchSensors)?(?P<dense>Dense)?-v\d+$"
)


def reward_fn_for_id(env_id: str) -> RewardFn:
    """The sparse reward of a standard Fetch or ShadowHand manipulation env id.

    Accepts the registered ids, e.g. "FetchPush-v4", "HandManipulateBlock-v1",
    "HandManipulatePenRotate_BooleanTouchSensors-v1" (touch-sensor variants share the reward).
    "Dense" ids are refused: these functions are the sparse rewards.
    """
    match = _ID_PATTERN.match(env_id)
    task = match["task"] if match else None
    if task not in HAND_TASKS and task not in FETCH_TASKS:
        raise ValueError(
            f"unknown env id {env_id!r}; known tasks: {sorted((*FETCH_TASKS, *HAND_TASKS))} "
            "(with an optional touch-sensor suffix and -vN)"
        )
    if match["dense"]:
        raise ValueError(f"{env_id!r} has a dense reward; only the sparse reward is implemented")
    if task in FETCH_TASKS:
        return functools.partial(fetch_reward, distance_threshold=_FETCH_DISTANCE_THRESHOLD)
    return hand_reward(**HAND_TASKS[task])


def gymnasium_env(env: Any) -> Any:
    """The gymnasium env, its gymnasium wrappers kept (``TimeLimit``: ``.spec``), inside a TorchRL
    ``GymEnv``/``GymWrapper`` or a ``TransformedEnv`` of one; a gymnasium env is returned as is."""
    while True:
        if hasattr(env, "base_env"):  # torchrl TransformedEnv
            env = env.base_env
        elif hasattr(env, "_env"):  # torchrl GymWrapper / GymEnv
            env = env._env
        else:
            return env


def unwrapped_env(env: Any) -> Any:
    """The innermost (unwrapped) gymnasium env of a gymnasium env, a TorchRL ``GymEnv``/
    ``GymWrapper`` or a ``TransformedEnv`` of one; of a gymnasium ``SyncVectorEnv``, its first
    env's (they are copies of one task)."""
    env = gymnasium_env(env)
    envs = getattr(env, "envs", None)
    if isinstance(envs, (list, tuple)) and envs:  # SyncVectorEnv
        env = envs[0]
    return getattr(env, "unwrapped", env)


def reward_fn_for_env(env: Any) -> RewardFn:
    """The sparse reward of a live Fetch or ShadowHand manipulation env, read from its settings.

    Works on a gymnasium env (wrapped or not), a torchrl ``GymEnv``/``GymWrapper`` and a
    ``TransformedEnv`` around one; it reads ``distance_threshold`` and, for the Hand tasks,
    ``target_position``, ``target_rotation``, ``rotation_threshold`` and
    ``ignore_z_target_rotation`` from the unwrapped env.
    """
    from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv, MujocoPyFetchEnv
    from gymnasium_robotics.envs.shadow_dexterous_hand.manipulate import (
        MujocoManipulateEnv,
        MujocoPyManipulateEnv,
    )

    goal_env = unwrapped_env(env)
    if not isinstance(
        goal_env, (MujocoFetchEnv, MujocoPyFetchEnv, MujocoManipulateEnv, MujocoPyManipulateEnv)
    ):
        raise TypeError(
            f"{type(goal_env).__name__} is neither a Fetch nor a ShadowHand manipulation env"
        )
    reward_type = goal_env.reward_type
    if reward_type != "sparse":
        raise ValueError(
            f"{type(goal_env).__name__} has reward_type={reward_type!r}; only the sparse "
            "reward is implemented"
        )
    if isinstance(goal_env, (MujocoManipulateEnv, MujocoPyManipulateEnv)):
        return hand_reward(
            target_position=goal_env.target_position,
            target_rotation=goal_env.target_rotation,
            distance_threshold=goal_env.distance_threshold,
            rotation_threshold=goal_env.rotation_threshold,
            ignore_z_target_rotation=goal_env.ignore_z_target_rotation,
        )
    return functools.partial(fetch_reward, distance_threshold=goal_env.distance_threshold)
