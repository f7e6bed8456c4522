"""TrajectoryEnergy: stream == batch == functional on real rollouts, specs, resets, bad input."""

import itertools
import math
from functools import partial

import gymnasium as gym
import gymnasium_robotics
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymEnv,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from torchrl_ebp import TrajectoryEnergy, energy_preset, transition_energy

gym.register_envs(gymnasium_robotics)

ENVS = ["FetchPickAndPlace-v4", "HandManipulateBlock-v1"]
ENERGY_KEYS = [("next", "transition_energy"), ("next", "trajectory_energy")]


def make_env(env_id, seed=0, double=False):
    base = GymEnv(env_id)
    transforms = [] if double else [DoubleToFloat()]
    env = TransformedEnv(
        base, Compose(*transforms, TrajectoryEnergy(**energy_preset(env_id, base)))
    )
    env.set_seed(seed)
    return env


def episodes_of(td):
    """Splits a single-env rollout into its episodes at ("next", "done")."""
    ends = td["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist()
    bounds = [-1] + ends + ([len(td) - 1] if not ends or ends[-1] != len(td) - 1 else [])
    return [td[a + 1 : b + 1] for a, b in itertools.pairwise(bounds) if b > a]


@pytest.fixture(scope="module", params=[(e, d) for e in ENVS for d in (False, True)])
def rollout(request):
    """(env_id, tolerance, rollout) of 2.5 episodes, float32 (DoubleToFloat) or float64."""
    env_id, double = request.param
    env = make_env(env_id, double=double)
    torch.manual_seed(0)  # the random actions
    T = env.base_env._env.spec.max_episode_steps
    td = env.rollout(2 * T + T // 2, break_when_any_done=False)
    # Rounding bound. Two summation orders (vectorised vs per-step) may differ by an ulp in
    # an Euler angle (|angle| <= pi); through E_r = dphi^2 / (2 dt^2) that ulp moves a motion
    # energy M by dphi * ulp / dt^2 = sqrt(2 M) * ulp / dt, and e_t holds two such terms.
    eps = torch.finfo(td["achieved_goal"].dtype).eps
    motion = td["next", "motion_energy"].max().item()
    ulp = 2 * (2 * motion) ** 0.5 * math.pi * eps / energy_preset(env_id)["dt"] + eps * motion
    return env_id, {"rtol": 1e-5 if not double else 1e-12, "atol": max(ulp, 1e-12)}, td


@pytest.mark.parametrize("double", [False, True])
@pytest.mark.parametrize("env_id", ENVS)
def test_env_transform_specs_pass(env_id, double):
    check_env_specs(make_env(env_id, double=double))


def test_the_energy_state_joins_the_state_of_other_transforms():
    """The trajectory and motion energies are added to the env's state spec beside what is
    there (StepCounter's ``step_count``), as float32 ``[1]`` entries on the goal's device."""
    env_id = "FetchPickAndPlace-v4"
    base = GymEnv(env_id)
    energy = TrajectoryEnergy(**energy_preset(env_id, base))
    env = TransformedEnv(base, Compose(DoubleToFloat(), StepCounter(), energy))
    state = env.full_state_spec
    assert {"step_count", "trajectory_energy", "motion_energy"} <= set(state.keys())
    for key in ("trajectory_energy", "motion_energy"):
        assert state[key].shape == (1,) and state[key].dtype == torch.float32
        assert state[key].device == env.full_observation_spec["achieved_goal"].device
    check_env_specs(env)


def test_a_goal_the_slices_do_not_fit_fails_before_the_first_step():
    """FetchReach's 3-dim goal has no quaternion at 3:7: the env's specs are refused (by the
    reset at the latest), naming the slice, before any energy is computed."""
    with pytest.raises(ValueError, match="quat"):
        env = TransformedEnv(GymEnv("FetchReach-v4"), TrajectoryEnergy(quat=slice(3, 7)))
        env.reset()


def test_stepping_without_the_transforms_reset_names_the_fix():
    env_id = "FetchPickAndPlace-v4"
    env = make_env(env_id)
    td = env.base_env.reset()  # the base env's reset: no energy state in the tensordict
    td = env.transform[0](td)  # float32 goals, as the TransformedEnv's own reset would give
    with pytest.raises(
        KeyError, match="'motion_energy' missing .* reset the env through the TransformedEnv"
    ):
        env.step(env.rand_action(td))


def test_stream_equals_functional_on_real_rollouts(rollout):
    env_id, tol, td = rollout
    kwargs = energy_preset(env_id)
    for episode in episodes_of(td):
        states = torch.cat([episode["achieved_goal"][:1], episode["next", "achieved_goal"]])
        expected = transition_energy(states, **kwargs)
        streamed = episode["next", "transition_energy"].squeeze(-1)
        torch.testing.assert_close(streamed, expected, **tol)
        running = episode["next", "trajectory_energy"].squeeze(-1)
        torch.testing.assert_close(running, expected.cumsum(0), **tol)
    assert td["next", "trajectory_energy"].max() > 0  # random actions do move the object


def test_stream_equals_batch_on_real_rollouts(rollout):
    env_id, tol, td = rollout
    batch = TrajectoryEnergy(**energy_preset(env_id))(td.exclude(*ENERGY_KEYS))
    for key in ENERGY_KEYS:
        torch.testing.assert_close(batch[key], td[key], **tol)


def test_data_that_holds_energy_is_returned_unchanged(rollout):
    env_id, _, td = rollout
    marked = td.clone()
    marked["next", "trajectory_energy"] += 1.0
    out = TrajectoryEnergy(**energy_preset(env_id))(marked)
    torch.testing.assert_close(
        out["next", "trajectory_energy"], td["next", "trajectory_energy"] + 1
    )


def test_collector_interleaved_flat_and_done_only_batches_match_stream():
    env_id = "FetchPickAndPlace-v4"
    env = SerialEnv(2, [partial(make_env, env_id, seed) for seed in (0, 1)])
    collector = Collector(
        env,
        policy=None,
        frames_per_batch=2 * 70,
        total_frames=2 * 70,
        auto_register_policy_transforms=False,  # the env as built: no InitTracker added
    )
    data = next(iter(collector))
    collector.shutdown()
    assert data.shape == (2, 70) and data["next", "done"].sum() == 2
    assert data["next", "trajectory_energy"].max() > 0
    transform = TrajectoryEnergy(**energy_preset(env_id))
    # flat, time-major: the two envs' frames alternate; trajectories told apart by traj_ids
    flat = data.transpose(0, 1).reshape(-1)
    out = transform(flat.exclude(*ENERGY_KEYS))
    for key in ENERGY_KEYS:
        torch.testing.assert_close(out[key], flat[key], rtol=1e-5, atol=1e-5)
    # [B, T] without traj_ids: done flags along the time dim
    out = transform(data.exclude(*ENERGY_KEYS, ("collector", "traj_ids")))
    for key in ENERGY_KEYS:
        torch.testing.assert_close(out[key], data[key], rtol=1e-5, atol=1e-5)


def test_replay_buffer_write_time_transform_and_collector_postproc():
    env_id = "FetchPickAndPlace-v4"
    raw_env = GymEnv(env_id)
    raw_env.set_seed(3)
    transform = TrajectoryEnergy(**energy_preset(env_id))
    collector = Collector(
        raw_env,
        policy=None,
        frames_per_batch=100,
        total_frames=100,
        auto_register_policy_transforms=False,
    )
    data = next(iter(collector))
    collector.shutdown()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), transform=transform)
    rb.extend(data)
    stored = rb.storage[:100]
    expected = transform.inv(data)
    for key in ENERGY_KEYS:
        torch.testing.assert_close(stored[key], expected[key])
    assert ("next", "trajectory_energy") not in data.keys(True)  # inv works on a copy
    sample = rb.sample(32)  # sample-time forward leaves the stored energies alone
    torch.testing.assert_close(sample[ENERGY_KEYS[1]], rb.storage[sample["index"]][ENERGY_KEYS[1]])


