"""Replay sampling throughput for goal-conditioned RL: this project's samplers and their peers.

Usage::

    python benchmarks/sampler_throughput.py                       # 1e5 and 1e6, B 256 / 4096
    python benchmarks/sampler_throughput.py --quick --out /tmp/bench   # CI smoke size
    python benchmarks/sampler_throughput.py --device cuda

The harness: every system of ``sampler_systems.py`` is filled to capacity by one ``extend``,
then timed in interleaved rounds against the gather floor (sampling), one write then one sample
(after a write), and one-episode writes (insert rate); targets, tables, plot and JSON. Method
and results: ``docs/benchmarks.md``. One torch thread unless ``--threads`` says otherwise.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from machine import machine_info, output_dir
from sampler_report import evaluate_targets, plot, print_tables
from sampler_systems import (  # the workload and the systems
    ACTION_DIM,
    BUILDERS,
    GOAL_DIM,
    HER_RATIO,
    INSERT_EPISODES,
    LABELS,
    OBS_DIM,
    ZERO_ENERGY_FRACTION,
    EpisodeSource,
    System,
    SystemUnavailable,
    T,
    build_tdrb_random,
    gather_floor,
    make_frames,
)
from tensordict import TensorDict
from torch.utils import benchmark

# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


class Timer:
    """Seconds per call of a function: ``torch.utils.benchmark.Timer`` at the current torch
    thread count (it synchronises the accelerator at each reading, and pauses the GC)."""

    def __init__(self, min_time: float):
        self.min_time = min_time

    def per_call(self, fn: Callable[[], object], calls: int) -> float:
        timer = benchmark.Timer("fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
        return timer.timeit(calls).mean

    def calls_for(self, fn: Callable[[], object]) -> int:
        """How many calls make one repeat last about ``min_time`` (after a warm-up call)."""
        fn()
        return max(1, min(10_000, math.ceil(self.min_time / self.per_call(fn, 1))))


def measure_sampling(
    systems: dict[str, System], floor, batch_size: int, timer: Timer, repeats: int
) -> dict[str, dict]:
    """Median sampling time of every system over ``repeats`` rounds.

    Each round times every system in turn, each followed by the gather floor, so that systems
    and floor are compared within the same few seconds of a noisy machine.
    """
    gather = lambda: floor(batch_size)  # noqa: E731
    samples = {name: (lambda s=system: s.sample(batch_size)) for name, system in systems.items()}
    calls = {name: timer.calls_for(sample) for name, sample in samples.items()}
    floor_calls = timer.calls_for(gather)
    times = {name: [] for name in systems}
    floor_times = {name: [] for name in systems}
    for _ in range(repeats):
        for name, sample in samples.items():
            times[name].append(timer.per_call(sample, calls[name]))
            floor_times[name].append(timer.per_call(gather, floor_calls))
    return {
        name: {
            "transitions_per_s": batch_size / statistics.median(times[name]),
            "sample_ms": 1e3 * statistics.median(times[name]),
            "floor_transitions_per_s": batch_size / statistics.median(floor_times[name]),
            "time_ratio_to_floor": statistics.median(
                t / f for t, f in zip(times[name], floor_times[name], strict=True)
            ),
            "calls_per_repeat": calls[name],
        }
        for name in systems
    }


def measure_after_write(
    system: System, episodes: EpisodeSource, batch_size: int, timer: Timer, repeats: int
) -> dict:
    """The first sample right after writing one episode vs the sample right after it."""
    sample = lambda: system.sample(batch_size)  # noqa: E731
    first, warm = [], []
    for _ in range(repeats):
        system.write(episodes())
        if system.crashes_after_write:
            try:
                first.append(timer.per_call(sample, 1))
            except Exception as err:  # the known failure is the measurement
                return {"error": f"{type(err).__name__}: {err}"}
        else:
            first.append(timer.per_call(sample, 1))
        warm.append(timer.per_call(sample, 1))
    return {
        "first_ms": 1e3 * statistics.median(first),
        "warm_ms": 1e3 * statistics.median(warm),
        "first_to_warm": statistics.median(f / w for f, w in zip(first, warm, strict=True)),
    }


def measure_insert(
    system: System, reference: System, episodes: EpisodeSource, timer: Timer, repeats: int
) -> dict:
    """Episodes/s of one-episode writes on the full buffer, interleaved with a plain extend."""

    def writes(target: System) -> Callable[[], None]:
        batch = [episodes() for _ in range(INSERT_EPISODES)]
        return lambda: [target.write(ep) for ep in batch]

    times, reference_times = [], []
    for _ in range(repeats):
        times.append(timer.per_call(writes(system), 1))
        reference_times.append(timer.per_call(writes(reference), 1))
    return {
        "episodes_per_s": INSERT_EPISODES / statistics.median(times),
        "plain_extend_episodes_per_s": INSERT_EPISODES / statistics.median(reference_times),
        "ratio_to_plain_extend": statistics.median(
            r / t for t, r in zip(times, reference_times, strict=True)
        ),
    }


def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return None


def _device_bytes(device: torch.device) -> int | None:
    return torch.cuda.memory_allocated(device) if device.type == "cuda" else _rss_bytes()


def build_system(name: str, data: TensorDict) -> tuple[System | None, dict]:
    """Builds and fills one system; returns it (None if unavailable) and its record so far."""
    gc.collect()
    before = _device_bytes(data.device)
    start = time.perf_counter()
    try:
        system = BUILDERS[name](data)
    except SystemUnavailable as reason:
        print(f"  {LABELS[name]}: skipped, {reason}")
        return None, {"skipped": str(reason)}
    fill_s = time.perf_counter() - start
    after = _device_bytes(data.device)
    memory_key = "rss_delta_bytes" if data.device.type == "cpu" else "cuda_delta_bytes"
    print(f"  {LABELS[name]}: filled in {fill_s:.1f}s")
    return system, {
        "config": system.config,
        "fill_s": fill_s,
        "memory": {
            "storage_bytes": system.storage_bytes,
            memory_key: None if before is None else after - before,
        },
        "batches": {},
    }


def measure_writes(
    name: str,
    system: System,
    record: dict,
    reference: System,
    episodes: EpisodeSource,
    batch_sizes: list[int],
    timer: Timer,
    repeats: int,
) -> None:
    """Adds the after-write samples (per batch size) and the insert rate to ``record``."""
    for b in batch_sizes:
        after_write = measure_after_write(system, episodes, b, timer, repeats)
        record["batches"][str(b)]["after_write"] = after_write
        if "error" in after_write:
            print(f"  {LABELS[name]}: sampling after a write raised {after_write['error'][:100]}")
            break
    record["insert"] = measure_insert(system, reference, episodes, timer, repeats)
    if system.crashes_after_write:
        record["note"] = (
            "sampling timed on the full buffer before any further write: "
            "sampling after a write on a full buffer raises (see after_write)"
        )


def metadata(args, device: torch.device) -> dict:
    return {
        **machine_info(),
        "device": str(device),
        "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        "quick": args.quick,
        "repeats": args.repeats,
        "min_time_s": args.min_time,
    }


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="tiny sizes for a smoke test (N=2000, B=64/256, short repeats)",
    )
    parser.add_argument(
        "--sizes",
        type=float,
        nargs="+",
        default=[1e5, 1e6],
        help="buffer sizes in transitions (multiples of 50)",
    )
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 4096])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument(
        "--min-time",
        type=float,
        default=0.2,
        help="seconds per timed repeat (sets the calls per repeat)",
    )
    parser.add_argument("--systems", nargs="+", choices=list(BUILDERS), default=list(BUILDERS))
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (0: torch's default). 1 by default: on a "
        "small shared machine the thread pool's wake-ups make sample times "
        "of a few hundred rows jump from 0.2 ms to 5-50 ms at random",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for sampler_throughput.json and .png (default: "
        "benchmarks/results; with --quick a temporary folder)",
    )
    args = parser.parse_args(argv)
    args.out = output_dir(args.out, args.quick, "sampler_throughput")
    if args.quick:
        args.sizes, args.batch_sizes, args.min_time = [2000], [64, 256], 0.005
    args.sizes = [int(n) for n in args.sizes]
    if any(n % T for n in args.sizes):
        parser.error(f"buffer sizes must be multiples of T={T}")
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(
            f"--device {args.device}: no CUDA device is available "
            f"(torch {torch.__version__}, torch.cuda.is_available() is False)"
        )
    return args


def run_size(n: int, args, timer: Timer, device: torch.device) -> dict[str, dict]:
    """Every system on a buffer of ``n`` transitions; returns their records by name.

    All systems are built first and live together (about 0.3 GB each at 1e6), so that the
    sampling rounds interleave them; the writes (after-write samples, insert rate) come last,
    one system at a time.
    """
    generator = torch.Generator().manual_seed(args.seed)
    data = make_frames(n // T, 0, generator).to(device)
    episodes = EpisodeSource(n // T, generator, device)
    floor = gather_floor(data)
    reference = build_tdrb_random(data)
    systems, records = {}, {}
    for name in args.systems:
        system, records[name] = build_system(name, data)
        if system is not None:
            systems[name] = system
    for b in args.batch_sizes:
        timer.per_call(lambda b=b: (reference.sample(b), floor(b)), 3)  # warm-up
        start = time.perf_counter()
        for name, row in measure_sampling(systems, floor, b, timer, args.repeats).items():
            records[name]["batches"][str(b)] = row
        print(f"  sampling B={b}: {time.perf_counter() - start:.1f}s")
    for name, system in systems.items():
        if system.write is not None:
            measure_writes(
                name,
                system,
                records[name],
                reference,
                episodes,
                args.batch_sizes,
                timer,
                args.repeats,
            )
    return records


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    timer = Timer(args.min_time)
    report = {
        "meta": metadata(args, device),
        "workload": {
            "T": T,
            "obs_dim": OBS_DIM,
            "goal_dim": GOAL_DIM,
            "action_dim": ACTION_DIM,
            "her_ratio": HER_RATIO,
            "zero_energy_fraction": ZERO_ENERGY_FRACTION,
            "buffer_sizes": args.sizes,
            "batch_sizes": args.batch_sizes,
            "insert_episodes_per_repeat": INSERT_EPISODES,
        },
        "systems": {name: LABELS[name] for name in args.systems},
        "results": {name: {} for name in args.systems},
    }
    print(
        f"torch {torch.__version__} threads={torch.get_num_threads()} device={device} "
        f"cpu={report['meta']['cpu_model']}"
    )
    for n in args.sizes:
        print(f"\nbuffer {n} transitions ({n // T} episodes)")
        for name, record in run_size(n, args, timer, device).items():
            report["results"][name][str(n)] = record
    report["targets"] = evaluate_targets(
        report["results"], max(args.sizes), min(args.batch_sizes), max(args.batch_sizes)
    )
    print_tables(report["results"], args.sizes, args.batch_sizes, report["targets"])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sampler_throughput.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(report["results"], args.sizes, args.batch_sizes, args.out / "sampler_throughput.png")
    print(f"\nwrote {args.out / 'sampler_throughput.json'} and sampler_throughput.png")


if __name__ == "__main__":
    main()
