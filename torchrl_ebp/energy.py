"""Trajectory energy of achieved goals (SPEC §1, Zhao & Tresp 2018, Method).

Pure tensor functions, batched over any leading dims, CPU or CUDA, float32 or
float64, differentiable almost everywhere (clip and asin clamp have zero
gradient where they saturate).

Per state ``s_t`` (the achieved goal, i.e. the object; position ``s[pos]``, optional
quaternion ``s[quat]`` in MuJoCo order (w, x, y, z)) the energy is
``E(t) = w_p E_p + w_k E_k + w_r E_r`` (potential, kinetic, rotational). The
transition energy is ``e_t = clip(E(t+1) - E(t), 0, E_max)`` and the trajectory
energy their sum. ``w_k E_k + w_r E_r`` of a state is its *motion energy*, the only
quantity a streaming computation carries between steps (:func:`energy_step`).

Formulas: docs/method.md (Trajectory energy); API: docs/library.md.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "quaternion_to_euler",
    "transition_energy",
    "trajectory_energy",
    "energy_step",
    "check_energy_params",
]

SliceLike = slice | Sequence[int] | None


def quaternion_to_euler(q: Tensor) -> Tensor:
    """Euler angles (phi, theta, psi) of quaternions by the paper's formulas.

    Args:
        q: ``[..., 4]`` quaternions in (w, x, y, z) order; normalised first
            (a zero quaternion maps to zero angles rather than NaN).

    Returns:
        ``[..., 3]``: ``atan2(2(ab+cd), 1-2(b²+c²))``, ``asin(clamp(2(ac-db), -1, 1))``,
        ``atan2(2(ad+bc), 1-2(c²+d²))`` with ``q = a + bi + cj + dk``.
    """
    if q.shape[-1] != 4:
        raise ValueError(
            f"quaternion_to_euler: expected q of shape [..., 4] (w, x, y, z), got {tuple(q.shape)}."
        )
    norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    a, b, c, d = (q / norm.clamp_min(torch.finfo(q.dtype).tiny)).unbind(-1)
    phi = torch.atan2(2 * (a * b + c * d), 1 - 2 * (b * b + c * c))
    theta = torch.asin((2 * (a * c - d * b)).clamp(-1.0, 1.0))
    psi = torch.atan2(2 * (a * d + b * c), 1 - 2 * (c * c + d * d))
    return torch.stack((phi, theta, psi), dim=-1)


def _as_slice(value: SliceLike, name: str) -> slice | None:
    """A contiguous, non-negative slice (or None) from a slice or a (start, stop) pair."""
    if value is None:
        return None
    if not isinstance(value, slice):
        if not (isinstance(value, Sequence) and len(value) == 2):
            raise ValueError(
                f"{name} must be a slice, a (start, stop) pair or None, got {value!r}."
            )
        value = slice(*value)
    start, stop = value.start or 0, value.stop
    if not (isinstance(start, int) and isinstance(stop, int) and 0 <= start < stop):
        raise ValueError(f"{name}={value} must have int bounds 0 <= start < stop.")
    if value.step not in (None, 1):
        raise ValueError(f"{name}={value} must be contiguous (step 1).")
    return slice(start, stop)


def check_energy_params(
    goal_dim: int | None = None,
    *,
    pos: SliceLike = slice(0, 3),
    quat: SliceLike = None,
    dt: float = 0.04,
    gravity: float = 9.81,
    mass: float = 1.0,
    inertia: Sequence[float] = (1.0, 1.0, 1.0),
    weights: Sequence[float] = (1.0, 1.0, 1.0),
    clip_max: float | None = None,
    wrap_angles: bool = True,
) -> dict:
    """Validates the energy keyword arguments and returns them normalised.

    ``pos``/``quat`` become slices; with ``goal_dim`` given, both must fit in it.
    Raises ``ValueError`` naming the offending argument.
    """
    pos, quat = _as_slice(pos, "pos"), _as_slice(quat, "quat")
    if pos is None:
        raise ValueError("pos must select the (x, y, z) position, e.g. pos=slice(0, 3).")
    for name, sl, width in (("pos", pos, 3), ("quat", quat, 4)):
        if sl is None:
            continue
        if goal_dim is not None and sl.stop > goal_dim:
            raise ValueError(
                f"{name}={sl} does not fit an achieved goal of last dim {goal_dim}: the goal is "
                f"too small for the slices. Pass {name} explicitly (see torchrl_ebp.energy_preset)."
            )
        if sl.stop - sl.start != width:
            what = "x, y, z" if width == 3 else "a quaternion w, x, y, z"
            raise ValueError(
                f"{name}={sl} selects {sl.stop - sl.start} entries of the achieved goal; "
                f"expected {width} ({what})."
            )
    dt = _real(dt, "dt", "a finite time step > 0 (the env's dt)", lambda v: v > 0)
    gravity = _real(gravity, "gravity", "a finite value >= 0 (m/s², 9.81 on Earth)", _nonneg)
    mass = _real(mass, "mass", "a finite mass > 0 (the paper uses 1)", lambda v: v > 0)
    if clip_max is not None:
        clip_max = _real(clip_max, "clip_max", "None or a finite value >= 0", _nonneg)
    inertia = _triple(inertia, "inertia", "(I_x, I_y, I_z)")
    weights = _triple(weights, "weights", "(potential, kinetic, rotational)")
    return dict(
        pos=pos,
        quat=quat,
        dt=dt,
        gravity=gravity,
        mass=mass,
        inertia=inertia,
        weights=weights,
        clip_max=clip_max,
        wrap_angles=bool(wrap_angles),
    )


def _nonneg(value: float) -> bool:
    return value >= 0


def _real(value, name: str, expected: str, valid) -> float:
    """``value`` as a float when it is a finite real number (Python or NumPy scalar, or a
    one-element tensor) that ``valid`` accepts; a ``ValueError`` naming ``name`` otherwise."""
    if isinstance(value, Tensor) and value.numel() == 1:
        value = value.item()
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and valid(float(value))):
        raise ValueError(f"{name} must be {expected}, got {value!r}.")
    return float(value)


def _triple(values, name: str, what: str) -> tuple[float, float, float]:
    """Three finite values >= 0 named ``what`` (e.g. the inertia); ``ValueError`` otherwise."""
    if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, Tensor)):
        raise ValueError(f"{name} must be {what}, three finite values >= 0, got {values!r}.")
    values = list(values.tolist() if isinstance(values, Tensor) else values)
    if len(values) != 3:
        raise ValueError(f"{name} must be {what}, three finite values >= 0, got {values!r}.")
    expected = f"{what}, three finite values >= 0"
    return tuple(_real(v, f"{name}[{i}]", expected, _nonneg) for i, v in enumerate(values))


def _check_finite(x: Tensor, name: str) -> None:
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains non-finite values (NaN or inf) where energy is read.")


def _wrap(angle: Tensor) -> Tensor:
    """Wraps angle differences into (-pi, pi]."""
    return angle - (2 * math.pi) * torch.ceil((angle - math.pi) / (2 * math.pi))


def _motion(prev_ag: Tensor, ag: Tensor, p: dict, keepdim: bool = False) -> tuple[Tensor, Tensor]:
    """``(w_k E_k + w_r E_r of state ag reached from prev_ag, its height gain)``, both ``[...]``
    (``[..., 1]`` with ``keepdim``)."""
    if not ag.is_floating_point():  # integer goals (e.g. grid positions): energies in floats
        prev_ag, ag = prev_ag.to(torch.get_default_dtype()), ag.to(torch.get_default_dtype())
    two_dt2 = 2 * p["dt"] ** 2
    dpos = ag[..., p["pos"]] - prev_ag[..., p["pos"]]
    energy = (dpos * dpos).sum(-1, keepdim=keepdim).mul_(p["weights"][1] * p["mass"] / two_dt2)
    if p["quat"] is not None:
        euler = quaternion_to_euler(torch.stack((prev_ag[..., p["quat"]], ag[..., p["quat"]])))
        dang = euler[1] - euler[0]
        if p["wrap_angles"]:
            dang = _wrap(dang)
        inertia = dang.new_tensor(p["inertia"])
        rotational = (inertia * dang * dang).sum(-1, keepdim=keepdim)
        energy = energy.add_(rotational, alpha=p["weights"][2] / two_dt2)
    return energy, dpos[..., 2:3] if keepdim else dpos[..., 2]


def _increase(dz: Tensor, motion: Tensor, next_motion: Tensor, p: dict) -> Tensor:
    """Clipped energy increase ``clip(E(t+1) - E(t), 0, E_max)`` for a height gain ``dz``."""
    increase = torch.add(next_motion - motion, dz, alpha=p["weights"][0] * p["mass"] * p["gravity"])
    return increase.clamp_(min=0.0, max=p["clip_max"])


def energy_step(
    achieved_goal: Tensor, next_achieved_goal: Tensor, motion_energy: Tensor, **params
) -> tuple[Tensor, Tensor]:
    """One streaming step: the transition energy of ``s_t -> s_{t+1}``.

    This runs at every env step, so it does not validate: ``params`` must come from
    :func:`check_energy_params` (called once, with the goal dim). Only the result is
    checked for non-finite values.

    Args:
        achieved_goal: ``[..., D]``, ``s_t``.
        next_achieved_goal: ``[..., D]``, ``s_{t+1}``.
        motion_energy: ``[..., 1]``, the motion energy of ``s_t`` (0 at the first state).
        **params: the validated keyword arguments of :func:`transition_energy`.

    Returns:
        ``(e_t, motion energy of s_{t+1})``, both ``[..., 1]``.
    """
    next_motion, dz = _motion(achieved_goal, next_achieved_goal, params, keepdim=True)
    e = _increase(dz, motion_energy, next_motion, params)
    # NaN or inf anywhere in pos/quat reaches the motion energy (a sum of squared
    # differences): one host sync, and no reduction for a single env
    check = next_motion if next_motion.numel() == 1 else next_motion.sum()
    if not math.isfinite(float(check)):
        raise ValueError(
            "the achieved goal contains non-finite values (NaN or inf) where energy is read."
        )
    return e, next_motion


def transition_energy(
    achieved_goal: Tensor,
    *,
    pos: SliceLike = slice(0, 3),
    quat: SliceLike = None,
    dt: float = 0.04,
    gravity: float = 9.81,
    mass: float = 1.0,
    inertia: Sequence[float] = (1.0, 1.0, 1.0),
    weights: Sequence[float] = (1.0, 1.0, 1.0),
    clip_max: float | None = None,
    wrap_angles: bool = True,
) -> Tensor:
    """Transition energies ``e_t = clip(E(t+1) - E(t), 0, clip_max)`` of a trajectory.

    Args:
        achieved_goal: ``[..., T+1, D]``, the achieved goals ``s_0 … s_T``.
        pos: slice of ``D`` holding (x, y, z); z is the height.
        quat: slice of ``D`` holding a (w, x, y, z) quaternion, or None (no rotation).
        dt: time between states (the env's ``dt``).
        gravity, mass, inertia: physical constants (the paper uses m = I = 1).
        weights: (potential, kinetic, rotational) weights.
        clip_max: ``E_max``; None clips at 0 only.
        wrap_angles: wrap Euler differences into (-pi, pi]. The authors' code
            does not (``False`` reproduces it).

    Returns:
        ``[..., T]`` transition energies ``e_0 … e_{T-1}``.
    """
    p = check_energy_params(
        achieved_goal.shape[-1],
        pos=pos,
        quat=quat,
        dt=dt,
        gravity=gravity,
        mass=mass,
        inertia=inertia,
        weights=weights,
        clip_max=clip_max,
        wrap_angles=wrap_angles,
    )
    if achieved_goal.ndim < 2 or achieved_goal.shape[-2] < 2:
        raise ValueError(
            "achieved_goal must be [..., T+1, D] with at least 2 goal states (T >= 1), "
            f"got shape {tuple(achieved_goal.shape)}."
        )
    _check_finite(achieved_goal, "achieved_goal")
    ag, next_ag = achieved_goal[..., :-1, :], achieved_goal[..., 1:, :]
    next_motion, dz = _motion(ag, next_ag, p)
    motion = torch.nn.functional.pad(next_motion[..., :-1], (1, 0))  # zero velocity before s_0
    return _increase(dz, motion, next_motion, p)


def trajectory_energy(achieved_goal: Tensor, **params) -> Tensor:
    """``E_traj = sum_t e_t``: ``[..., T+1, D] -> [...]``; keywords of :func:`transition_energy`."""
    return transition_energy(achieved_goal, **params).sum(-1)