def test_partial_reset_of_a_batched_env_resets_only_that_env():
    env_id = "FetchPickAndPlace-v4"
    base = SerialEnv(2, lambda: GymEnv(env_id))
    env = TransformedEnv(base, Compose(DoubleToFloat(), TrajectoryEnergy(**energy_preset(env_id))))
    env.set_seed(0)
    td = env.reset()
    for _ in range(5):
        td = env.step_and_maybe_reset(env.rand_action(td))[1]
    before = td["trajectory_energy"].clone()
    assert (before > 0).all()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    assert after["trajectory_energy"][0].item() == 0 and after["motion_energy"][0].item() == 0
    assert after["trajectory_energy"][1] == before[1]


def test_a_native_autoreset_zeroes_only_the_envs_that_reset():
    """A batched env with its own auto-reset (a gymnasium vector env) resets inside ``step``;
    TorchRL then calls the transform's ``_reset_on_native_autoreset`` on the step's output with
    the ``_reset`` mask (``EnvBase.step_and_maybe_reset``). The envs that reset start from zero
    energy; the others keep theirs: no TorchRL merge runs after this hook."""
    energy = TrajectoryEnergy(pos=slice(0, 3), dt=0.04, clip_max=0.5)
    state = {
        "trajectory_energy": torch.tensor([[1.5], [2.25], [0.125]]),
        "transition_energy": torch.tensor([[0.5], [0.75], [0.0625]]),
        "motion_energy": torch.tensor([[0.3], [0.4], [0.7]]),
    }
    td = TensorDict(
        {
            "achieved_goal": torch.ones(3, 3),
            **state,
            "_reset": torch.tensor([[True], [False], [True]]),
        },
        batch_size=[3],
    )
    out = energy._reset_on_native_autoreset(td, td)
    for key, value in state.items():
        assert out[key].tolist() == [[0.0], value[1].tolist(), [0.0]], key
    fresh = TensorDict({"achieved_goal": torch.ones(3, 3)}, batch_size=[3])
    unmasked = TensorDict(state, batch_size=[3])  # a reset of the whole batch
    for whole in (energy._reset(None, fresh.clone()), energy._reset(unmasked, fresh.clone())):
        for key in state:  # a first reset, or one without a mask: every env from zero
            assert whole[key].tolist() == [[0.0]] * 3, key


