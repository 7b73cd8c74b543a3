"""Router of the double. The clients reach the simulated arm through `router.transport.robot`."""

from __future__ import annotations

from typing import Any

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
        if not self.m_isActive:
            raise KClientException(2, 0, "Activation Status set to False")
        robot = self.transport.robot
        if robot is None:
            raise KClientException(2, 0, "Couldn't send message frame: transport not connected")
        return robot.rpc(self.transport.channel, self.transport.address[1], name, msg, deviceId, options)
