"""Collection workers (recipes/workers.py): local worker processes and Ray actors.

- Real worker data (2 processes, 2 Ray actors), also interleaved step by step, stays apart in
  the sampler: every stored trajectory is one worker's episode, and HER goals come from it.
- The workers act with the learner's current weights.
- ``collector.backend=ray`` end to end on a local Ray cluster that this module starts (loopback,
  2 CPUs): the same logs as the local backend, and the run leaves the cluster as it found it;
  a local instance is on 127.0.0.1 only.
- A worker that dies is named, with the env, and the run stops with a checkpoint; an address
  that does not answer (a local socket that never does) fails at its deadline, naming it; no
  Ray gives an install hint.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from test_recipe import RECIPE, ROOT, TINY, checkpoint, compose, run, scalar
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ebp import EnergyPrioritizedSampler
from torchrl_ebp.rewards import fetch_reward

sys.path.insert(0, str(ROOT / "recipes"))
import agent as recipe_agent  # noqa: E402
import ray_cluster as recipe_ray  # noqa: E402  (recipes/ray_cluster.py)
import utils  # noqa: E402
import workers  # noqa: E402

ray = pytest.importorskip("ray", reason="the [ray] extra is not installed")
# One Ray instance for the module, and `pgrep ray::Collector` must see only this module's
# actors: under `pytest -n 2 --dist loadgroup` every Ray test runs on one worker (docs/testing.md).
pytestmark = pytest.mark.xdist_group("ray")
T = 50  # FetchReach horizon


@pytest.fixture(scope="module")
def ray_cluster():
    """A local 2-CPU Ray cluster on loopback; yields its address (host:port)."""
    recipe_ray.start_local_ray(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        object_store_memory=200 * 2**20,
    )
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def config(*overrides: str):
    return compose("env=fetch_reach", "collector.num_workers=2", *overrides)


def collector_for(cfg, deterministic: bool):
    env = utils.make_env(cfg.env)
    actor, _, exploration, _ = recipe_agent.make_agent(cfg, env, torch.device("cpu"))
    env.close()
    policy = actor if deterministic else exploration
    collector = workers.make_collector(
        cfg, policy, episodes=2, deterministic=deterministic, device=torch.device("cpu")
    )
    return collector, actor


def one_batch(cfg, *, deterministic: bool, seed: int):
    """The first batch of a fresh collector of ``cfg`` (2 episodes per worker), seeded."""
    collector, _ = collector_for(cfg, deterministic=deterministic)
    role = "test" if deterministic else "training"
    try:
        return workers.collect(
            collector, iter(collector), seed=seed, episodes=2, role=role, env_id=cfg.env.id
        )
    finally:
        collector.shutdown()


def steps_by_worker(batch):
    """``[2·E·T]`` worker-contiguous frames -> interleaved step by step, as a ``ParallelEnv``
    flattened in time order would give them."""
    return batch.reshape(2, -1).transpose(0, 1).reshape(-1)


def check_trajectories_stay_apart(rb, episodes: int):
    """Every stored trajectory is one whole episode of one worker; HER goals come from it."""
    index = rb.sampler.trajectory_index
    rows = index.sampleable()
    assert rows.numel() == episodes
    assert bool((index.length[rows] == T).all())
    slots = index.record_slots[rows, :T]  # [episodes, T]
    data = rb.storage[slots.reshape(-1)].reshape(episodes, T)
    # each step continues the previous one: the steps of two workers never mix
    assert torch.equal(data["next", "observation"][:, :-1], data["observation"][:, 1:])
    assert bool((data["collector", "traj_ids"] == data["collector", "traj_ids"][:, :1]).all())
    assert bool(data["next", "done"][:, -1].all()) and not bool(data["next", "done"][:, :-1].any())

    batch = rb.sample(4096)
    record, step = index.slot_record[batch["index"]], index.slot_step[batch["index"]]
    position = (rows.unsqueeze(0) == record.unsqueeze(1)).float().argmax(1)  # [B] into rows
    future = data["next", "achieved_goal"][position]  # [B, T, 3]: goals of its own trajectory
    match = (future == batch["desired_goal"].unsqueeze(1)).all(-1)  # [B, T]
    later = torch.arange(T).unsqueeze(0) >= step.unsqueeze(1)
    relabeled = batch["her_relabeled"].reshape(-1)
    assert relabeled.any() and bool((match & later).any(1)[relabeled].all())


def buffer():
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(10_000),
        sampler=EnergyPrioritizedSampler(reward_fn=fetch_reward, strategy="future"),
    )


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_workers_episodes_stay_apart_and_use_the_current_weights(backend, request):
    """2 workers, 2 batches of 2 episodes each: stored in the recipe's layout and interleaved
    step by step, every trajectory in the sampler is one worker's episode. The test
    collector's actions are the learner's actor on the observations, after its weights
    changed."""
    overrides = []
    if backend == "ray":
        request.getfixturevalue("ray_cluster")
        overrides = ["collector.backend=ray"]
    cfg = config(*overrides)
    collector, actor = collector_for(cfg, deterministic=True)  # no Ray CPUs reserved
    try:
        batches = iter(collector)
        recipe_layout, interleaved = buffer(), buffer()
        for k in range(2):
            with torch.no_grad():
                for p in actor.parameters():
                    p.add_(0.05 * torch.randn_like(p))
            batch = workers.collect(
                collector, batches, seed=k, episodes=4, role="test", env_id=cfg.env.id
            )
            assert torch.allclose(actor(batch.clone())["action"], batch["action"], atol=1e-6)
            # Ray actors number their episodes each from 0, so ids come from the run's counter;
            # then the energy of each episode, as the recipe stores them
            batch = utils.make_energy(cfg.env)(workers.number_episodes(batch, first_id=4 * k))
            recipe_layout.extend(batch)
            interleaved.extend(steps_by_worker(batch))
        check_trajectories_stay_apart(recipe_layout, episodes=8)
        check_trajectories_stay_apart(interleaved, episodes=8)
    finally:
        collector.shutdown()


def reset_goals(env_id: str, seed: int, envs: int) -> set[tuple[float, ...]]:
    """The desired goals of ``envs`` fresh envs at their first reset, seeded along the chain
    ``set_seed`` documents: ``seed`` for the first, then the "next seed" each one returns."""
    from torchrl_ebp import make_goal_env

    goals = set()
    for _ in range(envs):
        env = make_goal_env(env_id, stream_energy=False)
        seed = env.set_seed(seed)
        goals.add(tuple(env.reset()["desired_goal"].tolist()))
        env.close()
    return goals


def test_a_batched_worker_seeds_each_of_its_envs_along_the_set_seed_chain():
    """One in-process worker, ``collector.batch_episodes=true``: its two episodes step together
    in one vector env, and each is the first episode of an env seeded along ``set_seed(31)``'s
    chain, the goals fresh envs seeded that way draw."""
    cfg = compose("env=fetch_reach", "collector.batch_episodes=true")
    batch = one_batch(cfg, deterministic=True, seed=31)
    goals = {tuple(goal.tolist()) for goal in batch.reshape(2, T)["desired_goal"][:, 0]}
    assert goals == reset_goals(cfg.env.id, 31, envs=2)


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_batched_episodes_are_whole_distinct_and_reproducible(backend, request):
    """2 workers of 2 batched episodes: 4 whole episodes with 4 different goals; the same seed
    gives the same episodes again, another seed other ones."""
    overrides = ["collector.batch_episodes=true"]
    if backend == "ray":
        request.getfixturevalue("ray_cluster")
        overrides.append("collector.backend=ray")
    cfg = config(*overrides)
    collector, _ = collector_for(cfg, deterministic=True)
    batches, goals = iter(collector), []
    try:
        for seed in (31, 31, 32):
            batch = workers.collect(
                collector, batches, seed=seed, episodes=4, role="test", env_id=cfg.env.id
            )
            episodes = batch.reshape(4, T)  # each row one episode: it continues step by step
            assert torch.equal(
                episodes["next", "observation"][:, :-1], episodes["observation"][:, 1:]
            )
            goals.append({tuple(goal.tolist()) for goal in episodes["desired_goal"][:, 0]})
    finally:
        collector.shutdown()
    assert len(goals[0]) == 4 and goals[1] == goals[0] and not goals[2] & goals[0]


@pytest.mark.slow
def test_the_placement_log_has_one_line_per_epoch_after_a_resume(tmp_path, ray_cluster):
    """A run killed after logging epoch 3 but before its checkpoint resumes from epoch 1's and
    logs epochs 2 and 3 again: the file keeps one line per epoch, the newest."""
    placed = object.__new__(recipe_ray.PlacedRayCollector)  # only what log_placement reads
    placed.role, placed.workers = "training", [dict(worker=0, node_id="n0")]
    for epoch, digest in [(1, "a"), (2, "b"), (3, "c"), (2, "B"), (3, "C")]:
        placed.learner_digest = digest
        recipe_ray.log_placement(tmp_path, epoch, placed)
    path = tmp_path / "ray_workers.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()]
    logged = [(r["epoch"], r["training"]["learner"]) for r in records]
    assert logged == [(1, "a"), (2, "B"), (3, "C")]
    assert records[0]["driver"]["pid"] == os.getpid()
    # a line cut by a kill is dropped; a resume from epoch 1 on local workers drops 2 and 3
    path.write_text(path.read_text() + '{"epoch": 4, "trai')
    recipe_ray.log_placement(tmp_path, 2)  # no Ray collector
    assert [json.loads(line)["epoch"] for line in path.read_text().splitlines()] == [1]
    assert not path.with_suffix(".jsonl.tmp").exists()


def test_a_ray_worker_without_the_learners_weights_is_named(ray_cluster):
    """Every Ray batch is checked: a worker whose weights are not the learner's (here: the
    learner's changed and no update was sent) stops the run, naming the worker and its node."""
    collector, actor = collector_for(config("collector.backend=ray"), deterministic=True)
    try:
        learner = collector.learner_digest
        assert [w["policy"] for w in collector.workers] == [learner, learner]
        assert {w["node_ip"] for w in collector.workers} == {"127.0.0.1"}
        with torch.no_grad():
            next(actor.parameters())[0, 0] += 0.5  # one weight of the learner's actor
        stale = r"test worker {} \(node \w+ at 127\.0\.0\.1, pid \d+\) holds policy weights {}"
        with pytest.raises(RuntimeError) as raised:
            collector.check_weights()
        message = str(raised.value)
        assert re.search(stale.format(0, learner), message), message
        assert re.search(stale.format(1, learner), message), message
        assert message.endswith("the weight update did not reach it.")
        assert collector.learner_digest != learner
        collector.update_policy_weights_()  # sent: now every worker holds the new weights
        assert [w["policy"] for w in collector.check_weights()] == [collector.learner_digest] * 2
    finally:
        collector.shutdown()


