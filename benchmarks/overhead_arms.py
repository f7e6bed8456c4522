"""The arms of ``training_overhead.py``: the recipe's learner (uniform HER, EBP, PER), the
bare-PyTorch DDPG+HER and SB3 DDPG + HER, each stepping one timed cycle at a time (phases:
collect, sample, update; per epoch: test, checkpoint). Details: ``docs/benchmarks.md``."""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))


import agent as recipe_agent  # noqa: E402  (recipes/agent.py)
import checkpoints  # noqa: E402  (recipes/checkpoints.py)
import learners  # noqa: E402  (recipes/learners.py)
import numpy as np  # noqa: E402
import run_logs  # noqa: E402
import torch  # noqa: E402
import utils as recipe  # noqa: E402  (recipes/utils.py: imports MuJoCo before torchrl)
import workers  # noqa: E402  (recipes/workers.py)
from bare_ddpg_her import BareDDPGHER  # noqa: E402

ARMS = ("uniform", "ebp", "per")
PHASES = ("collect", "sample", "update")

EPOCH_PHASES = ("test", "checkpoint")  # once per epoch, after its cycles
FULL = dict(
    env="fetch_push",
    epochs=1,
    cycles=50,
    episodes_per_cycle=2,
    batches=40,
    batch_size=256,
    buffer_size=1_000_000,
    warmup=1,
    eval_episodes=10,
    threads="auto",
    workers=1,
    compile=False,
    algo="ddpg",
)
QUICK = dict(
    env="fetch_reach",
    epochs=1,
    cycles=1,
    episodes_per_cycle=1,
    batches=2,
    batch_size=32,
    buffer_size=1000,
    warmup=0,
    eval_episodes=1,
    threads=1,
    workers=1,
    compile=False,
    algo="ddpg",
)


# --------------------------------------------------------------------------------------------
# Arms
# --------------------------------------------------------------------------------------------


def recipe_config(sampler: str, sched: dict, seed: int, extra: tuple[str, ...] = ()):
    """The recipe's Hydra config (recipes/config) with the benchmark's schedule as overrides.

    ``sched`` counts episodes per cycle, test episodes and updates in all; with ``workers`` > 1
    the recipe splits them over its workers (``collector.split_cycle=true``): the one-worker
    schedule, collected by parallel processes. ``compile``, ``algo``: the recipe's keys;
    ``extra``: more overrides.
    """
    overrides = [
        f"env={sched['env']}",
        f"sampler={sampler}",
        f"seed={seed}",
        "device=cpu",
        f"threads={sched['threads']}",
        f"collector.num_workers={sched['workers']}",
        "collector.split_cycle=true",
        f"compile={sched['compile']}",
        f"algo={sched['algo']}",
        f"epochs={sched['epochs']}",
        f"cycles={sched['cycles']}",
        f"episodes_per_cycle={sched['episodes_per_cycle']}",
        f"batches={sched['batches']}",
        f"batch_size={sched['batch_size']}",
        f"buffer_size={sched['buffer_size']}",
        f"eval_episodes={sched['eval_episodes']}",
        *extra,
    ]
    cfg = recipe.compose_config(*overrides)
    workers.check_collector_config(cfg)  # the split must be whole episodes per worker
    return cfg


