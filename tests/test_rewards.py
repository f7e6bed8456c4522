"""The torch rewards equal gymnasium-robotics' own ``compute_reward`` on real states."""

import functools

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

from torchrl_ebp.rewards import (
    HAND_TASKS,
    TARGET_POSITIONS,
    TARGET_ROTATIONS,
    HandReward,
    fetch_reward,
    hand_reward,
    reward_fn_for_env,
    reward_fn_for_id,
)

gym.register_envs(gymnasium_robotics)

ROLLOUT_ENVS = [
    "FetchPush-v4",
    "HandManipulateBlock-v1",
    "HandManipulateEgg-v1",
    "HandManipulatePenRotate-v1",
]
STEPS = 300
SHIFTS = (0, 1, 2, 5, 20)  # achieved goal of step i against that of step i + shift


def _rollout(env_id: str, steps: int = STEPS, seed: int = 0):
    """Random-action rollout; returns the env and its achieved / desired goals, [steps, D] each."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    achieved, desired = [], []
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        achieved.append(obs["achieved_goal"])
        desired.append(obs["desired_goal"])
        if terminated or truncated:
            obs, _ = env.reset()
    return env, np.stack(achieved), np.stack(desired)


def _goal_pairs(achieved: np.ndarray, desired: np.ndarray, seed: int = 0):
    """Real (achieved, goal) pairs: the env's own goals, other steps' achieved goals and desired
    goals of shuffled steps. Both rewards occur among them. Returns two [M, D] float64 arrays."""
    rng = np.random.default_rng(seed)
    n = len(achieved)
    a = [achieved, achieved]
    b = [desired, desired[rng.permutation(n)]]
    for shift in SHIFTS:
        a.append(achieved[: n - shift])
        b.append(achieved[shift:])
    return np.concatenate(a), np.concatenate(b)


def _env_reward(unwrapped, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The env's reward of every pair, [M].

    With ignore_z_target_rotation (the Pen tasks) the env's batched call is wrong (its
    ``euler_a[2] = euler_b[2]`` overwrites row 2 of the batch), so it is called goal by goal,
    which is how ``env.step`` calls it.
    """
    if getattr(unwrapped, "ignore_z_target_rotation", False):
        pairs = zip(achieved, goal, strict=True)
        return np.array([unwrapped.compute_reward(x, y, None) for x, y in pairs])
    return unwrapped.compute_reward(achieved, goal, None)


@pytest.fixture(scope="module", params=ROLLOUT_ENVS)
def rollout(request):
    env, achieved, desired = _rollout(request.param)
    yield request.param, env.unwrapped, *_goal_pairs(achieved, desired)
    env.close()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_equals_env_compute_reward(rollout, dtype):
    env_id, unwrapped, achieved, goal = rollout
    np_dtype = {torch.float32: np.float32, torch.float64: np.float64}[dtype]
    achieved, goal = achieved.astype(np_dtype), goal.astype(np_dtype)
    expected = _env_reward(unwrapped, achieved, goal)
    assert set(np.unique(expected)) == {-1.0, 0.0}, "the pairs must contain both rewards"

    for reward_fn in (reward_fn_for_id(env_id), reward_fn_for_env(unwrapped)):
        reward = reward_fn(torch.from_numpy(achieved), torch.from_numpy(goal))
        assert reward.dtype == dtype and reward.shape == expected.shape
        np.testing.assert_array_equal(reward.numpy(), expected)


