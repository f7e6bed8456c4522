"""The parts the hindsight samplers share: the write bookkeeping (``hindsight_writes.py``),
the draw tables, and the HER relabel written in TorchRL's relabel hook.

:class:`~torchrl_ebp.sampler.EnergyPrioritizedSampler` (EBP, uniform HER) and
:class:`~torchrl_ebp.per.HindsightPERSampler` (HER + PER) are built on it; how it plugs into a
buffer (the write hook, the lazy flush, the relabel hook, the host syncs) is in
``docs/DESIGN.md``.
"""

from __future__ import annotations

import threading
from numbers import Integral
from typing import Any, NamedTuple

import torch
from tensordict import NestedKey, TensorDictBase, is_tensor_collection
from tensordict.utils import unravel_key
from torchrl.data.replay_buffers.storages import Storage

from torchrl_ebp.her import (
    check_her_ratio,
    check_strategy,
    goal_steps,
    relabel,
    uniform_int,
    uniforms,
)
from torchrl_ebp.hindsight_writes import _column, _storage_table, _WriteBookkeeping
from torchrl_ebp.trajectories import TrajectoryIndex


class _Tables(NamedTuple):
    """Draw tables over the ``K`` record rows, rebuilt after writes (``O(K)``, no gathers).

    Rows that may not be drawn have zero width in the cumulative tables, so
    ``searchsorted(cdf, u, right=True)`` with ``u`` in ``[0, 1)`` lands on a drawable row.
    """

    steps_cdf: torch.Tensor | None  # [K] long, cumulative lengths of drawable rows ("random")
    steps_total: int  # number of drawable steps
    cdf: torch.Tensor | None  # [K] float64, cumulative probabilities, cdf[-1] == 1
    weight: torch.Tensor | None  # [K] float32, importance weights
    uniform: bool  # every priority was zero: uniform fallback


