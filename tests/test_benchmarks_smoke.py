"""The sampler benchmark runs end to end at its --quick size and writes its JSON schema.

Speed is not asserted: this only guards the harness (a CI smoke test).
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "sampler_throughput.py"
SYSTEMS = {"ebp_her", "uniform_her", "tdrb_random", "slice", "prioritized_slice", "torchrl_her",
           "sb3_her", "gather_floor"}
SAMPLING_KEYS = {"transitions_per_s", "sample_ms", "floor_transitions_per_s",
                 "time_ratio_to_floor", "calls_per_repeat"}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "PASS" in proc.stdout or "MISS" in proc.stdout or "N/A" in proc.stdout
    assert (out / "sampler_throughput.png").stat().st_size > 0
    return json.loads((out / "sampler_throughput.json").read_text())


def test_meta_records_the_environment(report):
    meta = report["meta"]
    for key in ("date", "python", "versions", "cpu_model", "torch_threads", "device", "repeats"):
        assert meta[key] is not None, key
    assert {"torch", "torchrl", "tensordict", "stable-baselines3"} <= set(meta["versions"])
    assert meta["quick"] is True and meta["repeats"] >= 5


def test_every_system_is_measured_or_skipped_with_a_reason(report):
    sizes = report["workload"]["buffer_sizes"]
    batch_sizes = report["workload"]["batch_sizes"]
    assert set(report["results"]) == SYSTEMS
    for name, by_size in report["results"].items():
        assert set(by_size) == {str(n) for n in sizes}, name
        for record in by_size.values():
            if "skipped" in record:
                assert name in {"ebp_her", "uniform_her", "sb3_her"} and record["skipped"]
                continue
            assert record["fill_s"] >= 0 and record["memory"]["storage_bytes"] > 0
            assert set(record["batches"]) == {str(b) for b in batch_sizes}
            for row in record["batches"].values():
                assert SAMPLING_KEYS <= set(row), name
                assert row["transitions_per_s"] > 0 and row["time_ratio_to_floor"] > 0
            if name == "gather_floor":
                continue
            insert = record["insert"]
            assert insert["episodes_per_s"] > 0 and insert["ratio_to_plain_extend"] > 0
            after_write = [row["after_write"] for row in record["batches"].values()
                           if "after_write" in row]
            assert after_write, name
            for row in after_write:
                assert "error" in row if name == "torchrl_her" else row["first_ms"] > 0, name


def test_targets_are_evaluated(report):
    targets = report["targets"]
    assert len(targets) == 12
    for target in targets:
        assert target["status"] in {"PASS", "MISS", "N/A"}
        assert (target["value"] is None) == (target["status"] == "N/A")
