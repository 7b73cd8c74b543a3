from ... import RouterClient


class SessionClient:
    serviceVersion = 1
    serviceId = 1

    def __init__(self, router: RouterClient.RouterClient) -> None:
        self.router = router

    def CreateSession(self, createsessioninfo, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._fake_rpc("CreateSession", createsessioninfo, deviceId, options)

    def CloseSession(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._fake_rpc("CloseSession", None, deviceId, options)

    def KeepAlive(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._fake_rpc("KeepAlive", None, deviceId, options)
