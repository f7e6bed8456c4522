"""The shared hindsight base (``hindsight.py``) and ``EnergyPrioritizedSampler``: what the
mutation run of the samplers left untested (``docs/mutation_samplers.md``).

Priorities, draws at the edges of ``[0, 1)``, the last record row of the draw table, custom
data keys, the relabel hook's guard after a failed sample, and the error texts' names of the
arguments, keys and APIs a user has to type.
"""

from __future__ import annotations

import math
import re
import warnings

import pytest
import torch
from conftest import chi2
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer

from torchrl_ebp import EnergyPrioritizedSampler, HindsightPERSampler


def _rb(sampler, capacity=1000, buffer=TensorDictReplayBuffer, seed=0, **kw):
    rb = buffer(storage=LazyTensorStorage(capacity), sampler=sampler, **kw)
    rb.set_rng(torch.Generator().manual_seed(seed))
    return rb


def _traj(batch):
    return batch["achieved_goal"][:, 0].long()


def _forced(sampler, monkeypatch, **rows):
    """Forces rows of the sampler's ``[4, B]`` uniforms (0: trajectory, 1: step, 2: goal
    source, 3: relabel coin) to the given ``[B]`` values; the others stay the buffer's draws."""
    draws = sampler._draws
    which = {"row": 0, "step": 1, "goal": 2, "coin": 3}

    def forced(batch_size, extra):
        u = draws(batch_size, extra)
        for name, value in rows.items():
            u[which[name]] = torch.as_tensor(value, dtype=torch.float64).expand(batch_size)
        return u

    monkeypatch.setattr(sampler, "_draws", forced)


# ---- priorities --------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [2.0, 3.0])
def test_integer_alpha_above_one_powers_the_energy(make_frames, reward_fn, alpha):
    """Energies 1, 2, 3, 4: P ∝ E^α, i.e. (1, 4, 9, 16) / 30 for α = 2 and (1, 8, 27, 64) / 100
    for α = 3 (not E / 10)."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn, alpha=alpha))
    rb.extend(make_frames([[2, 3, 2, 4]], energy=lambda i: float(i + 1)))
    counts = torch.bincount(_traj(rb.sample(100_000)), minlength=4)
    probs = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64) ** alpha
    stat, critical = chi2(counts, probs)
    assert stat < critical, (counts, stat, critical)
    # E / ΣE would give trajectory 0 a tenth of the draws; E^2 gives it 1/30, E^3 1/100
    assert counts[0] / counts.sum() < 0.05


def test_rank_ties_are_broken_by_record_row(make_frames, reward_fn):
    """Six trajectories of equal energy, written in order (record rows 0..5): ranks 1..6 by
    row, so P ∝ 1, 1/2, ..., 1/6 (the first-written trajectory gets the most draws)."""
    sampler = EnergyPrioritizedSampler(reward_fn, rank_based=True)
    rb = _rb(sampler)
    rb.extend(make_frames([[2] * 6], energy=lambda i: 1.0))
    sampler._flush()
    assert sampler._index.key[:6].tolist() == list(range(6))  # rows in write order
    counts = torch.bincount(_traj(rb.sample(120_000)), minlength=6)
    probs = 1 / torch.arange(1, 7, dtype=torch.float64)
    stat, critical = chi2(counts, probs)
    assert stat < critical, (counts, stat, critical)
    assert counts.argmax() == 0


# ---- draws at the edges ------------------------------------------------------------------------
def test_a_draw_of_exactly_zero_lands_on_a_drawable_row(make_frames, reward_fn, monkeypatch):
    """torch.rand can return 0. Record row 0 holds a zero-energy trajectory (never drawn with
    eps = 0), row 1 one of energy 2: every draw forced to u = 0 takes row 1's trajectory."""
    sampler = EnergyPrioritizedSampler(reward_fn)
    rb = _rb(sampler)
    rb.extend(make_frames([[3, 4]], energy=lambda i: [0.0, 2.0][i]))
    _forced(sampler, monkeypatch, row=0.0)
    batch = rb.sample(64)
    assert sampler._index.key[:2].tolist() == [0, 1]
    assert (_traj(batch) == 1).all()


