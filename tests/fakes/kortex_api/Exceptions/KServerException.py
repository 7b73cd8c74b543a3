"""The error the arm answered with. As in the wheel it is built from the answer's frame: the Error message
in the payload, or, when that carries ERROR_NONE, the codes in the header's frame_info."""

from .. import BitMaskTools
from ..autogen.messages import Errors_pb2 as ErrorsPb
from ..autogen.messages import Frame_pb2 as FramePb
from .KException import KException


class KServerException(KException):
    def __init__(self, frame: FramePb.Frame) -> None:
        self.frame = frame
        self.error = FramePb.Error()
        try:
            self.error.ParseFromString(frame.payload)
            if self.error.error_code == ErrorsPb.ERROR_NONE:
                self.error.error_code = BitMaskTools.extractErrorCode(frame.header.frame_info)
                self.error.error_sub_code = BitMaskTools.extractErrorSubCode(frame.header.frame_info)
                self.error.error_sub_string = "Error details were not received from server."
            self.error_code = self.error.error_code
            self.error_sub_code = self.error.error_sub_code
            super().__init__(self.error.error_sub_string)
        except Exception:
            self.error_code = ErrorsPb.ErrorCodes.Value("ERROR_INTERNAL")
            self.error_sub_code = ErrorsPb.SubErrorCodes.Value("FRAME_DECODING_ERR")
            super().__init__("Non-parsable payload received from device.")

    def __str__(self) -> str:
        code = ErrorsPb.ErrorCodes.Name(self.error.error_code)
        sub = ErrorsPb.SubErrorCodes.Name(self.error.error_sub_code)
        return f"Server error name={code}, sub name={sub} => {self.description} \n"

    def get_error_code(self) -> int:
        return self.error_code

    def get_error_sub_code(self) -> int:
        return self.error_sub_code
