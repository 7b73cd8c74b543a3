"""Frame.proto: the frame every RPC travels in, and the Error a failed call's answer carries."""

from typing import ClassVar

from ..._proto import BYTES, ENUM, STRING, UINT32, Message, message

MSG_FRAME_REQUEST = 0
MSG_FRAME_RESPONSE = 1
MSG_FRAME_NOTIFICATION = 2


class Header(Message):
    _FIELDS: ClassVar = {
        "frame_info": UINT32,  # header version, frame type, device id, error code, sub-code (BitMaskTools)
        "message_info": UINT32,  # session id, message id
        "service_info": UINT32,
        "payload_info": UINT32,
    }


class Frame(Message):
    _FIELDS: ClassVar = {"header": message(Header), "payload": BYTES}


class Error(Message):
    _FIELDS: ClassVar = {"error_code": ENUM, "error_sub_code": UINT32, "error_sub_string": STRING}
