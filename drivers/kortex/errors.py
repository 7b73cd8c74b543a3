"""The driver's errors, and what the errors Kortex raises say.

kortex_api raises four kinds of error, and the driver turns each into one of its own with a message that names
the host, the call and what failed:
- `KServerException`: the arm answered with an error. Built from the answer's frame; `get_error_code()` is an
  `Errors_pb2.ErrorCodes` value (ERROR_DEVICE, 3, for a refusal) and `get_error_sub_code()` a
  `Errors_pb2.SubErrorCodes` value (e.g. ROBOT_IN_FAULT = 22, WRONG_SERVOING_MODE = 75);
- `KClientException(sub_code, description)`: the client could not send or decode (code ERROR_PROTOCOL_CLIENT;
  it has no get_error_code(), the codes are in `.error`);
- `TimeoutError`: no answer within the call's `RouterClientSendOptions.timeout_ms` (the futures' timeout, the
  builtin TimeoutError since Python 3.11);
- `OSError`: the socket failed (connect refused or timed out, a send on a dead link).
"""

from __future__ import annotations

from typing import Any

# Kinova's Errors.proto, as its API reference lists them (api_python/doc/markdown/enums/Api/ErrorCodes.md and
# SubErrorCodes.md): the codes the driver acts on. Names for messages come from the wheel's own Errors_pb2.
ERROR_PROTOCOL_CLIENT = 2
ERROR_DEVICE = 3
INVALID_PARAM = 3
INVALID_SESSION = 12
INVALID_PASSWORD = 15
USER_NOT_FOUND = 16
ROBOT_NOT_MOVING = 19  # "Robot refuses stop command because robot is not moving"
ROBOT_NOT_READY = 21
ROBOT_IN_FAULT = 22
ROBOT_IN_MAINTENANCE = 23
ROBOT_IN_UPDATE_MODE = 24
ROBOT_IN_EMERGENCY_STOP = 25
CONTROL_ACTUATOR_COUNT_MISMATCH = 57
CONTROL_LARGE_SPEED = 60
WRONG_SERVOING_MODE = 75
SESSION_NOT_IN_CONTROL = 130

# The arm understood the call and will refuse it again: retrying cannot help.
REFUSALS = frozenset(
    {
        INVALID_PARAM,
        INVALID_SESSION,
        INVALID_PASSWORD,
        USER_NOT_FOUND,
        ROBOT_NOT_READY,
        ROBOT_IN_FAULT,
        ROBOT_IN_MAINTENANCE,
        ROBOT_IN_UPDATE_MODE,
        ROBOT_IN_EMERGENCY_STOP,
        CONTROL_ACTUATOR_COUNT_MISMATCH,
        CONTROL_LARGE_SPEED,
        WRONG_SERVOING_MODE,
        SESSION_NOT_IN_CONTROL,
    }
)


class KortexError(Exception):
    """Anything that went wrong talking to, or refusing to command, the Gen3."""


class KortexApiMissingError(KortexError, ImportError):
    """Kinova's `kortex_api` wheel is not installed, or does not import. The first line says why."""


class KortexCredentialsError(KortexError):
    """No usable credentials in the environment or the config file."""


class KortexLimitError(KortexError, ValueError):
    """A command past a speed cap or a position limit: raised before anything is sent."""


class KortexFaultError(KortexError):
    """The arm reports a fault. Cleared only by `KortexArm.clear_faults()`, on the operator's request."""


class KortexNotReadyError(KortexError):
    """The arm is not in ARMSTATE_SERVOING_READY."""


class KortexWatchdogError(KortexError):
    """The control loop stopped sending commands: the arm was stopped. Cleared by `KortexArm.rearm()`."""


class KortexLinkError(KortexError):
    """Feedback or frames stopped coming back from the arm, or its session expired."""


class KortexConnectionError(KortexLinkError):
    """The arm could not be reached, or no session could be opened on it."""


class KortexActionError(KortexError):
    """A move (stored action or joint pose) was not found, aborted, or did not finish in time."""


class KortexRpcError(KortexError):
    """A Kortex call failed. `code` / `sub_code` are the Errors_pb2 values when the error carried them."""

    def __init__(
        self, message: str, *, call: str, code: int | None = None, sub_code: int | None = None, timed_out: bool = False
    ) -> None:
        super().__init__(message)
        self.call = call
        self.code = code
        self.sub_code = sub_code
        self.timed_out = timed_out

    @property
    def refused(self) -> bool:
        """The arm refused the call in a way a retry cannot change (see REFUSALS)."""
        return self.code == ERROR_DEVICE and self.sub_code in REFUSALS


def kortex_codes(exc: BaseException) -> tuple[int, int] | None:
    """(error code, sub-code) of a kortex_api exception, or None for any other error."""
    get_code, get_sub = getattr(exc, "get_error_code", None), getattr(exc, "get_error_sub_code", None)
    if callable(get_code) and callable(get_sub):
        try:
            return int(get_code()), int(get_sub())
        except (TypeError, ValueError):
            pass
    error = getattr(exc, "error", None)  # KClientException keeps its codes in a Frame_pb2.Error
    if error is not None and hasattr(error, "error_code") and hasattr(error, "error_sub_code"):
        return int(error.error_code), int(error.error_sub_code)
    return None


def enum_name(enum: Any, value: int) -> str:
    """A protobuf enum value's name (ArmState, SubErrorCodes, ...), or its number when the enum does not know it."""
    try:
        return str(enum.Name(value))
    except (AttributeError, ValueError):
        return str(value)


def describe(exc: BaseException, errors_pb2: Any = None) -> str:
    """What a kortex_api error says, in one line: the code names and numbers, then the arm's text."""
    codes = kortex_codes(exc)
    if codes is not None:
        code, sub = codes
        code_name = enum_name(getattr(errors_pb2, "ErrorCodes", None), code)
        sub_name = enum_name(getattr(errors_pb2, "SubErrorCodes", None), sub)
        text = str(getattr(exc, "description", "") or "").strip()
        return f"{code_name}/{sub_name} ({code}/{sub})" + (f": {text}" if text else "")
    if isinstance(exc, TimeoutError):
        return "no answer in time"
    if isinstance(exc, OSError):
        return exc.strerror or str(exc) or type(exc).__name__
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def rpc_error(host: str, call: str, exc: BaseException, errors_pb2: Any, timeout_ms: float) -> KortexRpcError:
    """The driver's error for a failed call `call` to the arm at `host`."""
    codes = kortex_codes(exc)
    timed_out = isinstance(exc, TimeoutError)
    why = f"no answer within {timeout_ms / 1000:g} s" if timed_out else describe(exc, errors_pb2)
    code, sub = codes if codes is not None else (None, None)
    return KortexRpcError(f"the Gen3 at {host}: {call} failed: {why}", call=call, code=code, sub_code=sub,
                          timed_out=timed_out)  # fmt: skip
