"""The report of ``training_overhead.py``: per-phase rates, per-epoch seconds, the ratios to
the bare loop and the physical floor, the targets (PASS / MISS, never asserted), table and plot."""

from __future__ import annotations

import os
import statistics
from pathlib import Path

import numpy as np
from machine import machine_info
from overhead_arms import EPOCH_PHASES, PHASES, RecipeArm
from utils import cycle_steps


def _rates(times: dict, work: str) -> dict:
    env_steps, updates = sum(times["env_steps"]), sum(times["updates"])
    if work == "recipe":
        work_s = sum(times["sample"]) + sum(times["update"])
    else:
        work_s = sum(times["train"])
    return {
        "env_steps_per_s": env_steps / sum(times["collect"]),
        "updates_per_s": updates / work_s,
    }


def arm_record(arm, epochs: int) -> dict:
    phases = (*PHASES, "total") if isinstance(arm, RecipeArm) else ("collect", "train", "total")
    record = {
        "seconds_per_epoch": {p: sum(arm.times[p]) / epochs for p in phases},
        "median_cycle_s": {p: statistics.median(arm.times[p]) for p in phases},
        "cycle_total_s": arm.times["total"],
        "env_steps": sum(arm.times["env_steps"]),
        "updates": sum(arm.times["updates"]),
        **_rates(arm.times, "recipe" if isinstance(arm, RecipeArm) else "sb3"),
    }
    if isinstance(arm, RecipeArm):
        record["sample_share_of_updates"] = record["seconds_per_epoch"]["sample"] / (
            record["seconds_per_epoch"]["sample"] + record["seconds_per_epoch"]["update"]
        )
    return record


def epoch_record(arm, epochs: int) -> dict:
    """Seconds per epoch of every phase, the end-of-epoch ones included, and their sum."""
    phases = [p for p in (*PHASES, "train", *EPOCH_PHASES) if arm.times.get(p)]
    seconds = {p: sum(arm.times[p]) / epochs for p in phases}
    record = {"seconds_per_epoch": seconds, "total": sum(seconds.values())}
    if arm.times.get("energy"):
        record["energy_share_of_collect"] = sum(arm.times["energy"]) / sum(arm.times["collect"])
    return record


def _target(name: str, value: float, op: str, threshold: float, note: str) -> dict:
    ok = value <= threshold if op == "<=" else value >= threshold
    return {
        "name": name,
        "value": value,
        "op": op,
        "threshold": threshold,
        "status": "PASS" if ok else "MISS",
        "note": note,
    }


def loop_report(arms, sb3, bare, epochs: int) -> dict:
    """Whole epochs (cycles + test episodes + checkpoint) and the fast-loop targets."""
    rows = {arm.name: epoch_record(arm, epochs) for arm in (*arms, bare, sb3)}
    ebp, uniform, floor = rows["ebp"], rows["uniform"], rows["bare"]
    sb3_steps = arm_record(sb3, epochs)["env_steps_per_s"]
    ebp_steps = sum(arms[1].times["env_steps"]) / (ebp["total"] * epochs)
    bare_steps = sum(bare.times["env_steps"]) / (floor["total"] * epochs)
    sb3_end_to_end = sum(sb3.times["env_steps"]) / sum(sb3.times["total"])
    targets = [
        _target(
            "recipe_epoch_vs_bare_pytorch",
            ebp["total"] / floor["total"],
            "<=",
            1.0,
            "recipe = ebp arm; bare = bare_ddpg_her.py, same schedule, threads, test and "
            "checkpoint (the bare arm rewrites its filled buffer)",
        ),
        _target(
            "ebp_epoch_vs_uniform",
            ebp["total"] / uniform["total"],
            "<=",
            1.03,
            "whole epochs, test episodes and checkpoint included",
        ),
        _target(
            "energy_share_of_collect",
            ebp["energy_share_of_collect"],
            "<=",
            0.05,
            "TrajectoryEnergy on the collected episodes (batch mode)",
        ),
        _target(
            "checkpoint_share_of_epoch",
            ebp["seconds_per_epoch"]["checkpoint"] / ebp["total"],
            "<=",
            0.02,
            "buffer_checkpoint: only the new rows",
        ),
        _target(
            "recipe_end_to_end_env_steps_vs_sb3",
            ebp_steps / sb3_end_to_end,
            ">=",
            1.5,
            "env steps per second of whole epochs (SB3: collect + train, no test or checkpoint)",
        ),
    ]
    return {
        "epochs": rows,
        "bare_env_steps_per_s_end_to_end": bare_steps,
        "sb3_collect_env_steps_per_s": sb3_steps,
        "targets": targets,
    }


