"""SessionManager of the double: checks the credentials against the simulated arm.

As in the wheel, `connectionTimeoutCallback` is what the session's validation thread calls when no frame
has been received for `session_inactivity_timeout` (not the connection timeout); the double's arm calls it
on `FakeGen3.expire_sessions()`."""

from __future__ import annotations

import contextlib
from typing import Any

from .autogen.client_stubs.SessionClientRpc import SessionClient
from .autogen.messages import Errors_pb2 as ErrorsPb
from .Exceptions.KClientException import KClientException
from .RouterClient import RouterClient, RouterClientSendOptions
from .UDPTransport import UDPTransport

RT_PORT = 10001


def DropConnectionTimeoutCallback() -> None:
    pass  # the real one prints to stderr


class SessionManager(SessionClient):
    def __init__(self, router: RouterClient, connectionTimeoutCallback: Any = DropConnectionTimeoutCallback) -> None:
        super().__init__(router)
        self.m_connectionTimeoutCallback = connectionTimeoutCallback
        self.m_inactivityTimeout_ms = 0

    def CreateSession(self, createSessionInfo: Any, options: RouterClientSendOptions = RouterClientSendOptions()):
        try:
            super().CreateSession(createSessionInfo, options=options)
        except TimeoutError:
            transport = self.router.transport
            if isinstance(transport, UDPTransport) and transport.address and transport.address[1] != RT_PORT:
                raise KClientException(
                    ErrorsPb.UNSUPPORTED_NETWORK_TYPE, f"UDPTransport is no longer supported except on port {RT_PORT}"
                ) from None
            raise
        self.m_inactivityTimeout_ms = createSessionInfo.session_inactivity_timeout
        robot = self.router.transport.robot
        if robot is not None:
            robot.session_managers.append(self)

    def CloseSession(self, options: RouterClientSendOptions = RouterClientSendOptions()) -> None:
        self.router.m_hitCallback = None
        with contextlib.suppress(TimeoutError):  # as the real one: a close that times out is not an error
            super().CloseSession(options=options)
