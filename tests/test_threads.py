"""``threads=`` under load (docs/benchmarks.md): the recipe's process tells OpenMP to sleep at
once while it waits (``OMP_WAIT_POLICY=PASSIVE``) before torch loads it, unless the user set
OpenMP's wait; ``benchmarks/threads_under_load.py`` measures what that buys."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from test_recipe import ROOT

RECIPE_PROBE = """
import sys
sys.path.insert(0, {recipes!r})
import ddpg_her_ebp, os
names = list(sys.modules)
print(os.environ.get("OMP_WAIT_POLICY"), names.index("quiet") < names.index("torch"))
"""
QUIET_PROBE = """
import sys
sys.path.insert(0, {recipes!r})
import quiet, os
print(os.environ.get("OMP_WAIT_POLICY"), "torch" in sys.modules)
"""


@pytest.mark.parametrize(
    "probe, given, expected",
    [(RECIPE_PROBE, {}, "PASSIVE True"),  # the recipe: set, and before torch is imported
     (QUIET_PROBE, {"OMP_WAIT_POLICY": "ACTIVE"}, "ACTIVE False"),  # the user's kept
     (QUIET_PROBE, {"GOMP_SPINCOUNT": "300000"}, "None False")],
    ids=["unset", "policy-set", "spincount-set"],
)  # fmt: skip
def test_openmp_waits_passively_unless_told_otherwise_before_torch_loads(probe, given, expected):
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    code = probe.format(recipes=str(ROOT / "recipes"))
    out = subprocess.run([sys.executable, "-c", code], env=env | given, capture_output=True,
                         text=True, timeout=300, cwd=ROOT)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == expected


@pytest.mark.slow
def test_threads_under_load_quick_writes_its_schema(tmp_path):
    script = ROOT / "benchmarks" / "threads_under_load.py"
    command = [sys.executable, str(script), "--quick", "--arms", "auto_passive", "one", "--out"]
    out = subprocess.run([*command, str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                         timeout=900)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads((tmp_path / "threads_under_load.json").read_text())
    assert set(report["results"]) == {"idle", "one_core_busy"}
    for arms in report["results"].values():
        assert set(arms) == {"auto_passive", "one"}
        assert all(r["s_per_epoch"] > 0 and len(r["rounds"]) == 1 for r in arms.values())
    assert [t["name"] for t in report["targets"]] == ["auto_passive_busy_vs_one_busy"]
    assert report["meta"]["cpu_model"] and report["meta"]["quick"] is True
