"""Router of the double. The clients reach the simulated arm through `router.transport.robot`."""

from __future__ import annotations

import threading
from typing import Any

from .autogen.messages import Errors_pb2 as ErrorsPb
from .Exceptions.KClientException import KClientException


class RouterClientSendOptions:
    def __init__(self) -> None:
        self.andForget = False
        self.delay_ms = 0
        self.timeout_ms = 10000

    def getTimeoutInSecond(self) -> float:
        return self.timeout_ms / 1000


class RouterClient:
    def __init__(self, transport: Any, errorCallback: Any = None) -> None:
        self.transport = transport
        self.m_isActive = True
        self.errorCallback = errorCallback if errorCallback is not None else self.basicErrorCallback
        self.m_hitCallback: Any = None
        self.notificationService: dict[int, Any] = {}

    def basicErrorCallback(self, kException: Exception) -> None:
        pass  # the real one prints to stderr

    def SetActivationStatus(self, isActive: bool) -> None:
        self.m_isActive = isActive

    def registerNotificationCallback(self, serviceId: int, notificationService: Any) -> None:
        self.notificationService[serviceId] = notificationService

    def registerHitCallback(self, cb: Any) -> None:
        self.m_hitCallback = cb

    # Not in the real API: how the double's client stubs reach the simulated arm.
    def _fake_rpc(self, name: str, msg: Any, deviceId: int, options: RouterClientSendOptions) -> Any:
        if not self.m_isActive:  # the wheel passes ERROR_PROTOCOL_CLIENT as the sub-code here
            raise KClientException(ErrorsPb.ERROR_PROTOCOL_CLIENT, "Activation Status set to False")
        robot = self.transport.robot
        if robot is None:
            return self._unanswered(name, options)
        return robot.rpc(self.transport.channel, self.transport.address[1], name, msg, deviceId, options)

    def _unanswered(self, name: str, options: RouterClientSendOptions) -> Any:
        """What the wheel does when the peer is no arm: send, then wait for an answer that never comes."""
        self.transport.send(name.encode())  # OSError when the socket is closed or was never connected
        threading.Event().wait(options.getTimeoutInSecond())
        raise TimeoutError  # concurrent.futures.TimeoutError, the builtin one since Python 3.11
