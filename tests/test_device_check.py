"""benchmarks/device/: the prepared GPU check runs end to end here in its CPU dry run (the
script, not the GPU), and the wheels it carries are constraints.txt's pins."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEVICE = ROOT / "benchmarks" / "device"


@pytest.mark.slow
def test_check_dry_run_runs_every_step_and_writes_its_files(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "PYTHON": sys.executable}
    proc = subprocess.run(
        ["bash", str(DEVICE / "check.sh"), "--cpu-dry-run"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    check = json.loads((tmp_path / "check.json").read_text())
    assert check["dry_run"] is True and check["device"] == "cpu"
    names = [step["name"] for step in check["steps"]]
    assert names == ["env", "cuda_tests", "sampler", "reach", "push", "sync_count"]
    failed = {
        s["name"]: (tmp_path / f"{s['name']}.log").read_text()[-2000:]
        for s in check["steps"]
        if s["rc"]
    }
    assert not failed, failed
    assert json.loads((tmp_path / "env.json").read_text())["torchrl"] == "0.15.0"
    assert (tmp_path / "cuda_tests.xml").is_file()
    assert (tmp_path / "sampler" / "sampler_throughput.json").is_file()
    for run in ("reach", "push"):
        assert (tmp_path / run / "scalars" / "test" / "success.csv").is_file()
        assert not (tmp_path / run / "checkpoint.pt").exists()  # nothing large comes back
    sync = json.loads((tmp_path / "sync_count.json").read_text())
    rows = {(r["buffer"], r["batch_size"]) for r in sync["results"]}
    assert rows == {("cpu", 256), ("cpu", 4864), ("device", 256), ("device", 4864)}
    assert all(r["updates_per_s"] > 0 for r in sync["results"])
    assert all(r["host_syncs_per_iteration"] is None for r in sync["results"])  # CPU: none


def test_the_carried_wheels_are_the_pinned_versions():
    out = subprocess.run(
        ["bash", str(DEVICE / "fetch_wheels.sh"), "--list"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout.split()
    pins = {line.split("==")[0].lower(): line for line in out}
    constraints = {
        line.split("==")[0].lower(): line
        for line in (ROOT / "constraints.txt").read_text().splitlines()
        if "==" in line
    }
    for name in ("torchrl", "tensordict", "mujoco", "gymnasium-robotics", "hydra-core"):
        assert pins[name] == constraints[name]
    assert "torch" not in pins  # the device's own torch is used
