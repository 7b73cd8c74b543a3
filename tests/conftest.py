"""Shared fixtures. Opt-in hardware tests: `pytest --robot-host HOST` runs the tests that use the `robot_host` fixture
against that arm (read only); without the option they are skipped. No address is ever assumed."""

from __future__ import annotations

import socket

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--robot-host",
        default=None,
        metavar="HOST",
        help="Address of a real Kinova Gen3: run the read-only hardware tests against it (skipped otherwise).",
    )


@pytest.fixture
def robot_host(request: pytest.FixtureRequest) -> str:
    host = request.config.getoption("--robot-host")
    if not host:
        pytest.skip("needs a real robot: pass --robot-host HOST")
    return host


@pytest.fixture
def loopback_only(monkeypatch):
    """Fail any socket connect or send to an address other than 127.0.0.1 (tests stay on loopback)."""

    def guard(method):
        def guarded(self, *args):
            address = args[-1]
            if isinstance(address, tuple) and address[0] not in ("127.0.0.1", "localhost"):
                raise AssertionError(f"test tried to reach {address}")
            return method(self, *args)

        return guarded

    for name in ("connect", "connect_ex", "sendto"):
        monkeypatch.setattr(socket.socket, name, guard(getattr(socket.socket, name)))
