"""Collection workers of ``ddpg_her_ebp.py``: one env in-process, local worker processes
(``MultiSyncCollector``) or Ray actors (``RayCollector``), all feeding the learner's buffer.

The learner, the replay buffer and the normalisers stay in the driver process; workers only
step envs with the latest policy weights. A batch is ``episodes`` whole episodes per worker,
flat ``[workers·episodes·T]`` with each worker's episodes contiguous. A worker that dies is
reported as :class:`WorkerFailure` (worker, env, exit code or node) instead of a hang.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator

import torch
from omegaconf import DictConfig, OmegaConf
from ray_cluster import PlacedRayCollector
from tensor_policy import collection_policy
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.collectors.distributed import RayCollector
from torchrl.envs.utils import ExplorationType
from torchrl.weight_update import SharedMemWeightSyncScheme
from utils import env_maker, resolve_threads, worker_episodes

from torchrl_ebp.trajectories import episode_starts

BACKENDS = ("local", "ray")
AnyCollector = Collector | MultiSyncCollector | RayCollector


class WorkerFailure(RuntimeError):
    """A collection worker died; the message names the collector, the worker and the env."""


# ====================================================================
# Building
# --------


def check_collector_config(cfg: DictConfig) -> None:
    """Bad ``collector.*`` values fail before any work, naming the key."""
    collector = cfg.collector
    if not isinstance(collector.num_workers, int) or collector.num_workers < 1:
        raise ValueError(f"collector.num_workers={collector.num_workers!r}: expected an int >= 1.")
    if collector.backend not in BACKENDS:
        raise ValueError(f"collector.backend={collector.backend!r}: expected one of {BACKENDS}.")
    for key in (
        "ray.spread",
        "collector.batch_episodes",
        "collector.split_cycle",
        "collector.tensor_policy",
    ):
        if not isinstance(OmegaConf.select(cfg, key), bool):
            raise ValueError(f"{key}={OmegaConf.select(cfg, key)!r}: expected true or false.")
    for key in ("episodes_per_cycle", "eval_episodes"):
        if collector.split_cycle and cfg[key] % collector.num_workers:
            raise ValueError(
                f"{key}={cfg[key]} with collector.split_cycle=true and collector.num_workers="
                f"{collector.num_workers}: the workers split it, so it must be a multiple of "
                "num_workers. Change either, or set collector.split_cycle=false (per worker)."
            )
    ratio = collector.utd_ratio
    if ratio is not None and (isinstance(ratio, bool) or not ratio > 0):
        raise ValueError(
            f"collector.utd_ratio={ratio!r}: expected updates per env step > 0, or null for "
            "`batches` updates per cycle per worker."
        )


def make_collector(
    cfg: DictConfig,
    policy: TensorDictModule,
    *,
    episodes: int,
    deterministic: bool,
    device: torch.device,
) -> AnyCollector:
    """Yields ``episodes`` whole episodes per worker per batch, flat ``[workers·episodes·T]``.

    Episodes never end early in these tasks (they are truncated at ``T``), so a batch of
    ``episodes·T`` frames per worker is exactly ``episodes`` whole episodes; the first and every
    following batch start on a reset (:func:`collect`). With ``collector.batch_episodes=true``
    each worker steps its ``episodes`` together in one gymnasium vector env under one
    ``GymWrapper`` (one policy call and one TorchRL step a step for all of them; the episodes a
    ``SerialEnv`` of them gives: each env gets its own seed of the chain ``set_seed`` starts, as
    the workers do); each episode stays contiguous in the flat batch.

    - ``backend=local``: one worker runs in this process; ``N > 1`` workers run one env each in
      ``MultiSyncCollector`` processes (measured faster than one ``ParallelEnv``,
      ``benchmarks/collector_scaling.py``).
    - ``backend=ray``: ``N`` Ray actors, each a ``Collector`` of one env with its own copy of
      the policy (on the CPU), in a :class:`PlacedRayCollector` that checks their weights after
      every batch; :func:`connect_ray` must have run first. Test collectors reserve no Ray
      CPUs: they run only while the training workers wait. ``ray.spread=true`` asks Ray to
      spread the actors over the nodes (its ``SPREAD`` strategy).
    """
    workers = cfg.collector.num_workers
    kwargs = dict(
        frames_per_batch=episodes * cfg.env.horizon * workers,
        exploration_type=ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM,
        env_device="cpu",
        storing_device="cpu",
    )
    batched = cfg.collector.batch_episodes and episodes > 1
    make = env_maker(cfg.env, episodes if batched else 1)  # picklable for processes and actors
    if cfg.collector.backend == "ray":
        return _ray_collector(cfg, make, policy, deterministic, device, **kwargs)
    local = dict(
        total_frames=-1,
        policy_device=device,
        auto_register_policy_transforms=False,  # the policy needs no InitTracker
        **kwargs,
    )
    if workers == 1:
        return Collector(make, policy, **local)
    return MultiSyncCollector(
        [make] * workers,
        policy,
        cat_results=-1,
        use_buffers=True,  # TorchRL's default for cat_results=-1, said (else it warns each batch)
        num_threads=resolve_threads(cfg.threads),  # of this process; each worker gets one
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
        **local,
    )


def make_collectors(
    cfg: DictConfig, exploration_policy: TensorDictModule, actor: TensorDictModule, device
) -> tuple[AnyCollector, AnyCollector]:
    """The training collector (``episodes_per_cycle`` episodes a worker with exploration) and
    the evaluator (``eval_episodes`` deterministic ones) of :func:`make_collector`; with
    ``collector.tensor_policy`` their policies step as functions of tensors
    (:func:`tensor_policy.collection_policy`: the same actions, draws and frames)."""
    exploration_policy, actor = (collection_policy(cfg, p) for p in (exploration_policy, actor))
    roles = ((exploration_policy, "episodes_per_cycle", False), (actor, "eval_episodes", True))
    return tuple(
        make_collector(
            cfg, policy, episodes=worker_episodes(cfg, key), deterministic=det, device=device
        )
        for policy, key, det in roles
    )


def _ray_collector(cfg, make, policy, deterministic: bool, device, **kwargs) -> PlacedRayCollector:
    """``collector.num_workers`` Ray actors of ``make`` (see :func:`make_collector`)."""
    if device.type != "cpu":  # RayCollector ships the policy module itself to the actors
        raise ValueError(
            f"collector.backend=ray needs the learner on the CPU (device=cpu), got "
            f"device={device}: the Ray workers run a copy of the learner's policy on their "
            "CPUs and take its weights from it. Use device=cpu, or backend=local."
        )
    workers = cfg.collector.num_workers
    cpus = 0 if deterministic else cfg.ray.cpus_per_worker
    _check_ray_room(cfg, workers * cpus)
    remote = dict(num_cpus=cpus, num_gpus=0, memory=None)
    if cfg.ray.spread:
        remote["scheduling_strategy"] = "SPREAD"
    return PlacedRayCollector(
        [make] * workers,
        policy,
        role="test" if deterministic else "training",
        total_frames=2**62,  # RayCollector has no "endless" (-1)
        sync=True,
        collector_class=Collector,
        collector_kwargs=dict(policy_device="cpu", auto_register_policy_transforms=False),
        remote_configs=remote,
        **kwargs,
    )


def _actor_ids(collector: AnyCollector) -> list[str]:
    """The Ray actor ids of ``collector``'s workers, by worker index (none when local)."""
    return [actor._actor_id.hex() for actor in getattr(collector, "remote_collectors", None) or []]