def test_the_recipe_adds_the_energy_the_streaming_env_transform_computes():
    """The recipe's envs carry no energy transform; ``utils.make_energy`` on a cycle's numbered
    episodes gives, step by step, what ``make_goal_env``'s streaming transform gives on the same
    episodes (same seeds, same actions)."""
    from torchrl_ebp import make_goal_env

    cfg = compose("env=fetch_reach", "collector.num_workers=1")  # goal: the moving gripper
    batch = one_batch(cfg, deterministic=False, seed=11)
    assert ("next", "trajectory_energy") not in batch.keys(True)
    batch = utils.make_energy(cfg.env)(workers.number_episodes(batch, first_id=0))
    streamed = make_goal_env(cfg.env.id)  # the env transform, preset of the same env
    streamed.set_seed(11)
    replay = []
    for episode in batch.reshape(2, T).unbind(0):
        td = streamed.reset()
        assert torch.equal(td["observation"], episode[0]["observation"])
        for action in episode["action"]:
            td = streamed.step(td.set("action", action))
            replay.append(td["next"].select("transition_energy", "trajectory_energy"))
            td = streamed.step_mdp(td)
    streamed.close()
    replay = torch.stack(replay)
    for key in ("transition_energy", "trajectory_energy"):
        torch.testing.assert_close(batch["next", key], replay[key], rtol=1e-5, atol=1e-6)
    ends = batch["next", "trajectory_energy"].reshape(2, T)[:, -1]
    assert bool((ends > 0).all())  # the gripper moves: energy in each episode


