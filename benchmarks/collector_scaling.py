"""Env steps/s of the recipe's collection with 1 and 2 workers: local processes, one
``ParallelEnv``, Ray actors on a local instance and on a 2-node cluster.

Usage::

    .venv/bin/python benchmarks/collector_scaling.py                 # FetchPush, 20 timed cycles
    .venv/bin/python benchmarks/collector_scaling.py --quick --out /tmp/bench   # CI smoke size

Setups: ``local_1`` (``Collector``), ``local_2`` (``MultiSyncCollector``), ``parallel_env_2``
(``Collector`` over ``ParallelEnv(2)``), ``local_1_batched`` and ``local_2_batched`` (each
worker's episodes stepping together in one vector env: ``collector.batch_episodes=true``),
``ray_1`` and ``ray_2`` (``RayCollector`` on a local instance, when Ray is installed); every
setup but the ``_batched`` ones steps one env per worker, episode after episode. Then,
in a second phase (a driver joins one Ray cluster at a time), ``ray_2nodes_2``: 2 workers
spread over the 2 worker nodes of a ``ray.cluster_utils`` cluster on 127.0.0.1, timed beside a
second ``local_1`` as that phase's reference. A cycle is the recipe's ``workers.collect``,
interleaved round robin over a phase's setups; env steps/s = env steps of a cycle / its median
time; within it, the weight update (``update_policy_weights_``) and, on Ray, the check of
every batch's weights are timed apart. Speed is reported, never asserted.

Details: docs/benchmarks.md (Collection with 1 and 2 workers).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import agent as recipe_agent  # noqa: E402  (recipes/agent.py)
import ray_cluster  # noqa: E402  (recipes/ray_cluster.py)
import torch  # noqa: E402
import utils as recipe  # noqa: E402  (recipes/utils.py: imports MuJoCo before torchrl)
import workers  # noqa: E402  (recipes/workers.py)
from machine import machine_info, output_dir  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import ParallelEnv  # noqa: E402
from torchrl.envs.utils import ExplorationType  # noqa: E402

FULL = dict(env="fetch_push", cycles=20, episodes_per_cycle=2)
QUICK = dict(env="fetch_reach", cycles=2, episodes_per_cycle=2)
BATCHED = "collector.batch_episodes=true"  # a worker's episodes step together in a vector env
ONE_ENV = "collector.batch_episodes=false"  # one env each, episode after episode (the other setups)


def config(
    env: str, episodes: int, workers_: int, backend: str = "local", cpus: float = 1, *extra: str
):
    one_env = [] if BATCHED in extra else [ONE_ENV]
    overrides = [
        *one_env,
        *extra,
        f"ray.cpus_per_worker={cpus}",
        f"env={env}",
        f"episodes_per_cycle={episodes}",
        f"collector.num_workers={workers_}",
        f"collector.backend={backend}",
        "device=cpu",
        "threads=1",
    ]
    return recipe.compose_config(*overrides)


def parallel_env_collector(cfg, policy):
    """``Collector(ParallelEnv(N))`` with the recipe's collector settings."""
    n = cfg.collector.num_workers
    return Collector(
        ParallelEnv(n, recipe.env_maker(cfg.env)),
        policy,
        frames_per_batch=recipe.cycle_steps(cfg),
        total_frames=-1,
        exploration_type=ExplorationType.RANDOM,
        env_device="cpu",
        policy_device="cpu",
        storing_device="cpu",
        auto_register_policy_transforms=False,
    )


