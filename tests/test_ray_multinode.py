"""Multi-node Ray on one machine: ``ray.cluster_utils.Cluster`` starts a head and two worker
nodes on 127.0.0.1, each with its own raylet and object store, and the recipe joins it.

- With ``ray.spread=true`` the two training workers run one on each worker node (nodes of 2
  CPUs, so packing both on one would also fit), the learner in the driver on the head (which has
  no CPU for workers), and every epoch's record shows the learner's weights on every worker.
- A worker node removed mid-run stops the run with a message naming the worker and the node,
  leaving the checkpoint of the last whole cycle; ``resume=`` with ``collector.num_workers=1``
  continues on the node that is left, and the logs hold every epoch once, every cycle's steps
  counted once.
- The cluster commands of ``docs/recipe.md``, as written there (loopback substitutions below),
  run end to end in a network and PID namespace this test creates: its only interface is
  loopback, and ``ray stop`` there sees none of this machine's other Ray processes.

Every node listens on 127.0.0.1; Ray's usage stats are off; the nodes' temp dirs are private.
"""

from __future__ import annotations

import json
import os
import re
import selectors
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_recipe import RECIPE, ROOT, TINY, checkpoint, run, scalar

sys.path.insert(0, str(ROOT / "recipes"))
import ray_cluster as recipe_ray  # noqa: E402  (recipes/ray_cluster.py)

pytest.importorskip("ray", reason="the [ray] extra is not installed")
from ray.cluster_utils import Cluster  # noqa: E402

# Every test here starts a multi-node Ray cluster; on the Ray tests' xdist worker (test_workers).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray")]

LOOPBACK = "127.0.0.1"


@pytest.fixture
def cluster(request):
    """A head without CPUs and two worker nodes of ``request.param`` CPUs (default 2)."""
    with recipe_ray.loopback_cluster(cpus_per_node=getattr(request, "param", 2)) as cluster:
        yield cluster


@pytest.fixture
def ray_env():
    """A private, short Ray temp dir and no usage stats (``recipe_ray.private_ray_env``)."""
    with recipe_ray.private_ray_env() as temp:
        yield temp


def on_cluster(cluster: Cluster, run_dir: Path, *overrides: str) -> list[str]:
    return [
        "env=fetch_reach",
        "collector.backend=ray",
        f"ray.address={cluster.address}",
        f"run_dir={run_dir}",
        *overrides,
    ]


