"""SessionManager of the double: checks the credentials against the simulated arm."""

from __future__ import annotations

import contextlib
from typing import Any

from .autogen.client_stubs.SessionClientRpc import SessionClient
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

    def CreateSession(self, createSessionInfo: Any, options: RouterClientSendOptions = RouterClientSendOptions()):
        transport = self.router.transport
        if isinstance(transport, UDPTransport) and transport.address and transport.address[1] != RT_PORT:
            raise KClientException(2, 0, f"UDPTransport is no longer supported except on port {RT_PORT}")
        super().CreateSession(createSessionInfo, options=options)

    def CloseSession(self, options: RouterClientSendOptions = RouterClientSendOptions()) -> None:
        self.router.m_hitCallback = None
        with contextlib.suppress(TimeoutError):  # as the real one: a close that times out is not an error
            super().CloseSession(options=options)
