"""The report of ``sampler_throughput.py``: the issue's targets as ratios measured in one run,
the tables it prints and its plot."""

from __future__ import annotations

from pathlib import Path

from sampler_systems import (  # the workload and the systems
    LABELS,
    PROJECT_SYSTEMS,
)


def _get(results: dict, system: str, n: int, *path):
    value = results.get(system, {}).get(str(n), {})
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def evaluate_targets(results: dict, n: int, small_b: int, large_b: int) -> list[dict]:
    """The issue's targets, for each of the project's systems, at buffer n."""
    targets = []
    for system in PROJECT_SYSTEMS:
        for target, op, threshold, value in target_rows(results, system, n, small_b, large_b):
            targets.append(
                {
                    "target": target,
                    "op": op,
                    "threshold": threshold,
                    "value": value,
                    "status": target_status(op, threshold, value),
                }
            )
    return targets


def target_rows(results: dict, system: str, n: int, small_b: int, large_b: int) -> list[tuple]:
    """``(target, op, threshold, value)`` of one system: throughput against the peers at
    ``small_b``, the gather floor at ``large_b``, the first sample after a write, inserts."""

    def vs(peer):  # throughput ratio to a peer at small_b
        ours = _get(results, system, n, "batches", str(small_b), "transitions_per_s")
        theirs = _get(results, peer, n, "batches", str(small_b), "transitions_per_s")
        return None if ours is None or theirs is None else ours / theirs

    label = f"{LABELS[system]} N={n}"
    after_write = _get(results, system, n, "batches", str(small_b), "after_write", "first_to_warm")
    return [
        (
            f"{label} B={small_b}: throughput vs TorchRL HERReplayBuffer",
            ">=",
            2.0,
            vs("torchrl_her"),
        ),
        (f"{label} B={small_b}: throughput vs SB3 HerReplayBuffer", ">=", 10.0, vs("sb3_her")),
        (f"{label} B={small_b}: throughput vs TDRB+RandomSampler", ">=", 0.8, vs("tdrb_random")),
        (
            f"{label} B={small_b}: throughput vs TDRB+RandomSampler on the same storage",
            "info",
            None,
            vs("tdrb_index_select"),
        ),
        (
            f"{label} B={large_b}: sample time vs gather floor",
            "<=",
            3.0,
            _get(results, system, n, "batches", str(large_b), "time_ratio_to_floor"),
        ),
        (f"{label} B={small_b}: first sample after a write vs warm", "<=", 2.0, after_write),
        (
            f"{label}: insert rate vs plain TDRB extend",
            ">=",
            0.8,
            _get(results, system, n, "insert", "ratio_to_plain_extend"),
        ),
    ]


def target_status(op: str, threshold, value) -> str:
    if threshold is None:
        return "info"  # no target: shown beside the targets
    if value is None:
        return "N/A"
    met = value >= threshold if op == ">=" else value <= threshold
    return "PASS" if met else "MISS"


def print_tables(results: dict, sizes: list[int], batch_sizes: list[int], targets: list[dict]):
    header = (
        f"{'system':34s} {'N':>8s} {'B':>5s} {'trans/s':>10s} {'xfloor':>7s} {'ms':>8s} "
        f"{'1st/wrt':>8s} {'warm':>7s} {'ins ep/s':>9s} {'xplain':>7s} {'RSS MB':>7s}"
    )
    print("\n" + header + "\n" + "-" * len(header))
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    for n in sizes:
        for name, label in LABELS.items():
            record = results.get(name, {}).get(str(n), {})
            if "skipped" in record:
                print(f"{label:34s} {n:8d} skipped: {record['skipped']}")
                continue
            memory = record.get("memory", {})
            mem = memory.get("rss_delta_bytes", memory.get("cuda_delta_bytes"))
            for b in batch_sizes:
                row = record.get("batches", {}).get(str(b), {})
                after = row.get("after_write", {})
                insert = record.get("insert", {})
                print(
                    f"{label:34s} {n:8d} {b:5d} {fmt(row.get('transitions_per_s'), '10.3g')} "
                    f"{fmt(row.get('time_ratio_to_floor'), '7.2f')} "
                    f"{fmt(row.get('sample_ms'), '8.3f')} "
                    f"{'   crash' if 'error' in after else fmt(after.get('first_ms'), '8.3f')} "
                    f"{fmt(after.get('warm_ms'), '7.3f')} "
                    f"{fmt(insert.get('episodes_per_s'), '9.4g')} "
                    f"{fmt(insert.get('ratio_to_plain_extend'), '7.2f')} "
                    f"{fmt(None if mem is None else mem / 2**20, '7.0f')}"
                )
    print(
        "\ntrans/s: sampled transitions per second (median); xfloor: sample time / gather-floor "
        "time;\n1st/wrt: first sample after writing one episode (ms); warm: the next sample (ms);"
        "\nins ep/s: one-episode writes per second on the full buffer; xplain: vs TDRB extend."
    )
    print(f"\n{'target':82s} {'value':>8s} {'need':>8s} status")
    for t in targets:
        need = "-" if t["threshold"] is None else t["op"] + format(t["threshold"], "g")
        print(f"{t['target']:82s} {fmt(t['value'], '8.2f')} {need:>8s} {t['status']}")


def plot(results: dict, sizes: list[int], batch_sizes: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        len(sizes),
        len(batch_sizes),
        squeeze=False,
        figsize=(5.5 * len(batch_sizes), 4.2 * len(sizes)),
    )
    names = list(LABELS)
    colors = [
        "tab:red" if n in PROJECT_SYSTEMS else "tab:gray" if n == "gather_floor" else "tab:blue"
        for n in names
    ]
    for row, n in enumerate(sizes):
        for col, b in enumerate(batch_sizes):
            ax = axes[row][col]
            values = [
                _get(results, name, n, "batches", str(b), "transitions_per_s") or 0.0
                for name in names
            ]
            bars = ax.barh(range(len(names)), values, color=colors)
            for bar, name, value in zip(bars, names, values, strict=True):
                ratio = _get(results, name, n, "batches", str(b), "time_ratio_to_floor")
                text = " not measured" if not value else f" {value:.3g}/s, {ratio:.1f}x floor time"
                ax.text(
                    bar.get_width(),
                    bar.get_y() + bar.get_height() / 2,
                    text,
                    va="center",
                    fontsize=7,
                )
            ax.set_yticks(range(len(names)), [LABELS[name] for name in names], fontsize=8)
            ax.invert_yaxis()
            ax.set_title(f"buffer {n:.0e} transitions, batch {b}", fontsize=10)
            ax.set_xlabel("sampled transitions / s (median)")
            ax.set_xlim(0, 1.7 * max(values) if max(values) > 0 else 1)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
