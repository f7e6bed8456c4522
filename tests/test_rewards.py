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


def test_goals_of_any_array_type_and_dtype_are_promoted_as_torch_does():
    """Lists, NumPy arrays and tensors mix; the result has torch's promoted float dtype (float64
    for float32 with float64, the default float dtype for integers), in either order."""
    near = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    goal = [[0.03, 0.0, 0.0], [0.0, 0.2, 0.0]]  # 3 cm and 20 cm away
    f32, f64 = torch.tensor(near, dtype=torch.float32), torch.tensor(goal, dtype=torch.float64)
    for achieved, desired, dtype in (
        (f32, f64, torch.float64),
        (f64, f32, torch.float64),
        (near, f64, torch.float64),
        (f32, goal, torch.float32),
        (np.array(near), np.array(goal, dtype=np.float32), torch.float64),
    ):
        reward = fetch_reward(achieved, desired)
        assert reward.dtype == dtype and reward.tolist() == [0.0, -1.0]
    ints = fetch_reward(torch.zeros(2, 3, dtype=torch.long), torch.tensor([[0, 0, 0], [0, 1, 0]]))
    assert ints.dtype == torch.get_default_dtype() and ints.tolist() == [0.0, -1.0]


def test_one_goal_is_a_vector_and_a_scalar_is_refused():
    assert fetch_reward(torch.zeros(3), torch.tensor([0.0, 0.04, 0.0])).shape == ()
    assert fetch_reward(torch.zeros(3), torch.tensor([0.0, 0.06, 0.0])).item() == -1.0
    with pytest.raises(ValueError, match="achieved_goal must have a goal dimension, got a scalar"):
        fetch_reward(torch.tensor(0.0), torch.tensor(0.0))


def test_hand_goals_wider_than_seven_are_refused():
    with pytest.raises(ValueError, match=r"achieved_goal must have last dim 7, got shape \(4, 8\)"):
        hand_reward()(torch.zeros(4, 8), torch.zeros(4, 8))


def test_quaternion_to_euler_equals_gymnasium_robotics_off_the_unit_sphere_and_at_gimbal_lock():
    """The Pen tasks' ``ignore_z_target_rotation`` path: random quaternions scaled by 0.5-3
    (quat2euler normalises), and pitch = ±90° (the singular branch), against
    gymnasium_robotics.utils.rotations.quat2euler."""
    from gymnasium_robotics.utils import rotations

    from torchrl_ebp.rewards import _quat2euler

    rng = np.random.default_rng(3)
    quats = rng.normal(size=(64, 4)) * rng.uniform(0.5, 3.0, size=(64, 1))
    half = np.sqrt(0.5)
    locked = [
        rotations.euler2quat(np.array([roll, pitch, 0.3]))
        for roll in (0.0, 0.7, -1.1)
        for pitch in (np.pi / 2, -np.pi / 2)
    ]
    quats = np.concatenate([quats, np.array(locked), [[half, 0.0, half, 0.0]]])
    expected = np.stack([rotations.quat2euler(q) for q in quats])
    np.testing.assert_allclose(_quat2euler(torch.from_numpy(quats)).numpy(), expected, atol=1e-9)


def test_rotation_distance_of_a_negated_quaternion_is_two_pi_even_past_minus_one():
    """q and -q: the cosine rounds to -1.0000001 in float32 for this q; clamped, the distance
    is 2π (gymnasium-robotics' np.clip), not NaN."""
    q = torch.tensor(
        [0.08322855085134506, 0.23528766632080078, -0.9618257284164429, 0.11226803064346313]
    )
    assert float((q * -q).sum()) < -1.0  # the case the clamp is for
    goal = torch.cat([torch.zeros(3), q])
    negated = torch.cat([torch.zeros(3), -q])
    _, d_rot = hand_reward(target_position="ignore").goal_distance(goal, negated)
    assert d_rot.item() == pytest.approx(2 * np.pi, abs=1e-6)


def test_a_rotation_distance_equal_to_the_threshold_fails():
    """Hand compares ``d_rot < rotation_threshold`` (gymnasium-robotics): at the threshold the
    goal is missed, one float above it is reached."""
    identity = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    turned = torch.tensor(
        [0.0, 0.0, 0.0, np.cos(0.04), 0.0, 0.0, np.sin(0.04)], dtype=torch.float64
    )
    _, d_rot = hand_reward().goal_distance(identity, turned)
    assert d_rot.item() == pytest.approx(0.08, abs=1e-12)
    at = hand_reward(rotation_threshold=d_rot.item())
    above = hand_reward(rotation_threshold=float(np.nextafter(d_rot.item(), 1.0)))
    assert (at(identity, turned).item(), above(identity, turned).item()) == (-1.0, 0.0)


def test_unknown_ids_and_envs_are_named_in_the_error():
    with pytest.raises(
        ValueError, match=r"unknown env id 'not an env id'.*touch-sensor suffix and -vN"
    ):
        reward_fn_for_id("not an env id")
    with pytest.raises(TypeError, match="^object is neither a Fetch nor a ShadowHand"):
        reward_fn_for_env(object())
    env = gym.make("FetchReachDense-v4")
    message = r"^MujocoFetchReachEnv has reward_type='dense'; only the sparse reward is implemented"
    with pytest.raises(ValueError, match=message):
        reward_fn_for_env(env)
    env.close()
