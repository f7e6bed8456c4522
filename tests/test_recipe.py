"""recipes/ddpg_her_ebp.py: it learns, it resumes exactly, it refuses bad input clearly.

The end-to-end tests run the recipe as users do (a subprocess with Hydra overrides) on short
schedules; the unit tests check the pieces the recipe adds to TorchRL (utils.py).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "ddpg_her_ebp.py"
PLOT = ROOT / "recipes" / "plot.py"
sys.path.insert(0, str(ROOT / "recipes"))
import agent as recipe_agent  # noqa: E402  (recipes/agent.py)
import checkpoints  # noqa: E402  (recipes/checkpoints.py)
import losses as recipe_losses  # noqa: E402  (recipes/losses.py)
import tensor_networks  # noqa: E402  (recipes/tensor_networks.py)
import utils  # noqa: E402  (recipes/utils.py)
from torchrl.objectives import DDPGLoss  # noqa: E402

# a short schedule: 3 cycles of 2 episodes and 5 updates per epoch, 2 test episodes
TINY = ["cycles=3", "batches=5", "eval_episodes=2", "buffer_size=5000"]


def run(
    *overrides: str, env: dict | None = None, timeout: float = 600
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(RECIPE), *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def scalar(run_dir: Path, name: str) -> list[tuple[int, float]]:
    with (run_dir / "scalars" / f"{name}.csv").open() as f:
        return [(int(float(step)), float(value)) for step, value in csv.reader(f)]


def steps_of(path: Path) -> list[str]:
    return [row.split(",")[0] for row in path.read_text().splitlines()]


def checkpoint(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=False)


def compose(*overrides: str):
    return utils.compose_config(*overrides)


# ---- end to end ---------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ddpg", "td3", "sac"])
def test_fetch_reach_learns_with_ebp(tmp_path, algo):
    """FetchReach-v4, EBP, one worker: test success >= 0.9 within 4 epochs of 10 cycles, with
    each algo's own training metrics logged."""
    run_dir = tmp_path / "reach"
    out = run(
        "env=fetch_reach",
        f"algo={algo}",
        "sampler=ebp",
        "seed=1",
        "epochs=4",
        "cycles=10",
        "buffer_size=20000",
        f"run_dir={run_dir}",
    )
    assert out.returncode == 0, out.stderr[-3000:]
    success = scalar(run_dir, "test/success")
    assert [step for step, _ in success] == [
        1000,
        2000,
        3000,
        4000,
    ]  # 10 cycles x 2 episodes x 50 steps
    assert max(value for _, value in success) >= 0.9, success  # 9 of 10 episodes
    assert scalar(run_dir, "buffer/transitions")[-1] == (4000, 4000.0)
    logged = {path.stem for path in (run_dir / "scalars" / "train").glob("*.csv")}
    own = {"sac": {"alpha", "entropy"}}.get(algo, {"action_l2", "q_mean"})
    assert logged == {"success", "loss_actor", "loss_critic", "object_moved"} | own
    plot = subprocess.run(
        [sys.executable, str(PLOT), str(run_dir), "-o", str(tmp_path / "c.png")],
        capture_output=True,
        text=True,
    )
    assert plot.returncode == 0 and (tmp_path / "c.png").stat().st_size > 0, plot.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    "sampler, workers, algo",
    [("ebp", 1, "ddpg"), ("per", 2, "ddpg"), ("per", 1, "td3"), ("ebp", 1, "sac")],
)
def test_interrupted_and_resumed_run_equals_uninterrupted_run(tmp_path, sampler, workers, algo):
    """Ctrl-C mid-epoch checkpoints at the end of the cycle; resume=PATH then continues so
    exactly that every logged value equals the one of a run that was never stopped (the same
    episodes, updates and RNG draws: no transition lost or repeated), with one env or two
    worker processes, and for each algo (TD3's delay counter and noise, SAC's temperature)."""
    args = ["env=fetch_reach", f"sampler={sampler}", f"collector.num_workers={workers}", "epochs=2"]
    args += [f"algo={algo}"]
    args += TINY
    whole = tmp_path / "whole"
    assert run(*args, f"run_dir={whole}").returncode == 0

    stopped = tmp_path / "stopped"
    proc = subprocess.Popen(
        [sys.executable, str(RECIPE), *args, f"run_dir={stopped}"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    seen = ""
    while "| 1/6" not in seen:  # the first cycle is done: the loop is running
        chunk = proc.stdout.read(1)
        assert chunk, f"the run ended before its first cycle: {seen[-2000:]}"
        seen += chunk
    proc.send_signal(signal.SIGINT)
    rest = proc.communicate(timeout=300)[0]
    assert proc.returncode == 130, rest[-2000:]
    assert f"continue with resume={stopped}" in rest
    state = checkpoint(stopped)["progress"]
    steps_per_cycle = workers * 2 * 50
    assert (state["epoch"], state["cycle"]) < (2, 0)
    assert state["env_steps"] == steps_per_cycle * (3 * state["epoch"] + state["cycle"])

    resumed = run(*args, f"resume={stopped}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    logged = sorted(
        str(path.relative_to(whole / "scalars").with_suffix(""))
        for path in (whole / "scalars").rglob("*.csv")
        if path.parent.name != "time"  # wall-clock speeds differ
    )
    assert {"test/success", "train/loss_critic", "train/loss_actor", "buffer/energy_mean"} <= set(
        logged
    )
    for name in logged:
        assert scalar(stopped, name) == scalar(whole, name), name
    assert scalar(stopped, "progress/env_steps")[-1][0] == 6 * steps_per_cycle


@pytest.mark.slow
def test_compiled_bf16_run_trains_with_per_and_resumes_eager(tmp_path):
    """``compile=true precision=bf16`` end to end with PER (its priorities are the learner's
    float32 |δ|: ``test_algos.py``), and its checkpoint resumes with ``compile=false`` (the
    state dict is the eager one's)."""
    run_dir = tmp_path / "run"
    first = run(
        "env=fetch_reach",
        "sampler=per",
        "epochs=1",
        *TINY,
        "compile=true",
        "precision=bf16",
        f"run_dir={run_dir}",
    )
    assert first.returncode == 0, first.stderr[-3000:]
    assert checkpoint(run_dir)["config"]["precision"] == "bf16"
    losses = [value for _, value in scalar(run_dir, "train/loss_critic")]
    assert len(losses) == 1 and 0 < losses[0] < 10  # finite, rewards in {-1, 0}
    second = run(
        "env=fetch_reach", "sampler=per", "epochs=2", *TINY, "precision=bf16", f"resume={run_dir}"
    )
    assert second.returncode == 0, second.stderr[-3000:]
    assert [step for step, _ in scalar(run_dir, "test/success")] == [300, 600]
    assert checkpoint(run_dir)["progress"]["updates"] == 2 * 3 * 5


# runs the recipe with argv[1:], SIGKILLed where epoch 2's checkpoint is written (after the
# epoch's log_metrics, before checkpoint.pt is replaced)
KILLED_AT_EPOCH_2_CHECKPOINT = """
import os, runpy, signal, sys
sys.path.insert(0, {recipes!r})
import checkpoints
save = checkpoints.save_checkpoint
def save_or_die(run_dir, cfg, progress, *args):
    if progress.epoch == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    save(run_dir, cfg, progress, *args)
checkpoints.save_checkpoint = save_or_die
sys.argv = [{recipe!r}, *sys.argv[1:]]
runpy.run_path({recipe!r}, run_name="__main__")
"""


@pytest.mark.slow
def test_kill_while_checkpointing_leaves_logs_that_agree_with_the_checkpoint(tmp_path):
    """kill -9 after epoch 2 is logged and before its checkpoint: the run resumes from epoch
    1's checkpoint, runs epoch 2 again and its logs equal those of a run never stopped (each
    epoch's row once, the same values)."""
    args = ["env=fetch_reach", "sampler=ebp", "epochs=3", *TINY]
    whole = tmp_path / "whole"
    assert run(*args, f"run_dir={whole}").returncode == 0

    killed = tmp_path / "killed"
    script = KILLED_AT_EPOCH_2_CHECKPOINT.format(recipes=str(RECIPE.parent), recipe=str(RECIPE))
    out = subprocess.run(
        [sys.executable, "-c", script, *args, f"run_dir={killed}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == -signal.SIGKILL, out.stderr[-3000:]
    assert checkpoint(killed)["progress"]["epoch"] == 1
    assert [step for step, _ in scalar(killed, "test/success")] == [300, 600]  # epoch 2 logged

    resumed = run(*args, f"resume={killed}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    logged = sorted(str(p.relative_to(whole)) for p in (whole / "scalars").rglob("*.csv"))
    assert logged == sorted(str(p.relative_to(killed)) for p in (killed / "scalars").rglob("*.csv"))
    for name in logged:  # times differ from run to run: their steps must agree
        if name.startswith("scalars/time/"):
            assert steps_of(killed / name) == steps_of(whole / name), name
        else:
            assert (killed / name).read_text() == (whole / name).read_text(), name
    assert [step for step, _ in scalar(killed, "test/success")] == [300, 600, 900]


def test_per_beta_anneals_once_over_the_first_budget_when_resumed_with_more_epochs(tmp_path):
    """PER, 2 epochs of 3 cycles × 5 updates (a budget of 30 updates), then resumed to 3 epochs.
    β is set before each update from the updates done: the last update of epoch k reads
    0.4 + 0.6·min(1, (15k - 1)/30): 0.68, 0.98, then 1.0 (not 0.4 + 0.6·44/45 = 0.987, the anneal
    stretched over the new 45 updates)."""
    run_dir = tmp_path / "per"
    args = ["env=fetch_reach", "sampler=per", *TINY]
    assert run(*args, "epochs=2", f"run_dir={run_dir}").returncode == 0
    resumed = run(*args, "epochs=3", f"resume={run_dir}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    beta = scalar(run_dir, "train/per_beta")
    assert [step for step, _ in beta] == [300, 600, 900]
    assert [value for _, value in beta] == pytest.approx([0.68, 0.98, 1.0], abs=1e-6)


def test_resume_refuses_a_checkpoint_of_the_whole_buffer_format(tmp_path):
    """A checkpoint written before the incremental buffer (``buffer_dir``, two optimizers) is
    refused before any work, naming the version that reads it."""
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    torch.save(
        {"buffer_dir": "buffer-0000050", "optimizers": [{}, {}], "progress": {"epoch": 1}},
        run_dir / "checkpoint.pt",
    )
    with pytest.raises(ValueError, match=r"before 2026-12-15.*5811a5f"):
        checkpoints.prepare_run_dir(compose(f"resume={run_dir}", "epochs=2"))


@pytest.mark.parametrize(
    "path, meant, changed",
    [
        (("collector", "batch_episodes"), "false", "true"),
        (("collector", "split_cycle"), "false", "true"),
        (("precision",), "fp32", "bf16"),
        (("network", "init"), "xavier", "default"),
    ],
)
def test_resume_takes_a_checkpoint_saved_before_a_key_was_added(tmp_path, path, meant, changed):
    """``collector.batch_episodes``, ``collector.split_cycle``, ``precision`` and ``network.init``
    came after runs were saved: a checkpoint without one resumes with the value those runs had
    (``meant``); one of a run that set another value does not, and the error gives the override
    that resumes it as it ran."""
    from omegaconf import OmegaConf

    run_dir = tmp_path / "old"
    run_dir.mkdir()
    key = ".".join(path)
    saved = OmegaConf.to_container(compose("env=fetch_reach", "epochs=1"), resolve=True)
    parent = saved[path[0]] if len(path) == 2 else saved
    del parent[path[-1]]
    torch.save({"config": saved, "progress": {"epoch": 1}}, run_dir / "checkpoint.pt")
    resume = compose("env=fetch_reach", f"resume={run_dir}", "epochs=2", f"{key}={meant}")
    assert checkpoints.prepare_run_dir(resume)[0] == run_dir
    parent[path[-1]] = {"true": True, "false": False}.get(changed, changed)
    torch.save({"config": saved, "progress": {"epoch": 1}}, run_dir / "checkpoint.pt")
    with pytest.raises(ValueError, match=rf"{key}: {parent[path[-1]]!r} \(checkpoint\)") as err:
        checkpoints.prepare_run_dir(resume)
    assert str(err.value).endswith(f"To resume it as it ran, add: {key}={changed}")


def test_a_run_from_before_batched_episodes_became_the_default_resumes_with_the_hint(tmp_path):
    """``collector.batch_episodes`` is true by default since 2026-12-23: a run saved without the
    key (or with false) stepped one env, so a plain resume refuses it and says what to add."""
    from omegaconf import OmegaConf

    run_dir = tmp_path / "old"
    run_dir.mkdir()
    saved = OmegaConf.to_container(compose("env=fetch_reach", "epochs=1"), resolve=True)
    assert saved["collector"]["batch_episodes"] is True
    del saved["collector"]["batch_episodes"]
    saved["seed"] = 7
    torch.save({"config": saved, "progress": {"epoch": 1}}, run_dir / "checkpoint.pt")
    plain = compose("env=fetch_reach", f"resume={run_dir}", "epochs=2", "seed=7")
    with pytest.raises(ValueError, match=r"batch_episodes: False \(checkpoint\) != True") as err:
        checkpoints.prepare_run_dir(plain)
    hint = str(err.value).rsplit("add: ", 1)[1]
    assert hint == "collector.batch_episodes=false"
    resumed = compose("env=fetch_reach", f"resume={run_dir}", "epochs=2", "seed=7", hint)
    assert checkpoints.prepare_run_dir(resumed)[0] == run_dir


@pytest.mark.parametrize(
    "value",
    [
        "fp32",
        "FetchPush-v4",
        "/root/runs/x",
        "1e-3",
        "true",
        "null",
        "a b",
        3,
        0.25,
        None,
        False,
        [1, 2],
    ],
)
def test_the_resume_hint_reads_back_as_the_checkpoints_value(value):
    """The override a refused resume prints parses, with Hydra's own parser, to the value the
    checkpoint holds: strings Hydra would read as another type (``"1e-3"``, ``"true"``) or
    split (``"a b"``) are quoted, the rest left plain."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    override = checkpoints._override("collector.backend", value)
    parsed = OverridesParser.create().parse_override(override)
    assert parsed.key_or_group == "collector.backend" and parsed.value() == value
    assert checkpoints._override("collector", {"backend": "ray"}) is None  # no plain override


def test_resume_may_turn_compile_on_or_off(tmp_path):
    """``compile`` and ``compile_mode`` change only how the same update runs: a run saved
    before they existed, or with other values, resumes with them on; ``precision`` does not."""
    from omegaconf import OmegaConf

    run_dir = tmp_path / "old"
    run_dir.mkdir()
    saved = OmegaConf.to_container(compose("env=fetch_reach", "epochs=1"), resolve=True)
    before = {k: v for k, v in saved.items() if k not in ("compile", "compile_mode")}
    resume = compose("env=fetch_reach", f"resume={run_dir}", "epochs=2", "compile=true")
    for config in (before, {**saved, "compile_mode": "max-autotune"}):
        torch.save({"config": config, "progress": {"epoch": 1}}, run_dir / "checkpoint.pt")
        assert checkpoints.prepare_run_dir(resume)[0] == run_dir
    with pytest.raises(ValueError, match=r"precision: 'fp32' \(checkpoint\)"):
        checkpoints.prepare_run_dir(OmegaConf.merge(resume, {"precision": "bf16"}))


def test_progress_of_a_checkpoint_with_the_old_buffer_energies_loads():
    """Checkpoints written before the buffer's energies came from the sampler hold
    ``episode_energy``; the progress loads from them without it, every counter kept."""
    state = checkpoints.Progress(epoch=3, cycle=2, env_steps=700, updates=41).state_dict()
    progress = checkpoints.Progress.from_state({**state, "episode_energy": torch.ones(4)})
    assert progress == checkpoints.Progress(epoch=3, cycle=2, env_steps=700, updates=41)


def test_resume_refuses_bad_paths_and_configs(tmp_path):
    run_dir = tmp_path / "run"
    assert run("env=fetch_reach", "epochs=1", *TINY, f"run_dir={run_dir}").returncode == 0

    missing = run(f"resume={tmp_path / 'nowhere'}")  # the command line shows the refusal
    assert missing.returncode != 0 and "does not exist" in missing.stderr
    assert not (tmp_path / "nowhere").exists()

    # the same checks in-process (prepare_run_dir runs them before any work)
    with pytest.raises(ValueError, match=r"(?s)does not match.*env.id: 'FetchReach-v4' \(che"):
        checkpoints.prepare_run_dir(
            compose("env=fetch_push", "epochs=2", *TINY, f"resume={run_dir}")
        )
    with pytest.raises(ValueError, match="has finished its 1 epochs"):
        checkpoints.prepare_run_dir(compose("env=fetch_reach", "epochs=1", f"resume={run_dir}"))
    with pytest.raises(FileExistsError, match="already holds a checkpoint"):
        checkpoints.prepare_run_dir(compose("env=fetch_reach", "epochs=1", f"run_dir={run_dir}"))
    assert not list(run_dir.glob("*.tmp"))


@pytest.mark.parametrize(
    "override, message",
    [
        ("env.horizon=40", "FetchReach-v4 has episodes of 50 steps but env.horizon=40"),
        ("env.energy.dt=0.05", "FetchReach-v4 has dt=0.04"),
        ("env.goal_dim=7", "FetchReach-v4 has 3-dim goals but the preset expects env.goal_dim=7"),
    ],
)
def test_check_env_reads_the_horizon_dt_and_goal_size_off_the_live_env(override, message):
    cfg = compose("env=fetch_reach", override)
    env = utils.make_env(cfg.env)
    with pytest.raises(ValueError, match=re.escape(message)):
        utils.check_env(env, cfg.env, utils.make_reward_fn(cfg.env))
    env.close()


@pytest.mark.parametrize(
    "overrides, env, message",
    [
        (["env=fetch_jump"], None, "Available options in 'env'"),
        (
            ["env=fetch_reach", "env.id=HandManipulateEggFull-v1"],
            None,
            "7-dim goals but the preset expects env.goal_dim=3",
        ),
        (["env=fetch_reach", "env.id=FetchJump-v4"], None, "env.id='FetchJump-v4'"),
        (
            ["env=hand_block", "env.reward.distance_threshold=0.5"],
            None,
            "disagrees with HandManipulateBlockFull-v1",
        ),
        (["env=fetch_reach"], {"MUJOCO_GL": "no-such-backend"}, "unset MUJOCO_GL"),
        (["logger=wandb"], None, "pip install wandb"),
        # the config checks below are tested in-process too (test_bad_input.py): here, that
        # the command line shows them, in the slow tier
        *(
            pytest.param(*case, marks=pytest.mark.slow)
            for case in (
                (["device=cuda"], None, "no CUDA device is available"),
                (
                    ["buffer_device=cuda"],
                    None,
                    "buffer_device=cuda but no CUDA device is available",
                ),
                (
                    ["buffer_device=gpu"],
                    None,
                    "buffer_device='gpu': expected auto, cpu, cuda or cuda:N",
                ),
                (["epochs=0"], None, "epochs=0: expected an int >= 1"),
                (["buffer_size=50"], None, "buffer_size=50: smaller than one cycle's 100 frames"),
            )
        ),
    ],
    ids=[
        "unknown-preset",
        "goal-shape",
        "unknown-id",
        "wrong-reward",
        "gl-backend",
        "missing-logger",
        "no-cuda",
        "no-cuda-buffer",
        "bad-buffer-device",
        "no-epochs",
        "tiny-buffer",
    ],
)
def test_bad_input_fails_before_training_with_a_clear_message(tmp_path, overrides, env, message):
    if overrides == ["logger=wandb"] and importlib.util.find_spec("wandb") is not None:
        pytest.skip("wandb is installed")
    if overrides in (["device=cuda"], ["buffer_device=cuda"]) and torch.cuda.is_available():
        pytest.skip("a GPU is present")
    out = run(*overrides, f"run_dir={tmp_path / 'run'}", env=env, timeout=300)
    assert out.returncode != 0
    assert message in out.stderr, out.stderr[-3000:]
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    if overrides[0].startswith(("epochs", "buffer_size")):  # refused before the run dir exists
        assert not (tmp_path / "run").exists()


def test_unknown_preset_lists_the_presets(tmp_path):
    out = run("env=fetch_jump", f"run_dir={tmp_path}")
    for preset in (
        "fetch_reach",
        "fetch_push",
        "fetch_pick_and_place",
        "hand_block",
        "hand_egg",
        "hand_pen",
    ):
        assert preset in out.stderr


def test_missing_mujoco_gets_an_install_hint(tmp_path):
    """MuJoCo hidden from both torchrl and gymnasium-robotics, as when it is not installed."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text("import sys\nsys.modules['mujoco'] = None\n")
    out = run("env=fetch_reach", f"run_dir={tmp_path / 'run'}", env={"PYTHONPATH": str(site)})
    assert out.returncode != 0
    assert "needs MuJoCo" in out.stderr and "pip install 'mujoco>=3.3,<3.4'" in out.stderr, (
        out.stderr[-3000:]
    )


def test_help_shows_groups_and_keys():
    out = run("--help", timeout=120)
    assert out.returncode == 0
    for text in (
        "env: fetch_pick_and_place, fetch_push, fetch_reach",
        "sampler: ebp, per, uniform",
        "logger: csv, tensorboard, wandb",
        "num_workers",
        "buffer_size",
        "resume",
    ):
        assert text in out.stdout


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["fetch_pick_and_place", "hand_block", "hand_egg", "hand_pen"])
def test_smoke_one_short_epoch(tmp_path, preset):
    run_dir = tmp_path / preset
    out = run(
        f"env={preset}",
        "epochs=1",
        "cycles=1",
        "batches=2",
        "eval_episodes=1",
        "buffer_size=2000",
        f"run_dir={run_dir}",
    )
    assert out.returncode == 0, out.stderr[-3000:]
    horizon = OmegaConf.load(run_dir / "config.yaml").env.horizon
    assert scalar(run_dir, "progress/env_steps") == [(2 * horizon, 2.0 * horizon)]
    assert scalar(run_dir, "test/success")[0][1] in (0.0, 1.0)  # one test episode
    if preset.startswith("hand"):  # the quaternion term, recomputed from the run's buffer
        breakdown = subprocess.run(
            [
                sys.executable,
                str(ROOT / "recipes" / "energy_breakdown.py"),
                str(run_dir),
                "--out",
                str(tmp_path),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert breakdown.returncode == 0, breakdown.stderr[-3000:]
        result = json.loads((tmp_path / "energy_breakdown.json").read_text())
        assert result["trajectories"] == 2 and result["transitions"] == 2 * horizon
        assert result["max_abs_diff_vs_stored"] < 1e-3  # the run's own energies
        assert 0 <= result["E_traj_position_only_over_full"] <= 1
        assert result["E_traj_mean_unclipped"] >= result["E_traj_mean"] > 0


# ---- the pieces ---------------------------------------------------------------------------


@pytest.fixture
def agent():
    torch.manual_seed(0)  # the nets' init and the rollout's noise: the same agent in any order
    cfg = compose("env=fetch_reach")
    env = utils.env_maker(cfg.env)()
    actor, critic, policy, normalizers = recipe_agent.make_agent(cfg, env, torch.device("cpu"))
    loss, updater = recipe_losses.make_loss(cfg, actor, critic, 1.0)
    batch = env.rollout(50, policy, break_when_any_done=False)
    env.close()
    return cfg, actor, critic, normalizers, loss, updater, batch


def test_critic_target_is_clipped_to_the_return_range(agent):
    cfg, *_, loss, _, batch = agent
    batch = batch.clone()
    target = loss.value_estimator.value_estimate(
        batch.clone(), target_params=loss._cached_target_params
    )
    assert target.min() >= -1 / (1 - cfg.env.gamma) and target.max() <= 0
    batch["next", "reward"] = torch.full_like(batch["next", "reward"], 10.0)
    assert (
        loss.value_estimator.value_estimate(batch, target_params=loss._cached_target_params).max()
        == 0
    )
    batch["next", "reward"] = torch.full_like(batch["next", "reward"], -1e4)
    assert (
        loss.value_estimator.value_estimate(batch, target_params=loss._cached_target_params).min()
        == -50
    )


def test_the_time_limit_step_bootstraps_as_the_baselines_do(agent):
    """Fetch episodes end by the time limit only: the last step is done and truncated, never
    terminated, and its target bootstraps ``r + gamma Q'(s', pi'(s'))`` as every other step's
    (the baselines never mask). The same targets with done and truncated cleared everywhere;
    with the last step marked terminated, its target is its reward alone."""
    *_, loss, _, batch = agent
    last = batch.shape[0] - 1
    batch = batch.clone()
    # a failed last step (reward -1): a solved one (0) with Q' > 0 clips to 0 either way
    batch["next", "reward"][last] = -1.0
    assert batch["next", "done"][last].item() and batch["next", "truncated"][last].item()
    assert not batch["next", "terminated"].any()

    def targets(td):
        return loss.value_estimator.value_estimate(
            td, target_params=loss._cached_target_params
        ).reshape(-1)

    as_run = targets(batch.clone())
    cleared = batch.clone()
    cleared["next", "done"] = torch.zeros_like(cleared["next", "done"])
    cleared["next", "truncated"] = torch.zeros_like(cleared["next", "truncated"])
    assert torch.equal(targets(cleared), as_run)
    ended = batch.clone()
    ended["next", "terminated"][last] = True
    ended["next", "done"][last] = True
    masked = targets(ended)
    reward = batch["next", "reward"].reshape(-1)[last].clamp(-50, 0)
    assert masked[last] == reward and not torch.equal(masked[last], as_run[last])
    assert torch.equal(masked[:last], as_run[:last])


def test_actor_loss_adds_the_action_penalty(agent):
    _, actor, critic, *_, loss, _, batch = agent
    out = loss(batch.clone())
    with torch.no_grad():
        td = actor(batch.select("observation", "desired_goal").clone())
        q = critic(td)["state_action_value"]
        expected = -q.mean() + (td["action"] ** 2).mean()
    torch.testing.assert_close(out["loss_actor"].detach(), expected)
    torch.testing.assert_close(out["action_penalty"], (td["action"] ** 2).mean())
    # TorchRL's idiom, the sum of every loss_* key, is the recipe's actor + critic loss
    total = sum(value for key, value in out.items() if key.startswith("loss_"))
    torch.testing.assert_close(total, out["loss_actor"] + out["loss_value"])


def test_importance_weights_weight_the_critic_only(agent):
    """A constant weight 0.5 halves the critic loss; per-row weights (0.1 to 1, shuffled) give
    mean(w_i · δ_i²) with each row's own δ_i² (the authors' weighted MSE), the actor loss as
    it was."""
    *_, loss, _, batch = agent
    plain = loss(batch.clone())
    weighted = batch.clone()
    weighted["priority_weight"] = torch.full((batch.numel(),), 0.5)
    out = loss(weighted)
    torch.testing.assert_close(out["loss_value"], 0.5 * plain["loss_value"])
    torch.testing.assert_close(out["loss_actor"], plain["loss_actor"])
    _, metadata = loss.loss_value(batch.clone())
    squared_td = metadata["td_error"]  # (Q - y)² of each row, unweighted
    rows = torch.linspace(0.1, 1.0, batch.numel())[torch.randperm(batch.numel())]
    weighted["priority_weight"] = rows
    out = loss(weighted)
    torch.testing.assert_close(out["loss_value"].detach(), (rows * squared_td).mean())
    torch.testing.assert_close(out["loss_actor"], plain["loss_actor"])


def test_targets_share_the_normaliser_statistics_and_soft_update_the_weights(agent):
    _, actor, _, normalizers, loss, updater, batch = agent
    obs_normalizer, _ = normalizers
    obs_normalizer.update(batch["observation"] * 3 + 1)
    target_mean = loss.target_actor_network_params["module", "0", "module", "mean"]
    assert target_mean.data_ptr() == obs_normalizer.mean.data_ptr()
    assert torch.equal(
        loss.target_value_network_params["module", "0", "module", "std"], obs_normalizer.std
    )
    weight = next(actor.parameters())
    target = loss.target_actor_network_params["module", "2", "module", "0", "weight"]
    before = target.clone()
    with torch.no_grad():
        weight.add_(1.0)
    updater.step()
    torch.testing.assert_close(target, 0.95 * before + 0.05 * weight)


def _functional_losses(loss, batch):
    """DDPG's two losses the way ``DDPGLoss`` computes them, swapping the parameters into the
    networks on each call: its own ``loss_value``, and its ``loss_actor`` steps plus the
    baselines' action penalty (the reference for the bound networks of ``HERDDPGLoss``)."""
    value, info = DDPGLoss.loss_value(loss, batch)
    td = batch.select(*loss.actor_in_keys, *loss.value_exclusive_keys, strict=False).detach()
    with loss.actor_network_params.to_module(loss.actor_network):
        td = loss.actor_network(td)
    with loss._cached_detached_value_params.to_module(loss.value_network):
        td = loss.value_network(td)
    penalty = td["action"].pow(2).mean()  # max_u = 1
    return value, -td["state_action_value"].mean() + penalty, info


def _assert_bound_equals_functional(loss, batch):
    params = [p for p in loss.parameters() if p.requires_grad]
    results = []
    for compute in (_functional_losses, lambda loss, b: (*_bound_losses(loss, b),)):
        value, actor_loss, info = compute(loss, batch.clone())
        grads = torch.autograd.grad(value + actor_loss, params, allow_unused=True)
        results.append((value, actor_loss, info["td_error"], info["target_value"], grads))
    (v0, a0, td0, t0, g0), (v1, a1, td1, t1, g1) = results
    for fixed in (loss._target_actor_critic, loss._detached_critic):  # no graph, no grads
        assert not any(p.requires_grad for p in fixed.parameters())
    assert torch.equal(v0, v1) and torch.equal(a0, a1)
    assert torch.equal(td0, td1) and torch.equal(t0, t1)
    assert all((x is None and y is None) or torch.equal(x, y) for x, y in zip(g0, g1, strict=True))


def _bound_losses(loss, batch):
    value, info = loss.loss_value(batch)
    actor_loss, _ = loss.loss_actor(batch)
    return value, actor_loss, info


def test_the_bound_networks_compute_ddpglosss_own_losses_bit_for_bit(agent):
    """HERDDPGLoss runs its networks bound to their parameters for good; TorchRL's DDPGLoss
    swaps them in per call. Same losses, TD errors, targets and gradients, bit for bit: on a
    fresh loss, after an optimiser step, a soft update and a normaliser update (in-place
    changes the bound networks must see), and after loading another loss's state dict."""
    cfg, actor, critic, normalizers, loss, updater, batch = agent
    batch = batch.clone()
    batch["next", "reward"] = -(torch.arange(batch.numel()) % 3 == 0).float().unsqueeze(-1)
    assert loss._actor is actor and loss._critic is critic  # the trained modules themselves
    _assert_bound_equals_functional(loss, batch)

    optimizer = recipe_losses.make_optimizers(cfg, actor, critic)
    out = loss(batch.clone())
    (out["loss_actor"] + out["loss_value"]).backward()
    optimizer.step()
    updater.step()
    normalizers[0].update(batch["observation"] * 2.5 - 0.7)
    normalizers[1].update(batch["desired_goal"] + 0.3)
    _assert_bound_equals_functional(loss, batch)

    env = utils.env_maker(cfg.env)()
    other = recipe_losses.make_loss(cfg, *recipe_agent.make_agent(cfg, env, "cpu")[:2], 1.0)[0]
    env.close()
    with torch.no_grad():
        for p in other.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    before = loss.loss_value(batch.clone())[0]
    loss.load_state_dict(other.state_dict())
    assert not torch.equal(loss.loss_value(batch.clone())[0], before)  # the load is seen
    _assert_bound_equals_functional(loss, batch)
    torch.testing.assert_close(
        loss.loss_value(batch.clone())[0], other.loss_value(batch.clone())[0], rtol=0, atol=0
    )
    assert loss._actor is actor and loss._critic is critic
    loss.double()  # new tensors in the loss: the networks are bound again, to them
    _assert_bound_equals_functional(
        loss, batch.apply(lambda x: x.double() if x.is_floating_point() else x)
    )


def test_exploration_adds_noise_then_random_actions():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    cfg = compose("env=fetch_reach")
    env = utils.env_maker(cfg.env)()
    actor, _, policy, _ = recipe_agent.make_agent(cfg, env, torch.device("cpu"))
    td = env.reset().expand(20000).clone()
    env.close()
    _, gaussian, random_action = policy
    with torch.no_grad():
        greedy = actor(td.clone())
        with set_exploration_type(ExplorationType.RANDOM):
            noisy = gaussian(greedy.clone())
            explored = random_action(noisy.clone())
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            deterministic = policy(td.clone())
    assert torch.equal(deterministic["action"], greedy["action"])  # tests explore nothing
    noise = (noisy["action"] - greedy["action"])[(greedy["action"].abs() < 0.3).all(-1)]
    assert abs(noise.std().item() - 0.2) < 0.01  # N(0, 0.2 max_u), max_u = 1
    replaced = (explored["action"] != noisy["action"]).any(-1)
    assert abs(replaced.float().mean().item() - 0.3) < 0.02  # a uniform action with p = 0.3
    assert (
        explored["action"].abs().max() <= 1 and explored["action"][replaced].std() > 0.5
    )  # U[-1, 1]: 0.58


def test_evaluation_scores_success_at_the_last_step_and_at_reset():
    """3 test episodes of 4 steps. Success at the last step: only episode 0 (episode 1 succeeds
    mid-way, then fails) -> 1/3. At reset, the object is 0.03, 0.049 and 0.051 from the goal:
    fetch_reward's 5 cm threshold makes 2 of 3 start solved -> 2/3."""
    from torchrl_ebp.rewards import fetch_reward

    n, start_distance = 12, [0.03, 0.049, 0.051]
    achieved = torch.zeros(n, 3)
    desired = torch.zeros(n, 3)
    desired[:, 0] = torch.tensor(start_distance).repeat_interleave(4)
    achieved[torch.tensor([1, 2, 3, 5, 6, 7, 9, 10, 11]), 0] = 1.0  # moved after reset
    success = torch.zeros(n, 1, dtype=torch.bool)
    success[[3, 5], 0] = True  # episode 0's last step; episode 1's second step
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[[3, 7, 11], 0] = True
    test = TensorDict(
        {
            "achieved_goal": achieved,
            "desired_goal": desired,
            ("next", "done"): done,
            ("next", "is_success"): success,
        },
        [n],
    )
    scores = utils.evaluation_scores(test, fetch_reward)
    assert scores == pytest.approx((1 / 3, 2 / 3), abs=1e-12)


def test_normaliser_update_uses_relabeled_goals():
    """Goals of the stats: the real goal with prob 1 - ratio, else the achieved goal of a step
    after the drawn one in the same episode (``future``), paired row by row with the drawn
    observations."""
    cfg = compose("env=fetch_reach", "her.ratio=0.8")
    T, E = 50, 40
    t = torch.arange(T).repeat(E).float()
    episode = torch.arange(E).repeat_interleave(T).float()
    episodes = TensorDict(
        {
            "observation": torch.stack([t, episode, *torch.randn(8, E * T)], -1),
            "desired_goal": torch.full((E * T, 3), -100.0),
            # the achieved goal after step t of episode e: (t + 1, e, 0)
            ("next", "achieved_goal"): torch.stack([t + 1, episode, torch.zeros(E * T)], -1),
            ("next", "done"): (t == T - 1).unsqueeze(-1),
        },
        [E * T],
    )

    class Recorder:
        def update(self, x):
            self.seen = x

    observations, goals = Recorder(), Recorder()
    torch.manual_seed(0)
    recipe_agent.update_normalizers((observations, goals), episodes, cfg)
    obs, goal = observations.seen, goals.seen
    assert obs.shape == (E * T, 10) and goal.shape == (E * T, 3)
    real = goal[:, 0] == -100
    assert abs(real.float().mean() - 0.2) < 0.03
    step, same_episode = obs[~real, 0], goal[~real, 1] == obs[~real, 1]
    assert same_episode.all()
    assert ((goal[~real, 0] >= step + 1) & (goal[~real, 0] <= T)).all()  # after its own step
    assert (goal[~real, 0] == step + 1).any() and (goal[~real, 0] == T).any()  # both ends


def test_every_preset_composes_and_matches_the_energy_preset():
    from torchrl_ebp.presets import energy_preset

    for name in utils.presets("env"):
        cfg = compose(f"env={name}")
        preset = energy_preset(cfg.env.id)
        assert slice(*cfg.env.energy.pos) == preset["pos"]
        assert (None if cfg.env.energy.quat is None else slice(*cfg.env.energy.quat)) == preset[
            "quat"
        ]
        assert cfg.env.energy.clip_max == preset["clip_max"] and cfg.env.energy.dt == preset["dt"]
        assert cfg.env.gamma == pytest.approx(1 - 1 / cfg.env.horizon)


def test_every_preset_reward_is_a_plain_partial_with_its_thresholds():
    """``make_reward_fn``: a plain ``functools.partial`` (no per-call Hydra policy check) of the
    preset's function and keywords, scoring like the config's own Hydra partial."""
    import functools

    from hydra.utils import instantiate

    ag = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]] * 3)
    g = ag.clone()
    g[1, 0], g[2, 0] = 0.03, 0.3  # 3 cm and 30 cm away: inside/outside Fetch's 5 cm
    for name in utils.presets("env"):
        cfg = compose(f"env={name}")
        fn = utils.make_reward_fn(cfg.env)
        hydra_fn = instantiate(cfg.env.reward)
        if isinstance(hydra_fn, functools.partial):  # Fetch: _partial_: true
            assert type(fn) is functools.partial and fn.func is hydra_fn.func
            assert fn.keywords == hydra_fn.keywords
        else:  # Hand: a reward object built from the config
            assert type(fn) is type(hydra_fn)
        dim = cfg.env.goal_dim
        assert torch.equal(fn(ag[:, :dim], g[:, :dim]), hydra_fn(ag[:, :dim], g[:, :dim]))
    fetch = utils.make_reward_fn(compose("env=fetch_push").env)
    assert fetch(ag[:, :3], g[:, :3]).tolist() == [0.0, 0.0, -1.0]


def test_running_normalizer_matches_the_baselines_normalizer():
    from torchrl_ebp.normalizers import RunningNormalizer

    norm = RunningNormalizer(3, eps=0.01, clip_range=5.0, clip_input=200.0)
    x = torch.randn(1000, 3) * torch.tensor([2.0, 0.001, 50.0]) + torch.tensor([1.0, 0.0, 0.0])
    x[0, 2] = 1e4  # clipped to 200 before it counts
    assert torch.equal(norm(x), x.clamp(-200, 200).clamp(-5, 5))  # mean 0, std 1 before any update
    norm.update(x[:600])
    norm.update(x[600:])
    clipped = x.double().clamp(-200, 200)
    count = 1 + len(x)  # the baselines' count starts at 1
    mean = clipped.sum(0) / count
    std = (clipped.square().sum(0) / count - mean.square()).clamp_min(0.01**2).sqrt()
    torch.testing.assert_close(norm.mean, mean.float())
    torch.testing.assert_close(norm.std, std.float())
    assert norm.std[1] == pytest.approx(0.01)  # the eps floor
    expected = ((x.clamp(-200, 200) - mean.float()) / std.float()).clamp(-5, 5)
    torch.testing.assert_close(norm(x), expected)
    assert set(dict(norm.named_buffers())) == {"sum", "sumsq", "count", "mean", "std"}
    assert not list(norm.parameters())


def test_energy_td_correlation_is_logged_on_request(tmp_path):
    """``analysis.energy_td_every=1`` logs the paper's Fig. 5 statistic every epoch; the last
    value is that of the checkpoint's learner and buffer, recomputed here."""
    from torchrl_ebp.analysis import energy_td_correlation

    run_dir = tmp_path / "run"
    every = "analysis.energy_td_every=1"
    out = run("env=fetch_reach", "epochs=2", *TINY, every, f"run_dir={run_dir}")
    assert out.returncode == 0, out.stderr[-3000:]
    logged = scalar(run_dir, "analysis/energy_td_r")
    assert [step for step, _ in logged] == [s for s, _ in scalar(run_dir, "test/success")]

    cfg = OmegaConf.load(run_dir / "config.yaml")
    env = utils.env_maker(cfg.env)()
    actor, critic, _, _ = recipe_agent.make_agent(cfg, env, torch.device("cpu"))
    loss, _ = recipe_losses.make_loss(cfg, actor, critic, recipe_agent.max_action(env))
    env.close()
    rb = utils.make_replay_buffer(cfg, utils.make_reward_fn(cfg.env))
    checkpoints.load_checkpoint(
        run_dir, checkpoint(run_dir), loss, recipe_losses.make_optimizers(cfg, actor, critic), rb
    )
    draw = torch.Generator().manual_seed(cfg.seed + 1)  # the recipe's draw at epoch 2
    again = energy_td_correlation(
        rb, loss, max_trajectories=cfg.analysis.trajectories, generator=draw
    )
    assert again["trajectories"] == 12  # 2 epochs x 3 cycles x 2 episodes, all in the buffer
    assert logged[-1][1] == pytest.approx(again["pearson_r"], abs=1e-6)
    assert logged[0][1] != logged[-1][1]


def test_bind_params_of_a_module_holding_other_tensors_trains_the_given_parameters(agent):
    """A module that does not hold ``params`` (here a copy of the actor, as after moving the loss
    alone) is bound through a copy: its gradients reach the given parameters, the optimiser's,
    and the module it was copied from is left as it was."""
    import copy

    _, actor, *_, loss, _, batch = agent
    stranger = copy.deepcopy(actor)
    bound = tensor_networks.bind_params(stranger, loss.actor_network_params, trained=True)
    assert bound is not stranger
    bound(batch.select("observation", "desired_goal").clone())["action"].sum().backward()
    trained = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    assert trained and all(p.grad is not None and p.grad.abs().sum() > 0 for p in trained)
    assert all(p.grad is None for p in stranger.parameters())
    fixed = tensor_networks.bind_params(stranger, loss.target_actor_network_params, trained=False)
    assert not any(p.requires_grad for p in fixed.parameters())
    assert tensor_networks.bind_params(actor, loss.actor_network_params, trained=True) is actor


def test_a_critic_reading_anothers_normalisers_is_refused_by_the_ddpg_loss():
    """A critic built with ``own_stats=False`` reads the actor's normalisers through an
    unregistered attribute; a bound copy would freeze them, so HERDDPGLoss refuses it."""
    cfg = compose("env=fetch_reach")
    env = utils.env_maker(cfg.env)()
    actor, critic, _, _ = recipe_agent.make_agent(cfg, env, torch.device("cpu"), own_stats=False)
    env.close()
    with pytest.raises(ValueError, match=r"outside its parameters and buffers.*own_stats=True"):
        recipe_losses.make_loss(cfg, actor, critic, 1.0)


@pytest.mark.parametrize("init", ["xavier", "default"])
def test_network_init_is_glorot_with_zero_biases_or_pytorchs_own(init):
    """The actor's first layer (FetchPush: 25 + 3 inputs, 256 outputs): Glorot-uniform in
    ±sqrt(6 / (28 + 256)) = ±0.1453 with zero biases, or nn.Linear's ±1 / sqrt(28) = ±0.1890 for
    weights and biases alike; the other layers and the critic likewise."""
    cfg = compose("env=fetch_push", f"network.init={init}")
    torch.manual_seed(0)
    mlp = recipe_agent.make_mlp(28, 4, cfg)
    first = next(m for m in mlp.modules() if isinstance(m, torch.nn.Linear))
    bound = 0.1453 if init == "xavier" else 0.1890
    weight = first.weight.abs().max().item()
    assert 0.99 * bound < weight <= bound + 1e-4  # 7 168 draws reach the bound's last percent
    biases = torch.cat([m.bias for m in mlp.modules() if isinstance(m, torch.nn.Linear)])
    assert (biases.abs().max().item() == 0) is (init == "xavier")
    if init == "default":
        assert 0.95 * 0.1890 < first.bias.abs().max().item() <= 0.1890 + 1e-4


def test_a_bad_network_init_is_refused_by_name():
    with pytest.raises(ValueError, match="network.init='glorot': expected one of xavier, default"):
        recipe_agent.make_mlp(28, 4, compose("env=fetch_push", "network.init=glorot"))
