"""DDPG + HER with Energy-Based Prioritization (Zhao & Tresp, CoRL 2018), uniform HER or PER;
TD3 or SAC in place of DDPG with ``algo=``.

    python recipes/ddpg_her_ebp.py env=fetch_push sampler=ebp seed=1
    python recipes/ddpg_her_ebp.py env=fetch_push algo=sac sampler=ebp seed=1
    python recipes/ddpg_her_ebp.py --help

A cycle writes ``episodes_per_cycle`` whole episodes per worker into the replay buffer and
updates the obs/goal normalisers from them, runs ``batches`` gradient updates per worker (or
``collector.utd_ratio`` per env step) on relabeled batches, then one polyak update of the
targets. An epoch is ``cycles`` cycles, then ``eval_episodes`` deterministic episodes per
worker (success = ``is_success`` at the last step), logging and a checkpoint; with
``collector.split_cycle=true`` these counts are the cycle's and the epoch's totals, split over
the workers. Workers are local
processes or Ray actors (``workers.py``); the learner and the buffer stay in this process. The
builders are in ``utils.py`` (env, buffer), ``learners.py`` (the algo: nets, loss, update
rule; ``agent.py``, ``losses.py``, ``agent_td3.py``, ``agent_sac.py``) and ``checkpoints.py``;
the hyperparameters in ``config/``.
"""

from __future__ import annotations

import sys
import time
from typing import NoReturn

import quiet  # noqa: F401, I001  (first: OpenMP's wait policy is read when torch loads)

# isort: split
import hydra
import torch
import tqdm

# isort: split
from utils import (  # first: the quiet start and the MuJoCo check, before torchrl
    anneal_updates,
    check_config,
    check_env,
    cycle_episodes,
    cycle_steps,
    evaluation_scores,
    make_energy,
    make_env,
    make_replay_buffer,
    make_reward_fn,
    per_beta,
    resolve_device,
    resolve_threads,
    seed_everything,
    updates_per_cycle,
)

# isort: split
from agent import update_normalizers
from checkpoints import (
    GracefulInterrupt,
    Progress,
    load_checkpoint,
    prepare_run_dir,
    save_checkpoint,
)
from evaluation import evaluate_fixed_set, fixed_eval_seeds, is_eval_epoch
from learners import make_learner
from omegaconf import DictConfig, OmegaConf
from ray_cluster import connect_ray, log_placement
from run_logs import make_logger, rewind_logs
from safe_output import protect_output
from tensor_policy import collection_policy
from workers import (
    WorkerFailure,
    check_collector_config,
    collect,
    make_collectors,
    number_episodes,
    shutdown,
)

from torchrl_ebp.analysis import energy_td_correlation


def epoch_metrics(cfg, progress, rb, learner, test, reward_fn) -> dict[str, float]:
    """The logged scalars of the epoch that ``progress`` is closing: test success (and the
    share of test episodes that start solved), the epoch's training means, the buffer's
    trajectory energies, speeds and counters; every ``analysis.energy_td_every`` epochs the
    energy-TD correlation of the paper's Fig. 5."""
    test_success, at_reset = evaluation_scores(test, reward_fn)
    means = progress.means()
    energy = rb.sampler.trajectory_energies(rb.storage)  # E_traj of the buffer
    metrics = {
        "test/success": test_success,
        "test/success_at_reset": at_reset,  # episodes that start solved
        "train/success": means.pop("train_success"),
        "time/env_steps_per_s": cycle_steps(cfg) / means.pop("collect_time"),
        "time/updates_per_s": updates_per_cycle(cfg) / means.pop("update_time"),
        **{f"train/{key}": value for key, value in means.items()},  # the update's metrics
        "buffer/energy_mean": energy.mean().item(),
        "buffer/energy_max": energy.max().item(),
        "buffer/zero_energy_fraction": (energy == 0).float().mean().item(),
        "buffer/transitions": len(rb),
        "progress/epoch": progress.epoch + 1,
        "progress/env_steps": progress.env_steps,
        "progress/updates": progress.updates,
    }
    if cfg.sampler.name == "per":
        metrics["train/per_beta"] = rb.sampler.beta
    every = cfg.analysis.energy_td_every
    if every and (progress.epoch + 1) % every == 0:  # the paper's Fig. 5, on request
        draw = torch.Generator().manual_seed(cfg.seed + progress.epoch)  # own RNG
        metrics["analysis/energy_td_r"] = energy_td_correlation(
            rb, learner.abs_td_error, max_trajectories=cfg.analysis.trajectories, generator=draw
        )["pearson_r"]
    return metrics


