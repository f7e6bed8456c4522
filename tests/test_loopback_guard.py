"""The conftest guard: a socket connect beyond loopback is refused before anything is sent and
fails the test; loopback and Unix sockets go through."""

from __future__ import annotations

import socket

import conftest
import pytest


@pytest.mark.parametrize(
    "family, address, allowed",
    [
        (socket.AF_INET, ("127.0.0.1", 80), True),
        (socket.AF_INET, ("127.45.6.7", 80), True),
        (socket.AF_INET, ("localhost", 80), True),
        (socket.AF_INET6, ("::1", 80, 0, 0), True),
        (socket.AF_INET6, ("::ffff:127.0.0.1", 80, 0, 0), True),
        (socket.AF_UNIX, "/tmp/ray/session/sockets/raylet", True),
        # non-loopback destinations without naming a routable address: the unspecified
        # addresses (outside 127.0.0.0/8 and ::1, so a check looser than is_loopback, e.g.
        # "not global", lets them through) and names, which are refused unresolved
        (socket.AF_INET, ("0.0.0.0", 6379), False),
        (socket.AF_INET6, ("::", 80, 0, 0), False),
        (socket.AF_INET6, ("::ffff:0.0.0.0", 80, 0, 0), False),
        (socket.AF_INET, ("example.invalid", 80), False),  # a name is not resolved
        (socket.AF_INET, ("ray-head.invalid", 6379), False),
    ],
)
def test_only_loopback_destinations_pass(family, address, allowed):
    assert conftest.is_loopback_destination(family, address) is allowed


def test_a_foreign_connect_is_refused_unsent_and_recorded(monkeypatch):
    sent = []
    guarded = conftest._guarded(lambda sock, address: sent.append(address))
    with socket.socket() as sock:
        with pytest.raises(conftest.ForeignAddressError, match="loopback only.*0.0.0.0"):
            guarded(sock, ("0.0.0.0", 9))  # refused before any packet
        assert sent == []
        assert conftest.FOREIGN_CONNECTIONS == ["('0.0.0.0', 9)"]
        guarded(sock, ("127.0.0.1", 9))
        assert sent == [("127.0.0.1", 9)]
    conftest.FOREIGN_CONNECTIONS.clear()  # this test planted the record itself


def test_the_guard_is_installed_on_every_socket():
    assert hasattr(socket.socket.connect, "real") and hasattr(socket.socket.connect_ex, "real")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.close()  # a closed socket: without the guard, connect fails (EBADF) and sends nothing
    for connect in (sock.connect, sock.connect_ex):
        with pytest.raises(conftest.ForeignAddressError):
            connect(("0.0.0.0", 9))
    assert conftest.FOREIGN_CONNECTIONS == ["('0.0.0.0', 9)"] * 2
    conftest.FOREIGN_CONNECTIONS.clear()