def test_a_draw_of_exactly_zero_skips_an_open_trajectory(make_frames, reward_fn, monkeypatch):
    """Uniform HER: env 0's episode 0 (record row 0) has 3 of its 5 steps, env 1's episode 1
    (row 1) is complete. A draw of u = 0 must not return the open trajectory."""
    sampler = EnergyPrioritizedSampler(reward_fn, prioritize=False)
    rb = _rb(sampler)
    rb.extend(make_frames([[5], [3]])[:6])  # ticks 0-2 of both envs
    _forced(sampler, monkeypatch, row=0.0)
    batch = rb.sample(64)
    assert sampler._index.key[:2].tolist() == [0, 1]
    assert (_traj(batch) == 1).all()
    assert (batch["length"] == 3).all()


@pytest.mark.parametrize(
    "her_ratio, coin, relabeled",
    [
        (0.0, 0.0, False),  # her_ratio 0: never relabeled, not even on u = 0
        (0.5, 0.5, False),  # u < her_ratio relabels: P(relabel) = her_ratio exactly
        (0.5, math.nextafter(0.5, 0.0), True),
    ],
)
def test_the_relabel_coin_is_u_below_her_ratio(
    make_frames, reward_fn, monkeypatch, her_ratio, coin, relabeled
):
    sampler = EnergyPrioritizedSampler(reward_fn, "final", her_ratio)
    rb = _rb(sampler)
    rb.extend(make_frames([[5, 4]]))
    _forced(sampler, monkeypatch, coin=coin)
    batch = rb.sample(32)
    assert (batch["her_relabeled"] == relabeled).all()
    goal = batch["desired_goal"]
    if relabeled:  # "final": ag_T of its own trajectory
        assert torch.equal(goal[:, 0].long(), _traj(batch))
        assert torch.equal(goal[:, 1].long(), batch["length"])
    else:  # the stored goal (traj, -1, 7)
        assert (goal[:, 1] == -1).all() and (goal[:, 2] == 7).all()


# ---- the last record row of the draw table -----------------------------------------------------
def _last_rows_buffer(make_frames, sampler, energies):
    """1022 open trajectories fill record rows 0..1021 of the 1024-row table; two complete ones
    (ids 5000 and 5001, 3 and 2 steps, energies ``energies``) are written next, into the last
    two rows, 1022 and 1023. They are the only drawable trajectories."""
    rb = _rb(sampler, 2048)
    rb.extend(make_frames([[2]] * 1022)[:1022])  # step 0 of 1022 two-step episodes
    rb.extend(make_frames([[3, 2]], first_id=5000, energy=lambda i: energies[i - 5000]))
    sampler._flush()
    assert sampler._index.length.numel() == 1024
    assert sampler._index.key[1022:].tolist() == [5000, 5001]
    return rb


def _assert_last_two_rows_drawn(traj, weights):
    """Only trajectories 5000 and 5001 are drawn, in proportion to ``weights`` (χ² test)."""
    assert set(traj.tolist()) == {5000, 5001}
    stat, critical = chi2(
        torch.stack([(traj == 5000).sum(), (traj == 5001).sum()]), torch.tensor(weights)
    )
    assert stat < critical, (stat, critical)


