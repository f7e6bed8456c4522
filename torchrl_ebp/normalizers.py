"""Running mean/std normaliser of observations and goals, as in the HER baselines (SPEC §4).

TorchRL's :class:`~torchrl.envs.VecNorm` and :class:`~torchrl.envs.ObservationNorm` are env
transforms: they normalise the data before it is stored. HER needs the normaliser *inside* the
actor and critic, because relabeling rewrites goals after storage and the goal statistics must
be those of the relabeled goals (stored data stays raw). :class:`RunningNormalizer` is that
module: it reproduces ``baselines/her/normalizer.py`` (sum, sum of squares and a count that
starts at 1; ``std = sqrt(max(eps², E[x²] − E[x]²))``) and the ``clip_obs`` pre-clip of
``baselines/her/ddpg.py``.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["RunningNormalizer"]


class RunningNormalizer(nn.Module):
    """``clip((clip(x, ±clip_input) − mean) / std, ±clip_range)`` with running statistics.

    The statistics are buffers (float64 sums, float32 ``mean``/``std``), so they travel with
    ``state_dict()``, ``TensorDict.from_module`` and collector weight updates; they change only
    through :meth:`update`, never through gradients.

    Args:
        size: the feature dimension D.
        eps: lower bound of the standard deviation (``norm_eps = 0.01``).
        clip_range: normalised values are clipped to ``[-clip_range, clip_range]`` (5).
        clip_input: inputs are clipped to ``[-clip_input, clip_input]`` before anything else,
            both when normalising and when updating (``clip_obs = 200``).

    Shapes: :meth:`forward` and :meth:`update` take ``[..., D]``; forward returns ``[..., D]``.
    """

    def __init__(
        self, size: int, *, eps: float = 0.01, clip_range: float = 5.0, clip_input: float = 200.0
    ):
        super().__init__()
        if size <= 0:
            raise ValueError(f"RunningNormalizer: size must be positive, got {size}.")
        if not eps > 0:
            raise ValueError(f"RunningNormalizer: eps must be > 0, got {eps}.")
        self.size, self.eps, self.clip_range, self.clip_input = size, eps, clip_range, clip_input
        self.register_buffer("sum", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("sumsq", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("count", torch.ones((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Adds the rows of ``x`` ``[..., D]`` to the statistics and recomputes mean and std."""
        if x.shape[-1] != self.size:
            raise ValueError(
                f"RunningNormalizer.update: expected last dim {self.size}, got {tuple(x.shape)}."
            )
        x = x.detach().reshape(-1, self.size).to(self.sum).clamp(-self.clip_input, self.clip_input)
        self.sum.add_(x.sum(0))
        self.sumsq.add_(x.square().sum(0))
        self.count.add_(x.shape[0])
        mean = self.sum / self.count
        var = (self.sumsq / self.count - mean.square()).clamp_min(self.eps**2)
        self.mean.copy_(mean)
        self.std.copy_(var.sqrt())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.clamp(-self.clip_input, self.clip_input)
        return ((x - self.mean) / self.std).clamp(-self.clip_range, self.clip_range)

    def extra_repr(self) -> str:
        return (
            f"size={self.size}, eps={self.eps}, clip_range={self.clip_range}, "
            f"clip_input={self.clip_input}, count={int(self.count)}"
        )
