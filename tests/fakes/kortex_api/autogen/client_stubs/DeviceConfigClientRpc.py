"""DeviceConfigClient of the double: the device's identity (deviceId 0: the base the router talks to)."""

from ... import RouterClient

_OPTS = RouterClient.RouterClientSendOptions


class DeviceConfigClient:
    serviceVersion = 1
    serviceId = 9

    def __init__(self, router: RouterClient.RouterClient) -> None:
        self.router = router

    def GetSerialNumber(self, deviceId=0, options=_OPTS()):
        return self.router._fake_rpc("GetSerialNumber", None, deviceId, options)
