"""Hand-computed cases and bad input for the functional energy core (SPEC §1)."""

import math

import pytest
import torch

from torchrl_ebp import quaternion_to_euler, trajectory_energy, transition_energy
from torchrl_ebp.energy import check_energy_params, energy_step

DT, G = 0.04, 9.81
DTYPES = [torch.float32, torch.float64]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def positions(z, dtype=torch.float64, device="cpu"):
    """[T+1, 3] states at x = y = 0 and heights z."""
    z = torch.as_tensor(z, dtype=dtype, device=device)
    return torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], -1)


def spin_about_z(omega, steps, start=0.0, dtype=torch.float64):
    """[steps+1, 7] states at rest in position, spinning about z by omega rad per step."""
    angle = start + omega * torch.arange(steps + 1, dtype=dtype)
    quat = torch.stack(
        [
            torch.cos(angle / 2),
            torch.zeros_like(angle),
            torch.zeros_like(angle),
            torch.sin(angle / 2),
        ],
        -1,
    )
    return torch.cat([torch.zeros(steps + 1, 3, dtype=dtype) + 0.4, quat], -1)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("device", DEVICES)
def test_object_at_rest_has_zero_energy(dtype, device):
    ag = positions([0.42] * 11, dtype, device)
    e = transition_energy(ag, dt=DT)
    assert e.shape == (10,) and e.dtype == dtype and e.device.type == device
    assert torch.equal(e, torch.zeros_like(e))


@pytest.mark.parametrize("dtype", DTYPES)
def test_lift_at_constant_speed(dtype):
    c, T = 0.002, 20  # rise per step
    ag = positions([0.4 + c * t for t in range(T + 1)], dtype)
    e = transition_energy(ag, dt=DT)
    kinetic = c**2 / (2 * DT**2)  # from rest to speed c/dt in the first step, constant after
    expected = torch.full((T,), G * c, dtype=torch.float64)
    expected[0] += kinetic
    torch.testing.assert_close(e, expected.to(dtype))
    torch.testing.assert_close(
        trajectory_energy(ag, dt=DT), torch.tensor(T * G * c + kinetic, dtype=dtype)
    )


def test_drop_clips_negative_transitions_to_zero():
    c = 0.001  # the first step's kinetic gain (3.1e-4) is below the potential loss (9.8e-3)
    ag = positions([0.6 - c * t for t in range(16)])
    assert torch.equal(transition_energy(ag, dt=DT), torch.zeros(15, dtype=torch.float64))


def test_clip_saturates_at_clip_max():
    ag = positions(
        [0.4 + 0.05 * t for t in range(6)]
    )  # each step gains 9.81 * 0.05 ≈ 0.49 + kinetic
    e = transition_energy(ag, dt=DT, clip_max=0.3)
    assert torch.equal(e, torch.full((5,), 0.3, dtype=torch.float64))
    assert trajectory_energy(ag, dt=DT, clip_max=0.3).item() == pytest.approx(1.5)


def test_constant_spin_about_z_gains_rotational_energy_once():
    omega, T = 0.1, 12
    e = transition_energy(spin_about_z(omega, T), quat=slice(3, 7), dt=DT)
    expected = torch.zeros(T, dtype=torch.float64)
    expected[0] = omega**2 / (2 * DT**2)  # I_z = 1: from rest to omega/dt, constant after
    torch.testing.assert_close(e, expected)


