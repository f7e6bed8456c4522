"""Training overhead of the samplers: the recipe's uniform HER, EBP and PER, and SB3 DDPG + HER.

Usage::

    .venv/bin/python benchmarks/training_overhead.py              # FetchPush, 1 epoch, 10 cycles
    .venv/bin/python benchmarks/training_overhead.py --cycles 20 --epochs 2
    .venv/bin/python benchmarks/training_overhead.py --quick --out /tmp/bench   # CI smoke size

The analog of the paper's Table 2 (training time relative to HER: EBP ~0.97-1.02x, PER 2-11x).

Arms (all in one process, CPU, one torch thread as the recipe):

- ``uniform``, ``ebp``, ``per``: ``recipes/ddpg_her_ebp.py``'s learner, built by the recipe's own
  builders (``recipes/utils.py``, ``agent.py``) from its Hydra config (``hydra.compose`` with
  ``env=... sampler=...`` overrides), same seed, same schedule. A cycle is the recipe's cycle:
  ``episodes_per_cycle`` episodes collected, stored and fed to the normalisers (*collect*), then
  the recipe's ``updates_per_cycle`` (``batches`` with one worker) updates, each ``rb.sample()``
  (*sample*, PER's beta annealing included) and loss + backward + Adam steps + PER's priority
  update (*update*), then the polyak update (*update*).
  Test episodes, logging and checkpoints are not timed (not part of the training overhead).
- ``sb3``: stable-baselines3 DDPG + ``HerReplayBuffer`` (future, n_sampled_goal=4) with the same
  nets (``net_arch=[256, 256, 256]``), batch, buffer size, lr, gamma, the same env steps and
  updates per cycle: ``train_freq=(episodes_per_cycle, "episode")``, ``gradient_steps=batches``,
  ``learning_starts=0``; one cycle is one ``learn(total_timesteps=episodes_per_cycle * T,
  reset_num_timesteps=False)``. Its ``collect_rollouts`` and ``train`` are wrapped with timers on
  the instance (``learn`` calls both through ``self``): *collect* is env steps + buffer adds,
  *train* is HER sampling + critic/actor updates + SB3's per-step polyak update.

Interleaving: cycle by cycle, round robin over the four arms, the first arm rotating each
cycle, so machine noise hits every arm alike. ``--warmup`` untimed cycles per arm first (the
first write allocates the 1e6-transition storage). Per-epoch seconds are the timed cycles'
sums divided by the number of epochs; ratios are to ``uniform``. Recipe env steps/s =
env steps / collect s; updates/s = updates / (sample + update) s; SB3 the same from its collect
and train time. Speed is reported, never asserted: the targets print PASS or MISS.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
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
import numpy as np  # noqa: E402
import run_logs  # noqa: E402
import torch  # noqa: E402
import utils as recipe  # noqa: E402  (recipes/utils.py: imports MuJoCo before torchrl)
import workers  # noqa: E402  (recipes/workers.py)
from bare_ddpg_her import BareDDPGHER  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from machine import machine_info, output_dir  # noqa: E402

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
)


# --------------------------------------------------------------------------------------------
# Arms
# --------------------------------------------------------------------------------------------


def recipe_config(sampler: str, sched: dict, seed: int):
    """The recipe's Hydra config (recipes/config) with the benchmark's schedule as overrides."""
    overrides = [
        f"env={sched['env']}",
        f"sampler={sampler}",
        f"seed={seed}",
        "device=cpu",
        f"threads={sched['threads']}",
        "collector.num_workers=1",
        f"epochs={sched['epochs']}",
        f"cycles={sched['cycles']}",
        f"episodes_per_cycle={sched['episodes_per_cycle']}",
        f"batches={sched['batches']}",
        f"batch_size={sched['batch_size']}",
        f"buffer_size={sched['buffer_size']}",
        f"eval_episodes={sched['eval_episodes']}",
    ]
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


class RecipeArm:
    """The recipe's learner for one sampler; ``cycle()`` runs and times one recipe cycle."""

    def __init__(self, sampler: str, sched: dict, seed: int):
        self.name = sampler
        self.cfg = cfg = recipe_config(sampler, sched, seed)
        self.device = torch.device("cpu")
        recipe.seed_everything(cfg.seed)
        reward_fn = recipe.make_reward_fn(cfg.env)
        env = recipe.make_env(cfg.env)
        self.actor, critic, exploration, self.normalizers = recipe_agent.make_agent(
            cfg, env, self.device
        )
        max_u = float(env.action_spec_unbatched.space.high.max())
        env.close()
        self.loss, self.target_updater = recipe_agent.make_loss(cfg, self.actor, critic, max_u)
        self.optimizer = recipe_agent.make_optimizers(cfg, self.actor, critic)
        self.rb = recipe.make_replay_buffer(cfg, reward_fn)
        self.energy = recipe.make_energy(cfg.env)
        self.collector = workers.make_collector(
            cfg,
            exploration,
            episodes=cfg.episodes_per_cycle,
            deterministic=False,
            device=self.device,
        )
        self.batches = iter(self.collector)
        self.evaluator = workers.make_collector(
            cfg, self.actor, episodes=cfg.eval_episodes, deterministic=True, device=self.device
        )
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
            episodes=cfg.episodes_per_cycle,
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
            loss = self.loss(batch.to(self.device))
            self.optimizer.zero_grad()
            (loss["loss_actor"] + loss["loss_value"]).backward()
            self.optimizer.step()
            if per:
                rb.update_priority(batch["index"], loss["td_error"].sqrt().cpu())
            self.updates += 1
            t2 = time.perf_counter()
            sample, update = sample + t1 - t0, update + t2 - t1
        t0 = time.perf_counter()
        self.target_updater.step()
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
            episodes=cfg.eval_episodes,
            role="test",
            env_id=cfg.env.id,
        )
        t1 = time.perf_counter()
        self.progress.env_steps = self.env_steps
        checkpoints.save_checkpoint(
            self.run_dir, cfg, self.progress, self.loss, self.optimizer, self.rb, self.logger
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

    def __init__(self, cfg, seed: int, num_envs: int):
        self.cfg = cfg
        self.learner = BareDDPGHER(
            cfg.env.id,
            seed=seed,
            episodes=cfg.episodes_per_cycle,
            batches=recipe.updates_per_cycle(cfg),
            batch_size=cfg.batch_size,
            buffer_size=cfg.buffer_size,
            gamma=cfg.env.gamma,
            horizon=cfg.env.horizon,
            num_envs=num_envs,
            eval_episodes=cfg.eval_episodes,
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
        self.times.setdefault("env_steps", []).append(
            self.cfg.episodes_per_cycle * self.cfg.env.horizon
        )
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
        self.steps_per_cycle = cfg.episodes_per_cycle * cfg.env.horizon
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
            train_freq=(cfg.episodes_per_cycle, "episode"),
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


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def _rates(times: dict, work: str) -> dict:
    env_steps, updates = sum(times["env_steps"]), sum(times["updates"])
    if work == "recipe":
        work_s = sum(times["sample"]) + sum(times["update"])
    else:
        work_s = sum(times["train"])
    return {
        "env_steps_per_s": env_steps / sum(times["collect"]),
        "updates_per_s": updates / work_s,
    }


def arm_record(arm, epochs: int) -> dict:
    phases = (*PHASES, "total") if isinstance(arm, RecipeArm) else ("collect", "train", "total")
    record = {
        "seconds_per_epoch": {p: sum(arm.times[p]) / epochs for p in phases},
        "median_cycle_s": {p: statistics.median(arm.times[p]) for p in phases},
        "cycle_total_s": arm.times["total"],
        "env_steps": sum(arm.times["env_steps"]),
        "updates": sum(arm.times["updates"]),
        **_rates(arm.times, "recipe" if isinstance(arm, RecipeArm) else "sb3"),
    }
    if isinstance(arm, RecipeArm):
        record["sample_share_of_updates"] = record["seconds_per_epoch"]["sample"] / (
            record["seconds_per_epoch"]["sample"] + record["seconds_per_epoch"]["update"]
        )
    return record


def epoch_record(arm, epochs: int) -> dict:
    """Seconds per epoch of every phase, the end-of-epoch ones included, and their sum."""
    phases = [p for p in (*PHASES, "train", *EPOCH_PHASES) if arm.times.get(p)]
    seconds = {p: sum(arm.times[p]) / epochs for p in phases}
    record = {"seconds_per_epoch": seconds, "total": sum(seconds.values())}
    if arm.times.get("energy"):
        record["energy_share_of_collect"] = sum(arm.times["energy"]) / sum(arm.times["collect"])
    return record


def _target(name: str, value: float, op: str, threshold: float, note: str) -> dict:
    ok = value <= threshold if op == "<=" else value >= threshold
    return {
        "name": name,
        "value": value,
        "op": op,
        "threshold": threshold,
        "status": "PASS" if ok else "MISS",
        "note": note,
    }


def loop_report(arms, sb3, bare, epochs: int) -> dict:
    """Whole epochs (cycles + test episodes + checkpoint) and the fast-loop targets."""
    rows = {arm.name: epoch_record(arm, epochs) for arm in (*arms, bare, sb3)}
    ebp, uniform, floor = rows["ebp"], rows["uniform"], rows["bare"]
    sb3_steps = arm_record(sb3, epochs)["env_steps_per_s"]
    ebp_steps = sum(arms[1].times["env_steps"]) / (ebp["total"] * epochs)
    bare_steps = sum(bare.times["env_steps"]) / (floor["total"] * epochs)
    sb3_end_to_end = sum(sb3.times["env_steps"]) / sum(sb3.times["total"])
    targets = [
        _target(
            "recipe_epoch_vs_bare_pytorch",
            ebp["total"] / floor["total"],
            "<=",
            1.0,
            "recipe = ebp arm; bare = bare_ddpg_her.py, same schedule, threads, test and "
            "checkpoint (the bare arm rewrites its filled buffer)",
        ),
        _target(
            "ebp_epoch_vs_uniform",
            ebp["total"] / uniform["total"],
            "<=",
            1.03,
            "whole epochs, test episodes and checkpoint included",
        ),
        _target(
            "energy_share_of_collect",
            ebp["energy_share_of_collect"],
            "<=",
            0.05,
            "TrajectoryEnergy on the collected episodes (batch mode)",
        ),
        _target(
            "checkpoint_share_of_epoch",
            ebp["seconds_per_epoch"]["checkpoint"] / ebp["total"],
            "<=",
            0.02,
            "buffer_checkpoint: only the new rows",
        ),
        _target(
            "recipe_end_to_end_env_steps_vs_sb3",
            ebp_steps / sb3_end_to_end,
            ">=",
            1.5,
            "env steps per second of whole epochs (SB3: collect + train, no test or checkpoint)",
        ),
    ]
    return {
        "epochs": rows,
        "bare_env_steps_per_s_end_to_end": bare_steps,
        "sb3_collect_env_steps_per_s": sb3_steps,
        "targets": targets,
    }


def build_report(args, sched, arms, sb3, load_before, wall_s) -> dict:
    results = {arm.name: arm_record(arm, sched["epochs"]) for arm in arms}
    base = results["uniform"]
    for rec in results.values():
        rec["ratio_to_uniform"] = {
            p: rec["seconds_per_epoch"][p] / base["seconds_per_epoch"][p]
            for p in (*PHASES, "total")
        }
        rec["ratio_to_uniform_median_cycle"] = (
            rec["median_cycle_s"]["total"] / base["median_cycle_s"]["total"]
        )
    peer = arm_record(sb3, sched["epochs"])
    for rec in results.values():
        rec["vs_sb3"] = {k: rec[k] / peer[k] for k in ("env_steps_per_s", "updates_per_s")}
    ebp = results["ebp"]
    targets = [
        _target(
            "ebp_epoch_time_vs_uniform",
            ebp["ratio_to_uniform"]["total"],
            "<=",
            1.05,
            "paper Table 2: EBP 0.97-1.02x HER",
        ),
        _target(
            "recipe_env_steps_per_s_vs_sb3",
            ebp["vs_sb3"]["env_steps_per_s"],
            ">=",
            1.5,
            "recipe = ebp arm (the recipe's default sampler)",
        ),
        _target(
            "recipe_updates_per_s_vs_sb3",
            ebp["vs_sb3"]["updates_per_s"],
            ">=",
            1.5,
            "recipe = ebp arm; updates/s include sampling on both sides",
        ),
    ]
    cfg = arms[0].cfg
    return {
        "meta": {
            **machine_info(),
            "device": "cpu",
            "load_avg_before": load_before,
            "load_avg_after": list(os.getloadavg()),
            "wall_s": wall_s,
            "quick": args.quick,
        },
        "schedule": {
            **sched,
            "env_id": cfg.env.id,
            "horizon": cfg.env.horizon,
            "seed": args.seed,
            "env_steps_per_cycle": cfg.episodes_per_cycle * cfg.env.horizon,
            "updates_per_cycle": arms[0].updates_per_cycle,
            "timed_cycles_per_arm": sched["epochs"] * sched["cycles"],
            "interleave": "cycle by cycle, round robin over uniform/ebp/per/sb3, first arm "
            "rotating each cycle; warmup cycles untimed",
            "not_timed": "test episodes, logging, checkpoints (recipe); SB3 learn() setup",
        },
        "arms": results,
        "sb3": {
            **peer,
            "config": "DDPG MultiInputPolicy net_arch=[256,256,256], HerReplayBuffer future "
            "n_sampled_goal=4, train_freq=(episodes_per_cycle, 'episode'), "
            "gradient_steps=batches, learning_starts=0, tau=1-polyak every step, "
            "NormalActionNoise(0.2*max_u), no obs normalisation",
            "timing": "timers wrapped around model.collect_rollouts (collect) and model.train "
            "(train = HER sampling + updates + polyak) on the instance; one "
            "learn(total_timesteps=env_steps_per_cycle, reset_num_timesteps=False) "
            "per cycle",
        },
        "targets": targets,
    }


def print_report(report: dict) -> None:
    sched = report["schedule"]
    print(
        f"\n{sched['env_id']}: {sched['epochs']} epoch(s) x {sched['cycles']} cycles, "
        f"{sched['env_steps_per_cycle']} env steps + {sched['updates_per_cycle']} updates "
        f"(batch {sched['batch_size']}) per cycle, buffer {sched['buffer_size']}, "
        f"cpu={report['meta']['cpu_model']}, threads={report['meta']['torch_threads']}, "
        f"load {report['meta']['load_avg_before'][0]:.2f} -> "
        f"{report['meta']['load_avg_after'][0]:.2f}"
    )
    print(
        f"{'arm':8} {'collect s':>9} {'sample s':>9} {'update s':>9} {'total s':>8} "
        f"{'x uniform':>9} {'(median)':>8} {'steps/s':>8} {'upd/s':>7}"
    )
    for name, rec in report["arms"].items():
        s = rec["seconds_per_epoch"]
        print(
            f"{name:8} {s['collect']:9.3f} {s['sample']:9.3f} {s['update']:9.3f} "
            f"{s['total']:8.3f} {rec['ratio_to_uniform']['total']:9.3f} "
            f"{rec['ratio_to_uniform_median_cycle']:8.3f} {rec['env_steps_per_s']:8.0f} "
            f"{rec['updates_per_s']:7.1f}"
        )
    p = report["sb3"]
    s = p["seconds_per_epoch"]
    print(
        f"{'sb3':8} {s['collect']:9.3f} {'(train)':>9} {s['train']:9.3f} {s['total']:8.3f} "
        f"{s['total'] / report['arms']['uniform']['seconds_per_epoch']['total']:9.3f} "
        f"{'':8} {p['env_steps_per_s']:8.0f} {p['updates_per_s']:7.1f}"
    )
    print(f"\n{'target':34} {'value':>7}  {'threshold':>10}  status")
    for t in report["targets"]:
        print(f"{t['name']:34} {t['value']:7.3f}  {t['op']} {t['threshold']:7.2f}  {t['status']}")
    loop = report.get("loop")
    if loop is None:
        return
    print("\nwhole epochs (s per epoch):")
    for name, rec in loop["epochs"].items():
        phases = " ".join(f"{p}={v:.2f}" for p, v in rec["seconds_per_epoch"].items())
        print(f"{name:8} total={rec['total']:7.2f}  {phases}")
    for t in loop["targets"]:
        print(f"{t['name']:34} {t['value']:7.3f}  {t['op']} {t['threshold']:7.2f}  {t['status']}")


def plot(report: dict, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    names = [*report["arms"], "sb3"]
    rows = [report["arms"][n]["seconds_per_epoch"] for n in report["arms"]]
    s = report["sb3"]["seconds_per_epoch"]
    rows.append({"collect": s["collect"], "sample": 0.0, "update": s["train"]})
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bottom = np.zeros(len(names))
    labels = {"collect": "collect", "sample": "rb.sample", "update": "update (SB3: train)"}
    for phase in PHASES:
        values = np.array([r[phase] for r in rows])
        ax.bar(names, values, bottom=bottom, label=labels[phase])
        bottom += values
    ax.set_ylabel("seconds per epoch")
    sched = report["schedule"]
    ax.set_title(f"{sched['env_id']}, {sched['cycles']} cycles/epoch, 1 thread", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="CI smoke size: FetchReach, 1 cycle, 2 updates of batch 32",
    )
    parser.add_argument("--env", help=f"recipe env preset ({FULL['env']})")
    for key in (
        "epochs",
        "cycles",
        "episodes_per_cycle",
        "batches",
        "batch_size",
        "buffer_size",
        "warmup",
        "eval_episodes",
    ):
        parser.add_argument(
            f"--{key.replace('_', '-')}",
            type=int,
            dest=key,
            help=f"default {FULL[key]} ({QUICK[key]} with --quick)",
        )
    parser.add_argument(
        "--threads",
        help="torch threads of every arm: auto (every core, the "
        "recipe's default) or N; default auto (1 with --quick)",
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for training_overhead.json and .png (default "
        "benchmarks/results; with --quick a temporary folder, so a smoke "
        "run never overwrites the committed results)",
    )
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    sched = dict(QUICK if args.quick else FULL)
    for key in sched:
        if getattr(args, key, None) is not None:
            sched[key] = getattr(args, key)
    if sched["threads"] != "auto":
        sched["threads"] = int(sched["threads"])
    args.out = output_dir(args.out, args.quick, "training_overhead")
    torch.set_num_threads(recipe.resolve_threads(sched["threads"]))
    load_before = list(os.getloadavg())
    start = time.perf_counter()
    arms = [RecipeArm(name, sched, args.seed) for name in ARMS]
    sb3 = SB3Arm(arms[0].cfg, args.seed)
    bare = BareArm(arms[0].cfg, args.seed, num_envs=1)
    everyone = [*arms, sb3, bare]
    try:
        for _ in range(sched["warmup"]):
            for arm in everyone:
                arm.cycle(timed=False)
        for i in range(sched["epochs"] * sched["cycles"]):
            k = i % len(everyone)
            for arm in everyone[k:] + everyone[:k]:
                arm.cycle()
            print(
                f"cycle {i + 1}/{sched['epochs'] * sched['cycles']}: "
                + " ".join(f"{a.name}={a.times['total'][-1]:.2f}s" for a in everyone),
                flush=True,
            )
            if (i + 1) % sched["cycles"] == 0:
                for arm in everyone[k:] + everyone[:k]:
                    arm.end_epoch(i // sched["cycles"])
    finally:
        for arm in everyone:
            arm.close()
    report = build_report(args, sched, arms, sb3, load_before, time.perf_counter() - start)
    report["loop"] = loop_report(arms, sb3, bare, sched["epochs"])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "training_overhead.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(report, args.out / "training_overhead.png")
    print_report(report)
    print(f"\nwrote {args.out / 'training_overhead.json'}")


if __name__ == "__main__":
    main()
