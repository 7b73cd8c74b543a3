"""BaseClient of the double: the Base service calls the driver uses, with the real signatures."""

from ... import RouterClient

_OPTS = RouterClient.RouterClientSendOptions


class BaseClient:
    serviceVersion = 1
    serviceId = 2

    def __init__(self, router: RouterClient.RouterClient) -> None:
        self.router = router

    def _rpc(self, name, msg, deviceId, options):
        return self.router._fake_rpc(name, msg, deviceId, options)

    def GetArmState(self, deviceId=0, options=_OPTS()):
        return self._rpc("GetArmState", None, deviceId, options)

    def GetActuatorCount(self, deviceId=0, options=_OPTS()):
        return self._rpc("GetActuatorCount", None, deviceId, options)

    def GetServoingMode(self, deviceId=0, options=_OPTS()):
        return self._rpc("GetServoingMode", None, deviceId, options)

    def SetServoingMode(self, servoingmodeinformation, deviceId=0, options=_OPTS()):
        return self._rpc("SetServoingMode", servoingmodeinformation, deviceId, options)

    def SendJointSpeedsCommand(self, jointspeeds, deviceId=0, options=_OPTS()):
        return self._rpc("SendJointSpeedsCommand", jointspeeds, deviceId, options)

    def SendGripperCommand(self, grippercommand, deviceId=0, options=_OPTS()):
        return self._rpc("SendGripperCommand", grippercommand, deviceId, options)

    def Stop(self, deviceId=0, options=_OPTS()):
        return self._rpc("Stop", None, deviceId, options)

    def ApplyEmergencyStop(self, deviceId=0, options=_OPTS()):
        return self._rpc("ApplyEmergencyStop", None, deviceId, options)

    def SetAdmittance(self, admittance, deviceId=0, options=_OPTS()):
        return self._rpc("SetAdmittance", admittance, deviceId, options)

    def ClearFaults(self, deviceId=0, options=_OPTS()):
        return self._rpc("ClearFaults", None, deviceId, options)

    def ReadAllActions(self, requestedactiontype, deviceId=0, options=_OPTS()):
        return self._rpc("ReadAllActions", requestedactiontype, deviceId, options)

    def ExecuteActionFromReference(self, actionhandle, deviceId=0, options=_OPTS()):
        return self._rpc("ExecuteActionFromReference", actionhandle, deviceId, options)

    def ExecuteAction(self, action, deviceId=0, options=_OPTS()):
        return self._rpc("ExecuteAction", action, deviceId, options)

    def OnNotificationActionTopic(self, callback, notificationoptions, deviceId=0, options=_OPTS()):
        return self._rpc("OnNotificationActionTopic", (callback, notificationoptions), deviceId, options)

    def Unsubscribe(self, notificationhandle, deviceId=0, options=_OPTS()):
        return self._rpc("Unsubscribe", notificationhandle, deviceId, options)
