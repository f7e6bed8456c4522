"""Per-episode trajectory energies of random-action rollouts (Fetch and Shadow hand).

    python recipes/energy_demo.py [--episodes 5] [--seed 0]

A TorchRL collector drives ``GymEnv`` + ``TrajectoryEnergy`` with random actions;
at each episode's last step ``("next", "trajectory_energy")`` is E_traj (SPEC §1).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import gymnasium_robotics
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, DoubleToFloat, GymEnv, TransformedEnv

from torchrl_ebp import TrajectoryEnergy, energy_preset
from torchrl_ebp.rewards import gymnasium_env

ENV_IDS = ("FetchPickAndPlace-v4", "HandManipulateBlock-v1")


def episode_energies(env_id: str, episodes: int, seed: int) -> torch.Tensor:
    """``[episodes]`` trajectory energies of random-action episodes of ``env_id``."""
    base = GymEnv(env_id)
    env = TransformedEnv(
        base, Compose(DoubleToFloat(), TrajectoryEnergy(**energy_preset(env_id, base)))
    )
    env.set_seed(seed)
    T = gymnasium_env(base).spec.max_episode_steps
    collector = Collector(
        env, policy=None, frames_per_batch=T * episodes, total_frames=T * episodes
    )
    data = next(iter(collector))
    collector.shutdown()
    done = data["next", "done"].squeeze(-1)
    return data["next", "trajectory_energy"].squeeze(-1)[done]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    gym.register_envs(gymnasium_robotics)
    torch.manual_seed(args.seed)
    for env_id in ENV_IDS:
        energies = episode_energies(env_id, args.episodes, args.seed)
        preset = energy_preset(env_id)
        print(f"{env_id} (E_max {preset['clip_max']}, quaternion {preset['quat'] is not None}):")
        for i, energy in enumerate(energies.tolist()):
            print(f"  episode {i}: trajectory energy {energy:.4f}")


if __name__ == "__main__":
    main()
