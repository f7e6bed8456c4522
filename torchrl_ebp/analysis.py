"""Energy ↔ TD-error analysis of a replay buffer (the paper's Figure 5, Pearson r ≈ 0.6)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDictBase
from torch import nn
from torchrl.data import ReplayBuffer
from torchrl.objectives import DDPGLoss

__all__ = ["energy_td_correlation", "pearson_r"]


def pearson_r(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Pearson correlation of two ``[n]`` tensors (``n >= 2``); NaN if either is constant."""
    if x.shape != y.shape or x.ndim != 1 or x.numel() < 2:
        raise ValueError(f"pearson_r needs two [n] tensors, n >= 2; got {x.shape} and {y.shape}.")
    return torch.corrcoef(torch.stack((x.double(), y.double())))[0, 1]


@torch.no_grad()
def energy_td_correlation(
    rb: ReplayBuffer,
    td_error: DDPGLoss | Callable[[TensorDictBase], torch.Tensor],
    *,
    max_trajectories: int = 1000,
    chunk_size: int = 8192,
    energy_key: NestedKey = ("next", "trajectory_energy"),
    generator: torch.Generator | None = None,
) -> dict:
    """Pearson r between trajectory energy and mean |TD error| per trajectory in ``rb``.

    Up to ``max_trajectories`` complete, intact trajectories are drawn uniformly (without
    replacement) from the buffer's hindsight sampler; every step of them is scored with the
    stored (not relabeled) goals by ``td_error``. Energy is read from ``energy_key`` at each
    trajectory's last step, so every arm (EBP, uniform HER, PER) can be analysed. Random draws
    of the scoring (TD3's target noise, SAC's actions) come from a forked RNG: the caller's
    random streams are left as they were.

    Args:
        rb: a replay buffer whose sampler is one of :mod:`torchrl_ebp.sampler`'s.
        td_error: a ``DDPGLoss`` with its value estimator made (``|δ|`` is the square root of
            its ``loss_value``'s ``td_error``), or any function of a ``[n]`` TensorDict of stored
            transitions (on the buffer's device) returning ``|δ|`` ``[n]``, e.g. one over a
            ``TD3Loss`` or ``SACLoss``.
        max_trajectories: how many trajectories to score.
        chunk_size: rows per forward pass.
        energy_key: where the trajectory energy is stored.
        generator: RNG of the trajectory draw.

    Returns:
        ``{"pearson_r": float, "trajectories": int, "energy": [n], "abs_td_error": [n]}``.
    """
    index = getattr(rb.sampler, "trajectory_index", None)
    if index is None:
        raise ValueError(
            "energy_td_correlation needs a replay buffer with a torchrl_ebp hindsight sampler "
            "that has seen data (EnergyPrioritizedSampler or HindsightPERSampler)."
        )
    rows = index.sampleable()
    if rows.numel() < 2:
        raise ValueError(
            f"energy_td_correlation needs at least 2 complete trajectories; the buffer has "
            f"{rows.numel()}."
        )
    pick = torch.randperm(rows.numel(), generator=generator, device=rows.device)
    rows = rows[pick[:max_trajectories]]
    lengths = index.length[rows]
    slots = index.slots_of(rows)  # [sum(lengths)], trajectory by trajectory
    owner = torch.repeat_interleave(torch.arange(rows.numel(), device=rows.device), lengths)
    last = index.record_slots[rows, lengths - 1]
    energy = rb.storage[last].get(energy_key).reshape(-1).double().cpu()
    score = _abs_td_error(td_error)
    cuda = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    with torch.random.fork_rng(devices=cuda):  # no CUDA context for a CPU-only caller
        abs_td = torch.cat(
            [score(rb.storage[chunk]).reshape(-1) for chunk in slots.split(chunk_size)]
        )
    mean_abs_td = torch.zeros(rows.numel(), dtype=torch.float64, device=abs_td.device)
    mean_abs_td.index_add_(0, owner.to(abs_td.device), abs_td.double())
    mean_abs_td = (mean_abs_td / lengths.to(abs_td.device)).cpu()
    return {
        "pearson_r": pearson_r(energy, mean_abs_td).item(),
        "trajectories": int(rows.numel()),
        "energy": energy,
        "abs_td_error": mean_abs_td,
    }


def _abs_td_error(td_error) -> Callable[[TensorDictBase], torch.Tensor]:
    if isinstance(td_error, DDPGLoss):
        device = next(td_error.parameters()).device
        return lambda td: td_error.loss_value(td.to(device))[1]["td_error"].sqrt()
    if isinstance(td_error, nn.Module) or not callable(td_error):
        raise TypeError(
            "energy_td_correlation: td_error must be a DDPGLoss or a function of a TensorDict "
            f"returning |delta| per row; got {type(td_error).__name__} (wrap other losses in a "
            "function returning |delta| [n], as recipes/learners.Learner.abs_td_error does)."
        )
    return td_error
