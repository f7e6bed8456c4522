"""recipes/tensor_policy.py: the collection policies as functions of tensors act, draw and
store exactly what their ``TensorDictSequential``s do (DDPG, TD3, SAC; exploration and test
actors; one env, two worker processes), see the learner's new weights, resume a run of the old
path exactly, and refuse a layout they do not know."""

from __future__ import annotations

import sys

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from test_recipe import ROOT, TINY, compose, run, scalar
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule

sys.path.insert(0, str(ROOT / "recipes"))
import learners  # noqa: E402
import utils  # noqa: E402
import workers  # noqa: E402
from tensor_policy import TensorPolicy  # noqa: E402

CPU = torch.device("cpu")
# noise_eps=0.5 pushes many noisy actions past the bounds (the clamp), random_eps=0.3 replaces
# about 3 in 10 (the coins and the uniform draws); SAC with and without DDPG's noise on top
ALGOS = {
    "ddpg": ["exploration.noise_eps=0.5"],
    "td3": ["exploration.noise_eps=0.5"],
    "sac": [],
    "sac-noise": ["algo=sac", "exploration.noise_eps=0.5"],
}


def learner_of(name: str, *overrides: str):
    algo = [] if name == "sac-noise" else [f"algo={name}"]
    cfg = compose("env=fetch_reach", *algo, *ALGOS[name], *overrides)
    env = utils.make_env(cfg.env)
    torch.manual_seed(11)
    actor, exploration, normalizers, _ = learners.make_learner(cfg, env, CPU)
    env.close()
    normalizers[0].update(torch.randn(256, 10) * 2 + 1)  # non-trivial statistics
    normalizers[1].update(torch.randn(256, 3) * 0.3 + 1)
    return cfg, actor, exploration


def inputs(shape: tuple) -> TensorDict:
    gen = torch.Generator().manual_seed(3)
    return TensorDict(
        {
            "observation": torch.randn(*shape, 10, generator=gen) * 3,
            "desired_goal": torch.randn(*shape, 3, generator=gen),
        },
        batch_size=shape,
    )


def act(policy, data: TensorDict, kind: ExplorationType):
    """The policy's output and the global RNG state after it, from seed 5."""
    torch.manual_seed(5)
    with set_exploration_type(kind):
        out = policy(data.clone())
    return out, torch.get_rng_state()


@pytest.mark.parametrize("name", list(ALGOS))
@pytest.mark.parametrize("shape", [(), (200,)], ids=["one-env", "200-envs"])
def test_actions_and_draws_are_the_sequentials_bit_for_bit(name, shape):
    _, actor, exploration = learner_of(name)
    data = inputs(shape)
    for policy in (exploration, actor):
        for kind in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
            expected, expected_rng = act(policy, data, kind)
            got, rng = act(TensorPolicy(policy), data, kind)
            assert (
                set(got.keys()) == set(expected.keys()) == {"observation", "desired_goal", "action"}
            )
            assert torch.equal(got["action"], expected["action"]), (name, policy is actor, kind)
            assert torch.equal(rng, expected_rng)  # as many draws, in the same order
    if shape:  # the test reaches the clamp, the random actions and, for SAC, its own draws
        explored = act(exploration, data, ExplorationType.RANDOM)[0]["action"]
        deterministic = act(actor, data, ExplorationType.DETERMINISTIC)[0]["action"]
        assert (explored.abs() == 1).any() or name == "sac"
        moved = (explored != deterministic).all(-1).float().mean()
        assert moved > 0.25  # every random or noisy action moves; the test ones stay


def test_a_policy_of_another_layout_is_refused_by_name():
    _, actor, exploration = learner_of("ddpg")
    ou = TensorDictSequential(
        actor, OrnsteinUhlenbeckProcessModule(exploration.module[1].spec, device=CPU)
    )
    with pytest.raises(TypeError, match="exploration policy is not agent.py's layout"):
        TensorPolicy(ou)
    noisy_only = TensorDictSequential(actor, exploration.module[1])
    with pytest.raises(TypeError, match=r"got \[TensorDictSequential, AdditiveGaussianModule\]"):
        TensorPolicy(noisy_only)
    with pytest.raises(TypeError, match="actor is not agent.py's layout"):
        TensorPolicy(TensorDictSequential(*actor.module[2:]))
    assert isinstance(exploration.module[1], AdditiveGaussianModule)
    _, sac_actor, _ = learner_of("sac")
    with (
        set_exploration_type(ExplorationType.MEAN),
        pytest.raises(NotImplementedError, match="SAC's actor under .*MEAN"),
    ):
        TensorPolicy(sac_actor)(inputs(()))


