"""Energy ↔ TD-error analysis of a replay buffer (the paper's Figure 5, Pearson r ≈ 0.6)."""

from __future__ import annotations

import torch
from tensordict import NestedKey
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
    loss_module: DDPGLoss,
    *,
    max_trajectories: int = 1000,
    chunk_size: int = 8192,
    energy_key: NestedKey = ("next", "trajectory_energy"),
    generator: torch.Generator | None = None,
) -> dict:
    """Pearson r between trajectory energy and mean |TD error| per trajectory in ``rb``.

    Up to ``max_trajectories`` complete, intact trajectories are drawn uniformly (without
    replacement) from the buffer's hindsight sampler; every step of them is scored with the
    stored (not relabeled) goals by ``loss_module.loss_value``, whose ``td_error`` is the
    squared TD error, so ``|δ| = sqrt(td_error)``. Energy is read from ``energy_key`` at each
    trajectory's last step, so every arm (EBP, uniform HER, PER) can be analysed.

    Args:
        rb: a replay buffer whose sampler is one of :mod:`torchrl_ebp.sampler`'s.
        loss_module: a ``DDPGLoss`` with its value estimator made.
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
    device = next(loss_module.parameters()).device
    abs_td = torch.cat(
        [
            loss_module.loss_value(rb.storage[chunk].to(device))[1]["td_error"].sqrt().reshape(-1)
            for chunk in slots.split(chunk_size)
        ]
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