def test_parallel_env_stream_matches_batch():
    env_id = "FetchPickAndPlace-v4"
    makers = [partial(make_env, env_id, seed) for seed in (0, 1)]
    env = ParallelEnv(2, makers, mp_start_method="fork")
    try:
        check_env_specs(env)
        td = env.rollout(60, break_when_any_done=False)
    finally:
        env.close()
    out = TrajectoryEnergy(**energy_preset(env_id))(td.exclude(*ENERGY_KEYS))
    for key in ENERGY_KEYS:
        torch.testing.assert_close(out[key], td[key], rtol=1e-5, atol=1e-5)


def test_batch_rejects_a_trajectory_that_starts_mid_episode():
    env_id = "FetchPickAndPlace-v4"
    env = TransformedEnv(GymEnv(env_id), Compose(DoubleToFloat(), StepCounter()))
    td = env.rollout(30)
    whole = TrajectoryEnergy(**energy_preset(env_id))(td.clone())  # step_count 0 first: taken
    without_count = TrajectoryEnergy(**energy_preset(env_id))(td.clone().exclude("step_count"))
    assert torch.equal(
        whole["next", "trajectory_energy"], without_count["next", "trajectory_energy"]
    )
    mid = r"^TrajectoryEnergy: a trajectory starts mid-episode in this batch \(step_count != 0 "
    mid += r"at its first frame\)\. Collect whole episodes, or put TrajectoryEnergy in the env\.$"
    with pytest.raises(ValueError, match=mid):
        TrajectoryEnergy(**energy_preset(env_id))(td[10:])


def test_the_defaults_are_the_specs_and_the_keys_are_declared():
    """SPEC §1's defaults (position 0:3, dt 0.04, g 9.81, unit mass, angles wrapped, no clip),
    and the goal in, the three energies out."""
    spec = TrajectoryEnergy(
        pos=slice(0, 3), dt=0.04, gravity=9.81, mass=1.0, wrap_angles=True, clip_max=None
    )
    assert TrajectoryEnergy().energy_kwargs == spec.energy_kwargs
    assert TrajectoryEnergy(dt=1.04).energy_kwargs != spec.energy_kwargs  # the test can tell
    other = TrajectoryEnergy(pos=slice(3, 6)).energy_kwargs  # the arguments reach the core
    assert other != spec.energy_kwargs and other == TrajectoryEnergy(pos=(3, 6)).energy_kwargs
    hand = dict(pos=slice(0, 3), quat=slice(3, 7))
    wrapped = TrajectoryEnergy(**hand).energy_kwargs  # angles wrapped by default
    assert wrapped == TrajectoryEnergy(**hand, wrap_angles=True).energy_kwargs
    assert wrapped != TrajectoryEnergy(**hand, wrap_angles=False).energy_kwargs
    transform = TrajectoryEnergy(achieved_goal_key="object_pos")
    assert transform.in_keys == ["object_pos"]
    assert transform.out_keys == ["transition_energy", "trajectory_energy", "motion_energy"]