class _Hindsight(_WriteBookkeeping):
    """The parts the hindsight samplers share: bookkeeping on writes and the relabel hook."""

    _needs_energy = False

    def _setup(
        self,
        reward_fn,
        strategy: str,
        her_ratio: float,
        *,
        include_incomplete: bool,
        energy_key: NestedKey,
        traj_key: NestedKey,
        done_key: NestedKey,
        achieved_goal_key: NestedKey,
        desired_goal_key: NestedKey,
        reward_key: NestedKey,
        relabeled_key: NestedKey,
    ) -> None:
        if not callable(reward_fn):
            raise TypeError(
                "reward_fn must be a callable (achieved_goal, desired_goal) -> reward, e.g. "
                f"torchrl_ebp.her.fetch_reward; got {type(reward_fn).__name__}."
            )
        self.reward_fn = reward_fn
        self.strategy = check_strategy(strategy)
        self.her_ratio = check_her_ratio(her_ratio)
        self.include_incomplete = bool(include_incomplete)
        self.energy_key = unravel_key(energy_key)
        self.traj_key = unravel_key(traj_key)
        self.done_key = unravel_key(done_key)
        self.achieved_goal_key = unravel_key(achieved_goal_key)
        self.desired_goal_key = unravel_key(desired_goal_key)
        self.reward_key = unravel_key(reward_key)
        self.relabeled_key = unravel_key(relabeled_key)
        self._next_achieved_goal_key = unravel_key(("next", self.achieved_goal_key))
        self._index: TrajectoryIndex | None = None
        self._tables: _Tables | None = None
        self._reset_pending()
        self._warned_uniform = False
        self._local = threading.local()
        self._hook_seen = False  # the buffer has called _set_sample_names with a stash

    # ---- draw tables ------------------------------------------------------------------------
    def _priorities(self, drawable: torch.Tensor) -> torch.Tensor | None:
        """``[K]`` float64 priorities of the record rows (0 where not ``drawable``), or ``None``."""
        return None

    def _weight_exponent(self) -> float | None:
        """``β`` of the ``priority_weight`` output, ``None`` for no weights."""
        return None

    def _build_tables(self) -> _Tables:
        index = self._index
        drawable = index.drawable(self.include_incomplete)
        lengths = torch.where(drawable, index.length, 0)
        steps_cdf = lengths.cumsum(0) if self.strategy == "random" else None
        steps_total = int(lengths.sum())
        priority = self._priorities(drawable)
        if priority is None or not steps_total:
            return _Tables(steps_cdf, steps_total, None, None, False)
        cdf = priority.cumsum(0)
        total = float(cdf[-1])
        uniform = not total > 0
        if uniform:
            priority = drawable.double()
            cdf = priority.cumsum(0)
            total = float(cdf[-1])
        weight = None
        beta = self._weight_exponent()
        if beta is not None:
            # (M P_i)^-β / max_j (M P_j)^-β = (p_i / p_min)^-β, p_min over the drawable rows
            positive = priority > 0
            p_min = torch.where(positive, priority, torch.inf).min()
            ratio = (priority.log() - p_min.log()).mul_(-beta).exp_()  # no overflow of p/p_min
            weight = torch.where(positive, ratio, 0.0).float()
        # cdf[-1] / cdf[-1] == 1 exactly and u < 1, so searchsorted needs no clamp
        return _Tables(steps_cdf, steps_total, cdf.div_(total), weight, uniform)

    def _sampleable_tables(self) -> _Tables:
        if self._tables is None:
            self._tables = self._build_tables()
        return self._tables

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        if self._index is None:
            return 0
        self._flush()
        return self._sampleable_tables().steps_total

    def _check_sampleable(self, storage: Storage, batch_size) -> tuple[TensorDictBase, _Tables]:
        if isinstance(batch_size, bool) or not isinstance(batch_size, Integral) or batch_size < 1:
            raise ValueError(
                f"batch_size={batch_size!r}: expected an int >= 1 (the sampled transitions), "
                "passed as rb.sample(batch_size) or ReplayBuffer(batch_size=...)."
            )
        if len(storage) == 0:
            raise RuntimeError(
                "Cannot sample from an empty replay buffer: extend it with collected frames first."
            )
        if self._index is None:
            raise RuntimeError(
                f"{type(self).__name__} has not seen the data in this storage: it reads new "
                "frames when the replay buffer writes them, so write through rb.extend / rb.add "
                "of the buffer that holds this sampler (or restore its state with rb.loads)."
            )
        table = _storage_table(storage)
        self._flush()
        tables = self._sampleable_tables()
        if not tables.steps_total:
            raise RuntimeError(
                f"The replay buffer holds {len(storage)} steps but no complete trajectory: a "
                f"trajectory can be sampled once its last step ({self.done_key!r} True) is "
                "written, and leaves the buffer as soon as one of its steps is overwritten. "
                "Collect whole episodes before sampling (EnergyPrioritizedSampler also takes "
                "include_incomplete=True)."
            )
        return table, tables

    # ---- relabel ----------------------------------------------------------------------------
    def _draws(self, batch_size: int, extra: int) -> torch.Tensor:
        """``[extra + 2, B]`` float64 uniforms: ``extra`` for the arm, then the goal's, the coin."""
        return uniforms((extra + 2, batch_size), self._rng, self._index.device)

    def _stash_relabel(
        self,
        table: TensorDictBase,
        tables: _Tables,
        row: torch.Tensor,
        step: torch.Tensor,
        length: torch.Tensor,
        u_goal: torch.Tensor,
        u_coin: torch.Tensor,
        *,
        with_slots: bool = False,
    ) -> torch.Tensor | None:
        """Picks the goal source of each sample and stashes ``(goal [B, *G], mask [B])``.

        ``row``, ``step``, ``length``: ``[B]`` long, the sampled record rows, steps and lengths;
        ``u_goal``, ``u_coin``: ``[B]`` uniforms for the goal source and the relabel coin.
        With ``with_slots``, the storage slots of the sampled steps are looked up in the same
        gather as the goal sources' and returned (``[B]`` long); otherwise ``None``.
        """
        index = self._index
        width = index.record_slots.shape[1]
        position = torch.mul(row, width)  # flat position of each row's step 0 in record_slots
        if self.strategy == "random":
            # a uniform step among all drawable steps: the u-th of the cumulative table
            u = uniform_int(tables.steps_total, u_goal)
            goal_row = torch.searchsorted(tables.steps_cdf, u, right=True)
            # u - (steps before goal_row) = u - steps_cdf[goal_row] + length[goal_row]
            goal_position = (
                torch.mul(goal_row, width)
                .add_(u)
                .sub_(tables.steps_cdf.index_select(0, goal_row))
                .add_(index.length.index_select(0, goal_row))
            )
        else:
            goal_position = goal_steps(step, length, self.strategy, u_goal).add_(position)
        flat = index.record_slots.view(-1)
        if with_slots:
            both = flat.index_select(0, torch.cat((position.add_(step), goal_position)))
            slots, goal_slots = both[: row.numel()], both[row.numel() :]  # views, no split()
        else:
            slots, goal_slots = None, flat.index_select(0, goal_position)
        achieved = _column(
            table,
            self._next_achieved_goal_key,
            "the storage must hold the goal env's achieved goals",
        )
        if goal_slots.device != achieved.device:
            goal_slots = goal_slots.to(achieved.device)
        goal = achieved.index_select(0, goal_slots)
        if getattr(self._local, "pending", None) is not None and not self._hook_seen:
            raise RuntimeError(
                f"{type(self).__name__}: the previous sample's batch was never relabeled: the "
                "replay buffer did not pass it to the sampler's _set_sample_names hook (TorchRL's "
                "ReplayBuffer._sample calls it in torchrl 0.15). Batches would leave with their "
                "stored goals. Sample through rb.sample() of a TorchRL ReplayBuffer (torchrl "
                "0.15.x); if that is what you did, this TorchRL version changed the hook."
            )
        self._local.pending = (goal, u_coin < self.her_ratio)
        return slots

    def _set_sample_names(self, data):
        pending = getattr(self._local, "pending", None)
        if pending is None:
            return data
        self._local.pending = None
        self._hook_seen = True  # the buffer calls the hook: a stale stash is a failed sample
        goal, mask = pending
        if not is_tensor_collection(data) or data.batch_size[:1] != goal.shape[:1]:
            raise RuntimeError(
                f"{type(self).__name__}: the gathered batch does not match the {goal.shape[0]} "
                "sampled steps (a sample unit or collate_fn reshaped it); hindsight samplers "
                "need the flat [B] tensordict batch."
            )
        return relabel(
            data,
            goal,
            mask,
            self.reward_fn,
            achieved_goal_key=self.achieved_goal_key,
            desired_goal_key=self.desired_goal_key,
            reward_key=self.reward_key,
            relabeled_key=self.relabeled_key,
        )

    # ---- checkpointing ----------------------------------------------------------------------
    def _hindsight_state(self) -> dict[str, Any]:
        self._flush()
        return {
            "index": None if self._index is None else self._index.state_dict(),
            "warned_uniform": self._warned_uniform,
        }

    def _load_hindsight_state(self, state: dict[str, Any]) -> None:
        index = state["index"]
        self._index = None
        self._reset_pending()
        if index is not None:
            self._index = TrajectoryIndex(index["capacity"], index["slot_record"].device)
            self._index.load_state_dict(index)
        self._warned_uniform = state["warned_uniform"]
        self._tables = None

    def _empty_hindsight(self) -> None:
        self._index = None
        self._tables = None
        self._reset_pending()

    def __getstate__(self):
        self._flush()
        state = super().__getstate__()
        state.pop("_local", None)
        state["_tables"] = None
        state["_pending_mask"] = None  # all False after the flush; rebuilt on the next write
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self.__dict__.setdefault("_hook_seen", False)  # pickled before the hook guard
        self._local = threading.local()