def test_updates_per_cycle_scales_with_workers_or_follows_utd_ratio():
    assert utils.updates_per_cycle(compose("collector.num_workers=1")) == 40
    assert utils.updates_per_cycle(compose("collector.num_workers=3")) == 120  # SPEC §4, per worker
    ratio = compose("env=fetch_reach", "collector.num_workers=2", "collector.utd_ratio=0.25")
    assert utils.updates_per_cycle(ratio) == 50  # 0.25 x 2 workers x 2 episodes x 50 steps


def test_split_cycle_divides_the_cycle_and_the_epoch_among_the_workers():
    """collector.split_cycle=true: 6 episodes, 9 test episodes and 30 updates a cycle / epoch in
    all, whatever the number of workers (3 workers: 2 and 3 episodes each); false: per worker."""
    split = compose(
        "env=fetch_reach",
        "collector.num_workers=3",
        "collector.split_cycle=true",
        "episodes_per_cycle=6",
        "eval_episodes=9",
        "batches=30",
    )
    assert utils.worker_episodes(split, "episodes_per_cycle") == 2
    assert utils.worker_episodes(split, "eval_episodes") == 3
    assert utils.cycle_episodes(split) == 6 and utils.cycle_episodes(split, "eval_episodes") == 9
    assert utils.updates_per_cycle(split) == 30
    split.collector.utd_ratio = 0.05  # per env step of the cycle's 6 x 50
    assert utils.updates_per_cycle(split) == 15
    per_worker = compose(
        "env=fetch_reach", "collector.num_workers=3", "episodes_per_cycle=6", "batches=30"
    )
    assert utils.worker_episodes(per_worker, "episodes_per_cycle") == 6
    assert utils.cycle_episodes(per_worker) == 18 and utils.updates_per_cycle(per_worker) == 90