def placement(run_dir: Path) -> list[dict]:
    lines = (run_dir / "ray_workers.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def test_spread_workers_run_on_the_worker_nodes_with_the_learners_weights(tmp_path, cluster):
    run_dir = tmp_path / "run"
    args = on_cluster(cluster, run_dir, "epochs=2", *TINY, "collector.num_workers=2")
    out = run(*args, "ray.spread=true")
    assert out.returncode == 0, out.stderr[-3000:]
    records = placement(run_dir)
    assert [record["epoch"] for record in records] == [1, 2]
    worker_nodes = {node.node_id for node in cluster.worker_nodes}
    for record in records:
        assert record["driver"]["node_id"] == cluster.head_node.node_id  # learner and buffer
        training = record["training"]
        assert sorted(w["worker"] for w in training["workers"]) == [0, 1]
        assert {w["node_id"] for w in training["workers"]} == worker_nodes  # one on each
        assert {w["node_ip"] for w in training["workers"]} == {LOOPBACK}
        assert len({w["pid"] for w in training["workers"]}) == 2
        assert [w["policy"] for w in training["workers"]] == [training["learner"]] * 2
        assert [w["policy"] for w in record["test"]["workers"]] == [record["test"]["learner"]] * 2
    # the weights changed between the epochs, and each epoch's reached the workers
    assert records[0]["training"]["learner"] != records[1]["training"]["learner"]


def start_and_wait_for_a_cycle(args: list[str], within: float = 600):
    """Starts the recipe and returns ``(proc, output so far)`` once its first cycle is done;
    fails (killing it) if that takes longer than ``within`` seconds."""
    proc = subprocess.Popen(
        [sys.executable, str(RECIPE), *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    seen, deadline = b"", time.monotonic() + within
    with selectors.DefaultSelector() as selector:
        selector.register(proc.stdout, selectors.EVENT_READ)
        while b"| 1/" not in seen:  # the first cycle is done and checkpointable
            if not selector.select(timeout=max(deadline - time.monotonic(), 0)):
                proc.kill()
                pytest.fail(f"no first cycle within {within:g} s: {seen[-2000:]!r}")
            chunk = os.read(proc.stdout.fileno(), 4096)  # unbuffered: select sees all of it
            assert chunk, f"the run ended before its first cycle: {seen[-2000:]!r}"
            seen += chunk
    return proc, seen.decode(errors="replace")


@pytest.mark.parametrize("cluster", [1], indirect=True)  # 1 CPU a node: a worker on each
def test_a_lost_node_is_named_and_the_run_resumes_on_the_nodes_left(tmp_path, cluster):
    run_dir = tmp_path / "run"
    schedule = ["cycles=10", "batches=2", "eval_episodes=2", "buffer_size=20000"]
    args = on_cluster(cluster, run_dir, "epochs=2", *schedule, "collector.num_workers=2")
    proc, seen = start_and_wait_for_a_cycle(args)
    try:
        lost = sorted(cluster.worker_nodes, key=lambda node: node.node_id)[0]
        cluster.remove_node(lost)
        output = seen + proc.communicate(timeout=600)[0].decode(errors="replace")
    finally:
        proc.kill()  # a no-op once it has exited
    assert proc.returncode == 1, output[-3000:]
    message = re.search(
        r"training collector: worker (\d) \(actor \w+ on node (\w+) at ([\d.]+)"
        r", which left the cluster\) died while running FetchReach-v4",
        output,
    )
    assert message, output[-3000:]
    assert message[2] == lost.node_id and message[3] == LOOPBACK
    assert f"continue with resume={run_dir}" in output
    state = checkpoint(run_dir)["progress"]
    assert state["epoch"] == 0 and state["cycle"] >= 1
    done = state["cycle"]  # whole cycles of 2 workers, stored before the loss

    resumed = run(*args[:-1], "collector.num_workers=1", f"resume={run_dir}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert [epoch for _, epoch in scalar(run_dir, "progress/epoch")] == [1.0, 2.0]
    steps = [value for _, value in scalar(run_dir, "progress/env_steps")]
    per_worker_cycle = 2 * 50  # episodes_per_cycle × T
    first = done * 2 * per_worker_cycle + (10 - done) * per_worker_cycle
    assert steps == [first, first + 10 * per_worker_cycle]
    survivor = next(iter(cluster.worker_nodes)).node_id
    workers = [record["training"]["workers"] for record in placement(run_dir)]
    assert [[w["node_id"] for w in epoch] for epoch in workers] == [[survivor], [survivor]]


# ---- the documented commands ------------------------------------------------------------------


def documented_cluster_commands() -> list[str]:
    """The bash block after the ``cluster-commands`` marker of docs/recipe.md, one command a
    line (continuations joined, comments dropped)."""
    text = (ROOT / "docs" / "recipe.md").read_text()
    block = text.split("<!-- cluster-commands", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    joined = re.sub(r"\\\s*#[^\n]*\n|\\\n", " ", block)  # a comment may follow the backslash
    commands = [line.split("#", 1)[0].strip() for line in joined.splitlines()]
    return [" ".join(command.split()) for command in commands if command]


def test_the_documented_commands_are_ray_start_twice_the_recipe_and_ray_stop():
    commands = documented_cluster_commands()
    assert [command.split()[:2] for command in commands] == [
        ["ray", "start"],
        ["ray", "start"],
        ["python", "recipes/ddpg_her_ebp.py"],
        ["ray", "stop"],
    ]
    assert "--head" in commands[0] and "--address=HEAD_IP:6379" in commands[1]
    assert "ray.address=auto" in commands[2] and "collector.backend=ray" in commands[2]


def namespace_available() -> bool:
    probe = ["unshare", "-rnpf", "--mount-proc", "ip", "link", "set", "lo", "up"]
    try:
        return subprocess.run(probe, capture_output=True, timeout=30).returncode == 0
    except (FileNotFoundError, subprocess.TimeoutExpired):
        return False


@pytest.mark.skipif(not namespace_available(), reason="no user/network/PID namespaces here")
def test_the_documented_cluster_commands_run_end_to_end_on_loopback(tmp_path, ray_env):
    """Substitutions, all for loopback or size: the port, HEAD_IP = 127.0.0.1, one CPU a node
    (and the head's IP given), 2 workers, FetchReach for one tiny epoch in ``tmp_path``."""
    port = 20000 + os.getpid() % 20000  # in the namespace no other process holds it
    head, worker, recipe, stop = documented_cluster_commands()
    head = f"{head.replace('6379', str(port))} --node-ip-address={LOOPBACK} --num-cpus=1"
    worker = worker.replace("HEAD_IP:6379", f"{LOOPBACK}:{port}") + " --num-cpus=1"
    run_dir = tmp_path / "run"
    recipe = recipe.replace("env=fetch_push", "env=fetch_reach").replace(
        "collector.num_workers=19", "collector.num_workers=2"
    )
    recipe += " " + " ".join(["epochs=1", *TINY, f"run_dir={run_dir}"])
    script = " && ".join(["ip link set lo up", head, worker, recipe, stop])
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}:{env['PATH']}"  # this venv's python and ray
    out = subprocess.run(
        ["unshare", "-rnpf", "--mount-proc", "--kill-child", "bash", "-c", script],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    [record] = placement(run_dir)
    training = record["training"]["workers"]
    assert len({w["node_id"] for w in training}) == 2  # ray.spread: one on each node
    assert record["driver"]["node_id"] in {w["node_id"] for w in training}  # the head's CPU
    assert {w["node_ip"] for w in training} == {LOOPBACK}
    assert "Stopped all" in out.stdout + out.stderr