def test_vectorised_over_leading_dims(rollout):
    env_id, _, achieved, goal = rollout
    reward_fn = reward_fn_for_id(env_id)
    m = len(achieved) // 6 * 6
    achieved, goal = torch.from_numpy(achieved[:m]), torch.from_numpy(goal[:m])
    flat = reward_fn(achieved, goal)
    nested = reward_fn(achieved.view(2, 3, m // 6, -1), goal.view(2, 3, m // 6, -1))
    assert nested.shape == (2, 3, m // 6)
    torch.testing.assert_close(nested.reshape(-1), flat, rtol=0, atol=0)
    single = torch.stack([reward_fn(x, y) for x, y in zip(achieved[:20], goal[:20], strict=True)])
    torch.testing.assert_close(single, flat[:20], rtol=0, atol=0)


@pytest.fixture(scope="module")
def block_pairs():
    env, achieved, desired = _rollout("HandManipulateBlock-v1", steps=200, seed=1)
    yield env.unwrapped, *_goal_pairs(achieved, desired, seed=1)
    env.close()


@pytest.mark.parametrize("ignore_z", [False, True])
@pytest.mark.parametrize("target_rotation", TARGET_ROTATIONS)
@pytest.mark.parametrize("target_position", TARGET_POSITIONS)
def test_every_hand_mode_equals_env(block_pairs, target_position, target_rotation, ignore_z):
    """Every mode the env accepts, set on a live env, against its compute_reward."""
    unwrapped, achieved, goal = block_pairs
    settings = {
        "target_position": target_position,
        "target_rotation": target_rotation,
        "ignore_z_target_rotation": ignore_z,
        "distance_threshold": 0.02,
        "rotation_threshold": 0.2,
    }
    saved = {key: getattr(unwrapped, key) for key in settings}
    try:
        for key, value in settings.items():
            setattr(unwrapped, key, value)
        expected = _env_reward(unwrapped, achieved, goal)
        assert reward_fn_for_env(unwrapped) == hand_reward(**settings)
    finally:
        for key, value in saved.items():
            setattr(unwrapped, key, value)
    reward = hand_reward(**settings)(torch.from_numpy(achieved), torch.from_numpy(goal))
    np.testing.assert_array_equal(reward.numpy(), expected)


@pytest.mark.parametrize(
    "task", [*HAND_TASKS, "FetchReach", "FetchPush", "FetchSlide", "FetchPickAndPlace"]
)
def test_id_mapping_matches_registered_env(task):
    env_id = f"{task}-{'v4' if task.startswith('Fetch') else 'v1'}"
    env = gym.make(env_id)
    from_id, from_env = reward_fn_for_id(env_id), reward_fn_for_env(env)
    if isinstance(from_id, HandReward):
        assert from_id == from_env
    else:
        assert from_id.func is from_env.func is fetch_reward
        assert from_id.keywords == from_env.keywords
    env.close()


def test_touch_sensor_ids_share_the_reward():
    assert reward_fn_for_id("HandManipulatePenRotate_BooleanTouchSensors-v1") == reward_fn_for_id(
        "HandManipulatePenRotate-v1"
    )
    env = gym.make("HandManipulateEgg_ContinuousTouchSensors-v1")
    assert reward_fn_for_env(env) == reward_fn_for_id("HandManipulateEgg-v1")
    env.close()


def test_reads_torchrl_envs():
    from torchrl.envs import GymWrapper, StepCounter, TransformedEnv

    env = TransformedEnv(GymWrapper(gym.make("HandManipulatePenRotate-v1")), StepCounter())
    assert reward_fn_for_env(env) == reward_fn_for_id("HandManipulatePenRotate-v1")
    assert reward_fn_for_env(env.base_env) == reward_fn_for_env(env)
    env.close()
    fetch = reward_fn_for_env(GymWrapper(gym.make("FetchPush-v4")))
    assert isinstance(fetch, functools.partial) and fetch.keywords == {"distance_threshold": 0.05}


def test_threshold_boundaries_follow_gymnasium_robotics():
    """Fetch: a distance equal to the threshold succeeds (>); Hand: it fails (<)."""
    zero = torch.zeros(1, 3, dtype=torch.float64)
    assert (
        fetch_reward(
            zero, zero + torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64), distance_threshold=0.5
        ).item()
        == 0.0
    )
    identity = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    moved = identity.clone()
    moved[0, 0] = 0.5
    assert hand_reward(distance_threshold=0.5)(identity, moved).item() == -1.0
    assert hand_reward(distance_threshold=0.6)(identity, moved).item() == 0.0
    # a quaternion and its negation are 2π apart for gymnasium-robotics (no |w|)
    flipped = identity.clone()
    flipped[0, 3:] *= -1
    assert hand_reward(target_position="ignore")(identity, flipped).item() == -1.0


def test_bad_input_raises():
    three, seven = torch.zeros(4, 3), torch.zeros(4, 7)
    with pytest.raises(ValueError, match="desired_goal shape"):
        fetch_reward(three, torch.zeros(5, 3))
    with pytest.raises(ValueError, match="achieved_goal must have last dim >= 3"):
        fetch_reward(torch.zeros(4, 2), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="desired_goal must have last dim 7"):
        hand_reward()(seven, three)
    with pytest.raises(ValueError, match="achieved_goal must have last dim 7"):
        hand_reward()(three, three)
    with pytest.raises(ValueError, match="desired_goal shape"):
        hand_reward()(seven, torch.zeros(2, 2, 7))
    with pytest.raises(ValueError, match=r"target_position must be one of \('ignore', 'fixed'"):
        hand_reward(target_position="anywhere")
    with pytest.raises(ValueError, match=r"target_rotation must be one of .*'parallel'"):
        hand_reward(target_rotation="yaw")
    with pytest.raises(ValueError, match="unknown env id 'CartPole-v1'; known tasks"):
        reward_fn_for_id("CartPole-v1")
    with pytest.raises(ValueError, match="dense reward"):
        reward_fn_for_id("HandManipulateBlockDense-v1")
    with pytest.raises(ValueError, match="reward_type='dense'"):
        reward_fn_for_env(gym.make("FetchReachDense-v4"))
    with pytest.raises(TypeError, match="neither a Fetch nor a ShadowHand"):
        reward_fn_for_env(gym.make("HandReach-v3"))


def test_fetch_reward_default_threshold_is_five_centimetres():
    """With its defaults: 0.049 m from the goal succeeds (0), 0.051 m fails (-1), along a
    diagonal so every coordinate counts."""
    direction = torch.tensor([2.0, -1.0, 2.0], dtype=torch.float64) / 3.0  # unit length
    goal = torch.tensor([[1.3, 0.7, 0.42]], dtype=torch.float64)
    near, far = goal + 0.049 * direction, goal + 0.051 * direction
    assert fetch_reward(torch.cat([near, far]), goal.expand(2, 3)).tolist() == [0.0, -1.0]
