"""The Ray side of ``ddpg_her_ebp.py`` (``collector.backend=ray``): start a local instance
bound to loopback or join ``ray.address``, with a deadline and a clear error instead of a hang;
and :class:`PlacedRayCollector`, TorchRL's ``RayCollector`` that knows on which node each worker
runs and checks after every batch that the learner's weights reached it.
Every private Ray name is touched in ``_ray_on_loopback`` and checked by ``_check_ray_constants``.
"""

from __future__ import annotations

import hashlib
import ipaddress
import json
import math
import os
import shutil
import signal
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from omegaconf import DictConfig
from tensordict import TensorDict
from torch import nn
from torchrl.collectors.distributed import RayCollector

RAY_HINT = "collector.backend=ray needs Ray: pip install -e '.[ray]' (ray==2.61.0)"
LOOPBACK = "127.0.0.1"  # where a local Ray instance (ray.address=null) binds


@contextmanager
def _deadline(seconds: float, what: str):
    """Raises ``TimeoutError(what)`` if the block runs longer than ``seconds`` (main thread)."""

    def expire(signum, frame):
        raise TimeoutError(what)

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def connect_ray(cfg: DictConfig) -> None:
    """Starts or joins the Ray cluster of ``ray.address``.

    ``null`` starts a local instance with a CPU per training worker, bound to loopback
    (127.0.0.1: its GCS, raylet and object store are reachable from this machine only);
    ``auto`` joins the cluster that ``ray start --head`` started on this machine (or
    ``RAY_ADDRESS``); ``host:port`` joins that head. An address that does not answer within
    ``ray.connect_timeout_s`` fails with the address in the message. Ray's usage-stats reporter
    is off unless ``RAY_USAGE_STATS_ENABLED`` is set.
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # read when a head starts
    try:
        import ray
    except ModuleNotFoundError as err:
        raise RuntimeError(f"{RAY_HINT}; it is not installed.") from err
    address, timeout = cfg.ray.address, float(cfg.ray.connect_timeout_s)
    need = cfg.collector.num_workers * cfg.ray.cpus_per_worker
    init = dict(include_dashboard=False, log_to_driver=False, logging_level="warning")
    if address is None:
        start_local_ray(num_cpus=max(math.ceil(need), 1), **init)
        return
    if address != "auto":
        host, _, port = str(address).rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(
                f"ray.address={address!r}: expected host:port (the head's GCS port, 6379 by "
                "default), auto, or null for a local instance."
            )
        try:
            _check_grpc_server(host, int(port), timeout)
        except OSError as err:  # refused, unreachable, or silent (TimeoutError)
            raise ConnectionError(
                f"ray.address={address!r}: no Ray head answered within {timeout:g} s "
                f"({type(err).__name__}: {err}). Start one with `ray start --head --port={port}` "
                "on that node, or fix the address."
            ) from err
    loopback = address != "auto" and _is_loopback(host)
    if loopback:  # checked outside the try below, which would word it as a connection error
        _check_ray_constants()
    try:
        with _deadline(timeout, f"no answer within {timeout:g} s"), _ray_on_loopback(loopback):
            ray.init(address=address, **init)
    except Exception as err:  # ConnectionError, a timeout, or an RPC error of a non-Ray peer
        ray.shutdown()
        raise ConnectionError(
            f"ray.address={address!r}: {type(err).__name__}: {err}. Is a Ray head running "
            "there? Start one with `ray start --head`, or set ray.address=null for a local "
            "instance."
        ) from err


def start_local_ray(**init) -> None:
    """``ray.init(**init)`` of a local instance whose GCS, raylet and workers listen on and
    advertise 127.0.0.1 only."""
    import ray

    _check_ray_constants()
    with _ray_on_loopback():
        ray.init(_node_ip_address=LOOPBACK, **init)


@contextmanager
def _ray_on_loopback(active: bool = True):
    """Keeps ``ray.init`` on loopback inside the block: a local instance's node address, or
    a head's address (``127.0.0.1:port``) that a driver joins.

    Ray 2.61 replaces a loopback address by this host's interface address
    (``resolve_ip_for_localhost``) unless multi-node clusters are off
    (``ray._private.ray_constants.ENABLE_RAY_CLUSTER``, read at call time), so they are turned
    off for the block. This is the one place that touches it; ``tests/test_workers.py`` checks
    that a local instance is on loopback and that a recipe joins one there.
    """
    if not active:
        yield
        return
    from ray._private import ray_constants

    previous, ray_constants.ENABLE_RAY_CLUSTER = ray_constants.ENABLE_RAY_CLUSTER, False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = previous


@contextmanager
def private_ray_env(**extra: str):
    """Sets, for the block, what every Ray process started in it inherits: a temp dir of its
    own (short, for Ray's socket paths, which must fit 107 bytes; ``ray.address=auto`` then
    finds only the cluster started there), no usage stats, and ``extra``. Yields the temp dir;
    restores the environment and removes the dir at the end."""
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    env = dict(RAY_TMPDIR=temp, RAY_USAGE_STATS_ENABLED="0", **extra)
    saved = {key: os.environ.get(key) for key in env}
    os.environ.update(env)
    try:
        yield temp
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        shutil.rmtree(temp, ignore_errors=True)


@contextmanager
def loopback_cluster(cpus_per_node: int, nodes: int = 2, store_mib: int = 100):
    """A several-node Ray cluster on this machine, for tests and benchmarks: a head without
    CPUs (the driver's node) and ``nodes`` worker nodes of ``cpus_per_node`` CPUs, each its own
    raylet and object store (``ray.cluster_utils.Cluster``), all on 127.0.0.1. Yields the
    ``Cluster``; shut down, with its private temp dir, at the end.

    Every node and driver started in the block inherits :func:`private_ray_env` and no lookup
    of this host's interface address (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``).
    """
    from ray.cluster_utils import Cluster

    node = dict(node_ip_address=LOOPBACK, object_store_memory=store_mib * 2**20)
    with private_ray_env(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0"):
        with _ray_on_loopback():
            cluster = Cluster(
                initialize_head=True,
                head_node_args=dict(num_cpus=0, include_dashboard=False, **node),
                enable_token_auth=False,  # no ~/.ray/auth_token written; ports on loopback
            )
        try:
            with _ray_on_loopback():
                for _ in range(nodes):
                    cluster.add_node(num_cpus=cpus_per_node, **node)
                cluster.wait_for_nodes()
            yield cluster
        finally:
            cluster.shutdown()


def _check_ray_constants() -> None:
    """The one private Ray name this module touches (:func:`_ray_on_loopback`) must exist."""
    import ray
    from ray._private import ray_constants

    if not hasattr(ray_constants, "ENABLE_RAY_CLUSTER"):
        raise RuntimeError(
            f"ray {ray.__version__} has no ray._private.ray_constants.ENABLE_RAY_CLUSTER: "
            "recipes/ray_cluster.py cannot keep Ray on loopback; update _ray_on_loopback."
        )


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name
        return False


def _check_grpc_server(host: str, port: int, timeout: float) -> None:
    """Raises ``OSError`` unless ``host:port`` answers an HTTP/2 handshake (a Ray head's GCS
    is a gRPC server) within ``timeout`` s: ``TimeoutError`` for a peer that accepts the
    connection and stays silent, ``ConnectionError`` for one that answers something else.

    ``ray.init(address=...)`` waits for such a peer inside Ray's C++ client, where no Python
    signal (so no deadline) reaches it; this check keeps the wait bounded.
    """
    preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
    deadline = time.monotonic() + timeout
    with socket.create_connection((host, port), timeout=timeout) as sock:
        sock.sendall(preface)  # the client preface and an empty SETTINGS frame
        header = b""
        while len(header) < 9:  # the server's first frame header: a SETTINGS frame (type 4)
            sock.settimeout(max(deadline - time.monotonic(), 1e-3))
            chunk = sock.recv(9 - len(header))
            if not chunk:
                break
            header += chunk
    if len(header) < 9 or header[3] != 4:
        raise ConnectionError(f"the peer answered {header!r}, not an HTTP/2 (gRPC) handshake")


# ====================================================================
# Where the workers run
# ---------------------


def _probe_functions():
    """``(digest, probe)``: a digest of every parameter and buffer of a module (what a weight
    update sends), and the function each Ray actor runs on its ``Collector``
    (``actor.__ray_call__``) to say where it runs and which weights it holds.

    Both are built in this closure, so cloudpickle ships their code by value: the actors need
    not import this module (only the driver has ``recipes/`` on its path).
    """

    def digest(module: nn.Module) -> str:
        hashed = hashlib.sha1()
        for key, value in sorted(TensorDict.from_module(module).flatten_keys(".").items()):
            hashed.update(key.encode())
            hashed.update(value.detach().cpu().contiguous().numpy().tobytes())
        return hashed.hexdigest()[:16]

    def probe(collector) -> dict:
        import ray

        context = ray.get_runtime_context()
        return dict(
            actor=context.get_actor_id(),
            node_id=context.get_node_id(),
            node_ip=ray.util.get_node_ip_address(),
            pid=os.getpid(),
            policy=digest(collector.policy),
        )

    return digest, probe


weights_digest, _worker_probe = _probe_functions()


class PlacedRayCollector(RayCollector):
    """``RayCollector`` that records where each worker runs and checks the weights it holds.

    :meth:`check_weights` (run at construction and by ``workers.collect`` after every batch)
    asks each actor for its node, process and a digest of its policy's weights, keeps the
    answers in :attr:`workers` (by worker index), and raises if a worker's weights are not the
    learner's: the weight update of that batch did not reach it.
    """

    def __init__(self, *args, role: str, **kwargs):
        super().__init__(*args, **kwargs)
        self.role = role
        self.workers: list[dict] = []
        self.learner_digest = ""
        self.check_weights()

    def check_weights(self, timeout: float = 60.0) -> list[dict]:
        import ray

        # the module RayCollector sends the weights from (its local_policy() is broken in 0.15)
        expected = self.learner_digest = weights_digest(self.policy)
        answers = ray.get(
            [actor.__ray_call__.remote(_worker_probe) for actor in self.remote_collectors],
            timeout=timeout,
        )
        self.workers = [dict(worker=index, **answer) for index, answer in enumerate(answers)]
        stale = [worker for worker in self.workers if worker["policy"] != expected]
        if stale:
            raise RuntimeError(
                "; ".join(
                    f"{self.role} worker {w['worker']} (node {w['node_id']} at {w['node_ip']}, "
                    f"pid {w['pid']}) holds policy weights {w['policy']}"
                    for w in stale
                )
                + f", the learner's are {expected}: the weight update did not reach it."
            )
        return self.workers

    def node_of(self, actor_id: str) -> dict | None:
        """The recorded worker whose actor is ``actor_id`` (hex), if any."""
        return next((w for w in self.workers if w["actor"] == actor_id), None)


def log_placement(run_dir: Path, epoch: int, *collectors) -> None:
    """Writes where the learner and each Ray worker ran in ``epoch``, with the weight digests
    they held, as the last line of ``run_dir/ray_workers.jsonl``. Lines of this or later epochs
    (left by a run killed before its checkpoint, then resumed, on Ray or not) are dropped
    first, so each epoch has at most one line; local collectors add none."""
    placed = [c for c in collectors if isinstance(c, PlacedRayCollector)]
    path = run_dir / "ray_workers.jsonl"
    if not placed and not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            if json.loads(line)["epoch"] < epoch:
                kept.append(line)
        except (ValueError, KeyError, TypeError):  # a line cut by a kill: dropped
            continue
    if placed:
        import ray

        record = dict(
            epoch=epoch,
            driver=dict(node_id=ray.get_runtime_context().get_node_id(), pid=os.getpid()),
            **{c.role: dict(learner=c.learner_digest, workers=c.workers) for c in placed},
        )
        kept.append(json.dumps(record))
    partial = path.with_suffix(".jsonl.tmp")
    partial.write_text("".join(line + "\n" for line in kept))
    os.replace(partial, path)  # a kill leaves the old file or the new one, never half of one
