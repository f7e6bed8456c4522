"""make_goal_env: float32 observations cast inside gymnasium give what TorchRL's DoubleToFloat
gives, bit for bit (frames, specs), with and without the streaming energy; bad spaces refused."""

import functools

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch
from torchrl.envs import Compose, DoubleToFloat, GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.libs.gym import default_info_dict_reader

from torchrl_ebp import TrajectoryEnergy, energy_preset, make_goal_env
from torchrl_ebp.envs import float32_observations
from torchrl_ebp.rewards import gymnasium_env, unwrapped_env

gym.register_envs(gymnasium_robotics)

ENVS = ["FetchPush-v4", "HandManipulateBlockFull-v1"]


def reference_env(env_id: str, stream_energy: bool):
    """The env as TorchRL builds it: GymEnv, is_success from the info dict, DoubleToFloat."""
    base = GymEnv(env_id)
    base.set_info_dict_reader(default_info_dict_reader(["is_success"]))
    transforms = [DoubleToFloat()]
    if stream_energy:
        transforms.append(TrajectoryEnergy(**energy_preset(env_id, base)))
    return TransformedEnv(base, Compose(*transforms))


def scripted_rollout(env, steps: int, seed: int):
    """``steps`` steps (past one episode end) from ``set_seed(seed)`` with actions drawn from
    a generator of their own, spread over the action box (the object moves in some)."""
    env.set_seed(seed)
    generator = torch.Generator().manual_seed(seed + 1)
    shape = env.action_spec.shape

    def policy(td):
        return td.set("action", torch.rand(shape, generator=generator) * 2 - 1)

    return env.rollout(steps, policy, break_when_any_done=False)


@pytest.mark.parametrize("stream_energy", [False, True])
@pytest.mark.parametrize("env_id", ENVS)
def test_frames_and_specs_equal_torchrls_double_to_float(env_id, stream_energy):
    ours = make_goal_env(env_id, stream_energy=stream_energy)
    theirs = reference_env(env_id, stream_energy)
    horizon = theirs.base_env._env.spec.max_episode_steps
    a, b = (scripted_rollout(env, horizon + 7, seed=123) for env in (ours, theirs))
    keys = set(b.keys(True, True))
    assert set(a.keys(True, True)) == keys
    assert {("next", "is_success"), "observation", "achieved_goal", "desired_goal"} <= keys
    assert (("next", "trajectory_energy") in keys) is stream_energy
    for key in keys:
        assert a[key].dtype == b[key].dtype, key
        assert torch.equal(a[key], b[key]), key
    assert a["observation"].dtype == torch.float32
    assert a["next", "done"].sum() == 1  # the rollout crossed an episode end (and its reset)
    assert ours.full_observation_spec == theirs.full_observation_spec
    assert ours.full_reward_spec == theirs.full_reward_spec
    assert ours.full_done_spec == theirs.full_done_spec
    assert ours.full_action_spec == theirs.full_action_spec
    assert (
        unwrapped_env(ours) is ours.base_env._env.unwrapped
        if stream_energy
        else ours._env.unwrapped
    )
    wrapped = ours.base_env._env if stream_energy else ours._env  # gymnasium's wrappers kept
    assert gymnasium_env(ours) is wrapped and gymnasium_env(wrapped) is wrapped
    assert gymnasium_env(ours).spec.max_episode_steps == horizon  # what check_env reads


def test_the_cast_rounds_each_entry_to_nearest_and_types_the_space():
    env = float32_observations(gym.make("FetchReach-v4"))
    assert all(box.dtype == np.float32 for box in env.observation_space.spaces.values())
    env.reset(seed=5)
    cast, *_ = env.step(np.full(4, 0.37, dtype=np.float32))
    raw = env.unwrapped._get_obs()  # the same state's float64 values, before the wrapper
    for key, value in raw.items():
        assert value.dtype == np.float64 and cast[key].dtype == np.float32
        assert np.array_equal(cast[key], value.astype(np.float32))
        assert np.array_equal(cast[key], torch.tensor(value).float().numpy())


def test_a_space_that_is_not_a_dict_of_boxes_is_refused_by_name(monkeypatch):
    with pytest.raises(TypeError, match="float32_observations: expected a Dict of Box"):
        float32_observations(gym.make("CartPole-v1"))
    monkeypatch.setenv("MUJOCO_GL", "egl")  # set: other errors would get the GL hint
    with pytest.raises(TypeError, match="float32_observations: expected a Dict of Box"):
        make_goal_env("CartPole-v1")


