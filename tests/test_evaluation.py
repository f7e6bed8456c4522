"""The common evaluation set (``recipes/evaluation.py``) and ``train/object_moved``: the same
initial states in the recipe and the bare loop, the exact sets of moved episodes, the scores a
policy with a known outcome gets, and the logs of a run that uses them."""

from __future__ import annotations

import argparse
import csv
import sys

import gymnasium
import gymnasium_robotics
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from test_recipe import ROOT, TINY, checkpoint, compose, run, scalar

sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "benchmarks"))
import bare_ddpg_her  # noqa: E402
import checkpoints  # noqa: E402
import evaluation  # noqa: E402
import utils  # noqa: E402
from learners import make_learner  # noqa: E402

gymnasium.register_envs(gymnasium_robotics)


def test_object_moved_is_the_episodes_that_leave_their_start_by_more_than_a_centimetre():
    # three 4-step episodes of 7-d goals (position, then a quaternion that must be ignored)
    # 0: drifts 0.6 cm then 0.9 cm: not moved; 1: out 1.2 cm at step 2, back at its start by the
    # end: moved; 2: only its quaternion turns: not moved
    def episode(positions, quat_w=(1.0, 1.0, 1.0, 1.0, 1.0)):
        goals = torch.zeros(5, 7)
        goals[:, :3] = torch.tensor(positions)
        goals[:, 3] = torch.tensor(quat_w)
        return goals

    start = [0.3, 0.7, 0.42]
    drift = [start, [0.306, 0.7, 0.42], [0.3, 0.709, 0.42], [0.3, 0.7, 0.429], start]
    away = [start, start, [0.3, 0.7, 0.432], [0.3, 0.7, 0.425], start]
    turn = episode([start] * 5, (1.0, 0.0, -1.0, 0.0, 1.0))
    episodes = [episode(drift), episode(away), turn]
    ag = torch.cat([e[:-1] for e in episodes])
    next_ag = torch.cat([e[1:] for e in episodes])
    which = torch.arange(3).repeat_interleave(4)
    assert evaluation.object_moved(ag, next_ag, which, 3).tolist() == [False, True, False]
    # the bare loop's [n, T+1, G] form says the same
    bare = bare_ddpg_her.BareDDPGHER.__new__(bare_ddpg_her.BareDDPGHER)
    bare.T = 4
    assert bare.object_moved(torch.stack(episodes)).tolist() == [False, True, False]


def test_the_recipe_counts_moved_training_episodes_per_cycle():
    # 2 episodes of T = 3 in the collector's flat layout; the second moves its object by 2 cm
    ag = torch.tensor([[0.0, 0, 0]] * 4 + [[0.02, 0, 0]] * 2)
    next_ag = torch.tensor([[0.0, 0, 0]] * 3 + [[0.02, 0, 0]] * 3)
    done = torch.tensor([False, False, True] * 2).unsqueeze(-1)
    success = torch.tensor([0.0, 0, 1, 0, 1, 0]).unsqueeze(-1)  # at the last step: only the first
    frames = TensorDict(
        {
            "achieved_goal": ag,
            ("next", "achieved_goal"): next_ag,
            ("next", "done"): done,
            ("next", "is_success"): success,
        },
        [6],
    )
    assert utils.moved_share(frames, 2).item() == 0.5
    progress = checkpoints.Progress()  # what the recipe logs: train/object_moved, train/success
    progress.add_episodes(frames)
    assert (progress.env_steps, progress.episodes) == (6, 2)
    assert progress.means() == {"train_success": 0.5, "object_moved": 0.5}


def test_the_fixed_seeds_are_one_list_for_every_run_and_bad_counts_are_refused():
    assert evaluation.fixed_eval_seeds(3) == [2_000_000_000, 2_000_000_001, 2_000_000_002]
    assert evaluation.fixed_eval_seeds(0) == []
    with pytest.raises(ValueError, match=r"eval.fixed_seeds=-1"):
        evaluation.fixed_eval_seeds(-1)
    assert [e for e in range(1, 16) if evaluation.is_eval_epoch(e, 5)] == [5, 10, 15]


def solved_at_reset_by_gymnasium(env_id: str, seeds: list[int]) -> set[int]:
    env = gymnasium.make(env_id)
    solved = set()
    for seed in seeds:
        ob, _ = env.reset(seed=seed)
        reward = env.unwrapped.compute_reward(ob["achieved_goal"], ob["desired_goal"], {})
        if reward == 0:
            solved.add(seed)
    env.close()
    return solved


def zero_action_policy(action_dim: int) -> TensorDictModule:
    return TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], action_dim), ["observation"], ["action"]
    )


