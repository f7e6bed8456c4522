"""Energy presets of the gymnasium-robotics tasks used in the paper (SPEC §1)."""

from __future__ import annotations

from typing import Any

from torchrl_ebp.rewards import unwrapped_env

__all__ = ["energy_preset"]

# (env-id prefix, pos slice, quat slice, E_max)
_PRESETS = (
    ("Fetch", slice(0, 3), None, 0.5),
    ("HandManipulate", slice(0, 3), slice(3, 7), 2.5),
)
_DEFAULT_DT = 0.04


def _env_dt(env: Any) -> float:
    """``dt`` of a gymnasium env, a TorchRL ``GymEnv`` or a ``TransformedEnv`` around one."""
    dt = getattr(unwrapped_env(env), "dt", None)
    if dt is None:
        raise ValueError(
            f"energy_preset: cannot read dt from env {type(env).__name__}; pass env=None and "
            "set dt explicitly."
        )
    return float(dt)


def energy_preset(env_id: str, env: Any = None) -> dict:
    """Keyword arguments of :func:`torchrl_ebp.transition_energy` / ``TrajectoryEnergy`` for a task.

    Args:
        env_id: a gymnasium-robotics id, e.g. ``"FetchPickAndPlace-v4"`` or
            ``"HandManipulateBlock-v1"``.
        env: optional env (gymnasium, ``GymEnv`` or ``TransformedEnv``) to read ``dt`` from;
            without it ``dt = 0.04`` (Fetch and Hand).

    Returns:
        ``dict(pos=..., quat=..., clip_max=..., dt=...)``.
    """
    for prefix, pos, quat, clip_max in _PRESETS:
        if env_id.startswith(prefix):
            dt = _DEFAULT_DT if env is None else _env_dt(env)
            return dict(pos=pos, quat=quat, clip_max=clip_max, dt=dt)
    known = ", ".join(f"{prefix}*" for prefix, *_ in _PRESETS)
    raise ValueError(
        f"energy_preset: no preset for env_id={env_id!r} (known: {known}). Pass the slices "
        "explicitly instead, e.g. TrajectoryEnergy(pos=slice(0, 3), quat=slice(3, 7), "
        "clip_max=2.5, dt=env.unwrapped.dt), where pos indexes the object's (x, y, z) and quat "
        "its (w, x, y, z) quaternion in the achieved goal."
    )
