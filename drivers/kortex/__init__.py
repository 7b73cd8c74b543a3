"""Kinova Gen3 7-DoF arm over Kinova's own Python API, `kortex_api`.

`kortex_api` is Kinova's wheel, not on PyPI, so it is imported lazily: this package imports without it, and
constructing a `KortexArm` raises `KortexApiMissingError` with the install steps.

Two links, as Kinova's examples do: a TCP router and session (port 10000) for `Base` (servoing mode, joint
speeds, gripper, actions, faults), a UDP router and session (port 10001) for `BaseCyclic` (feedback, and the
1 kHz low-level frames). Everything the rest of the project sees is SI (rad, rad/s, N·m) with host monotonic
timestamps; degrees and the arm's [0, 360) positions are converted once, in convert.py.

The rooms:
- errors.py: the driver's errors, and what kortex_api's errors (KServerException's codes) say;
- api.py: the lazy import, and what to say when the wheel or its pins are wrong;
- config.py: limits, timing and credentials;
- convert.py: units at the boundary and the checks made before anything is sent (pure);
- link.py: the connection and the two sessions, with a bounded connect;
- high_level.py: the joint-speed stream (40 Hz), with the watchdog and retries of transient send errors;
- low_level.py: the 1 kHz cyclic loop, which calls nothing but Refresh;
- actions.py: moves, clearing faults, recovering an arm left in low-level servoing, hand guiding, the serial;
- arm.py: `KortexArm`, its lifecycle and the helpers the rest go through;
- threads.py, exits.py: the periodic thread, and closing the arm on every way out of the process.

Safety on the host: speed caps and position limits are checked before anything is sent (KortexLimitError,
nothing sent); a watchdog stops the arm when the control loop stops sending; a fault reported by the arm
latches and is cleared only by `clear_faults()` (the operator's request); `close()` - run by `with`, at
interpreter exit and, through SIGTERM -> SystemExit, on termination - stops the arm, returns to
SINGLE_LEVEL_SERVOING, closes both sessions and disconnects. Credentials come from the environment or a
config file and are never logged, shown in repr() or returned by describe().
"""

from drivers.kortex.actions import ADMITTANCE_MODES, KortexRecovery
from drivers.kortex.api import INSTALL_HINT, PINS, WHEEL, load_kortex_api
from drivers.kortex.arm import KortexArm, KortexStatus
from drivers.kortex.config import (
    DEFAULT_SPEED_CAP_DEG_S,
    DEFAULT_SPEED_CAPS_RAD_S,
    ENV_CONFIG,
    ENV_PASSWORD,
    ENV_USER,
    HW_POSITION_LIMITS_DEG,
    HW_POSITION_LIMITS_RAD,
    HW_SPEED_LIMITS_DEG_S,
    HW_SPEED_LIMITS_RAD_S,
    MODE_FOR_COMMAND,
    MODES,
    TCP_PORT,
    UDP_PORT,
    KortexConfig,
    KortexCredentials,
    Mode,
    default_config_path,
)
from drivers.kortex.convert import (
    check_position_limits,
    check_position_step,
    check_speed_caps,
    check_velocity_heading,
    fault_summary,
    next_frame_id,
    wrap_to_pi,
)
from drivers.kortex.errors import (
    KortexActionError,
    KortexApiMissingError,
    KortexConnectionError,
    KortexCredentialsError,
    KortexError,
    KortexFaultError,
    KortexLimitError,
    KortexLinkError,
    KortexNotReadyError,
    KortexRpcError,
    KortexWatchdogError,
    describe,
    kortex_codes,
)
from drivers.kortex.threads import _Periodic

__all__ = [
    "ADMITTANCE_MODES",
    "DEFAULT_SPEED_CAPS_RAD_S",
    "DEFAULT_SPEED_CAP_DEG_S",
    "ENV_CONFIG",
    "ENV_PASSWORD",
    "ENV_USER",
    "HW_POSITION_LIMITS_DEG",
    "HW_POSITION_LIMITS_RAD",
    "HW_SPEED_LIMITS_DEG_S",
    "HW_SPEED_LIMITS_RAD_S",
    "INSTALL_HINT",
    "MODES",
    "MODE_FOR_COMMAND",
    "PINS",
    "TCP_PORT",
    "UDP_PORT",
    "WHEEL",
    "KortexActionError",
    "KortexApiMissingError",
    "KortexArm",
    "KortexConfig",
    "KortexConnectionError",
    "KortexCredentials",
    "KortexCredentialsError",
    "KortexError",
    "KortexFaultError",
    "KortexLimitError",
    "KortexLinkError",
    "KortexNotReadyError",
    "KortexRecovery",
    "KortexRpcError",
    "KortexStatus",
    "KortexWatchdogError",
    "Mode",
    "_Periodic",
    "check_position_limits",
    "check_position_step",
    "check_speed_caps",
    "check_velocity_heading",
    "default_config_path",
    "describe",
    "fault_summary",
    "kortex_codes",
    "load_kortex_api",
    "next_frame_id",
    "wrap_to_pi",
]
