"""The package builds as a wheel that works on its own, without the repository's recipes."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

EXAMPLE = """
import torch, torchrl_ebp
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from tensordict import TensorDict
from torchrl_ebp import EnergyPrioritizedSampler, her
assert torchrl_ebp.__file__.startswith({target!r}), torchrl_ebp.__file__
n = 20
t = torch.arange(n) % 10
frames = TensorDict({{
    "achieved_goal": torch.rand(n, 3), "desired_goal": torch.rand(n, 3),
    ("collector", "traj_ids"): torch.arange(n) // 10,
    ("next", "achieved_goal"): torch.rand(n, 3), ("next", "desired_goal"): torch.rand(n, 3),
    ("next", "done"): (t == 9).unsqueeze(-1), ("next", "reward"): -torch.ones(n, 1),
    ("next", "trajectory_energy"): torch.ones(n, 1)}}, [n])
rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100),
                            sampler=EnergyPrioritizedSampler(her.fetch_reward), batch_size=8)
rb.extend(frames)
batch = rb.sample()
print(int(batch["her_relabeled"].shape == (8,)), batch["next", "reward"].shape)
"""


def test_the_wheel_installs_and_samples_without_the_recipes(tmp_path):
    wheels, target, source = tmp_path / "dist", tmp_path / "site", tmp_path / "source"
    source.mkdir()  # a copy: setuptools writes build/ and *.egg-info/ beside what it builds
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(ROOT / "torchrl_ebp", source / "torchrl_ebp", ignore=ignore)
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(source),
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(wheels),
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = wheels.glob("torchrl_ebp-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "torchrl_ebp/sampler.py" in names and not any(n.startswith("recipes/") for n in names)
    install = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--target",
            str(target),
            str(wheel),
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert install.returncode == 0, install.stderr[-3000:]
    run = subprocess.run(  # from outside the repository, the wheel's copy first on the path
        [sys.executable, "-c", EXAMPLE.format(target=str(target))],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": str(target)},
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.strip().splitlines()[-1] == "1 torch.Size([8, 1])"