def _check_ray_room(cfg: DictConfig, cpus: float) -> None:
    """Ray would wait forever for actors that do not fit: fail instead, naming the keys."""
    import ray

    free = ray.available_resources().get("CPU", 0.0)
    if free < cpus:
        raise RuntimeError(
            f"collector.num_workers={cfg.collector.num_workers} x ray.cpus_per_worker="
            f"{cfg.ray.cpus_per_worker} needs {cpus:g} free Ray CPUs, but the cluster at "
            f"ray.address={cfg.ray.address} has {free:g}: add nodes (`ray start --address=...`), "
            "or lower either key."
        )


def shutdown(*collectors: AnyCollector) -> None:
    """Stops the collectors, their weight-sync schemes and this process's Ray connection.

    TorchRL 0.15's ``collector.shutdown()`` leaves the schemes to their ``__del__``; the one of
    a multi-process collector whose weights were never sent (an evaluator stopped by Ctrl-C
    before its first epoch ended) then blocks the interpreter's exit, so they are shut here.
    Ray: the actors are stopped, then the local instance (``ray.address=null``) is shut down or
    the cluster is left running for the next job.
    """
    for collector in collectors:
        collector.shutdown()
        for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
            scheme.shutdown()
    if any(isinstance(collector, RayCollector) for collector in collectors):
        import ray

        ray.shutdown()


# ====================================================================
# Collecting
# ----------


def collect(
    collector: AnyCollector,
    batches: Iterator[TensorDictBase],
    *,
    seed: int,
    episodes: int,
    role: str,
    env_id: str,
) -> TensorDictBase:
    """The next batch of ``episodes`` whole episodes ``[episodes·T]``, with the current weights,
    from seeded resets (so a resumed run replays the same episodes).

    A dead worker raises :class:`WorkerFailure` naming ``role`` (``"training"``/``"test"``),
    the worker and ``env_id``.
    """
    ray_actors = _actor_ids(collector)  # before the call: a failing RayCollector forgets them
    try:
        _raise_if_dead(collector, role, env_id)
        collector.update_policy_weights_()
        collector.set_seed(seed)
        if isinstance(collector, RayCollector):
            collector.map_fn("reset")
        else:
            collector.reset()
        batch = next(batches).reshape(-1)  # Ray stacks its workers' batches: [workers, E·T]
        if isinstance(collector, PlacedRayCollector):
            collector.check_weights()  # each worker collected with the weights just sent
    except WorkerFailure:
        raise
    except Exception as err:
        dead = _dead_workers(collector, err, ray_actors)
        settle = time.monotonic() + 5  # a killed process may close its pipe before it exits
        while not dead and not isinstance(collector, RayCollector) and time.monotonic() < settle:
            time.sleep(0.1)
            dead = _dead_workers(collector, err)
        if not dead:
            raise
        raise WorkerFailure(_failure_message(collector, role, env_id, dead, err)) from err
    check_episodes(batch, episodes)
    return batch