def train_cycle(
    cfg, collector, train_batches, rb, add_energy, normalizers, learner, progress, device
):
    """One cycle: collect whole episodes from every worker, store them, update the normalisers;
    then ``updates_per_cycle`` gradient updates on relabeled batches and one polyak update of
    the targets."""
    # 1. collect whole episodes from every worker, number them, add their energy, store them,
    #    update the normalisers
    t0 = time.perf_counter()
    episodes = collect(  # [episodes of all workers * T]
        collector,
        train_batches,
        seed=cfg.seed + progress.env_steps,
        episodes=cycle_episodes(cfg),
        role="training",
        env_id=cfg.env.id,
    )
    episodes = add_energy(number_episodes(episodes, progress.episodes))
    rb.extend(episodes)
    update_normalizers(normalizers, episodes, cfg)
    progress.add_episodes(episodes)
    t1 = time.perf_counter()

    # 2. gradient updates on relabeled batches (the algo's rule: learners.py)
    per = cfg.sampler.name == "per"  # read once: cfg.sampler.name costs ~20 us (OmegaConf)
    for _ in range(updates_per_cycle(cfg)):
        if per:
            rb.sampler.beta = per_beta(cfg, progress.updates, progress.anneal_updates)
        batch = rb.sample()  # [batch_size], relabeled, on the buffer's device (CPU)
        metrics, abs_td_error = learner.update(batch.to(device), progress.updates)
        if per:  # new priorities |delta|
            rb.update_priority(batch["index"], abs_td_error.cpu())
        progress.updates += 1
        progress.add(**metrics)

    # 3. one polyak update of the targets
    learner.target_updater.step()
    t2 = time.perf_counter()
    progress.add(collect_time=t1 - t0, update_time=t2 - t1)
    progress.cycle += 1


def evaluate(cfg, evaluator, test_batches, rb, learner, reward_fn, progress) -> dict[str, float]:
    """The deterministic test episodes that close the epoch, and the epoch's logged scalars
    (``main`` adds the common evaluation set's, :func:`evaluate_common_set`)."""
    test = collect(  # [test episodes of all workers * T]
        evaluator,
        test_batches,
        # one seed an epoch: the workers' envs take the chain set_seed starts from it
        seed=cfg.seed + 10**9 + progress.epoch,
        episodes=cycle_episodes(cfg, "eval_episodes"),
        role="test",
        env_id=cfg.env.id,
    )
    return epoch_metrics(cfg, progress, rb, learner, test, reward_fn)


def evaluate_common_set(cfg, env, actor, reward_fn, progress, device) -> dict[str, float]:
    """Every ``eval.every`` epochs, the common evaluation set (``eval.fixed_seeds`` seeded
    resets, the same for every run) with the learner's actor on an env of this process."""
    if not (cfg.eval.fixed_seeds and is_eval_epoch(progress.epoch + 1, cfg.eval.every)):
        return {}
    seeds = fixed_eval_seeds(cfg.eval.fixed_seeds)
    policy = collection_policy(cfg, actor)  # the same actions either way, the tensor path faster
    success, at_reset = evaluate_fixed_set(env, policy, seeds, cfg.env.horizon, reward_fn, device)
    return {"eval/success": success, "eval/success_at_reset": at_reset}


def show_epoch(pbar, progress, metrics) -> None:
    """The epoch's line under the progress bar, and the bar's postfix."""
    summary = dict(
        epoch=progress.epoch,
        steps=progress.env_steps,
        success=f"{metrics['test/success']:.3f}",
        sps=f"{metrics['time/env_steps_per_s']:.0f}",
        ups=f"{metrics['time/updates_per_s']:.0f}",
    )
    pbar.set_postfix(summary)
    pbar.write(" ".join(f"{key}={value}" for key, value in summary.items()))


def stop_with_checkpoint(run_dir, cfg, progress, learner, rb, logger, failure) -> NoReturn:
    """After Ctrl-C (exit 130) or a worker failure (exit 1): save the checkpoint the run
    resumes from, at the last finished cycle (a worker failure before the first cycle exits
    without one: nothing was stored)."""
    if failure is not None and progress.env_steps == 0:  # nothing stored yet: nothing to save
        sys.exit(f"{failure}.\nNo cycle had finished, so there is no checkpoint: start again.")
    save_checkpoint(run_dir, cfg, progress, learner.loss_module, learner.optimizer, rb, logger)
    print(
        ("" if failure is None else f"{failure}.\n")
        + f"checkpoint saved at epoch {progress.epoch}, cycle {progress.cycle}: continue "
        f"with resume={run_dir}",
        file=sys.stdout if failure is None else sys.stderr,
    )
    sys.exit(1 if failure is not None else 130)  # 130: the shell's code for Ctrl-C