def test_the_last_record_row_gets_its_share_of_the_mass(make_frames, reward_fn):
    """Energies 1 and 3 in the last two rows: P = 1/4 and 3/4 (the total is the whole cumulative
    mass, 4, not the mass before the last row, 1), and no zero-energy warning."""
    rb = _last_rows_buffer(make_frames, EnergyPrioritizedSampler(reward_fn), (1.0, 3.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        traj = _traj(rb.sample(20_000))
    _assert_last_two_rows_drawn(traj, (1.0, 3.0))


def test_the_uniform_fallback_reaches_the_last_record_row(make_frames, reward_fn):
    """All energies zero: uniform over the two drawable rows (1/2 each), with the warning."""
    rb = _last_rows_buffer(make_frames, EnergyPrioritizedSampler(reward_fn), (0.0, 0.0))
    with pytest.warns(RuntimeWarning, match="zero energy"):
        traj = _traj(rb.sample(20_000))
    _assert_last_two_rows_drawn(traj, (1.0, 1.0))


# ---- keys --------------------------------------------------------------------------------------
def test_custom_keys_are_the_ones_relabeled(make_frames, reward_fn):
    """Goals under ``ag`` / ``dg``, the reward under ``("next", "r")`` (stored as 5), the flag as
    ``relab``: "final" with her_ratio 1 writes ag_T = (traj, T, 0) into both ``dg`` keys,
    rewards 0 on the last step and -1 elsewhere into ``("next", "r")``, and ``relab`` True;
    none of the default keys appears."""
    frames = make_frames([[3, 5], [4]])
    n = frames.numel()
    renamed = TensorDict(
        {
            "ag": frames["achieved_goal"],
            "dg": frames["desired_goal"],
            "step": frames["step"],
            "length": frames["length"],
            ("collector", "traj_ids"): frames["collector", "traj_ids"],
            ("next", "ag"): frames["next", "achieved_goal"],
            ("next", "dg"): frames["next", "desired_goal"],
            ("next", "done"): frames["next", "done"],
            ("next", "r"): torch.full((n, 1), 5.0),
            ("next", "trajectory_energy"): frames["next", "trajectory_energy"],
        },
        [n],
    )
    sampler = EnergyPrioritizedSampler(
        reward_fn,
        "final",
        1.0,
        achieved_goal_key="ag",
        desired_goal_key="dg",
        reward_key=("next", "r"),
        relabeled_key="relab",
    )
    rb = _rb(sampler)
    rb.extend(renamed)
    batch = rb.sample(256)
    traj, step, length = batch["ag"][:, 0], batch["step"], batch["length"]
    final = torch.stack([traj, length.float(), torch.zeros_like(traj)], -1)
    assert torch.equal(batch["dg"], final)
    assert torch.equal(batch["next", "dg"], final)
    reward = torch.where(step == length - 1, 0.0, -1.0).unsqueeze(-1)
    assert torch.equal(batch["next", "r"], reward)
    assert batch["relab"].dtype == torch.bool and batch["relab"].all()
    keys = set(batch.keys(include_nested=True, leaves_only=True))
    for default in ("desired_goal", ("next", "desired_goal"), ("next", "reward"), "her_relabeled"):
        assert default not in keys


# ---- the relabel hook --------------------------------------------------------------------------
def test_a_sample_that_failed_before_the_hook_does_not_block_the_next(make_frames, reward_fn):
    """Once the buffer has called the hook, a stash left by a sample that failed between the
    draw and the hook (here the collate_fn raised) is a failed sample, not a buffer without
    the hook: the next sample works and is relabeled."""
    fail = {"now": False}

    def collate(batch):
        if fail["now"]:
            raise OSError("collate failed")
        return batch

    rb = _rb(EnergyPrioritizedSampler(reward_fn, her_ratio=1.0), collate_fn=collate)
    rb.extend(make_frames([[5, 4]]))
    assert rb.sample(8)["her_relabeled"].all()
    fail["now"] = True
    with pytest.raises(OSError, match="collate failed"):
        rb.sample(8)
    fail["now"] = False
    for _ in range(2):
        assert rb.sample(8)["her_relabeled"].all()


@pytest.mark.parametrize(
    "buffer, collate",
    [
        (TensorDictReplayBuffer, lambda td: td.reshape(4, 2)),  # a tensordict, not flat
        (ReplayBuffer, lambda td: td["achieved_goal"]),  # not a tensordict
    ],
)
def test_a_reshaped_batch_is_refused_by_the_hook(make_frames, reward_fn, buffer, collate):
    rb = _rb(EnergyPrioritizedSampler(reward_fn), buffer=buffer, collate_fn=collate)
    rb.extend(make_frames([[5, 4]]))
    with pytest.raises(RuntimeError) as error:
        rb.sample(8)
    message = str(error.value)
    assert message.startswith(
        "EnergyPrioritizedSampler: the gathered batch does not match the 8 sampled steps "
    )
    assert "collate_fn" in message


def test_the_stale_stash_error_names_the_sampler_and_the_apis(make_frames, reward_fn):
    """Two draws with no hook call between them, before the buffer ever called it."""
    sampler = EnergyPrioritizedSampler(reward_fn)
    rb = _rb(sampler)
    rb.extend(make_frames([[5, 4]]))
    sampler.sample(rb.storage, 4)
    with pytest.raises(RuntimeError) as error:
        sampler.sample(rb.storage, 4)
    message = str(error.value)
    assert message.startswith(
        "EnergyPrioritizedSampler: the previous sample's batch was never relabeled"
    )
    for name in (
        "_set_sample_names",
        "ReplayBuffer._sample",
        "rb.sample()",
        "ReplayBuffer (torchrl ",
    ):
        assert name in message, name


# ---- errors that name arguments, keys and APIs -------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"alpha": -1}, "alpha must be finite and >= 0; got -1."),
        ({"alpha": math.inf}, "alpha must be finite and >= 0; got inf."),
        ({"eps": -0.5}, "eps must be finite and >= 0; got -0.5."),
        ({"eps": math.inf}, "eps must be finite and >= 0; got inf."),
        ({"beta": -0.5}, "beta must be finite and >= 0; got -0.5."),
        ({"beta": math.inf}, "beta must be finite and >= 0; got inf."),
        ({"beta": math.nan}, "beta must be finite and >= 0; got nan."),
    ],
)
def test_bad_exponents_are_refused_by_name(reward_fn, kwargs, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        EnergyPrioritizedSampler(reward_fn, **kwargs)


@pytest.mark.parametrize("cls", [EnergyPrioritizedSampler, HindsightPERSampler])
def test_a_reward_fn_that_is_not_callable_is_refused_naming_its_type(cls):
    kwargs = {"max_capacity": 8} if cls is HindsightPERSampler else {}
    for bad, name in (("fetch", "str"), (3, "int"), (None, "NoneType")):
        with pytest.raises(TypeError, match=rf"^reward_fn must be a callable .*; got {name}\.$"):
            cls(bad, **kwargs)


def test_a_bad_batch_size_error_names_both_ways_to_pass_it(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames([[5, 4]]))
    with pytest.raises(ValueError) as error:
        rb.sample(0)
    assert "rb.sample(batch_size) or ReplayBuffer(batch_size=...)" in str(error.value)


@pytest.mark.parametrize(
    "make_sampler, name",
    [
        (lambda fn: EnergyPrioritizedSampler(fn), "EnergyPrioritizedSampler"),
        (lambda fn: HindsightPERSampler(fn, max_capacity=100), "HindsightPERSampler"),
    ],
)
def test_a_sampler_that_saw_no_write_names_itself_and_the_apis(
    make_frames, reward_fn, make_sampler, name
):
    """Its storage was filled through another buffer."""
    rb = _rb(EnergyPrioritizedSampler(reward_fn), 100)
    rb.extend(make_frames([[5, 4]]))
    with pytest.raises(RuntimeError) as error:
        make_sampler(reward_fn).sample(rb.storage, 4)
    message = str(error.value)
    assert message.startswith(f"{name} has not seen the data in this storage")
    assert "rb.extend / rb.add" in message and "rb.loads" in message


def test_the_no_complete_trajectory_error_names_the_option(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames([[5]])[:3])
    with pytest.raises(RuntimeError) as error:
        rb.sample(4)
    message = str(error.value)
    assert "holds 3 steps but no complete trajectory" in message
    assert "('next', 'done') True" in message
    assert "(EnergyPrioritizedSampler also takes include_incomplete=True)" in message


def test_a_storage_without_achieved_goals_is_explained(make_frames, reward_fn):
    rb = _rb(EnergyPrioritizedSampler(reward_fn))
    rb.extend(make_frames([[5, 4]]).exclude(("next", "achieved_goal")))
    with pytest.raises(KeyError) as error:
        rb.sample(4)
    message = str(error.value)
    assert "('next', 'achieved_goal') is not in the replay buffer's storage" in message
    assert "None" not in message
    assert re.search(r"(?i)the storage must hold the goal env's achieved goals", message)