def test_the_recipe_and_the_bare_loop_score_the_same_initial_states():
    """A policy that never moves scores exactly the share solved at reset, on the set of seeds
    gymnasium itself says start solved; the recipe's TorchRL env and the bare loop's gymnasium
    env agree on it seed for seed."""
    seeds = evaluation.fixed_eval_seeds(30)
    solved = solved_at_reset_by_gymnasium("FetchPush-v4", seeds)
    assert len(solved) == 3  # 4, 20 and 25: about 5 % of FetchPush's resets start solved
    cfg = compose("env=fetch_push")
    env, reward_fn = utils.make_env(cfg.env), utils.make_reward_fn(cfg.env)
    recipe = evaluation.evaluate_fixed_set(env, zero_action_policy(4), seeds, 50, reward_fn)
    env.close()
    assert recipe == (3 / 30, 3 / 30)

    bare = bare_ddpg_her.BareDDPGHER(
        "FetchPush-v4", seed=3, episodes=2, batches=1, batch_size=8, buffer_size=500,
        gamma=0.98, horizon=50,
    )  # fmt: skip
    torch.nn.init.zeros_(bare.actor[-1].weight)  # pi = max_u * tanh(0) = 0
    torch.nn.init.zeros_(bare.actor[-1].bias)
    assert bare.test_fixed_set(seeds) == recipe
    bare.close()


def test_a_recipe_run_starts_silently_and_logs_the_common_set_on_its_schedule(tmp_path):
    """No warning at the start (the DDPG loss binds its targets before its SoftUpdate exists,
    which TorchRL warned about once per run, and once more per worker: the warning came from the
    loss, built in this process), and the common set scored by the learner's actor every
    ``eval.every`` epochs."""
    run_dir = tmp_path / "run"
    args = ["env=fetch_reach", *TINY, "epochs=2", "eval.every=2", "eval.fixed_seeds=4"]
    out = run(*args, f"run_dir={run_dir}", "threads=1")
    assert out.returncode == 0, out.stderr[-3000:]
    start = "\n".join(out.stderr.splitlines()[:20])
    assert "Warning" not in start and "warn" not in start.lower(), start
    steps = 2 * 3 * 2 * 50  # epochs * cycles * episodes_per_cycle * T
    assert [s for s, _ in scalar(run_dir, "eval/success")] == [steps]  # epoch 2 only
    assert len(scalar(run_dir, "train/object_moved")) == 2
    assert all(0 <= v <= 1 for _, v in scalar(run_dir, "train/object_moved"))

    # the logged score is the saved actor's on the four seeded resets, recomputed here
    cfg = compose("env=fetch_reach", *TINY, "threads=1")
    env, reward_fn = utils.make_env(cfg.env), utils.make_reward_fn(cfg.env)
    actor, _, _, learner = make_learner(cfg, env, torch.device("cpu"))
    learner.loss_module.load_state_dict(checkpoint(run_dir)["loss"])
    seeds = evaluation.fixed_eval_seeds(4)
    success, at_reset = evaluation.evaluate_fixed_set(env, actor, seeds, 50, reward_fn)
    env.close()
    assert scalar(run_dir, "eval/success") == [(steps, success)]
    assert scalar(run_dir, "eval/success_at_reset") == [(steps, at_reset)]


def bare_args(out, epochs: int) -> argparse.Namespace:
    return argparse.Namespace(
        env="FetchReach-v4", seed=2, epochs=epochs, cycles=2, episodes=2, batches=3, threads=1,
        seeding="episode", init="default", fixed_seeds=3, eval_every=1, out=str(out),
    )  # fmt: skip


def read_logs(out) -> dict[str, list[list[str]]]:
    logs = {}
    for path in sorted((out / "scalars").rglob("*.csv")):
        if path.stem != "wall":
            logs[str(path.relative_to(out))] = list(csv.reader(path.open()))
    return logs


def test_a_resumed_bare_run_logs_what_an_uninterrupted_one_does(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["bare_ddpg_her.py"])
    bare_ddpg_her.learn(bare_args(tmp_path / "straight", 2))
    bare_ddpg_her.learn(bare_args(tmp_path / "resumed", 1))
    bare_ddpg_her.learn(bare_args(tmp_path / "resumed", 2))
    straight, resumed = read_logs(tmp_path / "straight"), read_logs(tmp_path / "resumed")
    assert set(straight) == {
        f"scalars/{name}.csv"
        for name in (
            "test/success", "test/success_at_reset", "train/object_moved", "eval/success",
            "eval/success_at_reset", "progress/epoch",
        )
    }  # fmt: skip
    assert resumed == straight
    assert [row[0] for row in straight["scalars/eval/success.csv"]] == ["200", "400"]
    summary = (tmp_path / "resumed" / "summary.json").read_text()
    assert '"status": "finished"' in summary and summary.count("bare_ddpg_her.py") == 2


def test_the_default_init_is_pytorchs_and_xavier_zeroes_the_biases():
    torch.manual_seed(0)
    xavier = bare_ddpg_her.mlp(28, 4, init="xavier")
    default = bare_ddpg_her.mlp(28, 4, init="default")
    hidden_x, hidden_d = xavier[2], default[2]  # 256 -> 256
    assert torch.count_nonzero(hidden_x.bias) == 0 and torch.count_nonzero(hidden_d.bias) > 0
    # PyTorch's default: U(-1/sqrt(in), 1/sqrt(in)) = ±1/16; Xavier: ±sqrt(6/(in+out)) = ±0.108
    assert 0.06 < hidden_d.weight.abs().max() <= 1 / 16
    assert 0.1 < hidden_x.weight.abs().max() <= np.sqrt(6 / 512)
    with pytest.raises(ValueError, match="init='he'"):
        bare_ddpg_her.mlp(28, 4, init="he")
