"""What a benchmark result was measured on: date, versions, CPU, threads, load, commit, command."""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

PACKAGES = (
    "torch",
    "torchrl",
    "tensordict",
    "numpy",
    "stable-baselines3",
    "gymnasium",
    "gymnasium-robotics",
    "mujoco",
    "hydra-core",
)


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cpu_id() -> dict:
    """``/proc/cpuinfo``'s family and model (AMD's family 23 model 1 is Zen 1, family 25 model
    1 Zen 3) and which of the vector units that matter here the CPU has."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("cpu family", "model", "flags"):
                    fields.setdefault(key.strip(), value.strip())
    except OSError:
        return {}
    flags = set(fields.get("flags", "").split())
    return {
        "cpu_family_model": f"family {fields.get('cpu family')} model {fields.get('model')}",
        "cpu_vector_units": [u for u in ("avx2", "avx512f", "amx_tile") if u in flags],
    }


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            check=False,
        )
    except OSError:
        return None
    return out.stdout.strip() or None


def machine_info() -> dict:
    """The fields every ``benchmarks/results/*.json`` ``meta`` starts with."""
    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "versions": {package: _version(package) for package in PACKAGES},
        "git_commit": _git_commit(),
        "cpu_model": _cpu_model(),
        **_cpu_id(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_avg": list(os.getloadavg()),
        "command": " ".join(["python", *sys.argv]),
    }


RESULTS_DIR = Path(__file__).resolve().parent / "results"  # the committed results


def output_dir(out: Path | None, quick: bool, name: str) -> Path:
    """Where a benchmark writes: ``out``, else a new temporary folder for ``--quick`` runs and
    ``benchmarks/results`` for full ones. A quick run never writes over the committed results:
    ``--quick --out benchmarks/results`` is refused."""
    if out is None:
        return Path(tempfile.mkdtemp(prefix=f"{name}_quick_")) if quick else RESULTS_DIR
    if quick and Path(out).resolve() == RESULTS_DIR:
        raise SystemExit(
            f"--quick --out {out}: quick runs do not write over the committed results; pass "
            "another --out, or none for a temporary folder."
        )
    return Path(out)