def build_report(args, sched, arms, sb3, load_before, wall_s, torch_threads: int) -> dict:
    """The JSON report; ``torch_threads``: those the arms ran with (a closed
    ``MultiSyncCollector`` hands its workers' threads back to this process)."""
    results = {arm.name: arm_record(arm, sched["epochs"]) for arm in arms}
    peer = arm_record(sb3, sched["epochs"])
    add_ratios(results, peer)
    targets = overhead_targets(results["ebp"])
    cfg = arms[0].cfg
    return {
        "meta": {
            **machine_info(),
            "torch_threads": torch_threads,
            "device": "cpu",
            "load_avg_before": load_before,
            "load_avg_after": list(os.getloadavg()),
            "wall_s": wall_s,
            "quick": args.quick,
        },
        "schedule": {
            **sched,
            "env_id": cfg.env.id,
            "horizon": cfg.env.horizon,
            "seed": args.seed,
            "env_steps_per_cycle": cycle_steps(cfg),
            "updates_per_cycle": arms[0].updates_per_cycle,
            "timed_cycles_per_arm": sched["epochs"] * sched["cycles"],
            "interleave": "cycle by cycle, round robin over uniform/ebp/per/sb3, first arm "
            "rotating each cycle; warmup cycles untimed",
            "not_timed": "test episodes, logging, checkpoints (recipe); SB3 learn() setup",
        },
        "arms": results,
        "sb3": {
            **peer,
            "config": "DDPG MultiInputPolicy net_arch=[256,256,256], HerReplayBuffer future "
            "n_sampled_goal=4, train_freq=(episodes_per_cycle, 'episode'), "
            "gradient_steps=batches, learning_starts=0, tau=1-polyak every step, "
            "NormalActionNoise(0.2*max_u), no obs normalisation",
            "timing": "timers wrapped around model.collect_rollouts (collect) and model.train "
            "(train = HER sampling + updates + polyak) on the instance; one "
            "learn(total_timesteps=env_steps_per_cycle, reset_num_timesteps=False) "
            "per cycle",
        },
        "targets": targets,
    }


def add_ratios(results: dict, peer: dict) -> None:
    """Each arm's phase times against uniform HER's, and its speeds against SB3's (``peer``)."""
    base = results["uniform"]
    for rec in results.values():
        rec["ratio_to_uniform"] = {
            p: rec["seconds_per_epoch"][p] / base["seconds_per_epoch"][p]
            for p in (*PHASES, "total")
        }
        rec["ratio_to_uniform_median_cycle"] = (
            rec["median_cycle_s"]["total"] / base["median_cycle_s"]["total"]
        )
        rec["vs_sb3"] = {k: rec[k] / peer[k] for k in ("env_steps_per_s", "updates_per_s")}


