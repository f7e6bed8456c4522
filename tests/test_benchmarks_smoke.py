"""The sampler benchmark runs end to end at its --quick size and writes its JSON schema.

Speed is not asserted: this only guards the harness (a CI smoke test).
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "sampler_throughput.py"
SYSTEMS = {
    "ebp_her",
    "uniform_her",
    "ebp_her_stock",
    "tdrb_random",
    "tdrb_index_select",
    "slice",
    "prioritized_slice",
    "torchrl_her",
    "sb3_her",
    "gather_floor",
}
SAMPLING_KEYS = {
    "transitions_per_s",
    "sample_ms",
    "floor_transitions_per_s",
    "time_ratio_to_floor",
    "calls_per_repeat",
}


def run_quick(
    script: Path, out: Path, timeout: float = 600, *args: str
) -> subprocess.CompletedProcess:
    """``script --quick --out out *args``; asserts it exits 0, with its output's tail if not."""
    proc = subprocess.run(
        [sys.executable, str(script), "--quick", "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = run_quick(SCRIPT, out, timeout=600)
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
                assert (
                    name
                    in {"ebp_her", "uniform_her", "ebp_her_stock", "tdrb_index_select", "sb3_her"}
                    and record["skipped"]
                )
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
            after_write = [
                row["after_write"] for row in record["batches"].values() if "after_write" in row
            ]
            assert after_write, name
            for row in after_write:
                assert "error" in row if name == "torchrl_her" else row["first_ms"] > 0, name


def test_targets_are_evaluated(report):
    targets = report["targets"]
    assert len(targets) == 14  # 6 targets and 1 same-storage ratio, for each project system
    for target in targets:
        if target["threshold"] is None:
            assert target["status"] == "info" and target["value"] > 0
            continue
        assert target["status"] in {"PASS", "MISS", "N/A"}
        assert (target["value"] is None) == (target["status"] == "N/A")


TRAINING_SCRIPT = SCRIPT.parent / "training_overhead.py"


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_training_overhead_quick_writes_its_schema(tmp_path, workers):
    """benchmarks/training_overhead.py --quick: every arm timed, ratios and targets reported;
    with --workers 2 (2 worker processes per recipe arm, the bare arm's AsyncVectorEnv) into
    its own file, the same totals per cycle."""
    pytest.importorskip("stable_baselines3", reason="its SB3 arm needs the [bench] extra")
    extra = ["--workers", "2", "--episodes-per-cycle", "2", "--eval-episodes", "2"]
    proc = run_quick(TRAINING_SCRIPT, tmp_path, 300, *(extra if workers == 2 else []))
    assert "PASS" in proc.stdout or "MISS" in proc.stdout
    name = "training_overhead" + ("_workers2" if workers == 2 else "")
    assert {p.name for p in tmp_path.iterdir()} == {f"{name}.json", f"{name}.png"}
    report = json.loads((tmp_path / f"{name}.json").read_text())
    assert report["schedule"]["workers"] == workers
    steps = report["schedule"]["env_steps_per_cycle"]
    assert steps == (1 if workers == 1 else 2) * 50  # FetchReach episodes of the whole cycle
    for arm in (*report["arms"].values(), report["sb3"]):
        assert arm["env_steps"] == steps * report["schedule"]["cycles"]
    meta = report["meta"]
    for key in ("date", "versions", "cpu_model", "torch_threads", "quick"):
        assert meta[key] is not None, key
    assert meta["quick"] is True and meta["torch_threads"] == 1
    assert {"torch", "torchrl", "stable-baselines3"} <= set(meta["versions"])
    sched = report["schedule"]
    for key in ("env_id", "epochs", "cycles", "episodes_per_cycle", "batches", "batch_size"):
        assert key in sched, key
    assert set(report["arms"]) == {"uniform", "ebp", "per"}
    for rec in report["arms"].values():
        assert set(rec["seconds_per_epoch"]) == {"collect", "sample", "update", "total"}
        assert all(v > 0 for v in rec["seconds_per_epoch"].values())
        assert set(rec["ratio_to_uniform"]) == {"collect", "sample", "update", "total"}
        assert rec["env_steps_per_s"] > 0 and rec["updates_per_s"] > 0
    assert report["arms"]["uniform"]["ratio_to_uniform"]["total"] == 1.0
    sb3 = report["sb3"]
    assert set(sb3["seconds_per_epoch"]) == {"collect", "train", "total"}
    assert sb3["env_steps_per_s"] > 0 and sb3["updates_per_s"] > 0
    assert sb3["updates"] == sched["batches"] * sched["cycles"] * sched["epochs"]
    assert [t["name"] for t in report["targets"]] == [
        "ebp_epoch_time_vs_uniform",
        "recipe_env_steps_per_s_vs_sb3",
        "recipe_updates_per_s_vs_sb3",
    ]
    assert all(t["status"] in {"PASS", "MISS"} for t in report["targets"])


def test_training_overhead_workers_keep_the_one_worker_schedule():
    """--workers 2: the recipe's arms split the cycle's 6 episodes and 4 test episodes over 2
    workers and keep 30 updates a cycle; the bare arm and SB3 count the same totals. Sizes that
    do not split are refused, naming the key."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import overhead_arms
    import utils as recipe

    sched = dict(overhead_arms.QUICK, episodes_per_cycle=6, eval_episodes=4, batches=30)
    sched["workers"] = 2
    cfg = overhead_arms.recipe_config("ebp", sched, seed=3)
    assert cfg.collector.num_workers == 2 and cfg.collector.split_cycle is True
    assert recipe.worker_episodes(cfg, "episodes_per_cycle") == 3
    assert recipe.worker_episodes(cfg, "eval_episodes") == 2
    assert recipe.updates_per_cycle(cfg) == 30
    assert recipe.cycle_episodes(cfg) == 6 and recipe.cycle_episodes(cfg, "eval_episodes") == 4
    one = overhead_arms.recipe_config("ebp", dict(sched, workers=1), seed=3)
    assert recipe.worker_episodes(one, "episodes_per_cycle") == 6
    assert recipe.updates_per_cycle(one) == 30
    with pytest.raises(ValueError, match="eval_episodes=5 with collector.split_cycle=true"):
        overhead_arms.recipe_config("ebp", dict(sched, eval_episodes=5), seed=3)
    import bare_ddpg_her

    with pytest.raises(ValueError, match="episodes=3 and eval_episodes=4 must be multiples"):
        bare_ddpg_her._vector_envs("FetchReach-v4", 2, "async", 3, 4)
    with pytest.raises(ValueError, match="vector='spawn'"):
        bare_ddpg_her._vector_envs("FetchReach-v4", 2, "spawn", 2, 4)


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # it starts Ray: on the Ray tests' xdist worker (docs/testing.md)
def test_collector_scaling_quick_writes_its_schema(tmp_path):
    script = SCRIPT.parent / "collector_scaling.py"
    run_quick(script, tmp_path, timeout=1200)  # a hang guard: 105-175 s, > 600 s under load 7
    report = json.loads((tmp_path / "collector_scaling.json").read_text())
    assert report["meta"]["quick"] is True and report["meta"]["versions"]["torchrl"]
    results = report["results"]
    phase1 = {"local_1", "local_2", "parallel_env_2", "local_1_batched", "local_2_batched"}
    phase1 |= {"ray_1", "ray_2"}
    assert phase1 | {"local_1_phase2", "ray_2nodes_2"} == set(results)
    for name, record in results.items():
        if "skipped" in record:
            assert name.startswith("ray") and record["skipped"]
            continue
        assert record["reference"] == ("local_1" if name in phase1 else "local_1_phase2")
        assert record["env_steps_per_s"] > 0 and record["ratio_to_reference"] > 0
        assert record["median_weight_update_s"] > 0
        on_ray = name.startswith("ray")  # the recipe's Ray collectors check every batch's weights
        assert (record["median_weight_check_s"] is not None) == on_ray
        assert record["env_steps_per_cycle"] == record["workers"] * 100  # 2 FetchReach episodes
    if "skipped" not in results["ray_2nodes_2"]:
        assert results["ray_2nodes_2"]["worker_nodes"] == 2  # spread: one worker on each node


def test_quick_runs_never_write_over_the_committed_results():
    """--quick without --out writes to a new temporary folder; --quick --out benchmarks/results
    is refused; a full run defaults to benchmarks/results."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import machine

    committed = ROOT / "benchmarks" / "results"
    quick = machine.output_dir(None, True, "sampler_throughput")
    assert quick.is_dir() and quick.resolve() != committed and not any(quick.iterdir())
    with pytest.raises(SystemExit, match="do not write over the committed results"):
        machine.output_dir(committed, True, "sampler_throughput")
    assert machine.output_dir(None, False, "sampler_throughput") == committed
    assert machine.output_dir(Path("/tmp/x"), True, "sampler_throughput") == Path("/tmp/x")


@pytest.mark.slow
def test_algo_speed_quick_writes_its_schema(tmp_path):
    script = SCRIPT.parent / "algo_speed.py"
    run_quick(script, tmp_path, timeout=600)
    report = json.loads((tmp_path / "algo_speed.json").read_text())
    assert report["meta"]["quick"] is True and report["meta"]["versions"]["torchrl"]
    results = report["results"]
    assert set(results) == {"ddpg", "td3", "sac"}
    assert results["ddpg"]["s_per_epoch_vs_ddpg"] == 1.0
    for record in results.values():
        assert record["s_per_epoch"] > 0 and record["updates_per_s"] > 0
        assert len(record["rounds"]) == 1
    assert report["targets"][0]["name"] == "sac_s_per_epoch_vs_ddpg"
    assert report["targets"][0]["status"] in {"PASS", "MISS"}
    # DDPG's matmul FLOPs, worked out by hand for FetchReach (obs 10, goal 3, action 4) and the
    # recipe's 256x3 nets. An MLP of widths d0..d4 takes F = sum d_i*d_(i+1) multiply-adds a
    # row forward; its weight gradients take F again, its input gradients F - d0*d1 (none for
    # data inputs) or F (when the input is an action that needs a gradient). An update runs the
    # critic 3 times and the actor twice forward; backward, the critic's loss gives the critic
    # F + (F - c0*h), the actor's loss the detached critic F (input gradients only) and the
    # actor F + (F - a0*h). So 2*B*(6*Fc + 4*Fa - h*(c0 + a0)) FLOPs.
    flops = report["update_flops"]
    h, a0, c0 = 256, 10 + 3, 10 + 3 + 4
    fa, fc = a0 * h + 2 * h * h + h * 4, c0 * h + 2 * h * h + h * 1
    batch = flops["ddpg"]["batch_size"]
    assert batch == 32
    assert flops["ddpg"]["matmul_flops_per_update"] == 2 * batch * (6 * fc + 4 * fa - h * (c0 + a0))
    assert flops["ddpg"]["vs_ddpg"] == 1.0
    # SAC: the actor (widths a0..h..2A: loc and scale) runs on s and s', the two critics on
    # (s', a'), (s, a) and (s, ã): 2*Fa + 6*Fc forward; backward, the critics' loss gives
    # 2*(2*Fc - c0*h), the actor's loss the detached critics 2*Fc and the actor 2*Fa - a0*h
    fs = a0 * h + 2 * h * h + h * 2 * 4
    sac = 2 * batch * (12 * fc + 4 * fs - h * (2 * c0 + a0))
    assert flops["sac"]["matmul_flops_per_update"] == sac
    # TD3: twin critics, the actor every 2nd update: more than DDPG, less than SAC
    assert 1.0 < flops["td3"]["vs_ddpg"] < flops["sac"]["vs_ddpg"] < 2.0
    update_ms = report["update_ms"]
    assert set(update_ms) == {"ddpg", "td3", "sac"} and update_ms["ddpg"]["vs_ddpg"] == 1.0
    for record in update_ms.values():
        assert len(record["rounds"]) == 1 and record["ms_per_update"] == record["rounds"][0] > 0


@pytest.mark.slow
def test_update_paths_quick_writes_its_schema(tmp_path):
    """The five update paths (bound networks, compiled, bf16, DDPGLoss's swaps, bare PyTorch)
    each time a positive ms per update at the quick size."""
    run_quick(SCRIPT.parent / "update_paths.py", tmp_path, timeout=600)
    report = json.loads((tmp_path / "update_paths.json").read_text())
    assert report["meta"]["versions"]["torchrl"] and report["schedule"]["updates"] == 2
    (medians,) = report["ms_per_update"].values()
    assert set(medians) == {"bound", "compiled", "bf16", "swapping", "bare"}
    assert min(medians.values()) > 0 and report["compile_s"] > 0


@pytest.mark.slow
def test_campaign_overhead_quick_runs_two_processes_and_writes_its_schema(tmp_path):
    run_quick(SCRIPT.parent / "campaign_overhead.py", tmp_path, timeout=600)
    report = json.loads((tmp_path / "campaign_overhead_fetch_reach.json").read_text())
    assert report["machine"]["cpu_model"] and report["schedule"]["threads"] == 1
    assert re.fullmatch(r"family \d+ model \d+", report["machine"]["cpu_family_model"])
    assert report["procs"] == 2 and len(report["processes"]) == 2
    for process in report["processes"]:
        arms = {"ddpg_ebp", "sac_ebp", "ddpg_ebp_sequential", "ddpg_ebp_one_env", "bare"}
        assert set(process) == arms | {"bare_vector"}
        for record in process.values():
            phases = record["seconds_per_epoch"]
            assert {"collect", "sample", "update", "test", "checkpoint"} <= set(phases)
            assert record["total"] == pytest.approx(sum(phases.values()))
    by_name = {target["name"]: target for target in report["targets"]}
    first = report["processes"][0]
    assert by_name["recipe_run_epoch_vs_bare"]["per_process"][0] == pytest.approx(
        first["ddpg_ebp"]["total"] / first["bare"]["total"]
    )
    gains = {row["name"] for row in report["gains"]}
    assert {"tensor_policy_collect_vs_sequential", "one_env_collect_vs_bare"} <= gains
    assert not list(tmp_path.glob("campaign_process*.json"))  # the children's files merged


def test_campaign_ratios_are_per_process_then_their_median():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import campaign_overhead

    def record(total, collect):
        return {"total": total, "seconds_per_epoch": {"collect": collect}}

    processes = [
        {"ddpg_ebp": record(3.0, 1.2), "bare": record(2.5, 1.0), "sac_ebp": record(4.2, 2.0)},
        {"ddpg_ebp": record(3.3, 1.5), "bare": record(3.0, 1.0), "sac_ebp": record(4.0, 2.0)},
        {"ddpg_ebp": record(2.0, 0.9), "bare": record(2.0, 0.6), "sac_ebp": record(3.5, 2.0)},
    ]
    rows = {row["name"]: row for row in campaign_overhead.ratios(processes)}
    epoch = rows["recipe_run_epoch_vs_bare"]
    assert epoch["per_process"] == pytest.approx([1.2, 1.1, 1.0])
    assert epoch["median"] == pytest.approx(1.1) and epoch["status"] == "MISS"  # > 1.05
    collect = rows["recipe_collect_vs_bare"]
    assert collect["per_process"] == pytest.approx([1.2, 1.5, 1.5]) and collect["status"] == "MISS"
    sac = rows["sac_run_epoch_vs_ddpg"]
    assert sac["median"] == pytest.approx(1.4) and sac["status"] == "PASS"  # 4.2/3, 4/3.3, 1.75
    assert (
        campaign_overhead.ratios([{"ddpg_ebp": record(1, 1), "bare": record(1, 1)}])[-1]["name"]
        == "recipe_collect_vs_bare"
    )  # no SAC arm: no SAC ratio


@pytest.mark.slow
def test_env_paths_quick_times_every_path_and_writes_its_schema(tmp_path):
    run_quick(SCRIPT.parent / "env_paths.py", tmp_path, timeout=300)
    report = json.loads((tmp_path / "env_paths_fetch_reach.json").read_text())
    paths = {"double_to_float", "float32", "serial_2", "vector_2"}
    assert set(report["ms_per_env_step"]) == set(report["ratios"]) == paths
    assert set(report["round_ratios"]) == paths
    assert report["round_ratios"]["double_to_float"] == dict(median=1.0, q1=1.0, q3=1.0)
    assert all(len(rounds) == 2 for rounds in report["rounds"].values())
    assert report["ratios"]["double_to_float"] == 1.0 and report["steps_per_cycle"] == 100
    assert report["machine"]["cpu_model"] and report["env"] == "FetchReach-v4"
