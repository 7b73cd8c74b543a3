"""DeviceConfig.proto: what the driver reads of a device's identity."""

from typing import ClassVar

from ..._proto import STRING, Message


class SerialNumber(Message):
    _FIELDS: ClassVar = {"serial_number": STRING}