class Setup:
    def __init__(self, name: str, cfg, build):
        self.name, self.cfg = name, cfg
        env = recipe.make_env(cfg.env)
        _, _, policy, _ = recipe_agent.make_agent(cfg, env, torch.device("cpu"))
        env.close()
        self.collector = build(cfg, policy)
        self.batches = iter(self.collector)
        self.episodes = recipe.cycle_episodes(cfg)
        self.times: list[float] = []
        self.calls: dict[str, list[float]] = {}  # seconds of each call, by method
        self.per_cycle: dict[str, list[float]] = {}  # their sum in each timed cycle
        self.cycles = 0
        for method in ("update_policy_weights_", "check_weights"):  # the second: Ray only
            if hasattr(self.collector, method):
                self.calls[method], self.per_cycle[method] = [], []
                setattr(self.collector, method, self.timed(method))

    def timed(self, name: str):
        method, calls = getattr(self.collector, name), self.calls[name]

        def call(*args, **kwargs):
            t0 = time.perf_counter()
            out = method(*args, **kwargs)
            calls.append(time.perf_counter() - t0)
            return out

        return call

    def cycle(self, timed: bool) -> None:
        before = {name: len(calls) for name, calls in self.calls.items()}
        t0 = time.perf_counter()
        batch = workers.collect(
            self.collector,
            self.batches,
            seed=self.cycles,
            episodes=self.episodes,
            role="training",
            env_id=self.cfg.env.id,
        )
        seconds = time.perf_counter() - t0
        self.cycles += 1
        if timed:
            self.times.append(seconds)
            for name, calls in self.calls.items():
                self.per_cycle[name].append(sum(calls[before[name] :]))
        self.steps = batch.numel()

    def record(self) -> dict:
        median = statistics.median(self.times)
        return {
            "workers": self.cfg.collector.num_workers,
            "env_steps_per_cycle": self.steps,
            "median_cycle_s": median,
            "cycle_s": self.times,
            "env_steps_per_s": self.steps / median,
            "median_weight_update_s": statistics.median(self.per_cycle["update_policy_weights_"]),
            "median_weight_check_s": (
                statistics.median(self.per_cycle["check_weights"])
                if "check_weights" in self.per_cycle
                else None
            ),
        }


def recipe_collector(cfg, policy):
    """The recipe's own training collector (``workers.make_collector``)."""
    cpu = torch.device("cpu")
    return workers.make_collector(
        cfg, policy, episodes=cfg.episodes_per_cycle, deterministic=False, device=cpu
    )


def time_phase(plan: list, cycles: int, reference: str) -> dict:
    """Builds the setups of ``plan``, times ``cycles`` interleaved cycles of each, and returns
    their records with env steps/s as a ratio to the ``reference`` setup's."""
    setups = [Setup(name, cfg, build) for name, cfg, build in plan]
    try:
        for setup in setups:
            setup.cycle(timed=False)
        for k in range(cycles):
            for setup in setups[k % len(setups) :] + setups[: k % len(setups)]:
                setup.cycle(timed=True)
    finally:
        workers.shutdown(*(setup.collector for setup in setups))
    results = {setup.name: setup.record() for setup in setups}
    base = results[reference]["env_steps_per_s"]
    for record in results.values():
        record["ratio_to_reference"] = record["env_steps_per_s"] / base
        record["reference"] = reference
    if any(setup.name == "ray_2nodes_2" for setup in setups):
        nodes = {w["node_id"] for w in setups[-1].collector.workers}
        results["ray_2nodes_2"]["worker_nodes"] = len(nodes)
    return results


def make_plan(env: str, episodes: int, no_ray: bool) -> tuple[list, dict]:
    """The phase-1 setups ``(name, cfg, builder)``, and the Ray setups skipped and why (Ray not
    installed, or ``--no-ray``); connects the local Ray instance when the Ray setups run."""
    plan = [
        ("local_1", config(env, episodes, 1), recipe_collector),
        ("local_2", config(env, episodes, 2), recipe_collector),
        ("parallel_env_2", config(env, episodes, 2), parallel_env_collector),
        ("local_1_batched", config(env, episodes, 1, "local", 1, BATCHED), recipe_collector),
        ("local_2_batched", config(env, episodes, 2, "local", 1, BATCHED), recipe_collector),
    ]
    ray_setups = ("ray_1", "ray_2", "ray_2nodes_2")
    if no_ray:
        return plan, dict.fromkeys(ray_setups, "--no-ray")
    try:
        import ray  # noqa: F401
    except ModuleNotFoundError:
        return plan, dict.fromkeys(ray_setups, "ray is not installed")
    ray_cluster.connect_ray(config(env, episodes, 2, "ray"))  # a local instance with 2 CPUs
    plan += [  # both Ray setups share it (Ray CPUs only schedule actors)
        ("ray_1", config(env, episodes, 1, "ray", cpus=0.5), recipe_collector),
        ("ray_2", config(env, episodes, 2, "ray", cpus=0.5), recipe_collector),
    ]
    return plan, {}


