"""Opt-in hardware tests: `pytest --robot-host HOST` runs the tests that use the `robot_host` fixture
against that arm (read only); without the option they are skipped. No address is ever assumed."""

from __future__ import annotations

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