def overhead_targets(ebp: dict) -> list[dict]:
    """The issue's targets, read off the EBP arm (the recipe's default sampler)."""
    return [
        _target(
            "ebp_epoch_time_vs_uniform",
            ebp["ratio_to_uniform"]["total"],
            "<=",
            1.05,
            "paper Table 2: EBP 0.97-1.02x HER",
        ),
        _target(
            "recipe_env_steps_per_s_vs_sb3",
            ebp["vs_sb3"]["env_steps_per_s"],
            ">=",
            1.5,
            "recipe = ebp arm (the recipe's default sampler)",
        ),
        _target(
            "recipe_updates_per_s_vs_sb3",
            ebp["vs_sb3"]["updates_per_s"],
            ">=",
            1.5,
            "recipe = ebp arm; updates/s include sampling on both sides",
        ),
    ]


def print_report(report: dict) -> None:
    sched = report["schedule"]
    print(
        f"\n{sched['env_id']}: {sched['epochs']} epoch(s) x {sched['cycles']} cycles, "
        f"{sched['env_steps_per_cycle']} env steps + {sched['updates_per_cycle']} updates "
        f"(batch {sched['batch_size']}) per cycle, buffer {sched['buffer_size']}, "
        f"cpu={report['meta']['cpu_model']}, threads={report['meta']['torch_threads']}, "
        f"load {report['meta']['load_avg_before'][0]:.2f} -> "
        f"{report['meta']['load_avg_after'][0]:.2f}"
    )
    print(
        f"{'arm':8} {'collect s':>9} {'sample s':>9} {'update s':>9} {'total s':>8} "
        f"{'x uniform':>9} {'(median)':>8} {'steps/s':>8} {'upd/s':>7}"
    )
    for name, rec in report["arms"].items():
        s = rec["seconds_per_epoch"]
        print(
            f"{name:8} {s['collect']:9.3f} {s['sample']:9.3f} {s['update']:9.3f} "
            f"{s['total']:8.3f} {rec['ratio_to_uniform']['total']:9.3f} "
            f"{rec['ratio_to_uniform_median_cycle']:8.3f} {rec['env_steps_per_s']:8.0f} "
            f"{rec['updates_per_s']:7.1f}"
        )
    p = report["sb3"]
    s = p["seconds_per_epoch"]
    print(
        f"{'sb3':8} {s['collect']:9.3f} {'(train)':>9} {s['train']:9.3f} {s['total']:8.3f} "
        f"{s['total'] / report['arms']['uniform']['seconds_per_epoch']['total']:9.3f} "
        f"{'':8} {p['env_steps_per_s']:8.0f} {p['updates_per_s']:7.1f}"
    )
    print(f"\n{'target':34} {'value':>7}  {'threshold':>10}  status")
    for t in report["targets"]:
        print(f"{t['name']:34} {t['value']:7.3f}  {t['op']} {t['threshold']:7.2f}  {t['status']}")
    loop = report.get("loop")
    if loop is None:
        return
    print("\nwhole epochs (s per epoch):")
    for name, rec in loop["epochs"].items():
        phases = " ".join(f"{p}={v:.2f}" for p, v in rec["seconds_per_epoch"].items())
        print(f"{name:8} total={rec['total']:7.2f}  {phases}")
    for t in loop["targets"]:
        print(f"{t['name']:34} {t['value']:7.3f}  {t['op']} {t['threshold']:7.2f}  {t['status']}")


def plot(report: dict, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    names = [*report["arms"], "sb3"]
    rows = [report["arms"][n]["seconds_per_epoch"] for n in report["arms"]]
    s = report["sb3"]["seconds_per_epoch"]
    rows.append({"collect": s["collect"], "sample": 0.0, "update": s["train"]})
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bottom = np.zeros(len(names))
    labels = {"collect": "collect", "sample": "rb.sample", "update": "update (SB3: train)"}
    for phase in PHASES:
        values = np.array([r[phase] for r in rows])
        ax.bar(names, values, bottom=bottom, label=labels[phase])
        bottom += values
    ax.set_ylabel("seconds per epoch")
    sched = report["schedule"]
    ax.set_title(f"{sched['env_id']}, {sched['cycles']} cycles/epoch, 1 thread", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