def test_yaw_crossing_pi_wrap_on_small_wrap_off_huge_but_clipped():
    omega, T = 0.05, 12  # 0.78 of rotational energy, under the clip
    crossing = spin_about_z(omega, T, start=math.pi - 0.45)  # psi goes 3.1 -> -3.1 mid-way
    psi = quaternion_to_euler(crossing[:, 3:7])[:, 2]
    assert (psi.diff() < -math.pi).any(), "the test trajectory must cross ±pi"
    kwargs = dict(quat=slice(3, 7), dt=DT, clip_max=2.5)
    wrapped = transition_energy(crossing, **kwargs)
    torch.testing.assert_close(wrapped, transition_energy(spin_about_z(omega, T), **kwargs))
    unwrapped = transition_energy(crossing, wrap_angles=False, **kwargs)
    assert unwrapped.max().item() == 2.5  # a ~2pi "rotation" in one step, hidden by the clip only
    assert trajectory_energy(crossing, wrap_angles=False, **kwargs) > 2 * trajectory_energy(
        crossing, **kwargs
    )


def test_q_and_minus_q_give_the_same_energy():
    torch.manual_seed(0)
    ag = torch.cat([torch.rand(30, 3), torch.randn(30, 4)], -1).double()
    flipped = ag.clone()
    flipped[:, 3:7] *= torch.where(torch.rand(30, 1) < 0.5, -1.0, 1.0).double()
    kwargs = dict(quat=slice(3, 7), dt=DT)
    torch.testing.assert_close(
        transition_energy(ag, **kwargs), transition_energy(flipped, **kwargs)
    )


def test_quaternion_to_euler_known_angles_and_normalisation():
    half = math.sqrt(0.5)
    c8, s8 = math.cos(math.pi / 8), math.sin(math.pi / 8)
    q = torch.tensor(
        [[1.0, 0, 0, 0], [half, half, 0, 0], [c8, 0, s8, 0], [2 * half, 0, 0, 2 * half]]
    )
    expected = torch.tensor(
        [[0, 0, 0], [math.pi / 2, 0, 0], [0, math.pi / 4, 0], [0, 0, math.pi / 2]]
    )
    torch.testing.assert_close(quaternion_to_euler(q), expected)
    # asin argument is clamped: a slightly non-unit input never produces NaN
    assert torch.isfinite(quaternion_to_euler(torch.tensor([half, 0, half + 1e-7, 0]))).all()


def test_batched_leading_dims_match_per_trajectory():
    torch.manual_seed(1)
    ag = torch.rand(4, 3, 9, 7, dtype=torch.float64)
    kwargs = dict(quat=slice(3, 7), dt=DT, clip_max=2.5)
    batched = transition_energy(ag, **kwargs)
    assert batched.shape == (4, 3, 8)
    torch.testing.assert_close(batched[2, 1], transition_energy(ag[2, 1], **kwargs))


def test_energy_step_streams_the_same_numbers():
    torch.manual_seed(2)
    ag = torch.rand(11, 7, dtype=torch.float64)
    kwargs = dict(quat=slice(3, 7), dt=DT, clip_max=2.5)
    params = check_energy_params(7, **kwargs)
    motion, streamed = torch.zeros(1, dtype=torch.float64), []
    for t in range(10):
        e, motion = energy_step(ag[t], ag[t + 1], motion, **params)
        assert e.shape == motion.shape == (1,)
        streamed.append(e[0])
    torch.testing.assert_close(torch.stack(streamed), transition_energy(ag, **kwargs))


def test_differentiable():
    ag = positions([0.4 + 0.003 * t for t in range(6)]).requires_grad_()
    trajectory_energy(ag, dt=DT).backward()
    assert ag.grad is not None and torch.isfinite(ag.grad).all() and ag.grad.abs().sum() > 0