def collect_frames(name: str, tensor_policy: bool, *overrides: str) -> list[TensorDict]:
    """Two training batches, with the actor's weights changed in place between them, then one
    test batch: every frame the collectors return, from seeded resets."""
    schedule = ("episodes_per_cycle=2", "eval_episodes=2", *overrides)
    cfg, actor, exploration = learner_of(
        name, f"collector.tensor_policy={tensor_policy}", *schedule
    )
    collector, evaluator = workers.make_collectors(cfg, exploration, actor, CPU)
    batches, tests = iter(collector), iter(evaluator)
    frames = []
    try:
        torch.manual_seed(7)
        for seed in (1, 2):
            frames.append(
                workers.collect(
                    collector,
                    batches,
                    seed=seed,
                    episodes=utils.cycle_episodes(cfg),
                    role="training",
                    env_id="x",
                )
            )
            with torch.no_grad():  # as an optimiser step would: the next batch must act on it
                for p in actor.parameters():
                    p.add_(0.05 * torch.randn_like(p))
        frames.append(
            workers.collect(
                evaluator,
                tests,
                seed=3,
                episodes=utils.cycle_episodes(cfg, "eval_episodes"),
                role="test",
                env_id="x",
            )
        )
    finally:
        workers.shutdown(collector, evaluator)
    return frames


def assert_same_frames(got: list[TensorDict], expected: list[TensorDict], ids=True) -> None:
    """Every entry equal; ``ids=False``: the collectors' trajectory ids (numbered by worker
    processes that count on from earlier collectors, and renumbered by the recipe) only mark
    the same episodes."""
    for a, b in zip(got, expected, strict=True):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in b.keys(True, True):
            if key == ("collector", "traj_ids") and not ids:
                same_episode = lambda x: x[1:] == x[:-1]  # noqa: E731
                assert torch.equal(same_episode(a[key]), same_episode(b[key]))
            else:
                assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize("name", ["ddpg", "sac"])
def test_the_collected_frames_are_the_sequentials_bit_for_bit(name):
    tensor, sequential = collect_frames(name, True), collect_frames(name, False)
    assert_same_frames(tensor, sequential)
    assert tensor[0].numel() == 100 and not torch.equal(tensor[0]["action"], tensor[1]["action"])


@pytest.mark.slow  # eight worker processes started (two collectors of two, on either path)
def test_two_worker_processes_collect_the_sequentials_frames_with_the_new_weights():
    """The weights reach the workers' copies of the tensor policy (shared memory), so their
    second batch acts on the changed actor, as the sequential policy's workers do."""
    two = ("collector.num_workers=2",)
    tensor, sequential = collect_frames("ddpg", True, *two), collect_frames("ddpg", False, *two)
    assert_same_frames(tensor, sequential, ids=False)
    assert tensor[0].numel() == 200


@pytest.mark.slow
def test_a_run_of_the_sequential_policy_resumes_on_the_tensor_policy_exactly(tmp_path):
    """A run checkpointed by the ``TensorDictSequential`` path and resumed with the tensor
    policy logs what a run that never left the old path logs: running campaigns resume on it."""
    args = ["env=fetch_reach", "sampler=ebp", "exploration.noise_eps=0.5", *TINY]
    old = "collector.tensor_policy=false"
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    assert run(*args, old, "epochs=2", f"run_dir={whole}").returncode == 0
    assert run(*args, old, "epochs=1", f"run_dir={resumed}").returncode == 0
    out = run(*args, "epochs=2", f"resume={resumed}")  # collector.tensor_policy=true
    assert out.returncode == 0, out.stderr[-3000:]
    names = [
        p.relative_to(whole / "scalars").with_suffix("") for p in (whole / "scalars").rglob("*.csv")
    ]
    names = [str(n) for n in names if n.parent.name != "time"]
    assert {"test/success", "train/loss_actor", "train/object_moved"} <= set(names)
    for name in names:
        assert scalar(resumed, name) == scalar(whole, name), name
