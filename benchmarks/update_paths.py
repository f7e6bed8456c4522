"""One DDPG update five ways, interleaved in one process: the recipe's ``HERDDPGLoss`` on its
bound networks, the same with ``compile=true`` and with ``precision=bf16``, the same loss
through ``DDPGLoss``'s per-call parameter swaps (the path before
``tensor_networks.bind_params``), and the bare-PyTorch update of ``bare_ddpg_her.py``.

Usage::

    python benchmarks/update_paths.py                      # FetchPush, threads 1 and 2
    python benchmarks/update_paths.py --quick --out /tmp/bench   # CI smoke size

Each arm runs ``--updates`` updates on batches drawn from its own buffer (after ``--cycles``
collected cycles), round robin for ``--rounds`` rounds; the medians of ms per update are
reported (never asserted). Writes ``update_paths.json``. Details: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import torch  # noqa: E402
import utils as recipe  # noqa: E402,F401  (recipes/utils.py: imports MuJoCo before torchrl)
from bare_ddpg_her import BareDDPGHER  # noqa: E402
from machine import machine_info, output_dir  # noqa: E402
from overhead_arms import FULL, QUICK, RecipeArm  # noqa: E402
from torchrl.objectives import DDPGLoss  # noqa: E402


def swapping_update(loss, optimizer, batch) -> None:
    """``HERDDPGLoss``'s update with ``DDPGLoss``'s swaps: its ``loss_value``, then its
    ``loss_actor`` steps (actor and detached critic swapped in) plus the action penalty."""
    value, _ = DDPGLoss.loss_value(loss, batch)
    td = batch.select(*loss.actor_in_keys, *loss.value_exclusive_keys, strict=False).detach()
    with loss.actor_network_params.to_module(loss.actor_network, preserve_module_state=False):
        td = loss.actor_network(td)
    with loss._cached_detached_value_params.to_module(
        loss.value_network, preserve_module_state=False
    ):
        td = loss.value_network(td)
    action = td["action"] / loss.max_action
    actor = -td["state_action_value"].mean() + loss.action_l2 * action.pow(2).mean()
    optimizer.zero_grad()
    (actor + value).backward()
    optimizer.step()


def make_arms(sched: dict, cycles: int, seed: int) -> dict:
    arm = RecipeArm("ebp", sched, seed)
    for _ in range(cycles):
        arm.cycle(timed=False)
    batches = [arm.rb.sample() for _ in range(20)]
    cfg = arm.cfg
    bare = BareDDPGHER(
        cfg.env.id,
        seed=seed,
        episodes=cfg.episodes_per_cycle,
        batches=cfg.batches,
        batch_size=cfg.batch_size,
        buffer_size=100 * cfg.env.horizon,
        gamma=cfg.env.gamma,
        horizon=cfg.env.horizon,
    )
    for _ in range(cycles):
        bare.store(bare.rollout(bare.envs, cfg.episodes_per_cycle, explore=True))
    bare_batches = [bare.sample() for _ in range(20)]
    learner = arm.learner
    compiled = dataclasses.replace(learner, compile=True)  # the same nets, compiled rule
    bf16 = dataclasses.replace(learner, precision="bf16")
    t0 = time.perf_counter()
    compiled.update(batches[0], 0)
    compile_s = time.perf_counter() - t0
    arms = {
        "bound": lambda i: learner.update(batches[i % 20], i),
        "compiled": lambda i: compiled.update(batches[i % 20], i),
        "bf16": lambda i: bf16.update(batches[i % 20], i),
        "swapping": lambda i: swapping_update(
            learner.loss_module, learner.optimizer, batches[i % 20]
        ),
        "bare": lambda i: bare.update(bare_batches[i % 20]),
    }
    return arms, compile_s


def measure(arms: dict, updates: int, rounds: int) -> dict:
    for i in range(updates):  # warm-up
        for update in arms.values():
            update(i)
    ms = {name: [] for name in arms}
    for _ in range(rounds):
        for name, update in arms.items():
            t0 = time.perf_counter()
            for i in range(updates):
                update(i)
            ms[name].append((time.perf_counter() - t0) / updates * 1e3)
    return {name: statistics.median(v) for name, v in ms.items()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="FetchReach, 2 updates, 1 round")
    parser.add_argument("--threads", type=int, nargs="+", default=None, help="default 1 2")
    parser.add_argument("--updates", type=int, default=None, help="per round (default 40)")
    parser.add_argument("--rounds", type=int, default=None, help="default 12")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    sched = dict(QUICK if args.quick else FULL)
    threads = args.threads or ([1] if args.quick else [1, 2])
    updates = args.updates or (2 if args.quick else 40)
    rounds = args.rounds or (1 if args.quick else 12)
    out = output_dir(args.out, args.quick, "update_paths")
    result = {
        "meta": {**machine_info(), "command": " ".join(["python", *sys.argv])},
        "schedule": {
            "env": sched["env"],
            "batch_size": sched["batch_size"],
            "updates": updates,
            "rounds": rounds,
        },
        "ms_per_update": {},
    }
    arms, result["compile_s"] = make_arms(sched, cycles=3 if not args.quick else 1, seed=args.seed)
    for n in threads:
        torch.set_num_threads(n)
        result["ms_per_update"][str(n)] = medians = measure(arms, updates, rounds)
        print(
            f"threads={n}: "
            + ", ".join(f"{k} {v:.2f} ms" for k, v in medians.items())
            + "; vs bare: "
            + ", ".join(f"{k} {v / medians['bare']:.3f}" for k, v in medians.items() if k != "bare")
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "update_paths.json").write_text(json.dumps(result, indent=2))
    print(f"wrote {out / 'update_paths.json'}")


if __name__ == "__main__":
    main()