@pytest.mark.parametrize("seed, static_seed", [(None, False), (41, True), (41, False)])
def test_a_vector_env_seeds_as_a_serial_env_does_with_no_seed_and_static_seeds(seed, static_seed):
    """``set_seed(None)`` (unseeded: each env draws its own, the same seed comes back) and
    ``static_seed=True`` (every env gets ``seed``, ``seed`` comes back) as ``SerialEnv``."""
    ours = make_goal_env("FetchReach-v4", stream_energy=False, num_envs=2)
    theirs = SerialEnv(2, functools.partial(make_goal_env, "FetchReach-v4", stream_energy=False))
    returned = ours.set_seed(seed, static_seed=static_seed)
    assert returned == theirs.set_seed(seed, static_seed=static_seed)
    goals = [env.reset()["desired_goal"] for env in (ours, theirs)]
    if seed is None:
        assert returned is None and not torch.equal(goals[0][0], goals[0][1])
    else:
        assert torch.equal(goals[0], goals[1])
        assert torch.equal(goals[0][0], goals[0][1]) is static_seed  # one seed: one goal twice
        assert (returned == seed) is static_seed
    theirs.close()


@pytest.mark.parametrize("stream_energy", [False, True])
def test_a_vector_env_gives_what_a_serial_env_of_the_same_envs_gives(stream_energy):
    """``num_envs=3``: one gymnasium SyncVectorEnv under one GymWrapper, against TorchRL's
    ``SerialEnv`` of 3 single envs seeded with the same seed: the same frames bit for bit across
    an episode end and its reset (so the same initial states: env i seeded along set_seed's
    chain), the same specs and the same returned seed."""
    env_id = "FetchPush-v4"
    ours = make_goal_env(env_id, stream_energy=stream_energy, num_envs=3)
    theirs = SerialEnv(3, functools.partial(make_goal_env, env_id, stream_energy=stream_energy))
    assert ours.batch_size == theirs.batch_size == (3,)
    assert ours.set_seed(77) == theirs.set_seed(77)
    a, b = (scripted_rollout(env, 50 + 4, seed=77) for env in (ours, theirs))
    keys = set(b.keys(True, True))
    assert set(a.keys(True, True)) == keys
    for key in keys:
        assert torch.equal(a[key], b[key]), key
    goals = a["desired_goal"][:, 0]
    assert len({tuple(goal.tolist()) for goal in goals}) == 3  # three different episodes
    assert a["next", "done"][:, 49].all() and not a["next", "done"][:, :49].any()
    specs = ("full_observation_spec", "full_done_spec", "full_reward_spec", "full_action_spec")
    for spec in (*specs, "full_state_spec"):
        mine, serial = getattr(ours, spec), getattr(theirs, spec)  # SerialEnv's says cpu
        assert set(mine.keys(True, True)) == set(serial.keys(True, True))
        assert all(mine[key] == serial[key] for key in serial.keys(True, True)), spec
    assert unwrapped_env(ours) is ours_first_env(ours, stream_energy)
    theirs.close()


def ours_first_env(env, stream_energy):
    base = env.base_env if stream_energy else env
    return base._env.envs[0].unwrapped


def test_a_partial_reset_resets_only_the_envs_it_names():
    """``_reset`` = [True, False]: env 0 starts a new episode (the draw a SerialEnv's env 0
    makes), env 1 keeps its state."""
    envs = [
        make_goal_env("FetchPush-v4", stream_energy=False, num_envs=2),
        SerialEnv(2, functools.partial(make_goal_env, "FetchPush-v4", stream_energy=False)),
    ]
    out = []
    for env in envs:
        env.set_seed(5)
        td = env.reset()
        td = env.step(td.set("action", torch.full((2, 4), 0.5)))["next"]
        before = td["observation"].clone()
        td["_reset"] = torch.tensor([[True], [False]])
        reset = env.reset(td)
        assert torch.equal(reset["observation"][1], before[1])
        assert not torch.equal(reset["observation"][0], before[0])
        out.append(reset)
    assert torch.equal(out[0]["observation"], out[1]["observation"])
    assert torch.equal(out[0]["desired_goal"], out[1]["desired_goal"])
    envs[1].close()


@pytest.mark.parametrize("num_envs", [0, -2, 1.5, True, "2"])
def test_a_bad_num_envs_is_refused_by_name(num_envs):
    with pytest.raises(ValueError, match=r"num_envs=.*expected an int >= 1"):
        make_goal_env("FetchReach-v4", num_envs=num_envs)