@pytest.mark.slow
def test_split_cycle_runs_the_one_worker_schedule_on_two_workers(tmp_path):
    """Two workers, split_cycle=true, 2 episodes and 4 updates a cycle: the logged env steps and
    updates are the one-worker run's (3 cycles: 300 steps, 12 updates), the test episodes 2."""
    run_dir = tmp_path / "split"
    args = ["env=fetch_reach", "epochs=1", "cycles=3", "batches=4", "eval_episodes=2"]
    out = run(
        *args,
        "buffer_size=5000",
        "collector.num_workers=2",
        "collector.split_cycle=true",
        f"run_dir={run_dir}",
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert scalar(run_dir, "progress/env_steps") == [(300, 300.0)]
    assert scalar(run_dir, "progress/updates") == [(300, 12.0)]
    assert scalar(run_dir, "buffer/transitions") == [(300, 300.0)]
    success = scalar(run_dir, "test/success")[0][1]
    assert success in (0.0, 0.5, 1.0)  # the mean of 2 test episodes


@pytest.mark.parametrize(
    "override, message",
    [
        ("collector.num_workers=0", "collector.num_workers=0"),
        ("collector.backend=mpi", "collector.backend='mpi'"),
        ("collector.utd_ratio=-1", "collector.utd_ratio=-1"),
        ("ray.spread=yes", "ray.spread='yes': expected true or false"),
        ("collector.batch_episodes=2", "collector.batch_episodes=2: expected true or false"),
        ("collector.split_cycle=1", "collector.split_cycle=1: expected true or false"),
        ("collector.tensor_policy=on", "collector.tensor_policy='on': expected true or false"),
        (
            ["collector.split_cycle=true", "collector.num_workers=2", "episodes_per_cycle=3"],
            "episodes_per_cycle=3 with collector.split_cycle=true and collector.num_workers=2",
        ),
        (
            [
                "collector.split_cycle=true",
                "collector.num_workers=4",
                "episodes_per_cycle=8",
                "eval_episodes=10",
            ],
            "eval_episodes=10 with collector.split_cycle=true and collector.num_workers=4",
        ),
    ],
)
def test_bad_collector_keys_name_the_key(override, message):
    overrides = [override] if isinstance(override, str) else override
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        workers.check_collector_config(compose(*overrides))


# ---- Ray end to end --------------------------------------------------------------------------


def csv_files(run_dir: Path) -> set[str]:
    return {str(p.relative_to(run_dir)) for p in (run_dir / "scalars").rglob("*.csv")}


@pytest.mark.slow
def test_ray_backend_runs_the_recipe_and_leaves_the_cluster_as_it_was(tmp_path, ray_cluster):
    """The same logs as the local backend; a local run resumes on Ray; no actor is left."""
    args = ["env=fetch_reach", "epochs=1", "collector.num_workers=2", *TINY]
    local, remote = tmp_path / "local", tmp_path / "ray"
    assert run(*args, f"run_dir={local}").returncode == 0
    out = run(*args, "collector.backend=ray", f"ray.address={ray_cluster}", f"run_dir={remote}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert csv_files(remote) == csv_files(local)
    assert (remote / "checkpoint.pt").is_file()
    # a run started locally continues on the cluster
    on_ray = ["collector.backend=ray", f"ray.address={ray_cluster}", "epochs=2"]
    resumed = run(*(a for a in args if a != "epochs=1"), *on_ray, f"resume={local}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert [epoch for _, epoch in scalar(local, "progress/epoch")] == [1.0, 2.0]
    deadline = time.monotonic() + 30  # the run's actors are gone: all CPUs are free again
    while ray.available_resources().get("CPU", 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert ray.available_resources().get("CPU", 0) == 2


def test_ray_workers_that_do_not_fit_the_cluster_fail_instead_of_waiting(ray_cluster):
    cfg = config("collector.backend=ray", "collector.num_workers=3")
    with pytest.raises(RuntimeError, match="needs 3 free Ray CPUs.*has 2"):
        collector_for(cfg, deterministic=False)


def test_ray_backend_refuses_a_learner_off_the_cpu():
    cfg = config("collector.backend=ray")
    env = utils.make_env(cfg.env)
    actor, *_ = recipe_agent.make_agent(cfg, env, torch.device("cpu"))
    env.close()
    with pytest.raises(ValueError, match="needs the learner on the CPU"):
        workers.make_collector(
            cfg, actor, episodes=1, deterministic=True, device=torch.device("cuda")
        )


# ---- faults -----------------------------------------------------------------------------------


def start_and_kill_workers(args: list[str], find_workers) -> tuple[subprocess.Popen, str]:
    """Starts the recipe, kills workers of it after its first cycle, returns the output."""
    proc = subprocess.Popen(
        [sys.executable, str(RECIPE), *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    seen = ""
    while "| 1/" not in seen:  # the first cycle is done and checkpointable
        chunk = proc.stdout.read(1)
        assert chunk, f"the run ended before its first cycle: {seen[-2000:]}"
        seen += chunk
    for pid in find_workers(proc.pid):
        os.kill(pid, signal.SIGKILL)
    return proc, seen + proc.communicate(timeout=180)[0]


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_dead_worker_is_named_and_the_run_stops_with_a_checkpoint(tmp_path, backend, request):
    run_dir = tmp_path / "run"
    args = ["env=fetch_reach", "epochs=2", "cycles=50", "batches=2", "eval_episodes=2"]
    args += ["buffer_size=20000", "collector.num_workers=2", f"run_dir={run_dir}"]
    if backend == "ray":
        args += ["collector.backend=ray", f"ray.address={request.getfixturevalue('ray_cluster')}"]

        def find_workers(pid):  # every actor of the run (Ray may reuse older worker processes)
            out = subprocess.run(["pgrep", "-f", "ray::Collector"], capture_output=True, text=True)
            return [int(p) for p in out.stdout.split()]
    else:

        def find_workers(pid):  # processes are spawned in order: training 0, 1, test 0, 1
            spawned = [c for c in children(pid) if "spawn_main" in cmdline(c)]
            return [spawned[1]]

    proc, output = start_and_kill_workers(args, find_workers)
    assert proc.returncode == 1, output[-3000:]
    assert "training collector: worker" in output and "died while running FetchReach-v4" in output
    if backend == "local":
        assert "training collector: worker 1 (pid" in output and "exit code -9" in output
    assert f"continue with resume={run_dir}" in output
    state = checkpoint(run_dir)["progress"]
    assert state["epoch"] == 0 and state["cycle"] >= 1


@pytest.fixture
def silent_listener():
    """``127.0.0.1:PORT`` of a socket that listens and never accepts or answers: the TCP
    connect succeeds through the backlog, any handshake then waits for ever."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen(8)
        yield f"127.0.0.1:{sock.getsockname()[1]}"


@pytest.fixture
def chatty_listener():
    """``127.0.0.1:PORT`` of a server that answers every connection with an HTTP/1.1 line."""
    import socket
    import threading

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(8)

    def serve():
        try:
            conn, _ = sock.accept()
        except OSError:  # closed by the fixture
            return
        with conn:
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n")

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    yield f"127.0.0.1:{sock.getsockname()[1]}"
    sock.close()
    thread.join(5)


def test_a_ray_address_that_never_answers_fails_at_its_deadline(silent_listener):
    address = f"ray.address={silent_listener}"
    cfg = compose("collector.backend=ray", address, "ray.connect_timeout_s=1")
    with pytest.raises(
        ConnectionError,
        match=rf"ray.address='{silent_listener}': no Ray head answered within 1 s \(TimeoutError",
    ):
        recipe_ray.connect_ray(cfg)


def test_a_ray_address_that_is_no_ray_head_or_refuses_is_named(chatty_listener):
    cfg = compose("collector.backend=ray", f"ray.address={chatty_listener}")
    with pytest.raises(
        ConnectionError, match=rf"ray.address='{chatty_listener}'.*not an HTTP/2 \(gRPC\)"
    ):
        recipe_ray.connect_ray(cfg)
    with pytest.raises(ConnectionError, match=r"ray.address='127.0.0.1:1'.*ray start --head"):
        recipe_ray.connect_ray(compose("collector.backend=ray", "ray.address=127.0.0.1:1"))
    with pytest.raises(ValueError, match="ray.address='nohost'.*host:port"):
        recipe_ray.connect_ray(compose("collector.backend=ray", "ray.address=nohost"))


def test_a_local_ray_instance_is_on_loopback_without_usage_stats(ray_cluster):
    """The recipe's local instance (``ray.address=null``, via ``recipe_ray.start_local_ray``, as
    the fixture) advertises and binds 127.0.0.1 only; usage stats are off."""
    import ipaddress

    from ray._common.usage import usage_lib

    host = ray_cluster.rpartition(":")[0]
    assert ipaddress.ip_address(host).is_loopback, ray_cluster
    nodes = {node["NodeManagerAddress"] for node in ray.nodes()}
    assert all(ipaddress.ip_address(ip).is_loopback for ip in nodes), nodes
    assert not usage_lib.usage_stats_enabled()


def test_ray_backend_without_ray_gives_an_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(RuntimeError, match=r"pip install -e '\.\[ray\]'"):
        recipe_ray.connect_ray(compose("collector.backend=ray"))
