"""Shared fixtures: synthetic goal-env frames whose goals encode where they come from, and a
guard that fails any test whose process connects a socket beyond loopback.

The guard covers Python's ``socket.socket.connect``/``connect_ex`` in the pytest process
(``create_connection``, asyncio, requests): not subprocesses (recipe runs, collector workers),
not Ray's C++ GCS/raylet clients, not ``sendto`` on unconnected UDP sockets, and not the
resolver (``create_connection`` resolves a host name before it connects). Those are kept on
loopback by what they are given: 127.0.0.1 addresses and ``RAY_USAGE_STATS_ENABLED=0``.
"""

from __future__ import annotations

import ipaddress
import math
import os
import socket

# Before any test imports Ray: a head it starts must not post usage stats (subprocesses inherit it).
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import pytest  # noqa: E402
import torch
from tensordict import TensorDict

if os.environ.get("PYTEST_XDIST_WORKER"):  # pytest -n 2: one core per worker (docs/testing.md)
    torch.set_num_threads(1)


def goal_frames(episodes: list[list[int]], *, first_id: int = 0, energy=None) -> TensorDict:
    """Flat frames of ``len(episodes)`` envs stepping in lockstep, time-major (interleaved).

    ``episodes[e]`` lists the episode lengths of env ``e``; trajectory ids are handed out in
    order of episode start, as TorchRL collectors do. Every frame carries its provenance:
    ``achieved_goal`` = ``(traj, t, 0)``, ``("next", "achieved_goal")`` = ``(traj, t + 1, 0)``,
    ``desired_goal`` = ``(traj, -1, 7)``, ``"step"`` = ``t`` and ``"length"`` = ``T``. The
    energy of trajectory ``i`` is ``energy(i)`` (default ``1 + i % 5``) at every step.
    """
    energy = energy or (lambda i: 1.0 + i % 5)
    streams = []  # per env: list of (traj, t, T) in time order
    starts = []  # (tick, env, index in env) of every episode start
    for env, lengths in enumerate(episodes):
        tick = 0
        for k, T in enumerate(lengths):
            starts.append((tick, env, k))
            tick += T
        streams.append([])
    ids = {(env, k): first_id + i for i, (_, env, k) in enumerate(sorted(starts))}
    for env, lengths in enumerate(episodes):
        for k, T in enumerate(lengths):
            streams[env] += [(ids[env, k], t, T) for t in range(T)]
    rows = []
    for tick in range(max(len(s) for s in streams)):
        rows += [s[tick] for s in streams if tick < len(s)]
    traj, step, length = torch.tensor(rows, dtype=torch.long).reshape(-1, 3).unbind(-1)
    n = traj.numel()
    zero = torch.zeros(n)
    desired = torch.stack([traj.float(), -torch.ones(n), 7 + zero], -1)
    return TensorDict(
        {
            "achieved_goal": torch.stack([traj.float(), step.float(), zero], -1),
            "desired_goal": desired,
            "step": step,
            "length": length,
            ("collector", "traj_ids"): traj,
            ("next", "achieved_goal"): torch.stack([traj.float(), step.float() + 1, zero], -1),
            ("next", "desired_goal"): desired.clone(),
            ("next", "done"): (step == length - 1).unsqueeze(-1),
            ("next", "reward"): -torch.ones(n, 1),
            ("next", "trajectory_energy"): torch.tensor(
                [energy(int(i)) for i in traj], dtype=torch.float32
            ).unsqueeze(-1),
        },
        [n],
    )


def chi2_critical(df: int, z: float = 3.719) -> float:
    """Upper quantile of chi2(df) at the normal quantile ``z`` (3.719: p = 1e-4).

    Wilson-Hilferty: (chi2/df)^(1/3) is close to normal with mean 1 - 2/(9 df) and variance
    2/(9 df); the quantile is within 1% of the exact one for df >= 3 (scipy is not installed).
    """
    a = 2 / (9 * df)
    return df * (1 - a + z * math.sqrt(a)) ** 3


def chi2(counts: torch.Tensor, probs: torch.Tensor) -> tuple[float, float]:
    """Pearson's statistic over the cells with a positive probability, and its critical value."""
    counts, probs = counts.double(), probs.double()
    keep = probs > 0
    n = counts.sum()
    expected = n * probs[keep] / probs[keep].sum()
    stat = ((counts[keep] - expected) ** 2 / expected).sum().item()
    return stat, chi2_critical(int(keep.sum()) - 1)


def goal_reward(achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
    """Fetch's sparse reward, local to the tests."""
    return -(torch.linalg.norm(achieved_goal - desired_goal, dim=-1) > 0.05).float()


@pytest.fixture(scope="session")
def make_frames():
    return goal_frames


@pytest.fixture(scope="session")
def reward_fn():
    return goal_reward


# ====================================================================
# Loopback only: tests talk to 127.0.0.0/8 and ::1, never to another address
# ------------------------------------------------------------------


class ForeignAddressError(ConnectionRefusedError):
    """A test's socket tried to connect beyond loopback; nothing was sent."""


FOREIGN_CONNECTIONS: list[str] = []  # every refused destination, checked after each test


def is_loopback_destination(family: int, address) -> bool:
    """``True`` for a Unix socket path or a literal loopback IP (or ``localhost``); any other
    host name is refused at connect time."""
    if family not in (socket.AF_INET, socket.AF_INET6):
        return True
    host = address[0]
    if host == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host.split("%")[0])
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def _guarded(real):
    def connect(self, address):
        if not is_loopback_destination(self.family, address):
            FOREIGN_CONNECTIONS.append(repr(address))
            raise ForeignAddressError(f"tests may connect to loopback only; refused {address!r}")
        return real(self, address)

    connect.real = real
    return connect


# Installed at import, before any test module imports a library that may connect;
# socket.create_connection and asyncio go through socket.socket.connect too.
if not hasattr(socket.socket.connect, "real"):
    socket.socket.connect = _guarded(socket.socket.connect)
    socket.socket.connect_ex = _guarded(socket.socket.connect_ex)


@pytest.fixture(autouse=True)
def loopback_only():
    """Fails the test if its process tried to connect beyond loopback, even if the code under
    test caught the error."""
    FOREIGN_CONNECTIONS.clear()
    yield
    if FOREIGN_CONNECTIONS:
        refused = ", ".join(FOREIGN_CONNECTIONS)
        FOREIGN_CONNECTIONS.clear()
        pytest.fail(f"the test connected beyond loopback: {refused}")