def two_node_phase(env: str, episodes: int, cycles: int) -> dict:
    """Phase 2: the driver leaves the local instance and joins a 2-node loopback cluster."""
    with ray_cluster.loopback_cluster(cpus_per_node=1) as cluster:
        address = f"ray.address={cluster.address}"
        on_nodes = config(env, episodes, 2, "ray", 1, address, "ray.spread=true")
        ray_cluster.connect_ray(on_nodes)
        phase = [
            ("local_1_phase2", config(env, episodes, 1), recipe_collector),
            ("ray_2nodes_2", on_nodes, recipe_collector),
        ]
        return time_phase(phase, cycles, "local_1_phase2")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny CI size")
    parser.add_argument("--cycles", type=int, help="timed cycles per setup")
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray setups")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="default: benchmarks/results; with --quick a temporary folder",
    )
    args = parser.parse_args()
    args.out = output_dir(args.out, args.quick, "collector_scaling")
    sched = dict(QUICK if args.quick else FULL)
    if args.cycles:
        sched["cycles"] = args.cycles
    torch.set_num_threads(1)
    env, episodes = sched["env"], sched["episodes_per_cycle"]
    plan, skipped = make_plan(env, episodes, args.no_ray)

    load_before, start = list(os.getloadavg()), time.perf_counter()
    results = time_phase(plan, sched["cycles"], "local_1")
    if not skipped:
        results.update(two_node_phase(env, episodes, sched["cycles"]))
    results.update({name: {"skipped": why} for name, why in skipped.items()})
    report = {
        "meta": {
            **machine_info(),
            "device": "cpu",
            "load_avg_before": load_before,
            "load_avg_after": list(os.getloadavg()),
            "wall_s": time.perf_counter() - start,
            "quick": args.quick,
        },
        "schedule": {
            **sched,
            "env_id": plan[0][1].env.id,
            "horizon": plan[0][1].env.horizon,
            "cycle": "workers.collect: weights to the workers, seeded reset, "
            "episodes_per_cycle whole episodes per worker",
            "interleave": "round robin over a phase's setups, first rotating each cycle; one "
            "untimed warm-up cycle each",
        },
        "results": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "collector_scaling.json").write_text(json.dumps(report, indent=2) + "\n")
    print_report(report)
    print(f"wrote {args.out / 'collector_scaling.json'}")


def print_report(report: dict) -> None:
    sched, meta = report["schedule"], report["meta"]
    print(
        f"\n{sched['env_id']}: {sched['cycles']} timed cycles of "
        f"{sched['episodes_per_cycle']} episode(s) per worker, cpu={meta['cpu_model']}, load "
        f"{meta['load_avg_before'][0]:.2f} -> {meta['load_avg_after'][0]:.2f}"
    )
    print(
        f"{'setup':16} {'workers':>7} {'median cycle s':>14} {'env steps/s':>11} {'vs 1':>6} "
        f"{'weight update s':>15} {'weight check s':>14}"
    )
    for name, record in report["results"].items():
        if "skipped" in record:
            print(f"{name:16} skipped: {record['skipped']}")
            continue
        print(
            f"{name:16} {record['workers']:>7} {record['median_cycle_s']:>14.3f} "
            f"{record['env_steps_per_s']:>11.0f} {record['ratio_to_reference']:>6.2f} "
            f"{record['median_weight_update_s']:>15.4f} "
            f"{record['median_weight_check_s'] or 0:>14.4f}"
        )


if __name__ == "__main__":
    main()
