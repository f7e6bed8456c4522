"""HER + PER (the paper's PER baseline) for stock TorchRL replay buffers.

:class:`HindsightPERSampler` draws transitions by TD-error priority from TorchRL's sum tree and
relabels their goals with hindsight, with the trajectory bookkeeping of
:mod:`torchrl_ebp.hindsight`. ``HERPrioritizedSampler`` is its old, deprecated name.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey
from torchrl.data.replay_buffers.samplers import PrioritizedSampler
from torchrl.data.replay_buffers.storages import Storage

from torchrl_ebp.her import (
    uniforms,
)
from torchrl_ebp.hindsight import _Hindsight
from torchrl_ebp.trajectories import WriteResult

__all__ = ["HindsightPERSampler", "HERPrioritizedSampler"]


def _tree_device(tree) -> torch.device:
    """The device of a TorchRL sum/min tree (the CPU trees have no ``device`` attribute)."""
    return torch.device(getattr(tree, "device", "cpu"))


class HindsightPERSampler(_Hindsight, PrioritizedSampler):
    """HER + PER: TD-error priorities per transition in TorchRL's sum tree, then HER relabel.

    The paper's PER baseline. A transition enters the tree at the max priority seen so far
    once its trajectory is complete; slots of incomplete or overwritten trajectories have
    zero probability (and are skipped by :meth:`update_priority`). After each loss step call
    ``rb.update_priority(batch["index"], abs_td_error)`` with ``|δ|``: TorchRL's ``DDPGLoss``
    writes ``td_error`` = ``δ²``, so pass ``loss["td_error"].sqrt()`` (as the recipe does), not
    ``rb.update_tensordict_priority(batch)``, which would read ``δ²``; anneal ``beta`` yourself
    (``sampler.beta = ...``).
    ``info["priority_weight"]`` = ``(p_i / p_min)^-β``, the weight TorchRL losses read.

    Trajectory bookkeeping and relabel are those of :class:`EnergyPrioritizedSampler` (see it
    for the keys, how trajectories are told apart and what a batch holds).

    Args:
        reward_fn, strategy, her_ratio: as for :class:`EnergyPrioritizedSampler`.

    Keyword Args:
        max_capacity (int): the storage capacity (size of the sum tree).
        alpha (float): priority exponent, 0.6. beta (float): importance exponent, 0.4.
        eps (float): added to every priority, 1e-8. dtype: the trees' dtype.
        traj_key, done_key, achieved_goal_key, desired_goal_key, reward_key, relabeled_key:
            the data keys.
    """

    def __init__(
        self,
        reward_fn,
        strategy: str = "future",
        her_ratio: float = 0.8,
        *,
        max_capacity: int,
        alpha: float = 0.6,
        beta: float = 0.4,
        eps: float = 1e-8,
        dtype: torch.dtype = torch.float,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        achieved_goal_key: NestedKey = "achieved_goal",
        desired_goal_key: NestedKey = "desired_goal",
        reward_key: NestedKey = ("next", "reward"),
        relabeled_key: NestedKey = "her_relabeled",
    ):
        PrioritizedSampler.__init__(self, max_capacity, alpha, beta, eps=eps, dtype=dtype)
        self._setup(
            reward_fn,
            strategy,
            her_ratio,
            include_incomplete=False,
            energy_key=("next", "trajectory_energy"),
            traj_key=traj_key,
            done_key=done_key,
            achieved_goal_key=achieved_goal_key,
            desired_goal_key=desired_goal_key,
            reward_key=reward_key,
            relabeled_key=relabeled_key,
        )

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        if storage is not None:
            self._maybe_init_from_storage(storage)
            if storage.max_size > self._max_capacity:  # the C++ trees do not check their bounds
                raise ValueError(
                    f"HindsightPERSampler(max_capacity={self._max_capacity}) is smaller than "
                    f"its storage ({storage.max_size} slots): the sum tree would be written past "
                    f"its end. Pass max_capacity={storage.max_size}, the storage's size."
                )
        super().mark_update(index, storage=storage)

    def _apply(self, result: WriteResult) -> None:
        super()._apply(result)
        device = self.device
        removed = result.removed.to(device)
        if removed.numel():
            self._sum_tree[removed] = torch.zeros(removed.numel(), dtype=self.dtype, device=device)
            self._min_tree[removed] = torch.full(
                (removed.numel(),), torch.finfo(self.dtype).max, dtype=self.dtype, device=device
            )
        if result.completed.numel():
            slots = self._index.slots_of(result.completed).to(device)
            # in the trees' dtype: TorchRL's C++ trees refuse another one (dtype=torch.float64)
            priority = torch.as_tensor(self.default_priority, dtype=self.dtype)
            PrioritizedSampler.update_priority(self, slots, priority)

    @torch.no_grad()
    def update_priority(self, index, priority, *, storage: Storage | None = None) -> None:
        """Sets the priorities of the slots that still hold a complete, intact trajectory."""
        if self._index is None:
            return
        self._flush()
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        priority = torch.as_tensor(priority, dtype=self.dtype)  # the C++ trees take no other
        bad = ~torch.isfinite(priority) | (priority < 0)
        if bool(bad.any()):
            raise ValueError(
                f"update_priority: {int(bad.sum())} of {priority.numel()} priorities are inf, NaN "
                "or negative (e.g. the |TD error| of a diverged critic); priorities must be "
                "finite and >= 0."
            )
        keep = self._index.is_sampleable_slot(index.to(self._index.device)).to(index.device)
        if priority.numel() > 1:
            priority = priority.reshape(-1)[keep.to(priority.device)]
        if keep.any():
            PrioritizedSampler.update_priority(self, index[keep], priority, storage=storage)

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        table, tables = self._check_sampleable(storage, batch_size)
        index, device = self._index, self.device
        n = len(storage)
        if device.type == "cuda":
            bounds = (
                torch.zeros((), dtype=torch.long, device=device),
                torch.full((), n, device=device),
            )
        else:
            bounds = (0, n)
        p_sum = float(self._sum_tree.query(*bounds))
        p_min = float(self._min_tree.query(*bounds))
        if not p_sum > 0:
            raise RuntimeError(
                "HindsightPERSampler: every priority is zero; keep eps > 0 so that a zero "
                "TD error leaves a transition drawable."
            )
        u_slot, u_goal, u_coin = self._draws(batch_size, 1).unbind(0)
        slot, priority = self._scan(u_slot.to(device) * p_sum, p_sum, n)
        weight = (priority / p_min).pow(-self._beta)
        slot = slot.to(index.device)
        row, step = index.slot_record.index_select(0, slot), index.slot_step.index_select(0, slot)
        length = index.length.index_select(0, row)
        self._stash_relabel(table, tables, row, step, length, u_goal, u_coin)
        return slot, {"priority_weight": weight}

    def _scan(self, mass: torch.Tensor, p_sum: float, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B]`` slots drawn from the sum tree at ``mass`` ``[B]`` in ``[0, p_sum)``, and their
        priorities."""
        device = self.device

        def scan(mass):
            slot = torch.as_tensor(
                self._sum_tree.scan_lower_bound(mass.to(self.dtype)), device=device
            )
            return slot.reshape(-1).clamp_max_(n - 1)

        slot = scan(mass)
        priority = torch.as_tensor(self._sum_tree[slot], device=device)
        redraw = priority <= 0
        while redraw.any():
            # rounding in the tree can land a draw on a zero-priority slot: draw those again
            todo = redraw.nonzero().squeeze(-1)
            slot[todo] = scan(uniforms((todo.numel(),), self._rng, device) * p_sum)
            priority = torch.as_tensor(self._sum_tree[slot], device=device)
            redraw = priority <= 0
        return slot, priority

    def _empty(self) -> None:
        PrioritizedSampler._empty(self)
        self._empty_hindsight()

    def state_dict(self) -> dict[str, Any]:
        self._flush()  # the trees take the queued writes first
        return {**PrioritizedSampler.state_dict(self), **self._hindsight_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        # TorchRL takes the checkpoint's trees as they are: of another capacity, the next writes
        # would go past their end (the C++ trees do not check their bounds); of another dtype,
        # sample and update_priority (which cast to this sampler's) would fail. As in loads.
        capacity = getattr(state_dict["_sum_tree"], "size", self._max_capacity)
        if capacity != self._max_capacity:
            raise RuntimeError(
                f"Cannot load the trees of a capacity-{capacity} sampler into a "
                f"capacity-{self._max_capacity} one."
            )
        PrioritizedSampler.load_state_dict(self, state_dict)
        # a tree is indexed on its own device (the C++ trees read the index's memory directly)
        every = torch.arange(self._max_capacity, device=_tree_device(self._sum_tree))
        if torch.as_tensor(self._sum_tree[every[:2]]).dtype != self.dtype:
            self._rebuild_trees()  # new trees in this sampler's dtype
        self._load_hindsight_state(state_dict)

    def _maybe_init_from_storage(self, storage: Storage | None) -> None:
        # TorchRL's own moves the trees to a CUDA storage's device by making new, empty ones:
        # priorities loaded (resume) or written before the first write to that storage would
        # be lost, so the new trees take the old ones' values. Compared with the device asked
        # for (``_device``, which TorchRL's ``_tree_device_from_storage`` returns once set), not
        # with the trees' own name for it: a tree naming ``cuda`` as ``cuda:0`` would be
        # rebuilt, a whole-capacity copy, at every write
        device = self._tree_device_from_storage(storage)
        if device is not None and device != self._device:
            self._device = device
            self._rebuild_trees()

    def _rebuild_trees(self) -> None:
        """New trees (TorchRL's ``_init``: this sampler's dtype, on ``self._device``) that hold
        the priorities, minima and max priority of the old ones."""
        every = torch.arange(self._max_capacity, device=_tree_device(self._sum_tree))
        sums = torch.as_tensor(self._sum_tree[every], dtype=torch.float64).cpu()
        mins = torch.as_tensor(self._min_tree[every], dtype=torch.float64).cpu()
        max_priority = self._max_priority
        self._init()
        every = every.to(_tree_device(self._sum_tree))
        self._sum_tree[every] = sums.to(every.device, self.dtype)
        self._min_tree[every] = mins.to(every.device, self.dtype)
        self._max_priority = max_priority

    def dumps(self, path) -> None:
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        self._flush()
        every = torch.arange(self._max_capacity, device=self.device)
        state = {
            **self._hindsight_state(),
            "sum_tree": torch.as_tensor(self._sum_tree[every]).cpu(),
            "min_tree": torch.as_tensor(self._min_tree[every]).cpu(),
            "alpha": self._alpha,
            "beta": self._beta,
            "eps": self._eps,
            "max_priority": self._max_priority,
        }
        torch.save(state, path / "her_prioritized_sampler.pt")

    def loads(self, path) -> None:
        state = torch.load(Path(path).absolute() / "her_prioritized_sampler.pt")
        if state["sum_tree"].numel() != self._max_capacity:
            raise RuntimeError(
                f"Cannot load the trees of a capacity-{state['sum_tree'].numel()} sampler into a "
                f"capacity-{self._max_capacity} one."
            )
        every = torch.arange(self._max_capacity, device=self.device)
        self._sum_tree[every] = state["sum_tree"].to(self.device, self.dtype)
        self._min_tree[every] = state["min_tree"].to(self.device, self.dtype)
        self._alpha, self._beta, self._eps = state["alpha"], state["beta"], state["eps"]
        self._max_priority = state["max_priority"]
        self._load_hindsight_state(state)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(strategy={self.strategy!r}, her_ratio={self.her_ratio}, "
            f"alpha={self._alpha}, beta={self._beta}, eps={self._eps})"
        )


class HERPrioritizedSampler(HindsightPERSampler):
    """Deprecated: the old name of :class:`HindsightPERSampler` (it did not say PER)."""

    def __init__(self, *args, **kwargs):
        warnings.warn(
            "HERPrioritizedSampler is now HindsightPERSampler (HER + PER); the old name will be "
            "removed in a later release.",
            DeprecationWarning,
            stacklevel=3,  # the caller's line: TorchRL's sampler metaclass __call__ is between
        )
        super().__init__(*args, **kwargs)
