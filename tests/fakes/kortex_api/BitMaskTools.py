"""The header bit fields the exceptions read (the real module's masks: error code 0x0000F000, sub-code
0x00000FFF of `frame_info`)."""

_ERROR_CODE_MASK, _ERROR_CODE_SHIFT = 0x0000F000, 12
_SUB_CODE_MASK = 0x00000FFF


def extractErrorCode(frame_info: int) -> int:
    return (frame_info & _ERROR_CODE_MASK) >> _ERROR_CODE_SHIFT


def extractErrorSubCode(frame_info: int) -> int:
    return frame_info & _SUB_CODE_MASK


def changeErrorCode(error_code: int, frame_info: int = 0) -> int:
    return (frame_info & ~_ERROR_CODE_MASK) | ((error_code << _ERROR_CODE_SHIFT) & _ERROR_CODE_MASK)


def changeErrorSubCode(sub_code: int, frame_info: int = 0) -> int:
    return (frame_info & ~_SUB_CODE_MASK) | (sub_code & _SUB_CODE_MASK)
