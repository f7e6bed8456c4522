"""Where the trajectory energy of a run's replay buffer comes from: position vs rotation.

    python recipes/energy_breakdown.py runs/hand_egg/ebp/seed1 [--out results/hand_egg]

Reads the buffer a recipe run checkpointed (``RUN_DIR/checkpoint.pt``, ``RUN_DIR/buffer``), and
recomputes ``E_traj`` of every complete trajectory with ``TrajectoryEnergy`` on the stored
achieved goals, three ways: as the run did (the preset of its ``config.yaml``), without the
quaternion term (``quat=None``), and without the clip (``clip_max=None``). It prints and writes
``energy_breakdown.json``: the mean ``E_traj`` of each, the share of transitions at the clip,
and the recomputed energy against the stored one (they must agree).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from torchrl_ebp import TrajectoryEnergy

KEYS = ("achieved_goal", ("next", "achieved_goal"), ("next", "done"), ("collector", "traj_ids"))


def complete_trajectories(run_dir: Path) -> TensorDict:
    """The stored frames of the complete trajectories of the run's latest checkpoint, ``[n]``,
    in time order (the chunks of ``buffer_checkpoint``, oldest first)."""
    path = run_dir / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} holds no checkpoint.pt of a recipe run.")
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    manifest = checkpoint["progress"].get("buffer")
    if manifest is None:
        raise ValueError(f"{path} has no buffer manifest: it was written before 2026-12-15.")
    chunks = [
        TensorDict(
            torch.load(run_dir / "buffer" / chunk["file"], weights_only=True),
            batch_size=[chunk["stop"] - chunk["first"]],
        ).select(*KEYS, ("next", "trajectory_energy"))
        for chunk in manifest["chunks"]
    ]
    frames = torch.cat(chunks)
    capacity = checkpoint["config"]["buffer_size"]
    ids = frames["collector", "traj_ids"].reshape(-1)
    keep = torch.isin(ids, ids[frames["next", "done"].reshape(-1)])  # ended
    if frames.shape[0] > capacity:  # the ring buffer wrapped: the oldest frames are gone
        keep[: frames.shape[0] - capacity] = False
        keep &= ids != ids[frames.shape[0] - capacity]  # that trajectory lost its head
    return frames[keep]


def energies(frames: TensorDict, **params) -> tuple[torch.Tensor, torch.Tensor]:
    """``([n] e_t, [S] E_traj)`` of ``frames`` with the energy ``params``."""
    out = TrajectoryEnergy(**params)(frames.select(*KEYS).clone())
    e = out["next", "transition_energy"].reshape(-1)
    done = out["next", "done"].reshape(-1)
    return e, out["next", "trajectory_energy"].reshape(-1)[done]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="folder for energy_breakdown.json")
    args = parser.parse_args()
    cfg = OmegaConf.load(args.run_dir / "config.yaml")
    preset = OmegaConf.to_container(cfg.env.energy)
    frames = complete_trajectories(args.run_dir)
    e, E = energies(frames, **preset)
    _, E_pos = energies(frames, **{**preset, "quat": None})
    _, E_free = energies(frames, **{**preset, "clip_max": None})
    stored = frames["next", "trajectory_energy"].reshape(-1)[frames["next", "done"].reshape(-1)]
    clip = preset.get("clip_max")
    result = {
        "run_dir": str(args.run_dir),
        "env_id": cfg.env.id,
        "energy_preset": preset,
        "trajectories": int(E.numel()),
        "transitions": int(e.numel()),
        "E_traj_mean": float(E.mean()),
        "E_traj_mean_position_only": float(E_pos.mean()),
        "E_traj_position_only_over_full": float(E_pos.sum() / E.sum()),
        "E_traj_mean_unclipped": float(E_free.mean()),
        "transitions_at_clip": None if clip is None else float((e >= clip).float().mean()),
        "transitions_with_energy": float((e > 0).float().mean()),
        "max_abs_diff_vs_stored": float((E - stored).abs().max()),
    }
    print(json.dumps(result, indent=2))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "energy_breakdown.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