def test_batch_bad_input():
    transform = TrajectoryEnergy()
    goals = r"needs 'achieved_goal' and \('next', 'achieved_goal'\) in the data; use a goal-con"
    goals += r"ditioned env \(gymnasium-robotics through GymEnv\)\."
    no_goal = TensorDict({"observation": torch.zeros(4, 3)}, [4])
    with pytest.raises(KeyError, match=goals):
        transform(no_goal)
    next_only = TensorDict({("next", "achieved_goal"): torch.zeros(4, 3)}, [4])
    with pytest.raises(KeyError, match=goals):  # either goal missing is named
        transform(next_only)
    no_ids = TensorDict(
        {"achieved_goal": torch.zeros(4, 3), ("next", "achieved_goal"): torch.zeros(4, 3)}, [4]
    )
    ids = r"traj_ids'\) or \('next', 'done'\) to tell trajectories apart in collected data; "
    with pytest.raises(KeyError, match=ids + "collect with a TorchRL collector"):
        transform(no_ids)
    wider = no_ids.clone()
    wider["next", "achieved_goal"] = torch.zeros(4, 4)
    with pytest.raises(
        ValueError,
        match=r"'achieved_goal' \(4, 3\) and \('next', 'achieved_goal'\) \(4, 4\) disagree",
    ):
        transform(wider)
    nan = no_ids.clone()
    nan["next", "done"] = torch.zeros(4, 1, dtype=torch.bool)
    nan["next", "achieved_goal"][1, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        transform(nan)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"clip_max": -0.5}, "clip_max"), ({"dt": 0}, "dt"), ({"quat": slice(3, 5)}, "quat")],
)
def test_transform_rejects_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrajectoryEnergy(**kwargs)


def test_preset_goal_mismatch_and_unknown_id():
    with pytest.raises(ValueError, match="quat"):
        TrajectoryEnergy(**energy_preset("HandManipulateBlock-v1"))(
            TensorDict(
                {
                    "achieved_goal": torch.zeros(3, 3),
                    ("next", "achieved_goal"): torch.zeros(3, 3),
                    ("next", "done"): torch.zeros(3, 1, dtype=torch.bool),
                },
                [3],
            )
        )
    with pytest.raises(ValueError, match="pos=slice"):
        energy_preset("HandReach-v2")
    assert energy_preset("FetchPush-v4", gym.make("FetchPush-v4"))["dt"] == pytest.approx(0.04)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_batch_on_cuda_matches_cpu(rollout):
    env_id, tol, td = rollout
    transform = TrajectoryEnergy(**energy_preset(env_id))
    out = transform(td.exclude(*ENERGY_KEYS).to("cuda"))
    for key in ENERGY_KEYS:
        torch.testing.assert_close(out[key].cpu(), td[key], **tol)


def test_runs_under_a_collector_with_a_policy():
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MLP

    env = make_env("FetchPickAndPlace-v4")
    policy = TensorDictModule(
        torch.nn.Sequential(MLP(in_features=25, out_features=4, num_cells=[32]), torch.nn.Tanh()),
        in_keys=["observation"],
        out_keys=["action"],
    )
    collector = Collector(
        env, policy, frames_per_batch=60, total_frames=120, auto_register_policy_transforms=False
    )
    batches = list(collector)
    collector.shutdown()
    data = torch.cat(batches)
    assert data["next", "trajectory_energy"].shape == (120, 1)
    out = TrajectoryEnergy(**energy_preset("FetchPickAndPlace-v4"))(data.exclude(*ENERGY_KEYS))
    # the second collector batch continues the first episode: batch mode on the whole stream
    for key in ENERGY_KEYS:
        torch.testing.assert_close(out[key], data[key], rtol=1e-5, atol=1e-5)
