"""Cost of the energy computation: the batched core and the env transform's share of a step.

    python benchmarks/energy_speed.py [--repeats 7] [--steps 2000] [--out benchmarks/results]

- core: ``transition_energy`` on 1e6 Fetch transitions (20,000 x 51 x 3), float32; and on
  Hand-shaped goals (quaternion, 10,000 x 101 x 7). Target: <= 0.2 s on 2 CPU cores.
- env: FetchPickAndPlace-v4 ``GymEnv + DoubleToFloat`` with and without ``TrajectoryEnergy``,
  stepped as a collector steps it, same seeds and actions, interleaved. Target: the transform
  adds <= 5% per step.

Medians of ``--repeats`` runs; writes ``energy_speed.json`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import gymnasium as gym
import gymnasium_robotics
import torch
from machine import machine_info
from torchrl.envs import Compose, DoubleToFloat, GymEnv, TransformedEnv

from torchrl_ebp import TrajectoryEnergy, energy_preset, transition_energy


def median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def core_seconds(repeats: int) -> dict:
    torch.manual_seed(0)
    fetch = torch.rand(20_000, 51, 3)
    hand = torch.cat([torch.rand(10_000, 101, 3), torch.randn(10_000, 101, 4)], -1)
    fetch_kw, hand_kw = energy_preset("FetchPush-v4"), energy_preset("HandManipulateBlock-v1")
    return {
        "fetch_20000x51x3_s": median_seconds(lambda: transition_energy(fetch, **fetch_kw), repeats),
        "hand_10000x101x7_s": median_seconds(lambda: transition_energy(hand, **hand_kw), repeats),
    }


def env_step_seconds(repeats: int, steps: int) -> dict:
    """Per-step time of ``step_and_maybe_reset`` (what a collector calls), with and without energy.

    Both envs replay the same seeds and actions (MuJoCo's step cost depends on the contacts);
    each repeat times them back to back and the paired ratios' median is the overhead.
    """
    env_id = "FetchPickAndPlace-v4"

    def make(with_energy: bool):
        base = GymEnv(env_id)
        transforms = [DoubleToFloat()]
        if with_energy:
            transforms.append(TrajectoryEnergy(**energy_preset(env_id, base)))
        return TransformedEnv(base, Compose(*transforms))

    def time_steps(env, seed: int) -> float:
        env.set_seed(seed)
        actions = torch.rand(steps, 4, generator=torch.Generator().manual_seed(seed)) * 2 - 1
        td = env.reset()
        start = time.perf_counter()
        for action in actions:
            td["action"] = action
            _, td = env.step_and_maybe_reset(td)
        return (time.perf_counter() - start) / steps

    envs = {"plain": make(False), "energy": make(True)}
    times = {name: [] for name in envs}
    for repeat in range(repeats):
        for name, env in envs.items():
            times[name].append(time_steps(env, repeat))
    ratios = [e / p for p, e in zip(times["plain"], times["energy"], strict=True)]
    return {
        "plain_step_s": statistics.median(times["plain"]),
        "energy_step_s": statistics.median(times["energy"]),
        "overhead": statistics.median(ratios) - 1,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    gym.register_envs(gymnasium_robotics)
    core, env = core_seconds(args.repeats), env_step_seconds(args.repeats, args.steps)
    result = {
        "meta": machine_info(),
        "core": core,
        "env": env,
        "targets": {
            "core_fetch_le_0.2s": core["fetch_20000x51x3_s"] <= 0.2,
            "env_overhead_le_5pct": env["overhead"] <= 0.05,
        },
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "energy_speed.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