def _raise_if_dead(collector: AnyCollector, role: str, env_id: str) -> None:
    dead = _dead_workers(collector)
    if dead:
        raise WorkerFailure(_failure_message(collector, role, env_id, dead))


def _dead_workers(
    collector: AnyCollector, err: BaseException | None = None, actors: list[str] | None = None
) -> list[str]:
    """``"worker i (...)"`` for each worker that is dead, after ``err`` if given (``actors``:
    the Ray actor ids of the workers, as they were before the error)."""
    if isinstance(collector, RayCollector):
        return [] if err is None else _dead_actors(collector, err, actors or [])
    dead = []
    for index, process in enumerate(getattr(collector, "procs", None) or []):
        try:
            alive = process.is_alive()
        except ValueError:  # closed by torchrl after it saw another worker die
            continue
        if not alive:
            dead.append(f"worker {index} (pid {process.pid}, exit code {process.exitcode})")
    if not dead and err is not None:  # torchrl closed every process; its message names one
        found = re.search(r"worker (\d+) \(exit code (-?\d+)\)", str(err))
        if found:
            dead.append(f"worker {found[1]} (exit code {found[2]})")
    return dead


def _dead_actors(collector: RayCollector, err: BaseException, actors: list[str]) -> list[str]:
    """The dead Ray workers: the one ``err`` names, else those that no longer answer.

    ``RayCollector`` drops its actors when its iterator fails, so ``actors`` are the ids from
    before; an error outside the iterator (a weight update to a dead actor) leaves them.
    """
    import ray

    cause = err
    while cause is not None and not isinstance(cause, ray.exceptions.RayActorError):
        cause = cause.__cause__ or cause.__context__

    def name(died: ray.exceptions.RayActorError) -> str:
        index = actors.index(died.actor_id) if died.actor_id in actors else "?"
        placed = None
        if isinstance(collector, PlacedRayCollector):
            placed = collector.node_of(died.actor_id)
        if placed is not None:  # where it ran, as it said at its last weight check
            gone = ", which left the cluster" if _node_gone(placed["node_id"]) else ""
            node = f" on node {placed['node_id']} at {placed['node_ip']}{gone}"
        else:
            node = f" on {died.ip}" if getattr(died, "ip", None) else ""
        return f"worker {index} (actor {died.actor_id}{node})"

    if cause is not None:
        return [name(cause)]
    dead = []
    for index, actor in enumerate(collector.remote_collectors):
        try:
            ray.get(actor.__ray_ready__.remote(), timeout=30)
        except ray.exceptions.RayActorError as died:
            dead.append(name(died))
        except ray.exceptions.GetTimeoutError:
            dead.append(f"worker {index} (actor {actor._actor_id.hex()}: no answer in 30 s)")
    return dead


def _node_gone(node_id: str) -> bool:
    """Whether the cluster lists ``node_id`` as dead (``False`` when it cannot say)."""
    import ray

    try:
        nodes = ray.nodes()
    except Exception:  # the head is gone too: say nothing of the nodes
        return False
    return any(node["NodeID"] == node_id and not node["Alive"] for node in nodes)


def _failure_message(
    collector: AnyCollector,
    role: str,
    env_id: str,
    dead: list[str],
    err: BaseException | None = None,
) -> str:
    where = "Ray" if isinstance(collector, RayCollector) else f"host {os.uname().nodename}"
    detail = ""
    if err is not None:  # with its first line (an EOFError of a closed pipe has none)
        first = str(err).splitlines()[:1]
        detail = f": {type(err).__name__}" + "".join(f": {line}" for line in first)
    detail = detail.rstrip(".")  # the caller ends the sentence
    return f"{role} collector: {', '.join(dead)} died while running {env_id} on {where}{detail}"


def check_episodes(batch: TensorDictBase, episodes: int) -> None:
    """``batch`` ``[E·T]`` must hold ``episodes`` whole episodes (done exactly at their ends)."""
    done = batch["next", "done"].reshape(-1)
    if int(done.sum()) != episodes or not bool(done[-1]):
        raise RuntimeError(
            f"the collector returned {int(done.sum())} episode ends where {episodes} whole "
            "episodes were expected: env.horizon must equal the env's max_episode_steps and the "
            "task must not terminate early."
        )


def number_episodes(batch: TensorDictBase, first_id: int) -> TensorDictBase:
    """Sets ``("collector", "traj_ids")`` ``[E·T]`` to ``first_id, first_id + 1, …`` per episode.

    The samplers group steps by these ids. Ray actors number their episodes each from 0 (the
    ids of two workers collide) and multi-process collectors in the order the workers happen
    to finish; ids from the run's episode counter keep the workers' episodes apart and runs
    (and resumed runs) reproducible.
    """
    first = episode_starts(batch["next", "done"].reshape(-1))
    batch["collector", "traj_ids"] = first_id + first.long().cumsum(0) - 1
    return batch
