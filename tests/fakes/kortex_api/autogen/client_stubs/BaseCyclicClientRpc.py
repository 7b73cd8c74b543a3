"""BaseCyclicClient of the double: 1 kHz feedback and low-level command frames."""

from ... import RouterClient

_OPTS = RouterClient.RouterClientSendOptions


class BaseCyclicClient:
    serviceVersion = 1
    serviceId = 3

    def __init__(self, router: RouterClient.RouterClient) -> None:
        self.router = router

    def Refresh(self, command, deviceId=0, options=_OPTS()):
        return self.router._fake_rpc("Refresh", command, deviceId, options)

    def RefreshCommand(self, command, deviceId=0, options=_OPTS()):
        return self.router._fake_rpc("RefreshCommand", command, deviceId, options)

    def RefreshFeedback(self, deviceId=0, options=_OPTS()):
        return self.router._fake_rpc("RefreshFeedback", None, deviceId, options)
