"""TCP transport of the double: 'connects' to the simulated arm registered for the address; no socket."""

from __future__ import annotations

from typing import Any

from . import _sim


class TCPTransport:
    channel = "tcp"

    def __init__(self) -> None:
        self.address: tuple[str, int] | None = None
        self.robot: _sim.FakeGen3 | None = None
        self._on_frame: Any = None

    def connect(self, ip: str, port: int) -> None:
        robot = _sim.lookup(ip)  # ConnectionRefusedError for an address nobody registered
        robot.on_connect(self.channel, port)
        self.address = (ip, port)
        self.robot = robot

    def disconnect(self) -> None:
        if self.robot is not None:
            self.robot.on_disconnect(self.channel)
        self.robot = None

    def registerOnFrameCallback(self, callback: Any) -> None:
        self._on_frame = callback

    def getMaxTxBufferSize(self) -> int:
        return 65507