class RecipeArm:
    """The recipe's learner for one sampler; ``cycle()`` runs and times one recipe cycle."""

    def __init__(self, sampler: str, sched: dict, seed: int, extra: tuple[str, ...] = ()):
        self.name = sampler
        self.cfg = cfg = recipe_config(sampler, sched, seed, extra)
        self.device = torch.device("cpu")
        recipe.seed_everything(cfg.seed)
        reward_fn = recipe.make_reward_fn(cfg.env)
        env = recipe.make_env(cfg.env)
        self.actor, exploration, self.normalizers, self.learner = learners.make_learner(
            cfg, env, self.device
        )
        env.close()
        self.rb = recipe.make_replay_buffer(cfg, reward_fn)
        self.energy = recipe.make_energy(cfg.env)
        self.collector, self.evaluator = workers.make_collectors(
            cfg, exploration, self.actor, self.device
        )
        self.batches = iter(self.collector)
        self.test_batches = iter(self.evaluator)
        self.run_dir = Path(tempfile.mkdtemp(prefix=f"training_overhead_{sampler}_"))
        self.logger = run_logs.make_logger(cfg, self.run_dir, None)
        self.progress = checkpoints.Progress()
        self.env_steps = self.updates = 0
        self.updates_per_cycle = recipe.updates_per_cycle(cfg)  # as the recipe's loop
        self.times: dict[str, list[float]] = defaultdict(list)  # phase -> seconds per cycle

    def cycle(self, timed: bool = True) -> None:
        cfg, rb = self.cfg, self.rb
        t0 = time.perf_counter()
        episodes = workers.collect(
            self.collector,
            self.batches,
            seed=cfg.seed + self.env_steps,
            episodes=recipe.cycle_episodes(cfg),
            role="training",
            env_id=cfg.env.id,
        )
        e0 = time.perf_counter()
        episodes = self.energy(workers.number_episodes(episodes, self.env_steps // cfg.env.horizon))
        energy = time.perf_counter() - e0
        rb.extend(episodes)
        recipe_agent.update_normalizers(self.normalizers, episodes, cfg)
        self.env_steps += episodes.numel()
        collect = time.perf_counter() - t0

        sample = update = 0.0
        per = cfg.sampler.name == "per"
        for _ in range(self.updates_per_cycle):
            t0 = time.perf_counter()
            if per:
                rb.sampler.beta = recipe.per_beta(cfg, self.updates, recipe.anneal_updates(cfg))
            batch = rb.sample()
            t1 = time.perf_counter()
            _, abs_td_error = self.learner.update(batch.to(self.device), self.updates)
            if per:
                rb.update_priority(batch["index"], abs_td_error.cpu())
            self.updates += 1
            t2 = time.perf_counter()
            sample, update = sample + t1 - t0, update + t2 - t1
        t0 = time.perf_counter()
        self.learner.target_updater.step()
        update += time.perf_counter() - t0
        if timed:
            for phase, seconds in zip(PHASES, (collect, sample, update), strict=True):
                self.times[phase].append(seconds)
            self.times["total"].append(collect + sample + update)
            self.times["energy"].append(energy)
            self.times["env_steps"].append(episodes.numel())
            self.times["updates"].append(self.updates_per_cycle)

    def end_epoch(self, epoch: int) -> None:
        """The recipe's end of epoch, timed: test episodes, then a checkpoint."""
        cfg = self.cfg
        t0 = time.perf_counter()
        workers.collect(
            self.evaluator,
            self.test_batches,
            seed=cfg.seed + 10**9 + epoch,
            episodes=recipe.cycle_episodes(cfg, "eval_episodes"),
            role="test",
            env_id=cfg.env.id,
        )
        t1 = time.perf_counter()
        self.progress.env_steps = self.env_steps
        checkpoints.save_checkpoint(
            self.run_dir,
            cfg,
            self.progress,
            self.learner.loss_module,
            self.learner.optimizer,
            self.rb,
            self.logger,
        )
        t2 = time.perf_counter()
        self.times["test"].append(t1 - t0)
        self.times["checkpoint"].append(t2 - t1)

    def close(self) -> None:
        workers.shutdown(self.collector, self.evaluator)
        shutil.rmtree(self.run_dir, ignore_errors=True)


class BareArm:
    """``bare_ddpg_her.BareDDPGHER`` (plain tensors, gymnasium envs) on the same schedule."""

    name = "bare"

    def __init__(self, cfg, seed: int, num_envs: int, vector: str = "sync"):
        self.cfg = cfg
        self.learner = BareDDPGHER(
            cfg.env.id,
            seed=seed,
            episodes=recipe.cycle_episodes(cfg),
            batches=recipe.updates_per_cycle(cfg),
            batch_size=cfg.batch_size,
            buffer_size=cfg.buffer_size,
            gamma=cfg.env.gamma,
            horizon=cfg.env.horizon,
            num_envs=num_envs,
            vector=vector,
            eval_episodes=recipe.cycle_episodes(cfg, "eval_episodes"),
        )
        self.times = self.learner.times
        self.run_dir = Path(tempfile.mkdtemp(prefix="training_overhead_bare_"))

    def cycle(self, timed: bool = True) -> None:
        self.learner.cycle()
        if not timed:
            for phase in PHASES:
                self.times[phase].pop()
            return
        self.times.setdefault("total", []).append(sum(self.times[p][-1] for p in PHASES))
        self.times.setdefault("env_steps", []).append(recipe.cycle_steps(self.cfg))
        self.times.setdefault("updates", []).append(self.learner.batches)

    def end_epoch(self, epoch: int) -> None:
        t0 = time.perf_counter()
        self.learner.test()
        t1 = time.perf_counter()
        self.learner.checkpoint(self.run_dir / "checkpoint.pt")
        self.times.setdefault("test", []).append(t1 - t0)
        self.times.setdefault("checkpoint", []).append(time.perf_counter() - t1)

    def close(self) -> None:
        self.learner.close()
        shutil.rmtree(self.run_dir, ignore_errors=True)


class SB3Arm:
    """SB3 DDPG + HerReplayBuffer on the same task and schedule; one ``learn`` call a cycle."""

    name = "sb3"

    def __init__(self, cfg, seed: int):
        import gymnasium
        import gymnasium_robotics
        from stable_baselines3 import DDPG, HerReplayBuffer
        from stable_baselines3.common.noise import NormalActionNoise

        gymnasium.register_envs(gymnasium_robotics)
        env = gymnasium.make(cfg.env.id)
        action_dim = env.action_space.shape[0]
        max_u = float(env.action_space.high.max())
        self.steps_per_cycle = recipe.cycle_steps(cfg)
        self.batches = recipe.updates_per_cycle(cfg)
        self.model = DDPG(
            "MultiInputPolicy",
            env,
            learning_rate=cfg.optim.actor_lr,
            buffer_size=cfg.buffer_size,
            learning_starts=0,
            batch_size=cfg.batch_size,
            tau=1.0 - cfg.optim.polyak,  # SB3 soft-updates after every gradient step
            gamma=cfg.env.gamma,
            train_freq=(recipe.cycle_episodes(cfg), "episode"),
            gradient_steps=self.batches,
            action_noise=NormalActionNoise(
                np.zeros(action_dim), cfg.exploration.noise_eps * max_u * np.ones(action_dim)
            ),
            replay_buffer_class=HerReplayBuffer,
            replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
            policy_kwargs=dict(net_arch=list(cfg.network.hidden)),
            seed=seed,
            device="cpu",
            verbose=0,
        )
        self.times: dict[str, list[float]] = defaultdict(list)
        self._current: dict[str, float] = {}
        for method in ("collect_rollouts", "train"):
            setattr(self.model, method, self._timer(method, getattr(self.model, method)))

    def _timer(self, phase: str, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self._current[phase] = self._current.get(phase, 0.0) + time.perf_counter() - t0

        return timed

    def cycle(self, timed: bool = True) -> None:
        self._current = {}
        steps, updates = self.model.num_timesteps, self.model._n_updates
        self.model.learn(
            total_timesteps=self.steps_per_cycle, reset_num_timesteps=False, progress_bar=False
        )
        if timed:
            collect = self._current.get("collect_rollouts", 0.0)
            train = self._current.get("train", 0.0)
            self.times["collect"].append(collect)
            self.times["train"].append(train)
            self.times["total"].append(collect + train)
            self.times["env_steps"].append(self.model.num_timesteps - steps)
            self.times["updates"].append(self.model._n_updates - updates)

    def end_epoch(self, epoch: int) -> None:  # SB3's learn() has no test or checkpoint here
        pass

    def close(self) -> None:
        self.model.env.close()
