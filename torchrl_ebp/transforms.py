"""``TrajectoryEnergy``: the TorchRL transform over :mod:`torchrl_ebp.energy`."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_ebp.energy import SliceLike, check_energy_params, energy_step, transition_energy
from torchrl_ebp.trajectories import episode_starts

__all__ = ["TrajectoryEnergy"]


class TrajectoryEnergy(Transform):
    """Writes transition and trajectory energy of the achieved goal (SPEC §1).

    Reads ``achieved_goal`` (``s_t``) and ``("next", "achieved_goal")`` (``s_{t+1}``) and writes

    - ``("next", "transition_energy")`` ``[..., 1]``: ``e_t = clip(E(t+1) - E(t), 0, clip_max)``;
    - ``("next", "trajectory_energy")`` ``[..., 1]``: ``e_0 + … + e_t`` since the episode
      started, i.e. ``E_traj`` at the episode's last step.

    Three equivalent uses (same numbers to float tolerance):

    1. **Env transform**, streaming step by step::

           env = TransformedEnv(GymEnv("FetchPickAndPlace-v4"),
                                Compose(DoubleToFloat(), TrajectoryEnergy(**energy_preset(...))))

       Like :class:`~torchrl.envs.StepCounter`, the per-env state lives in the
       tensordict, so batched envs, ``ParallelEnv`` and partial resets need no
       bookkeeping here: ``motion_energy`` (kinetic + rotational energy of the current
       state, i.e. its velocity), ``trajectory_energy`` and ``transition_energy`` are
       declared observations (the first two also state entries), zeroed on reset.
       Put ``DoubleToFloat`` first so both goals of a step share one dtype.
    2. **On collected data**, ``[B, T]`` or flat with interleaved trajectories:
       ``TrajectoryEnergy(...)(batch)`` or as a replay buffer write-time transform /
       collector ``postproc`` (``inv``). Trajectories are told apart by
       ``("collector", "traj_ids")`` when present, else by ``("next", "done")``
       (along the last dim of a ``[B, T]`` batch, or in order for a flat one). Each
       trajectory's first frame in the batch is taken as its start (checked against
       ``step_count`` when present), so collect whole episodes or use (1). Data that
       already holds ``("next", "trajectory_energy")`` is returned unchanged: energy is
       computed once, which also makes the sample-time ``forward`` of a replay buffer free.
    3. The functional core :func:`torchrl_ebp.transition_energy`.

    Args:
        pos, quat, dt, gravity, mass, inertia, weights, clip_max, wrap_angles: see
            :func:`torchrl_ebp.transition_energy` (``energy_preset(env_id)`` gives them).
        achieved_goal_key: the achieved-goal entry. Defaults to ``"achieved_goal"``.
        traj_key: the trajectory-id entry of collected data.
    """

    transition_key = "transition_energy"
    trajectory_key = "trajectory_energy"
    motion_key = "motion_energy"

    def __init__(
        self,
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
        achieved_goal_key: NestedKey = "achieved_goal",
        traj_key: NestedKey = ("collector", "traj_ids"),
    ):
        self.energy_kwargs = check_energy_params(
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
        self.achieved_goal_key = achieved_goal_key
        self.traj_key = traj_key
        super().__init__(
            in_keys=[achieved_goal_key],
            out_keys=[self.transition_key, self.trajectory_key, self.motion_key],
        )

    # ---- env transform: streaming ---------------------------------------------------------
    def _zeros_like_state(self, ag: torch.Tensor) -> torch.Tensor:
        return ag.new_zeros((*ag.shape[:-1], 1))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        zeros = self._zeros_like_state(tensordict_reset.get(self.achieved_goal_key))
        reset = None if tensordict is None else tensordict.get("_reset", None)
        for key in (self.transition_key, self.trajectory_key, self.motion_key):
            previous = None if reset is None else tensordict.get(key, None)
            if previous is None:
                tensordict_reset.set(key, zeros)
            else:  # partial reset: keep the state of the envs that go on
                tensordict_reset.set(key, torch.where(reset.reshape(zeros.shape), zeros, previous))
        return tensordict_reset

    _reset_on_native_autoreset = _reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        next_ag = next_tensordict.get(self.achieved_goal_key)
        ag = tensordict.get(self.achieved_goal_key).to(next_ag.dtype)
        motion = tensordict.get(self.motion_key, None)
        if motion is None:
            raise KeyError(
                f"TrajectoryEnergy: '{self.motion_key}' missing from the step input; reset the "
                "env through the TransformedEnv that holds this transform before stepping it."
            )
        e, next_motion = energy_step(ag, next_ag, motion, **self.energy_kwargs)
        next_tensordict.set(self.transition_key, e)
        next_tensordict.set(self.trajectory_key, tensordict.get(self.trajectory_key) + e)
        next_tensordict.set(self.motion_key, next_motion)
        return next_tensordict

    def _energy_spec(self, ag_spec) -> Unbounded:
        return Unbounded(shape=(*ag_spec.shape[:-1], 1), dtype=ag_spec.dtype, device=ag_spec.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        ag_spec = observation_spec[self.achieved_goal_key]
        check_energy_params(ag_spec.shape[-1], **self.energy_kwargs)  # slices fit the goal
        for key in (self.transition_key, self.trajectory_key, self.motion_key):
            observation_spec[key] = self._energy_spec(ag_spec)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        ag_spec = self.parent.full_observation_spec[self.achieved_goal_key]
        state_spec = input_spec["full_state_spec"]  # TorchRL's env always has one: filled here
        for key in (self.trajectory_key, self.motion_key):
            state_spec[key] = self._energy_spec(ag_spec)
        return input_spec

    # ---- collected data: batch ------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if ("next", self.trajectory_key) in tensordict.keys(include_nested=True):
            return tensordict
        return self._energy_of_batch(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is not None:  # inside an env, inv sees the action input: nothing to do
            return tensordict
        return self.forward(tensordict)

    def _trajectory_ids(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[N]`` ids of the (row-major flattened) frames' trajectories."""
        traj_ids = tensordict.get(self.traj_key, None)
        if traj_ids is not None:
            return traj_ids.reshape(-1)
        done = tensordict.get(("next", "done"), None)
        if done is None:
            raise KeyError(
                f"TrajectoryEnergy needs {self.traj_key} or ('next', 'done') to tell "
                "trajectories apart in collected data; collect with a TorchRL collector."
            )
        done = done.reshape(*tensordict.shape, -1).any(-1)
        # the first frame of every row ([B, T]) or of the batch starts one
        return episode_starts(done).reshape(-1).cumsum(0)

    def _energy_of_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat = tensordict.reshape(-1)
        key = self.achieved_goal_key
        if key not in flat.keys(include_nested=True) or ("next", key) not in flat.keys(True):
            raise KeyError(
                f"TrajectoryEnergy needs '{key}' and ('next', '{key}') in the data; use a "
                "goal-conditioned env (gymnasium-robotics through GymEnv)."
            )
        ag, next_ag = flat.get(key), flat.get(("next", key))
        if ag.shape != next_ag.shape:
            raise ValueError(
                f"'{key}' {tuple(ag.shape)} and ('next', '{key}') {tuple(next_ag.shape)} disagree."
            )
        # Sort frames by trajectory (stable: time order kept), then lay each trajectory out as
        # one padded sequence s_0 … s_L so the functional core does all the arithmetic.
        ids = self._trajectory_ids(tensordict)
        order = torch.argsort(ids, stable=True)
        ids = ids[order]
        _, lengths = torch.unique_consecutive(ids, return_counts=True)
        starts = lengths.cumsum(0) - lengths
        seg = torch.repeat_interleave(torch.arange(len(lengths), device=ag.device), lengths)
        pos = torch.arange(len(ids), device=ag.device) - starts[seg]
        step_count = flat.get("step_count", None)
        if step_count is not None and bool((step_count.reshape(-1)[order][starts] != 0).any()):
            raise ValueError(
                "TrajectoryEnergy: a trajectory starts mid-episode in this batch (step_count != 0 "
                "at its first frame). Collect whole episodes, or put TrajectoryEnergy in the env."
            )
        # state k of segment s: k = 0 -> ag of its first frame, k >= 1 -> next_ag of frame k - 1,
        # padded past the end with the last state (zero increase there, never read back).
        steps = torch.arange(int(lengths.max()) + 1, device=ag.device)
        k = torch.minimum(steps, lengths[:, None])
        source = torch.where(
            k == 0, order[starts][:, None], order[(starts[:, None] + k - 1).clamp_min(0)]
        )
        states = torch.where((k == 0)[..., None], ag[source], next_ag[source])  # [S, L_max+1, D]
        e = transition_energy(states, **self.energy_kwargs)  # [S, L_max]
        shape = (*tensordict.shape, 1)
        out_e, out_sum = torch.empty_like(ag[:, 0]), torch.empty_like(ag[:, 0])
        out_e[order] = e[seg, pos]
        out_sum[order] = e.cumsum(-1)[seg, pos]
        tensordict.set(("next", self.transition_key), out_e.reshape(shape))
        tensordict.set(("next", self.trajectory_key), out_sum.reshape(shape))
        return tensordict
