"""Milliseconds per env step of the recipe's collection on each env path, in one process.

Usage::

    python benchmarks/env_paths.py                    # FetchPush, 24 rounds of 4 cycles each
    python benchmarks/env_paths.py --quick --out /tmp/e   # CI smoke size

Every path is a TorchRL ``Collector`` of one cycle (2 whole episodes) with the recipe's DDPG
exploration policy on the tensor path (``collector.tensor_policy=true``), seeded and reset as
``workers.collect`` does; the paths take turns, a round of ``--cycles`` cycles each, and the
median round is reported, and the median and quartiles of each path's ratio to
``double_to_float`` within a round:

- ``double_to_float``: ``TransformedEnv(GymEnv(id), DoubleToFloat())``, the recipe's env
  before ``float32_observations``;
- ``float32``: ``make_goal_env(id, stream_energy=False)``, the recipe's env now;
- ``serial_2``: ``SerialEnv(2, make_goal_env)`` of today's float32 env (``batch_episodes=true``
  was a ``SerialEnv`` of the ``DoubleToFloat`` env before);
- ``vector_2``: ``make_goal_env(id, num_envs=2)``, ``collector.batch_episodes=true`` now.

Speed is reported, never asserted. Details: ``docs/benchmarks.md`` (Campaign mode).
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import learners  # noqa: E402  (recipes/learners.py)
import torch  # noqa: E402
import utils as recipe  # noqa: E402  (recipes/utils.py: imports MuJoCo before torchrl)
from machine import machine_info, output_dir  # noqa: E402
from tensor_policy import collection_policy  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import DoubleToFloat, GymEnv, SerialEnv, TransformedEnv  # noqa: E402
from torchrl.envs.libs.gym import default_info_dict_reader  # noqa: E402
from torchrl.envs.utils import ExplorationType  # noqa: E402

from torchrl_ebp import make_goal_env  # noqa: E402

PATHS = ("double_to_float", "float32", "serial_2", "vector_2")


def double_to_float_env(env_id: str):
    env = GymEnv(env_id)
    env.set_info_dict_reader(default_info_dict_reader(["is_success"]))
    return TransformedEnv(env, DoubleToFloat())


def env_makers(env_id: str) -> dict:
    one = functools.partial(make_goal_env, env_id, stream_energy=False)
    return {
        "double_to_float": functools.partial(double_to_float_env, env_id),
        "float32": one,
        "serial_2": functools.partial(SerialEnv, 2, one),
        "vector_2": functools.partial(make_goal_env, env_id, stream_energy=False, num_envs=2),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="fetch_push", help="recipe env preset")
    parser.add_argument("--rounds", type=int, default=24)
    parser.add_argument("--cycles", type=int, default=4, help="cycles per path per round")
    parser.add_argument("--quick", action="store_true", help="FetchReach, 2 rounds of 1 cycle")
    parser.add_argument("--out", type=Path, help="folder for the JSON (default benchmarks/results)")
    args = parser.parse_args(argv)
    if args.quick:
        args.env, args.rounds, args.cycles = "fetch_reach", 2, 1
    torch.set_num_threads(1)
    cfg = recipe.compose_config(f"env={args.env}", "device=cpu", "threads=1")
    recipe.seed_everything(cfg.seed)
    env = recipe.make_env(cfg.env)
    _, exploration, _, _ = learners.make_learner(cfg, env, torch.device("cpu"))
    env.close()
    policy = collection_policy(cfg, exploration)
    steps = 2 * cfg.env.horizon
    collectors = {
        name: Collector(
            make,
            policy,
            frames_per_batch=steps,
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
            env_device="cpu",
            storing_device="cpu",
            auto_register_policy_transforms=False,
        )
        for name, make in env_makers(cfg.env.id).items()
    }
    batches = {name: iter(collector) for name, collector in collectors.items()}
    rounds = {name: [] for name in PATHS}

    def cycle(name: str, seed: int) -> None:
        collectors[name].set_seed(seed)
        collectors[name].reset()
        next(batches[name])

    for name in PATHS:
        cycle(name, 0)  # warm-up
    for r in range(args.rounds):
        for name in PATHS[r % len(PATHS) :] + PATHS[: r % len(PATHS)]:
            t0 = time.perf_counter()
            for c in range(args.cycles):
                cycle(name, 1 + r * args.cycles + c)
            rounds[name].append((time.perf_counter() - t0) / (args.cycles * steps) * 1e3)
    for collector in collectors.values():
        collector.shutdown()
    medians = {name: statistics.median(values) for name, values in rounds.items()}
    reference = rounds["double_to_float"]  # each round times every path back to back
    paired = {
        name: sorted(v / ref for v, ref in zip(rounds[name], reference, strict=True))
        for name in PATHS
    }
    report = dict(
        machine=machine_info(),
        env=cfg.env.id,
        steps_per_cycle=steps,
        cycles_per_round=args.cycles,
        ms_per_env_step=medians,
        rounds=rounds,
        ratios={name: medians[name] / medians["double_to_float"] for name in PATHS},
        round_ratios={  # the ratio within each round: its median and quartiles
            name: dict(
                median=statistics.median(values),
                q1=values[len(values) // 4],
                q3=values[(3 * len(values)) // 4],
            )
            for name, values in paired.items()
        },
    )
    out = output_dir(args.out, args.quick, "env_paths")
    out.mkdir(parents=True, exist_ok=True)
    (out / f"env_paths_{args.env}.json").write_text(json.dumps(report, indent=2) + "\n")
    for name in PATHS:
        q = report["round_ratios"][name]
        print(
            f"{name:>16}: {medians[name]:.3f} ms/env step, {report['ratios'][name]:.3f}x "
            f"(within rounds: median {q['median']:.3f}, quartiles {q['q1']:.3f}-{q['q3']:.3f})"
        )
    print(f"\nwrote {out / f'env_paths_{args.env}.json'}")


if __name__ == "__main__":
    main()
