"""Energy-Based Prioritization (EBP) and uniform HER for stock TorchRL replay buffers.

:class:`EnergyPrioritizedSampler` draws a trajectory with ``P ∝ E_traj^α``, then a uniform
step, and relabels goals with hindsight; ``prioritize=False`` is uniform HER. The HER + PER
sampler is :class:`~torchrl_ebp.per.HindsightPERSampler` (importable from here as well).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from torchrl_ebp.her import (
    uniform_int,
)
from torchrl_ebp.hindsight import _Hindsight

__all__ = ["EnergyPrioritizedSampler", "HindsightPERSampler", "HERPrioritizedSampler"]


class EnergyPrioritizedSampler(_Hindsight, Sampler):
    """Energy-Based Prioritization of hindsight experience (Zhao & Tresp, CoRL 2018).

    Draws a trajectory ``i`` with ``P(i) = p_i / Σ_j p_j`` over the complete, intact
    trajectories of the buffer, ``p_i = (E_i + eps)^α`` (or ``(1/rank(E_i + eps))^α`` with
    ``rank_based``: rank 1 for the highest energy, ties by record row), then a step uniformly
    within it, then relabels its goal (module :mod:`torchrl_ebp.her`). With every sampleable
    energy zero it draws uniformly and warns once. ``prioritize=False`` is uniform HER
    (uniform trajectory, uniform step) through the same code path.

    ``E_i`` is ``energy_key`` at the trajectory's last step, read once when that step is
    written; the learner never changes it. A trajectory is sampleable from its last step
    (``done_key`` True) on, and leaves the distribution the moment any of its slots is
    overwritten; it is then never returned again, not even as a goal source.

    Trajectories are told apart by ``traj_key`` when the data holds it (TorchRL collectors
    write ``("collector", "traj_ids")``; frames of many envs may then be interleaved).
    Otherwise by ``done_key`` alone: the frames of every write are then **one env's stream in
    time order**, and a trajectory still open at the end of a write continues in the next.
    An extend larger than the capacity keeps its last ``N`` rows (what the writer leaves in
    storage); with done flags its first trajectory is dropped (its start cannot be seen),
    with trajectory ids it raises (the cut trajectories cannot be identified).

    Each sampled batch gets (before the buffer's transform, see the module doc):
    ``desired_goal`` and ``("next", "desired_goal")`` (the hindsight goal in relabeled rows),
    ``("next", "reward")`` recomputed for **every** row as
    ``reward_fn(("next", "achieved_goal"), ("next", "desired_goal"))`` (one reward function
    for real and hindsight rows; it equals the stored reward when ``reward_fn`` is the env's),
    and ``her_relabeled`` ``[B]`` bool. Storage is never written.

    Args:
        reward_fn: ``(achieved_goal [B, *G], desired_goal [B, *G]) -> [B] or [B, 1]``, e.g.
            :func:`torchrl_ebp.her.fetch_reward` or ``torchrl_ebp.her.hand_reward(...)``.
        strategy (str): ``"future"`` (default), ``"final"``, ``"episode"`` or ``"random"``.
        her_ratio (float): probability to relabel each sample, ``k/(k+1)``; 0.8 (k=4).

    Keyword Args:
        prioritize (bool): draw trajectories by energy (default) or uniformly (HER).
        alpha (float): priority exponent, 1 as in the paper.
        rank_based (bool): priorities from the energy rank instead of its value.
        eps (float): floor added to every energy (0: a zero-energy trajectory is never drawn).
        beta (float, optional): if set, ``info["priority_weight"]`` = ``(M·P(i))^-β`` divided by
            its max over the drawable trajectories (``M`` of them); TorchRL's losses read it.
        include_incomplete (bool): also draw trajectories still being written (their energy and
            goals so far). Defaults to ``False``.
        energy_key, traj_key, done_key, achieved_goal_key, desired_goal_key, reward_key,
            relabeled_key: the data keys (defaults in the signature). Goals are read from
            ``("next", achieved_goal_key)``.

    Examples:
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(1_000_000),
        ...     sampler=EnergyPrioritizedSampler(her.fetch_reward, "future", 0.8),
        ...     batch_size=256,
        ... )
        >>> rb.extend(collector_batch.reshape(-1))  # energy from TrajectoryEnergy
        >>> batch = rb.sample()
    """

    def __init__(
        self,
        reward_fn,
        strategy: str = "future",
        her_ratio: float = 0.8,
        *,
        prioritize: bool = True,
        alpha: float = 1.0,
        rank_based: bool = False,
        eps: float = 0.0,
        beta: float | None = None,
        include_incomplete: bool = False,
        energy_key: NestedKey = ("next", "trajectory_energy"),
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        achieved_goal_key: NestedKey = "achieved_goal",
        desired_goal_key: NestedKey = "desired_goal",
        reward_key: NestedKey = ("next", "reward"),
        relabeled_key: NestedKey = "her_relabeled",
    ):
        for name, value in (
            ("alpha", alpha),
            ("eps", eps),
            ("beta", 0.0 if beta is None else beta),
        ):
            if not (value >= 0 and float(value) < float("inf")):
                raise ValueError(f"{name} must be finite and >= 0; got {value}.")
        self.prioritize = bool(prioritize)
        self.alpha = float(alpha)
        self.rank_based = bool(rank_based)
        self.eps = float(eps)
        self.beta = None if beta is None else float(beta)
        self._needs_energy = self.prioritize
        self._setup(
            reward_fn,
            strategy,
            her_ratio,
            include_incomplete=include_incomplete,
            energy_key=energy_key,
            traj_key=traj_key,
            done_key=done_key,
            achieved_goal_key=achieved_goal_key,
            desired_goal_key=desired_goal_key,
            reward_key=reward_key,
            relabeled_key=relabeled_key,
        )

    def _priorities(self, drawable: torch.Tensor) -> torch.Tensor:
        if not self.prioritize:
            return drawable.double()
        energy = self._index.energy
        if self.eps:
            energy = energy + self.eps
        if self.rank_based:
            order = torch.argsort(
                torch.where(drawable, energy, -torch.inf), descending=True, stable=True
            )
            rank = torch.empty_like(energy)
            rank[order] = torch.arange(
                1, energy.numel() + 1, dtype=energy.dtype, device=energy.device
            )
            energy = rank.reciprocal()
        # P ∝ E^α is scale-free: dividing by the largest drawable E first keeps E^α within
        # [0, 1] for any finite energies and α (1e308 or α = 1000 would overflow to inf)
        energy = torch.where(drawable, energy, 0.0)
        energy = energy / energy.max().clamp_min(torch.finfo(energy.dtype).tiny)
        return energy if self.alpha == 1 else energy.pow(self.alpha)

    def _weight_exponent(self) -> float | None:
        return self.beta

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        table, tables = self._check_sampleable(storage, batch_size)
        if tables.uniform and not self._warned_uniform:
            self._warned_uniform = True
            warnings.warn(
                f"EnergyPrioritizedSampler: every sampleable trajectory has zero energy "
                f"({self.energy_key!r}); sampling uniformly until one has energy.",
                RuntimeWarning,
                stacklevel=2,
            )
        # one op per step, each over [B] (or [4, B]) only; no host sync
        u_row, u_step, u_goal, u_coin = self._draws(batch_size, 2).unbind(0)
        row = torch.searchsorted(tables.cdf, u_row, right=True)
        length = self._index.length.index_select(0, row)
        step = uniform_int(length, u_step)
        slots = self._stash_relabel(
            table, tables, row, step, length, u_goal, u_coin, with_slots=True
        )
        info = {}
        if tables.weight is not None:
            info["priority_weight"] = tables.weight.index_select(0, row)
        return slots, info

    def _empty(self) -> None:
        self._empty_hindsight()

    def state_dict(self) -> dict[str, Any]:
        return self._hindsight_state()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._load_hindsight_state(state_dict)

    def dumps(self, path) -> None:
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "hindsight_sampler.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path).absolute() / "hindsight_sampler.pt"))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(strategy={self.strategy!r}, her_ratio={self.her_ratio}, "
            f"prioritize={self.prioritize}, alpha={self.alpha}, rank_based={self.rank_based}, "
            f"eps={self.eps}, beta={self.beta}, include_incomplete={self.include_incomplete})"
        )


# the PER sampler, importable from here as before
from torchrl_ebp.per import HERPrioritizedSampler, HindsightPERSampler  # noqa: E402
