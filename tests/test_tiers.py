"""The two tiers (docs/testing.md): the README's ``python -m pytest -q`` runs the fast tier
(``-m 'not slow'`` in pyproject's addopts) and ``.ci/run`` adds ``-m slow``. The mutation runs'
test files must stay wholly in the fast tier, so that it alone kills what the mutation runs
measured."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def collect(*args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider"]
    return subprocess.run([*command, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_no_test_of_the_mutation_runs_is_in_the_slow_tier():
    selection = PYPROJECT["tool"]["mutmut"]["pytest_add_cli_args_test_selection"]
    slow = collect("-m", "slow", *selection)
    assert slow.returncode == 5, slow.stdout[-3000:]  # 5: nothing collected
    fast = collect(*selection)
    assert fast.returncode == 0 and " tests collected" in fast.stdout, fast.stdout[-2000:]


def test_the_default_run_is_the_fast_tier_and_ci_runs_the_slow_one_after_it():
    assert "-m 'not slow'" in PYPROJECT["tool"]["pytest"]["ini_options"]["addopts"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'slow="python -m pytest -q -m slow' in ci and 'for command in "$tests" "$slow"' in ci
