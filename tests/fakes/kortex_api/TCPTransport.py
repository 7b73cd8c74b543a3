"""TCP transport of the double.

As the wheel's TCPTransport: it makes its socket (`sock`) at construction and connects it in `connect()`,
printing the wheel's one-line error to stderr and re-raising the OSError when that fails. An address with a
simulated arm registered (`_sim.register`) is 'connected' in-process and the socket is left unused; any
other address gets a real `connect()`, so a refused or silent port on 127.0.0.1 behaves as it does for the
wheel. Tests only ever use 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import socket
import sys
from typing import Any

from . import _sim


class TCPTransport:
    channel = "tcp"
    _socket_type = socket.SOCK_STREAM

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, self._socket_type)
        self.address: tuple[str, int] | None = None
        self.robot: _sim.FakeGen3 | None = None
        self.peer = False  # connected to a real socket that is not a simulated arm
        self._on_frame: Any = None

    def connect(self, ip: str, port: int) -> None:
        self.address = (ip, port)
        robot = _sim.lookup(ip, port)
        if robot is not None:
            robot.on_connect(self.channel, port)
            self.robot = robot
            return
        try:
            self.sock.connect(self.address)
        except OSError as ex:
            self.sock.close()
            print(f"[{type(self).__name__}.connect] ERROR: {ex.strerror}", file=sys.stderr, flush=True)
            raise
        self.peer = True

    def disconnect(self) -> None:
        if self.robot is not None:
            self.robot.on_disconnect(self.channel)
        self.robot = None
        self.peer = False
        with contextlib.suppress(OSError):
            self.sock.close()

    def send(self, payload: bytes) -> None:
        self.sock.sendall(payload)  # OSError on a closed socket, as the wheel's

    def registerOnFrameCallback(self, callback: Any) -> None:
        self._on_frame = callback

    def getMaxTxBufferSize(self) -> int | None:
        return None