@hydra.main(version_base="1.3", config_path="config", config_name="config")
def main(cfg: DictConfig) -> None:
    protect_output()  # a closed pipe (| tee stopped by the same Ctrl-C) must not stop the run
    # ---- run directory, device, seeds: every input error is raised here, before any work
    check_collector_config(cfg)
    check_config(cfg)
    run_dir, checkpoint = prepare_run_dir(cfg)
    device = resolve_device(cfg.device)
    resolve_device(cfg.buffer_device, "buffer_device")  # checked before any work
    logger = make_logger(cfg, run_dir, None if checkpoint is None else checkpoint["logger"])
    if checkpoint is not None:  # a kill after an epoch's log, before its checkpoint: take it back
        rewind_logs(logger, cfg.logger.backend, run_dir, checkpoint["progress"]["env_steps"])
    torch.set_num_threads(resolve_threads(cfg.threads))
    seed_everything(cfg.seed)

    # ---- env (checked against its preset), networks, loss, optimisers (the algo's learner), buffer
    reward_fn = make_reward_fn(cfg.env)
    env = make_env(cfg.env)
    check_env(env, cfg.env, reward_fn)
    actor, exploration_policy, normalizers, learner = make_learner(cfg, env, device)
    # env stays open: the common evaluation set runs on it (evaluate_common_set)
    rb = make_replay_buffer(cfg, reward_fn)
    add_energy = make_energy(cfg.env)  # E_traj of collected episodes (TrajectoryEnergy, batch)

    # ---- collectors: training episodes with exploration, deterministic test episodes
    interrupt = GracefulInterrupt()
    if cfg.collector.backend == "ray":
        connect_ray(cfg)
    with interrupt.ignored():  # workers ignore Ctrl-C; the loop stops them cleanly
        collector, evaluator = make_collectors(cfg, exploration_policy, actor, device)
    train_batches, test_batches = iter(collector), iter(evaluator)

    # ---- resume: learner, buffer, counters and RNG states (last, so nothing draws after them)
    progress = Progress(anneal_updates=anneal_updates(cfg))
    if checkpoint is not None:
        progress = load_checkpoint(run_dir, checkpoint, learner.loss_module, learner.optimizer, rb)
    OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)  # this run's (resumed: epochs)
    interrupt.install()

    start = time.perf_counter() - progress.elapsed
    pbar = tqdm.tqdm(
        total=cfg.epochs * cfg.cycles,
        initial=progress.epoch * cfg.cycles + progress.cycle,
        unit="cycle",
        dynamic_ncols=True,
    )
    failure = None
    try:
        while progress.epoch < cfg.epochs and not interrupt.requested:
            while progress.cycle < cfg.cycles and not interrupt.requested:
                train_cycle(
                    cfg,
                    collector,
                    train_batches,
                    rb,
                    add_energy,
                    normalizers,
                    learner,
                    progress,
                    device,
                )
                pbar.update(1)
            if progress.cycle < cfg.cycles:  # interrupted mid-epoch
                break

            # ---- end of epoch: test episodes, log, checkpoint
            metrics = evaluate(cfg, evaluator, test_batches, rb, learner, reward_fn, progress)
            metrics |= evaluate_common_set(cfg, env, actor, reward_fn, progress, device)
            metrics["time/wall"] = time.perf_counter() - start
            logger.log_metrics(metrics, step=progress.env_steps)
            log_placement(run_dir, progress.epoch + 1, collector, evaluator)  # Ray only
            progress.epoch, progress.cycle, progress.epoch_sums = progress.epoch + 1, 0, {}
            show_epoch(pbar, progress, metrics)
            progress.elapsed = time.perf_counter() - start
            save_checkpoint(
                run_dir, cfg, progress, learner.loss_module, learner.optimizer, rb, logger
            )
    except WorkerFailure as err:  # nothing of the failed cycle was stored: stop at the last one
        failure = err
    finally:
        try:
            pbar.close()
        finally:  # the workers always stop: a process left waiting for them never exits
            shutdown(collector, evaluator)
            env.close()
    if interrupt.requested or failure is not None:
        progress.elapsed = time.perf_counter() - start
        stop_with_checkpoint(run_dir, cfg, progress, learner, rb, logger, failure)


if __name__ == "__main__":
    main()