@pytest.mark.parametrize(
    "ag, kwargs, match",
    [
        (
            torch.zeros(5, 2),
            {},
            r"pos=slice\(0, 3, None\) does not fit an achieved goal of last "
            "dim 2",
        ),
        (torch.zeros(5, 6), {"quat": slice(3, 7)}, r"quat=slice\(3, 7, None\) does not fit"),
        (
            torch.zeros(1, 3),
            {},
            r"achieved_goal must be \[\.\.\., T\+1, D\] with at least 2 goal "
            r"states \(T >= 1\), got shape \(1, 3\)",
        ),
        (torch.zeros(3), {}, "at least 2 goal states"),
        (
            torch.tensor([[0.0, 0, 0], [0, float("nan"), 0]]),
            {},
            r"^achieved_goal contains non-finite values \(NaN or inf\)",
        ),
        (torch.tensor([[0.0, 0, 0], [0, float("inf"), 0]]), {}, "^achieved_goal contains non-fin"),
        (torch.zeros(5, 3), {"clip_max": -1.0}, "clip_max must be None or a finite value >= 0"),
        (torch.zeros(5, 3), {"dt": 0.0}, "dt must be a finite time step > 0"),
        (torch.zeros(5, 3), {"dt": -0.04}, "dt must be a finite time step > 0"),
        (
            torch.zeros(5, 7),
            {"quat": slice(3, 6)},
            r"quat=slice\(3, 6, None\) selects 3 entries of the achieved goal; expected 4 \(a "
            r"quaternion w, x, y, z\)",
        ),
        (
            torch.zeros(5, 7),
            {"pos": slice(1, 3)},
            r"pos=slice\(1, 3, None\) selects 2 entries of the achieved goal; expected 3 \(x, y, "
            r"z\)",
        ),
        (
            torch.zeros(5, 7),
            {"pos": (0, 3, 1)},
            r"pos must be a slice, a \(start, stop\) pair or "
            r"None, got \(0, 3, 1\)",
        ),
        (
            torch.zeros(5, 7),
            {"pos": (3, 3)},
            r"pos=slice\(3, 3, None\) must have int bounds 0 <= "
            "start < stop",
        ),
        (torch.zeros(5, 7), {"pos": (1.0, 4)}, "must have int bounds"),
        (torch.zeros(5, 7), {"pos": slice(0, 6, 2)}, r"pos=slice\(0, 6, 2\) must be contiguous"),
        (torch.zeros(5, 7), {"pos": None}, r"pos must select the \(x, y, z\) position"),
        (torch.zeros(5, 7), {"quat": (3, 7, 9)}, "quat must be a slice"),
        (torch.zeros(5, 3), {"mass": 0.0}, r"mass must be a finite mass > 0 \(the paper uses 1\)"),
        (
            torch.zeros(5, 3),
            {"inertia": "abc"},
            r"inertia must be \(I_x, I_y, I_z\), three finite "
            "values >= 0, got 'abc'",
        ),
        (
            torch.zeros(5, 3),
            {"weights": 5.0},
            r"weights must be \(potential, kinetic, rotational\)",
        ),
        (torch.zeros(5, 3), {"gravity": torch.zeros(2)}, "gravity must be a finite value >= 0"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(ag, kwargs, match):
    with pytest.raises(ValueError, match=match):
        transition_energy(ag, **kwargs)


NON_FINITE = r"^the achieved goal contains non-finite values \(NaN or inf\) where energy is read\.$"


def test_energy_step_rejects_non_finite_goals():
    params = check_energy_params(3)
    ok, bad = torch.zeros(3), torch.tensor([0.0, float("nan"), 0.0])
    with pytest.raises(ValueError, match=NON_FINITE):
        energy_step(ok, bad, torch.zeros(1), **params)
    with pytest.raises(ValueError, match=NON_FINITE):
        energy_step(ok, torch.tensor([float("inf"), 0.0, 0.0]), torch.zeros(1), **params)
    batch_ok, batch_bad = torch.zeros(4, 3), torch.zeros(4, 3)
    batch_bad[2, 2] = float("nan")  # only the height of one env
    with pytest.raises(ValueError, match=NON_FINITE):
        energy_step(batch_ok, batch_bad, torch.zeros(4, 1), **params)


def _axis_quaternion(axis: int, angle: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``angle`` about axis 0 (x), 1 (y) or 2 (z)."""
    q = [math.cos(angle / 2), 0.0, 0.0, 0.0]
    q[1 + axis] = math.sin(angle / 2)
    return q


def _hamilton(p: list[float], q: list[float]) -> list[float]:
    """The Hamilton product p ⊗ q of (w, x, y, z) quaternions, written out."""
    a1, b1, c1, d1 = p
    a2, b2, c2, d2 = q
    return [
        a1 * a2 - b1 * b2 - c1 * c2 - d1 * d2,
        a1 * b2 + b1 * a2 + c1 * d2 - d1 * c2,
        a1 * c2 - b1 * d2 + c1 * a2 + d1 * b2,
        a1 * d2 + b1 * c2 - c1 * b2 + d1 * a2,
    ]


@pytest.mark.parametrize(
    "roll, pitch, yaw", [(0.3, -0.4, 1.1), (-2.5, 0.9, -0.2), (1.2, 1.3, 2.9), (0.05, -1.45, -3.0)]
)
def test_quaternion_to_euler_of_composed_roll_pitch_yaw(roll, pitch, yaw):
    """q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll) (ZYX, every cross term non-zero) gives back
    (roll, pitch, yaw) for |pitch| < π/2; so does -q, and a scaled q."""
    q = _hamilton(
        _axis_quaternion(2, yaw), _hamilton(_axis_quaternion(1, pitch), _axis_quaternion(0, roll))
    )
    q = torch.tensor(q, dtype=torch.float64)
    expected = torch.tensor([roll, pitch, yaw], dtype=torch.float64)
    for variant in (q, -q, 3.7 * q):
        torch.testing.assert_close(quaternion_to_euler(variant), expected, rtol=0, atol=1e-12)


def test_every_constant_enters_its_own_term():
    """Three states of a 7-dim goal (position, quaternion), dt = 0.5 (2 dt² = 0.5), m = 2,
    g = 10, I = (1, 2, 3), weights (w_p, w_k, w_r) = (0.5, 2, 3):

    s0 at (0, 0, 0), identity; s1 at (1, 0, 1), rolled by 0.2; s2 at (1, 2, 1), yawed by 0.3.
    E(1) = w_p m g·1 + w_k m |(1,0,1)|²/0.5 + w_r (I_x 0.2²)/0.5 = 10 + 16 + 0.24 = 26.24
    E(2) = w_p m g·1 + w_k m |(0,2,0)|²/0.5 + w_r (I_x 0.2² + I_z 0.3²)/0.5 = 10 + 32 + 1.86
    so e = (26.24, 43.86 - 26.24 = 17.62), and (20, 17.62) with clip_max = 20.
    """
    goals = torch.tensor(
        [
            [0.0, 0.0, 0.0, *_axis_quaternion(0, 0.0)],
            [1.0, 0.0, 1.0, *_axis_quaternion(0, 0.2)],
            [1.0, 2.0, 1.0, *_axis_quaternion(2, 0.3)],
        ],
        dtype=torch.float64,
    )
    params = dict(
        pos=slice(0, 3),
        quat=slice(3, 7),
        dt=0.5,
        gravity=10.0,
        mass=2.0,
        inertia=(1.0, 2.0, 3.0),
        weights=(0.5, 2.0, 3.0),
    )
    energy = transition_energy(goals, **params)
    torch.testing.assert_close(energy, torch.tensor([26.24, 17.62], dtype=torch.float64))
    clipped = transition_energy(goals, **params, clip_max=20.0)
    torch.testing.assert_close(clipped, torch.tensor([20.0, 17.62], dtype=torch.float64))
    torch.testing.assert_close(
        trajectory_energy(goals, **params), torch.tensor(43.86, dtype=torch.float64)
    )
    # the streaming step gives the same numbers from the same constants
    checked = check_energy_params(7, **params)
    e0, motion = energy_step(goals[0], goals[1], torch.zeros(1, dtype=torch.float64), **checked)
    e1, _ = energy_step(goals[1], goals[2], motion, **checked)
    torch.testing.assert_close(torch.cat([e0, e1]), energy)


def test_the_defaults_are_the_papers_constants():
    """dt = 0.04, g = 9.81, m = 1, weights 1, no clip, angles wrapped: a lift by 0.1 m in one
    step, at rest before, gains m g 0.1 + m 0.1^2 / (2 dt^2) = 0.981 + 3.125; a yaw from 3.1 to
    -3.1 rad is a turn of 2π - 6.2 = 0.0832 rad once wrapped."""
    lift = positions([0.4, 0.5])
    assert transition_energy(lift).item() == pytest.approx(0.981 + 3.125, rel=1e-12)
    explicit = dict(dt=0.04, gravity=9.81, mass=1.0, weights=(1.0, 1.0, 1.0))
    torch.testing.assert_close(transition_energy(lift), transition_energy(lift, **explicit))
    turn = torch.cat(
        [torch.zeros(2, 3, dtype=torch.float64), spin_about_z(-6.2, 1, start=3.1)[:, 3:]], -1
    )
    expected = (2 * math.pi - 6.2) ** 2 / (2 * 0.04**2)
    assert transition_energy(turn, quat=slice(3, 7)).item() == pytest.approx(expected, rel=1e-9)


def test_zero_weights_and_tensor_constants_are_accepted():
    """A zero weight switches its term off (0 is allowed, unlike a zero mass); one-element
    tensors and NumPy-free floats give the same numbers."""
    lift = positions([0.4, 0.5])
    potential_only = transition_energy(lift, weights=(1.0, 0.0, 0.0))
    assert potential_only.item() == pytest.approx(0.981, rel=1e-12)
    same = transition_energy(
        lift,
        gravity=torch.tensor(9.81),
        mass=torch.tensor([1.0]),
        inertia=torch.ones(3),
        weights=torch.tensor([1.0, 0.0, 0.0]),
    )
    torch.testing.assert_close(same, potential_only)


def test_asin_argument_is_clamped_below_too():
    half = math.sqrt(0.5)
    euler = quaternion_to_euler(torch.tensor([half, 0.0, -(half + 1e-7), 0.0]))
    assert torch.isfinite(euler).all() and euler[1].item() == pytest.approx(-math.pi / 2)


def test_energy_step_batched_over_envs_with_rotation():
    """Three envs streamed together ([3, 7] per step) give each env's own transition energies,
    with shapes [3, 1]."""
    torch.manual_seed(3)
    ag = torch.rand(3, 6, 7, dtype=torch.float64)
    kwargs = dict(quat=slice(3, 7), dt=DT, mass=1.5, inertia=(0.5, 1.0, 2.0))
    params = check_energy_params(7, **kwargs)
    motion, streamed = torch.zeros(3, 1, dtype=torch.float64), []
    for t in range(5):
        e, motion = energy_step(ag[:, t], ag[:, t + 1], motion, **params)
        assert e.shape == motion.shape == (3, 1)
        streamed.append(e)
    torch.testing.assert_close(torch.cat(streamed, -1), transition_energy(ag, **kwargs))
    assert trajectory_energy(ag, **kwargs).shape == (3,)
    torch.testing.assert_close(
        trajectory_energy(ag, **kwargs), transition_energy(ag, **kwargs).sum(-1)
    )


def test_check_energy_params_defaults_and_quaternion_shape_message():
    assert check_energy_params(3) == dict(
        pos=slice(0, 3),
        quat=None,
        dt=0.04,
        gravity=9.81,
        mass=1.0,
        inertia=(1.0, 1.0, 1.0),
        weights=(1.0, 1.0, 1.0),
        clip_max=None,
        wrap_angles=True,
    )
    with pytest.raises(
        ValueError,
        match=r"expected q of shape \[\.\.\., 4\] \(w, x, y, z\), "
        r"got \(2, 3\)\.$",
    ):
        quaternion_to_euler(torch.zeros(2, 3))
