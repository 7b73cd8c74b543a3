"""An error raised on the client side (the router, a session check) before or instead of an answer.

Built as the wheel builds it, `KClientException(sub_code, description)`, the error code always
ERROR_PROTOCOL_CLIENT. Like the wheel's it has no get_error_code(): the codes are in `.error`. (The wheel
itself sometimes passes ERROR_PROTOCOL_CLIENT, 2, as the sub-code, which then reads as UNIMPLEMENTED.)"""

from __future__ import annotations

from ..autogen.messages import Errors_pb2 as ErrorsPb
from ..autogen.messages import Frame_pb2 as FramePb
from .KException import KException


class KClientException(KException):
    def __init__(self, sub_code: int, description: str) -> None:
        self.error = FramePb.Error()
        self.error.error_code = ErrorsPb.ERROR_PROTOCOL_CLIENT
        self.error.error_sub_code = sub_code
        self.error.error_sub_string = description
        super().__init__(self.error.error_sub_string)

    @staticmethod
    def createFromError(errorFrom: FramePb.Error) -> KClientException:
        return KClientException(errorFrom.error_sub_code, errorFrom.error_sub_string)

    def __str__(self) -> str:
        code = ErrorsPb.ErrorCodes.Name(self.error.error_code)
        sub = ErrorsPb.SubErrorCodes.Name(self.error.error_sub_code)
        return f"Clientside error encountered: Type: {code} -> SUB_NAME: {sub} -> {self.error.error_sub_string}"
