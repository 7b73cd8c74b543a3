"""Kinova Gen3 7-DoF arm over Kinova's own Python API, `kortex_api`.

`kortex_api` is Kinova's wheel, not on PyPI, so it is imported lazily: this module imports without it, and
constructing a `KortexArm` raises `KortexApiMissingError` with the install steps.

Two links, as Kinova's examples do: a TCP router and session (port 10000) for `Base` (servoing mode, joint
speeds, gripper, actions, faults), a UDP router and session (port 10001) for `BaseCyclic` (feedback, and the
1 kHz low-level frames). Everything the rest of the project sees is SI (rad, rad/s, N·m) with host monotonic
timestamps; degrees and the arm's [0, 360) positions are converted here, once, in `_FeedbackConverter`
(feedback) and `_deg_wrapped` (commands).

Command modes (`mode=`):
- "high_level": `send_joint_velocities` stores the newest command; a dedicated thread sends it with
  `SendJointSpeedsCommand` (all seven joints, deg/s) at most at `command_rate_hz` (the base takes one high-level
  command every 25 ms), newest command winning, and reads feedback, arm state and fault banks every cycle.
- "low_level": a 1 kHz thread streams `BaseCyclic.Command` frames in LOW_LEVEL_SERVOING. The setpoint starts
  at the measured positions (the first frame copies them) and follows the control loop's commands: velocities
  are integrated, positions interpolated over the interval between commands, every step capped by the speed
  caps; frame_id is incremented mod 65536 and copied into each actuator's command_id.

Safety on the host: speed caps and position limits are checked before anything is sent (KortexLimitError,
nothing sent); a watchdog stops the arm (zero speed or hold, then Stop()) when the control loop stops sending;
a fault reported by the arm latches and is cleared only by `clear_faults()` (the operator's request); `close()`
- run by `with`, at interpreter exit and, through SIGTERM -> SystemExit, on termination - sends Stop(), returns
to SINGLE_LEVEL_SERVOING, closes both sessions and disconnects. Credentials come from the environment or a
config file and are never logged, shown in repr() or returned by describe().
"""

from __future__ import annotations

import atexit
import collections
import collections.abc
import contextlib
import functools
import importlib
import logging
import math
import os
import signal
import threading
import time
import tomllib
import weakref
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from types import FrameType
from typing import Any, Literal

import numpy as np

from drivers import rt
from drivers.base import N_JOINTS, JointState

log = logging.getLogger(__name__)

Mode = Literal["high_level", "low_level"]
MODES: tuple[str, ...] = ("high_level", "low_level")
# The protocol's `arm.command_mode` names the same two modes by what the control loop sends.
MODE_FOR_COMMAND: dict[str, Mode] = {"velocity": "high_level", "position": "low_level"}

TCP_PORT = 10000  # Base and configuration services
UDP_PORT = 10001  # BaseCyclic: feedback and low-level frames, up to 1 kHz

ENV_USER = "VALVE_KORTEX_USER"
ENV_PASSWORD = "VALVE_KORTEX_PASSWORD"
ENV_CONFIG = "VALVE_KORTEX_CONFIG"

# Gen3 7-DoF hardware limits (hardware.md §1), joint order 0..6 = joints 1..7.
HW_SPEED_LIMITS_DEG_S: tuple[float, ...] = (80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0)
HW_POSITION_LIMITS_DEG: tuple[float | None, ...] = (None, 128.9, None, 147.8, None, 120.3, None)
HW_SPEED_LIMITS_RAD_S: tuple[float, ...] = tuple(math.radians(v) for v in HW_SPEED_LIMITS_DEG_S)
HW_POSITION_LIMITS_RAD: tuple[float | None, ...] = tuple(
    None if v is None else math.radians(v) for v in HW_POSITION_LIMITS_DEG
)
DEFAULT_SPEED_CAP_DEG_S = 20.0  # a quarter of the hardware limit
DEFAULT_SPEED_CAPS_RAD_S: tuple[float, ...] = (math.radians(DEFAULT_SPEED_CAP_DEG_S),) * N_JOINTS

_FRAME_ID_MOD = 0x10000  # frame_id and command_id are 16-bit on the arm

INSTALL_HINT = (
    "Kinova's Python API is not on PyPI. Download the wheel kortex_api-2.6.0.post3-py3-none-any.whl from Kinova "
    "(https://github.com/Kinovarobotics/kortex, 'Download links'), then install it without its pinned "
    "protobuf==3.5.1, which breaks on Python >= 3.10:\n"
    "    pip install protobuf==3.20.3 deprecated      # or: pip install -e '.[kortex]'\n"
    "    pip install --no-deps kortex_api-2.6.0.post3-py3-none-any.whl"
)


# ---- errors ---------------------------------------------------------------------------------------------


class KortexError(Exception):
    """Anything that went wrong talking to, or refusing to command, the Gen3."""


class KortexApiMissingError(KortexError, ImportError):
    """Kinova's `kortex_api` wheel is not installed, or does not import."""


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
    """Feedback or frames stopped coming back from the arm."""


class KortexActionError(KortexError):
    """A move (stored action or joint pose) was not found, aborted, or did not finish in time."""


# ---- the lazily imported API ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Api:
    """The parts of `kortex_api` the driver uses, resolved once."""

    TCPTransport: Any
    UDPTransport: Any
    RouterClient: Any
    RouterClientSendOptions: Any
    SessionManager: Any
    BaseClient: Any
    BaseCyclicClient: Any
    Session_pb2: Any
    Base_pb2: Any
    BaseCyclic_pb2: Any
    Common_pb2: Any
    KServerException: Any


def _restore_collections_aliases() -> None:
    # Kinova's examples do this on Python >= 3.10: older protobuf code still looks these up in `collections`.
    for name in ("MutableMapping", "MutableSequence"):
        if not hasattr(collections, name):
            setattr(collections, name, getattr(collections.abc, name))


def load_kortex_api() -> _Api:
    """Import `kortex_api`, or raise KortexApiMissingError saying how to install it."""
    _restore_collections_aliases()
    try:
        mod = importlib.import_module
        router = mod("kortex_api.RouterClient")
        messages = "kortex_api.autogen.messages."
        stubs = "kortex_api.autogen.client_stubs."
        return _Api(
            TCPTransport=mod("kortex_api.TCPTransport").TCPTransport,
            UDPTransport=mod("kortex_api.UDPTransport").UDPTransport,
            RouterClient=router.RouterClient,
            RouterClientSendOptions=router.RouterClientSendOptions,
            SessionManager=mod("kortex_api.SessionManager").SessionManager,
            BaseClient=mod(stubs + "BaseClientRpc").BaseClient,
            BaseCyclicClient=mod(stubs + "BaseCyclicClientRpc").BaseCyclicClient,
            Session_pb2=mod(messages + "Session_pb2"),
            Base_pb2=mod(messages + "Base_pb2"),
            BaseCyclic_pb2=mod(messages + "BaseCyclic_pb2"),
            Common_pb2=mod(messages + "Common_pb2"),
            KServerException=mod("kortex_api.Exceptions.KServerException").KServerException,
        )
    except (ImportError, AttributeError) as exc:
        if isinstance(exc, ModuleNotFoundError) and exc.name == "kortex_api":
            what = "The Kinova Gen3 driver needs the `kortex_api` package, which is not installed."
        else:
            what = f"`kortex_api` is installed but does not import ({type(exc).__name__}: {exc})."
        raise KortexApiMissingError(f"{what}\n{INSTALL_HINT}") from exc


def _dist_version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "unknown"


# ---- credentials -------------------------------------------------------------------------------------------


def default_config_path(env: Mapping[str, str] | None = None) -> Path:
    """$VALVE_KORTEX_CONFIG, else $XDG_CONFIG_HOME/valve/kortex.toml, else ~/.config/valve/kortex.toml."""
    env = os.environ if env is None else env
    if env.get(ENV_CONFIG):
        return Path(env[ENV_CONFIG]).expanduser()
    base = Path(env["XDG_CONFIG_HOME"]) if env.get("XDG_CONFIG_HOME") else Path.home() / ".config"
    return base / "valve" / "kortex.toml"


@dataclass(frozen=True, slots=True)
class KortexCredentials:
    """A Kortex login. Neither field appears in repr(); never log or store them."""

    username: str = field(repr=False)
    password: str = field(repr=False)
    source: str = field(default="argument", compare=False)  # where they came from, for error messages

    def __post_init__(self) -> None:
        if not isinstance(self.username, str) or not self.username:
            raise KortexCredentialsError(f"empty Kortex username (from {self.source})")
        if not isinstance(self.password, str) or not self.password:
            raise KortexCredentialsError(f"empty Kortex password (from {self.source})")

    @classmethod
    def resolve(cls, env: Mapping[str, str] | None = None, path: Path | None = None) -> KortexCredentials:
        """From VALVE_KORTEX_USER / VALVE_KORTEX_PASSWORD, else from the [kortex] table of the config file."""
        env = os.environ if env is None else env
        user, password = env.get(ENV_USER), env.get(ENV_PASSWORD)
        if user or password:
            if not (user and password):
                missing = ENV_PASSWORD if user else ENV_USER
                raise KortexCredentialsError(f"{missing} is not set (set both {ENV_USER} and {ENV_PASSWORD})")
            return cls(user, password, source="environment")
        path = default_config_path(env) if path is None else path
        if path.is_file():
            return cls._from_file(path)
        raise KortexCredentialsError(
            f"no Kortex credentials: set {ENV_USER} and {ENV_PASSWORD}, or write them to {path} as\n"
            '    [kortex]\n    username = "..."\n    password = "..."\n'
            f"(chmod 600 it; {ENV_CONFIG} points to another file)"
        )

    @classmethod
    def _from_file(cls, path: Path) -> KortexCredentials:
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise KortexCredentialsError(f"cannot read Kortex credentials from {path}: {exc}") from None
        section = table.get("kortex", table)
        user, password = section.get("username"), section.get("password")
        if not (isinstance(user, str) and isinstance(password, str)):
            raise KortexCredentialsError(f"{path}: expected string keys username and password under [kortex]")
        if path.stat().st_mode & 0o077:
            log.warning("%s is readable by other users: chmod 600 it", path)
        return cls(user, password, source=str(path))


# ---- configuration -----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class KortexConfig:
    """Limits and timing. Caps and limits may only be tighter than the hardware's."""

    speed_caps_rad_s: tuple[float, ...] = DEFAULT_SPEED_CAPS_RAD_S
    position_limits_rad: tuple[float | None, ...] = HW_POSITION_LIMITS_RAD  # symmetric ±; None = continuous
    position_margin_rad: float = math.radians(2.0)  # commands stay this far inside the position limits
    watchdog_s: float = 0.1  # longest gap between control-loop commands before the arm is stopped
    command_rate_hz: float = 40.0  # high-level sends; the base takes one command every 25 ms
    cyclic_rate_hz: float = 1000.0  # low-level frames
    cyclic_timeout_ms: int = 3  # per Refresh, as in Kinova's low-level examples
    feedback_timeout_ms: int = 50  # per RefreshFeedback
    feedback_loss_s: float = 0.1  # no feedback for this long: the link is lost, stop
    rpc_timeout_ms: int = 2000  # Base calls (the API's default is 10 s)
    action_timeout_s: float = 30.0  # bounded wait on a move's ACTION_END
    session_inactivity_timeout_ms: int = 60000  # as in Kinova's examples
    connection_inactivity_timeout_ms: int = 2000
    # SCHED_FIFO priority of the streaming thread (it also trips the host watchdog): above the control
    # loop's, so a busy loop cannot keep it off the CPU (drivers/rt.py; the GIL is not ranked). None: default scheduler.
    rt_priority: int | None = None

    def __post_init__(self) -> None:
        self._check_caps()
        self._check_limits()
        rt.check_priority("KortexConfig.rt_priority", self.rt_priority)
        positive = (
            "position_margin_rad",
            "watchdog_s",
            "command_rate_hz",
            "cyclic_rate_hz",
            "cyclic_timeout_ms",
            "feedback_timeout_ms",
            "feedback_loss_s",
            "rpc_timeout_ms",
            "action_timeout_s",
            "session_inactivity_timeout_ms",
            "connection_inactivity_timeout_ms",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"KortexConfig.{name} = {value!r}: must be a finite number > 0")
        if self.watchdog_s > 1.0:
            raise ValueError(f"KortexConfig.watchdog_s = {self.watchdog_s}: at most 1 s (a few control periods)")
        if self.command_rate_hz > 40.0:
            raise ValueError(f"KortexConfig.command_rate_hz = {self.command_rate_hz}: the base takes at most 40 Hz")
        if self.cyclic_rate_hz > 1000.0:
            raise ValueError(f"KortexConfig.cyclic_rate_hz = {self.cyclic_rate_hz}: the arm takes at most 1 kHz")

    def _check_caps(self) -> None:
        caps = self.speed_caps_rad_s
        if len(caps) != N_JOINTS:
            raise ValueError(f"KortexConfig.speed_caps_rad_s: {len(caps)} values, expected {N_JOINTS}")
        for j, (cap, hw) in enumerate(zip(caps, HW_SPEED_LIMITS_RAD_S, strict=True)):
            if not (math.isfinite(cap) and 0 < cap <= hw):
                raise ValueError(
                    f"KortexConfig.speed_caps_rad_s[{j}] (joint {j + 1}) = {cap!r} rad/s: must be > 0 and at most "
                    f"the hardware limit {hw:.4f} rad/s ({HW_SPEED_LIMITS_DEG_S[j]:g}°/s)"
                )

    def _check_limits(self) -> None:
        limits = self.position_limits_rad
        if len(limits) != N_JOINTS:
            raise ValueError(f"KortexConfig.position_limits_rad: {len(limits)} values, expected {N_JOINTS}")
        for j, (lim, hw) in enumerate(zip(limits, HW_POSITION_LIMITS_RAD, strict=True)):
            if lim is None and hw is None:
                continue
            if lim is None or not (math.isfinite(lim) and lim > self.position_margin_rad):
                raise ValueError(f"KortexConfig.position_limits_rad[{j}] (joint {j + 1}) = {lim!r}: must be > margin")
            if hw is not None and lim > hw:
                raise ValueError(
                    f"KortexConfig.position_limits_rad[{j}] (joint {j + 1}) = {lim:.4f} rad: wider than the "
                    f"hardware limit ±{hw:.4f} rad (±{HW_POSITION_LIMITS_DEG[j]}°)"
                )

    def soft_limits_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) per joint with the margin applied; ±inf for continuous joints."""
        hi = np.array([np.inf if v is None else v - self.position_margin_rad for v in self.position_limits_rad])
        return -hi, hi


# ---- conversions and checks (pure) -------------------------------------------------------------------------


def wrap_to_pi(q_rad: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(q_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def _deg_wrapped(q_rad: np.ndarray) -> list[float]:
    """SI to the arm's command convention: degrees in [0, 360)."""
    deg = np.degrees(q_rad) % 360.0
    return [0.0 if v >= 360.0 else float(v) for v in deg]


def next_frame_id(frame_id: int) -> int:
    return (frame_id + 1) % _FRAME_ID_MOD


class _FeedbackConverter:
    """Feedback in degrees, [0, 360), to SI: the single place the arm's units are converted.

    Limited joints (2, 4, 6) map to [-180°, 180°), which is exact because their range is narrower; continuous
    joints are unwrapped against the previous reading, so they stay continuous through 0°/360°.
    """

    def __init__(self) -> None:
        self._continuous = np.array([v is None for v in HW_POSITION_LIMITS_DEG])
        self._prev: np.ndarray | None = None
        self._lock = threading.Lock()

    def positions_rad(self, positions_deg: np.ndarray) -> np.ndarray:
        q = wrap_to_pi(np.radians(positions_deg))
        with self._lock:
            if self._prev is not None:
                c = self._continuous
                q[c] = self._prev[c] + wrap_to_pi(q[c] - self._prev[c])
            self._prev = q.copy()
        return q

    def state(self, fb: Any, t_mono_ns: int, fault: bool) -> JointState:
        acts = fb.actuators
        pos = np.array([a.position for a in acts], dtype=float)
        vel = np.array([a.velocity for a in acts], dtype=float)
        tau = np.array([a.torque for a in acts], dtype=float)  # N·m, as reported
        return JointState(self.positions_rad(pos), np.radians(vel), t_mono_ns, tau, fault)


def fault_summary(fb: Any, in_fault_state: int) -> str:
    """What the feedback says is wrong ("" when healthy): arm state and the base and actuator fault banks."""
    parts = []
    base = fb.base
    if base.active_state == in_fault_state:
        parts.append("arm state ARMSTATE_IN_FAULT")
    if base.fault_bank_a or base.fault_bank_b:
        parts.append(f"base fault banks a=0x{base.fault_bank_a:08x} b=0x{base.fault_bank_b:08x}")
    for j, a in enumerate(fb.actuators):
        if a.fault_bank_a or a.fault_bank_b:
            parts.append(f"joint {j + 1} fault banks a=0x{a.fault_bank_a:08x} b=0x{a.fault_bank_b:08x}")
    return "; ".join(parts)


def _as_joint_vector(value: Any, name: str) -> np.ndarray:
    v = np.array(value, dtype=float).reshape(-1)
    if v.shape != (N_JOINTS,):
        raise KortexLimitError(f"{name}: expected {N_JOINTS} values, got shape {np.shape(value)}; nothing was sent")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        j = int(bad[0])
        raise KortexLimitError(f"{name}: joint {j + 1} (index {j}) is {v[j]}; nothing was sent")
    return v


def _joint(j: int) -> str:
    return f"joint {j + 1} (index {j})"


def check_speed_caps(qd_rad_s: np.ndarray, caps_rad_s: np.ndarray) -> None:
    over = np.flatnonzero(np.abs(qd_rad_s) > caps_rad_s)
    if over.size:
        j = int(over[0])
        raise KortexLimitError(
            f"{_joint(j)} speed {qd_rad_s[j]:+.4f} rad/s ({math.degrees(qd_rad_s[j]):+.1f}°/s) exceeds the cap "
            f"{caps_rad_s[j]:.4f} rad/s ({math.degrees(caps_rad_s[j]):.1f}°/s); nothing was sent"
        )


def check_position_limits(q_rad: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str = "position") -> None:
    out = np.flatnonzero((q_rad < lo) | (q_rad > hi))
    if out.size:
        j = int(out[0])
        raise KortexLimitError(
            f"{_joint(j)} {what} {q_rad[j]:+.4f} rad ({math.degrees(q_rad[j]):+.1f}°) is outside the limit "
            f"±{hi[j]:.4f} rad (±{math.degrees(hi[j]):.1f}°, margin included); nothing was sent"
        )


def check_position_step(q_rad: np.ndarray, ref_rad: np.ndarray, caps_rad_s: np.ndarray, within_s: float) -> None:
    """Refuse a target the capped setpoint could not reach before the watchdog deadline (a jump)."""
    step = np.abs(q_rad - ref_rad)
    over = np.flatnonzero(step > caps_rad_s * within_s)
    if over.size:
        j = int(over[0])
        raise KortexLimitError(
            f"{_joint(j)} target {q_rad[j]:+.4f} rad is {step[j]:.4f} rad from the setpoint {ref_rad[j]:+.4f} rad: "
            f"more than the cap {caps_rad_s[j]:.4f} rad/s covers in the watchdog deadline {within_s:g} s; "
            "nothing was sent"
        )


def check_velocity_heading(
    q_rad: np.ndarray, qd_rad_s: np.ndarray, horizon_s: float, lo: np.ndarray, hi: np.ndarray
) -> None:
    """Refuse a speed that would carry a joint past its limit before the watchdog could stop it."""
    q_end = q_rad + qd_rad_s * horizon_s
    out = np.flatnonzero(((q_end > hi) & (qd_rad_s > 0)) | ((q_end < lo) & (qd_rad_s < 0)))
    if out.size:
        j = int(out[0])
        raise KortexLimitError(
            f"{_joint(j)} speed {qd_rad_s[j]:+.4f} rad/s from {q_rad[j]:+.4f} rad would pass the limit "
            f"±{hi[j]:.4f} rad within {horizon_s:.3f} s; nothing was sent"
        )


# ---- threads, link and exit hooks --------------------------------------------------------------------------


class _Periodic:
    """Runs `step()` every `period_s` on a daemon thread until stopped or `step()` returns False."""

    def __init__(
        self,
        name: str,
        period_s: float,
        step: Callable[[], bool],
        on_crash: Callable[[BaseException], None],
        rt_priority: int | None = None,
    ) -> None:
        self._period_s = period_s
        self._step = step
        self._on_crash = on_crash
        self._rt_priority = rt_priority
        self.rt_granted: bool | None = None  # None: not asked for (or not started yet)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.overruns = 0

    def start(self) -> None:
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout_s: float) -> bool:
        self._stop.set()
        if threading.current_thread() is not self._thread and self._thread.ident is not None:
            self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _run(self) -> None:
        try:
            self.rt_granted = rt.enter_fifo(self._rt_priority, self._thread.name)
            next_t = time.monotonic()
            while not self._stop.is_set():
                if not self._step():
                    return
                next_t += self._period_s
                delay = next_t - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    self.overruns += 1
                    if delay < -10 * self._period_s:  # after a stall, resynchronise rather than burst
                        next_t = time.monotonic()
        except BaseException as exc:
            self._on_crash(exc)


@dataclass
class _Channel:
    transport: Any
    router: Any
    session: Any = None


class _Link:
    """The TCP and UDP routers and sessions. Credentials live only in the CreateSessionInfo it sends."""

    def __init__(
        self,
        api: _Api,
        host: str,
        credentials: KortexCredentials,
        config: KortexConfig,
        on_connection_timeout: Callable[[], None],
    ) -> None:
        self._api = api
        self._host = host
        self._credentials = credentials
        self._config = config
        self._on_connection_timeout = on_connection_timeout
        self._channels: list[_Channel] = []
        self.base: Any = None
        self.base_cyclic: Any = None

    def open(self) -> None:
        tcp = self._open_channel(self._api.TCPTransport, TCP_PORT)
        udp = self._open_channel(self._api.UDPTransport, UDP_PORT)
        self.base = self._api.BaseClient(tcp.router)
        self.base_cyclic = self._api.BaseCyclicClient(udp.router)

    def _open_channel(self, transport_cls: Any, port: int) -> _Channel:
        transport = transport_cls()
        router = self._api.RouterClient(transport, self._on_router_error)
        transport.connect(self._host, port)
        channel = _Channel(transport, router)
        self._channels.append(channel)  # from here on close() undoes it
        try:
            session = self._api.SessionManager(router, connectionTimeoutCallback=self._on_connection_timeout)
        except TypeError:  # older wheels have no callback argument
            session = self._api.SessionManager(router)
        try:
            session.CreateSession(self._session_info(), self._options(self._config.rpc_timeout_ms))
        except Exception as exc:
            raise KortexError(f"could not open a Kortex session on {self._host}:{port}: {exc}") from None
        channel.session = session
        return channel

    def _session_info(self) -> Any:
        info = self._api.Session_pb2.CreateSessionInfo()
        info.username = self._credentials.username
        info.password = self._credentials.password
        info.session_inactivity_timeout = int(self._config.session_inactivity_timeout_ms)
        info.connection_inactivity_timeout = int(self._config.connection_inactivity_timeout_ms)
        return info

    def _options(self, timeout_ms: float) -> Any:
        options = self._api.RouterClientSendOptions()
        options.timeout_ms = int(timeout_ms)
        return options

    @staticmethod
    def _on_router_error(exc: Exception) -> None:
        log.warning("kortex router error: %s", exc)

    def close(self) -> list[Exception]:
        """Close the sessions and disconnect, UDP first (the reverse of opening); every step is attempted."""
        errors: list[Exception] = []
        for channel in reversed(self._channels):
            steps: list[Callable[[], Any]] = []
            if channel.session is not None:
                steps.append(functools.partial(channel.session.CloseSession, self._options(1000)))
            steps += [functools.partial(channel.router.SetActivationStatus, False), channel.transport.disconnect]
            for step in steps:
                try:
                    step()
                except Exception as exc:
                    errors.append(exc)
        self._channels.clear()
        return errors


def _sigterm_to_exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)  # unwinds `with` blocks and finally clauses, so close() runs


class _ExitGuard:
    """Close every connected arm at interpreter exit; turn SIGTERM into SystemExit while one is connected."""

    def __init__(self) -> None:
        self._arms: weakref.WeakSet[KortexArm] = weakref.WeakSet()
        self._lock = threading.Lock()
        self._atexit_registered = False
        self._sigterm_installed = False

    def watch(self, arm: KortexArm) -> None:
        with self._lock:
            self._arms.add(arm)
            if not self._atexit_registered:
                atexit.register(self._close_all)
                self._atexit_registered = True
            if _in_main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
                signal.signal(signal.SIGTERM, _sigterm_to_exit)
                self._sigterm_installed = True
            elif not self._sigterm_installed:
                log.debug("SIGTERM already handled by the application: it must close the arm")

    def forget(self, arm: KortexArm) -> None:
        with self._lock:
            self._arms.discard(arm)
            if self._arms or not self._sigterm_installed or not _in_main_thread():
                return
            if signal.getsignal(signal.SIGTERM) is _sigterm_to_exit:
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
            self._sigterm_installed = False

    def _close_all(self) -> None:
        for arm in list(self._arms):
            try:
                arm.close()
            except Exception:
                log.exception("closing %r at exit", arm)


_EXIT_GUARD = _ExitGuard()


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def _deferred_signals() -> Iterator[None]:
    """Hold SIGINT/SIGTERM until the block is done (a second one forces), so a shutdown is not cut short."""
    if not _in_main_thread():
        yield
        return
    pending: list[int] = []

    def defer(signum: int, frame: FrameType | None) -> None:
        if pending:
            raise KeyboardInterrupt if signum == signal.SIGINT else SystemExit(128 + signum)
        pending.append(signum)
        log.warning("signal %d during the arm's shutdown: finishing it first (send again to force)", signum)

    previous = {s: signal.signal(s, defer) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if pending:
        raise KeyboardInterrupt if pending[0] == signal.SIGINT else SystemExit(128 + pending[0])


# ---- the arm -----------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class KortexStatus:
    """What `valve robot check` shows."""

    active_state: str  # e.g. "ARMSTATE_SERVOING_READY"
    servoing_mode: str  # e.g. "SINGLE_LEVEL_SERVOING"
    in_fault: bool
    ready: bool
    faults: str  # "" when none
    base_fault_banks: tuple[int, int]
    actuator_fault_banks: tuple[tuple[int, int], ...]
    joint_state: JointState


@dataclass
class _Command:
    """The control loop's newest command (guarded by KortexArm._state_lock)."""

    kind: str | None = None  # "velocity" (rad/s) or "position" (rad)
    value: np.ndarray | None = None
    seq: int = 0
    t_s: float = 0.0  # monotonic
    interval_s: float = 0.0  # between the last two position commands, for interpolation
    armed: bool = False  # the watchdog watches only while a command stands

    def driving(self, setpoint: np.ndarray | None) -> bool:
        if not self.armed or self.value is None:
            return False
        if self.kind == "velocity":
            return bool(np.any(self.value != 0.0))
        return setpoint is None or bool(np.any(np.abs(self.value - setpoint) > 1e-9))


class KortexArm:
    """The Gen3 behind the `Arm` protocol. Use as a context manager: `with KortexArm(host) as arm: ...`.

    `connect()` opens the links (status, faults, moves); `start()` checks the arm is ready and starts the
    command mode; `close()` stops the arm and tears everything down. All three are idempotent.
    """

    n_joints: int = N_JOINTS

    def __init__(
        self,
        host: str,
        *,
        mode: str = "high_level",
        config: KortexConfig | None = None,
        credentials: KortexCredentials | None = None,
    ) -> None:
        if not isinstance(host, str) or not host.strip():
            raise ValueError(f"KortexArm: host must be an address, got {host!r}")
        resolved = MODE_FOR_COMMAND.get(mode, mode)
        if resolved not in MODES:
            raise ValueError(f"KortexArm: mode must be one of {MODES} (or {tuple(MODE_FOR_COMMAND)}), got {mode!r}")
        self.host = host.strip()
        self.mode: Mode = resolved  # type: ignore[assignment]
        self.config = config if config is not None else KortexConfig()
        self._api = load_kortex_api()
        self._credentials = credentials if credentials is not None else KortexCredentials.resolve()
        self._caps = np.array(self.config.speed_caps_rad_s)
        self._lo, self._hi = self.config.soft_limits_rad()
        self._convert = _FeedbackConverter()
        self._link: _Link | None = None
        self._stream: _Periodic | None = None
        self._op_lock = threading.RLock()  # lifecycle and moves
        self._tcp_lock = threading.RLock()  # one Base call at a time
        self._udp_lock = threading.Lock()  # one BaseCyclic call at a time
        self._state_lock = threading.Lock()  # command, error, latest feedback
        self._cmd = _Command()
        self._error: KortexError | None = None
        self._watchdog = threading.Event()
        self._fb: Any = None
        self._fb_t_ns = 0
        self._last_q: np.ndarray | None = None
        self._connected = False
        self._started = False
        self._closed = False
        self._commanded = False  # sent anything that moves the arm or changes its mode: close() must stop it
        # high-level thread
        self._hl_sent_seq = -1
        self._hl_moving = False
        self._hl_last_fb_s = 0.0
        # low-level thread
        self._frame_id = 0
        self._frame: Any = None
        self._sp: np.ndarray | None = None  # setpoint, rad
        self._ll_seq = -1
        self._seg_start: np.ndarray | None = None
        self._seg_t0 = 0.0
        self._seg_T = 0.0
        self._ll_last_t = 0.0
        self._ll_last_ok = 0.0
        self._ll_stop_requested = False

    # ---- lifecycle -----------------------------------------------------------------------------------

    def connect(self) -> None:
        """Open the TCP and UDP sessions. Nothing moves; commands need start()."""
        with self._op_lock:
            self._require_open()
            if self._connected:
                return
            link = _Link(self._api, self.host, self._credentials, self.config, self._on_connection_timeout)
            self._link = link
            _EXIT_GUARD.watch(self)
            log.info("connecting to the Gen3 at %s (TCP %d, UDP %d)", self.host, TCP_PORT, UDP_PORT)
            try:
                link.open()
                self._connected = True
                self._check_actuator_count()
            except BaseException:
                self.close()
                raise

    def start(self) -> None:
        """Refuse unless the arm is ready and not in fault, then start the command mode."""
        with self._op_lock:
            self._require_open()
            if self._started:
                return
            try:
                self.connect()
                self._check_ready("refusing to start")
                self._commanded = True
                single = self._servoing_msg(self._api.Base_pb2.SINGLE_LEVEL_SERVOING)
                self._base("SetServoingMode", single)
                self._base("Stop")
                self._start_stream()
                self._started = True
                log.info("Gen3 at %s started in %s mode", self.host, self.mode)
            except BaseException:
                self.close()
                raise

    def close(self) -> None:
        """Stop, back to single-level servoing, close both sessions, disconnect. Safe to call again."""
        with self._op_lock:
            if self._closed:
                return
            self._closed = True
            with _deferred_signals():
                self._teardown()
            _EXIT_GUARD.forget(self)  # after the deferral restored the handlers it replaced

    def _teardown(self) -> None:
        base_pb2 = self._api.Base_pb2
        steps: list[tuple[str, Callable[[], Any]]] = [("stopping the stream thread", self._stop_stream_thread)]
        # A read-only session (status) leaves the arm alone: it may be another client's arm right now.
        if self._connected and self._commanded:
            if self.mode == "high_level" and self._started:
                steps.append(
                    (
                        "zero joint speeds",
                        lambda: self._base("SendJointSpeedsCommand", self._speeds_msg(None), critical=True),
                    )
                )
            steps += [
                ("Stop()", lambda: self._base("Stop", critical=True)),
                (
                    "SetServoingMode(SINGLE_LEVEL_SERVOING)",
                    lambda: self._base(
                        "SetServoingMode", self._servoing_msg(base_pb2.SINGLE_LEVEL_SERVOING), critical=True
                    ),
                ),
            ]
        for what, step in steps:
            try:
                step()
            except Exception as exc:
                log.error("closing the Gen3 at %s: %s failed: %s", self.host, what, exc)
        if self._link is not None:
            for exc in self._link.close():
                log.warning("closing the Gen3 sessions at %s: %s", self.host, exc)
        self._connected = False
        log.info("Gen3 at %s closed", self.host)

    def __enter__(self) -> KortexArm:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "started" if self._started else "connected" if self._connected else "idle"
        return f"KortexArm(host={self.host!r}, mode={self.mode!r}, {state})"

    def describe(self) -> dict[str, Any]:
        """Driver facts for the log's metadata (JSON-safe, no credentials)."""
        cfg = self.config
        return {
            "driver": "kortex",
            "host": self.host,
            "mode": self.mode,
            "tcp_port": TCP_PORT,
            "udp_port": UDP_PORT,
            "kortex_api_version": _dist_version("kortex_api"),
            "speed_caps_rad_s": list(cfg.speed_caps_rad_s),
            "position_limits_rad": [None if v is None else [-v, v] for v in cfg.position_limits_rad],
            "position_margin_rad": cfg.position_margin_rad,
            "watchdog_s": cfg.watchdog_s,
            "command_rate_hz": cfg.command_rate_hz,
            "cyclic_rate_hz": cfg.cyclic_rate_hz,
            "session_inactivity_timeout_ms": cfg.session_inactivity_timeout_ms,
            "connection_inactivity_timeout_ms": cfg.connection_inactivity_timeout_ms,
            "rt_priority": cfg.rt_priority,
            "stream_rt_granted": None if self._stream is None else self._stream.rt_granted,
        }

    # ---- the Arm protocol ------------------------------------------------------------------------------

    def read_state(self) -> JointState:
        """Measured joint state, SI, stamped on the host when the feedback arrived."""
        self._require_connected()
        fb, t_ns = self._feedback()
        return self._to_state(fb, t_ns)

    def send_joint_velocities(self, qd_rad_s: np.ndarray) -> None:
        """Joint speeds in rad/s (all seven). Raises before sending past a cap or toward a limit."""
        qd = _as_joint_vector(qd_rad_s, "qd_rad_s")
        self._require_streaming()
        check_speed_caps(qd, self._caps)
        q_ref = self._sp if self.mode == "low_level" else self._last_q
        if q_ref is not None:
            horizon = self.config.watchdog_s + 2.0 / self._rate_hz()
            check_velocity_heading(q_ref, qd, horizon, self._lo, self._hi)
        self._set_command("velocity", qd)

    def send_joint_positions(self, q_rad: np.ndarray) -> None:
        """Joint position targets in rad (low-level mode), interpolated by the 1 kHz thread."""
        q = _as_joint_vector(q_rad, "q_rad")
        if self.mode != "low_level":
            raise KortexError("send_joint_positions streams low-level setpoints: use KortexArm(..., mode='low_level')")
        self._require_streaming()
        check_position_limits(q, self._lo, self._hi)
        with self._state_lock:
            ref = self._cmd.value if self._cmd.kind == "position" and self._cmd.armed else None
        ref = self._sp if ref is None else ref
        if ref is not None:
            check_position_step(q, ref, self._caps, self.config.watchdog_s)
        self._set_command("position", q)

    def set_gripper(self, closed_fraction: float) -> None:
        """0 = fully open, 1 = fully closed (GripperCommand in GRIPPER_POSITION)."""
        value = float(closed_fraction)
        if not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise KortexLimitError(f"gripper closed_fraction {closed_fraction!r} is not in [0, 1]; nothing was sent")
        self._require_connected()
        base_pb2 = self._api.Base_pb2
        command = base_pb2.GripperCommand()
        command.mode = base_pb2.GRIPPER_POSITION
        finger = command.gripper.finger.add()
        finger.finger_identifier = 1
        finger.value = value
        with self._single_level_section():
            self._base("SendGripperCommand", command)

    def open_gripper(self) -> None:
        self.set_gripper(0.0)

    def close_gripper(self) -> None:
        self.set_gripper(1.0)

    def stop(self) -> None:
        """Stop now: drop the command (hold in low-level), zero speeds, Stop(). Any time, any number of times."""
        if not self._connected or self._closed:
            return
        self._commanded = True
        with self._state_lock:
            self._cmd = _Command(seq=self._cmd.seq + 1)
        if self.mode == "high_level":
            errors = self._halt_high_level()
        else:
            errors = self._try(lambda: self._base("Stop", critical=True))
        if errors:
            raise KortexError(f"stopping the Gen3 at {self.host} failed: {errors[0]}") from errors[0]

    # ---- operations beyond the protocol --------------------------------------------------------------

    @property
    def watchdog_tripped(self) -> threading.Event:
        """Set when the watchdog stopped the arm; cleared by rearm()."""
        return self._watchdog

    @property
    def error(self) -> KortexError | None:
        """The latched safety trip or fault, if any."""
        return self._error

    def rearm(self) -> None:
        """Clear a host-side trip (watchdog, limit) once its cause is understood. Faults need clear_faults()."""
        with self._op_lock:
            with self._state_lock:
                err = self._error
                if err is not None and not isinstance(err, KortexWatchdogError | KortexLimitError):
                    raise type(err)(f"cannot rearm: {err}")
                self._error = None
                self._watchdog.clear()
            if self._started and not self._closed and (self._stream is None or not self._stream.alive):
                self._start_stream()

    def status(self) -> KortexStatus:
        """Arm state, servoing mode, fault banks and the joint state."""
        self._require_connected()
        base_pb2, common_pb2 = self._api.Base_pb2, self._api.Common_pb2
        active = self._base("GetArmState").active_state
        servoing = self._base("GetServoingMode").servoing_mode
        fb, t_ns = self._feedback()
        faults = fault_summary(fb, common_pb2.ARMSTATE_IN_FAULT)
        return KortexStatus(
            active_state=_enum_name(common_pb2.ArmState, active),
            servoing_mode=_enum_name(base_pb2.ServoingMode, servoing),
            in_fault=bool(faults) or active == common_pb2.ARMSTATE_IN_FAULT,
            ready=active == common_pb2.ARMSTATE_SERVOING_READY and not faults,
            faults=faults,
            base_fault_banks=(fb.base.fault_bank_a, fb.base.fault_bank_b),
            actuator_fault_banks=tuple((a.fault_bank_a, a.fault_bank_b) for a in fb.actuators),
            joint_state=self._to_state(fb, t_ns),
        )

    def clear_faults(self) -> KortexStatus:
        """ClearFaults() on the operator's explicit request; the arm stays stopped. Returns the new status."""
        with self._op_lock:
            self._require_connected()
            log.info("clearing faults on the Gen3 at %s at the operator's request", self.host)
            self._commanded = True
            if self.mode == "low_level" and self._stream is not None:
                self._leave_low_level()
            self._base("ClearFaults")
            with self._state_lock:
                if isinstance(self._error, KortexFaultError):
                    self._error = None
            status = self.status()
            if status.in_fault:
                raise KortexFaultError(
                    f"the Gen3 at {self.host} is still in fault after ClearFaults(): "
                    f"{status.faults or status.active_state}"
                )
            if self._started and self._error is None and (self._stream is None or not self._stream.alive):
                self._start_stream()
            return status

    def move_to_action(self, name: str = "Home", *, timeout_s: float | None = None) -> None:
        """Run a stored joint-angle action ("Home", "Retract") and wait for its end, at most `timeout_s`."""
        base_pb2 = self._api.Base_pb2
        with self._op_lock, self._single_level_section(check_ready=True):
            request = base_pb2.RequestedActionType()
            request.action_type = base_pb2.REACH_JOINT_ANGLES
            actions = self._base("ReadAllActions", request).action_list
            handle = next((a.handle for a in actions if a.name == name), None)
            if handle is None:
                found = ", ".join(repr(a.name) for a in actions) or "none"
                raise KortexActionError(
                    f"no stored joint-angle action {name!r} on the Gen3 at {self.host} (found: {found})"
                )
            log.info("moving the Gen3 at %s to its stored action %r", self.host, name)
            self._execute_and_wait(
                lambda: self._base("ExecuteActionFromReference", handle), f"action {name!r}", timeout_s
            )

    def move_to_joints(
        self, q_rad: np.ndarray, *, timeout_s: float | None = None, speed_rad_s: float | None = None
    ) -> None:
        """Move to a joint pose (ReachJointAngles) and wait. Without a speed the firmware picks the profile.

        Continuous joints end at the target modulo one turn: the arm takes angles in [0, 360).
        """
        q = _as_joint_vector(q_rad, "q_rad")
        check_position_limits(q, self._lo, self._hi)
        base_pb2 = self._api.Base_pb2
        action = base_pb2.Action()
        action.name = "valve move_to_joints"
        action.application_data = ""
        reach = action.reach_joint_angles
        for j, deg in enumerate(_deg_wrapped(q)):
            angle = reach.joint_angles.joint_angles.add()
            angle.joint_identifier = j
            angle.value = deg
        if speed_rad_s is not None:
            check_speed_caps(np.full(N_JOINTS, float(speed_rad_s)), self._caps)
            reach.constraint.type = base_pb2.JOINT_CONSTRAINT_SPEED
            reach.constraint.value = math.degrees(float(speed_rad_s))
        with self._op_lock, self._single_level_section(check_ready=True):
            self._execute_and_wait(lambda: self._base("ExecuteAction", action), "move_to_joints", timeout_s)

    # ---- checks and helpers --------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._closed:
            raise KortexError(f"{self!r} is closed; make a new KortexArm")

    def _require_connected(self) -> None:
        self._require_open()
        if not self._connected:
            raise KortexError(f"{self!r} is not connected: call connect() or start(), or use `with`")

    def _require_streaming(self) -> None:
        self._require_connected()
        if not self._started:
            raise KortexError(f"{self!r} is not started: call start(), or use `with KortexArm(...) as arm`")
        self._raise_latched()
        if self._stream is None or not self._stream.alive:
            raise KortexLinkError(f"the {self.mode} command stream to {self.host} is not running")

    def _raise_latched(self) -> None:
        err = self._error
        if err is not None:
            raise type(err)(*err.args)

    def _rate_hz(self) -> float:
        return self.config.cyclic_rate_hz if self.mode == "low_level" else self.config.command_rate_hz

    def _check_actuator_count(self) -> None:
        count = self._base("GetActuatorCount").count
        if count != N_JOINTS:
            raise KortexError(f"the arm at {self.host} has {count} actuators; this driver is for the 7-DoF Gen3")

    def _check_ready(self, why: str) -> None:
        common_pb2 = self._api.Common_pb2
        active = self._base("GetArmState").active_state
        fb, _ = self._refresh_feedback()
        faults = fault_summary(fb, common_pb2.ARMSTATE_IN_FAULT)
        if faults or active == common_pb2.ARMSTATE_IN_FAULT:
            raise KortexFaultError(
                f"{why}: the Gen3 at {self.host} is in fault ({faults or 'ARMSTATE_IN_FAULT'}). Check the arm, then "
                f"clear the faults on request (`valve robot clear-faults --host {self.host}`)"
            )
        if active != common_pb2.ARMSTATE_SERVOING_READY:
            raise KortexNotReadyError(
                f"{why}: the Gen3 at {self.host} is {_enum_name(common_pb2.ArmState, active)}, not "
                f"ARMSTATE_SERVOING_READY (see `valve robot check --host {self.host}`)"
            )

    def _options(self, timeout_ms: float) -> Any:
        options = self._api.RouterClientSendOptions()
        options.timeout_ms = int(timeout_ms)
        return options

    def _base(self, name: str, *args: Any, critical: bool = False) -> Any:
        """One Base call, `Method(*args, deviceId=0, options)`. A critical call proceeds even if the lock is stuck."""
        link = self._link
        if link is None or link.base is None:
            raise KortexError(f"{self!r} is not connected")
        method = getattr(link.base, name)
        options = self._options(self.config.rpc_timeout_ms)
        locked = self._tcp_lock.acquire(timeout=self.config.rpc_timeout_ms / 1000 if critical else -1)
        if not locked:
            log.warning("Base %s sent while another Base call is stuck", name)
        try:
            return method(*args, 0, options)
        finally:
            if locked:
                self._tcp_lock.release()

    @staticmethod
    def _try(step: Callable[[], Any]) -> list[Exception]:
        try:
            step()
        except Exception as exc:
            return [exc]
        return []

    def _servoing_msg(self, mode: int) -> Any:
        info = self._api.Base_pb2.ServoingModeInformation()
        info.servoing_mode = mode
        return info

    def _speeds_msg(self, qd_rad_s: np.ndarray | None) -> Any:
        """JointSpeeds, all seven joints every time, deg/s (None: zero)."""
        speeds = self._api.Base_pb2.JointSpeeds()
        values = [0.0] * N_JOINTS if qd_rad_s is None else [float(v) for v in np.degrees(qd_rad_s)]
        for j, value in enumerate(values):
            speed = speeds.joint_speeds.add()
            speed.joint_identifier = j
            speed.value = value
            speed.duration = 0  # not implemented by the base: the speed holds until the next command
        return speeds

    def _set_command(self, kind: str, value: np.ndarray) -> None:
        now = time.monotonic()
        with self._state_lock:
            self._raise_latched()
            old = self._cmd
            interval = 0.0
            if kind == "position" and old.kind == "position" and old.armed:
                interval = min(max(now - old.t_s, 1.0 / self._rate_hz()), self.config.watchdog_s)
            self._cmd = _Command(kind, value.copy(), old.seq + 1, now, interval, armed=True)

    def _latch(self, error: KortexError) -> bool:
        """Record the first trip or fault; commands raise it until it is cleared."""
        with self._state_lock:
            if self._error is not None:
                return False
            self._error = error
            self._cmd = _Command(seq=self._cmd.seq + 1)
        if isinstance(error, KortexWatchdogError):
            self._watchdog.set()
        # While commanding, a trip is an event worth an error; a fault read by `status` is just the state.
        log.log(logging.ERROR if self._started else logging.INFO, "%s", error)
        return True

    def _on_connection_timeout(self) -> None:
        self._latch(KortexLinkError(f"no answer from the Gen3 at {self.host} within the connection timeout"))

    # ---- feedback -------------------------------------------------------------------------------------

    def _refresh_feedback(self) -> tuple[Any, int]:
        link = self._link
        if link is None or link.base_cyclic is None:
            raise KortexError(f"{self!r} is not connected")
        with self._udp_lock:
            fb = link.base_cyclic.RefreshFeedback(0, self._options(self.config.feedback_timeout_ms))
            t_ns = time.monotonic_ns()
        with self._state_lock:
            self._fb, self._fb_t_ns = fb, t_ns
        return fb, t_ns

    def _feedback(self) -> tuple[Any, int]:
        """The cyclic thread's latest frame while it streams, else a fresh RefreshFeedback."""
        stream = self._stream
        if self.mode == "low_level" and stream is not None and stream.alive:
            stale_ns = int(max(0.01, 10.0 / self.config.cyclic_rate_hz) * 1e9)
            with self._state_lock:
                fb, t_ns = self._fb, self._fb_t_ns
            if fb is not None and time.monotonic_ns() - t_ns < stale_ns:
                return fb, t_ns
        return self._refresh_feedback()

    def _to_state(self, fb: Any, t_ns: int) -> JointState:
        faults = fault_summary(fb, self._api.Common_pb2.ARMSTATE_IN_FAULT)
        state = self._convert.state(fb, t_ns, bool(faults))
        self._last_q = state.q_rad
        if faults:
            self._note_fault(faults)
        return state

    def _note_fault(self, faults: str) -> None:
        self._latch(
            KortexFaultError(
                f"the Gen3 at {self.host} reports a fault: {faults}. Motion stopped; check the arm, then clear the "
                f"faults on request (`valve robot clear-faults --host {self.host}`)"
            )
        )

    # ---- command streams -----------------------------------------------------------------------------

    def _start_stream(self) -> None:
        if self.mode == "low_level":
            self._enter_low_level()
            period, step, name = 1.0 / self.config.cyclic_rate_hz, self._ll_tick, "kortex-cyclic"
        else:
            self._hl_sent_seq, self._hl_moving = -1, False
            self._hl_last_fb_s = time.monotonic()
            period, step, name = 1.0 / self.config.command_rate_hz, self._hl_tick, "kortex-high-level"
        self._stream = _Periodic(name, period, step, self._on_stream_crash, self.config.rt_priority)
        self._stream.start()

    def _stop_stream_thread(self) -> None:
        stream, self._stream = self._stream, None
        if stream is not None and not stream.stop(self.config.rpc_timeout_ms / 1000 + 1.0):
            log.error("the %s thread did not stop in time", self.mode)

    def _on_stream_crash(self, exc: BaseException) -> None:
        self._latch(KortexLinkError(f"the {self.mode} stream to {self.host} failed: {exc!r}"))
        if self.mode == "low_level":
            self._ll_emergency_exit()
        else:
            self._halt_high_level()

    @contextlib.contextmanager
    def _single_level_section(self, *, check_ready: bool = False) -> Iterator[None]:
        """Run Base commands that need single-level servoing: pause the low-level stream, resume on success."""
        with self._op_lock:
            self._require_connected()
            resume = self.mode == "low_level" and self._stream is not None
            if resume:
                self._leave_low_level()
            elif check_ready and self._started:
                self.stop()
            if check_ready:
                self._check_ready("refusing to move")
            self._commanded = True
            yield
            if resume and not self._closed and self._error is None:
                self._start_stream()

    def _halt_high_level(self) -> list[Exception]:
        """Zero speeds, then Stop(); under the Base lock so no older command can follow them."""
        with self._tcp_lock:
            errors = self._try(lambda: self._base("SendJointSpeedsCommand", self._speeds_msg(None), critical=True))
            errors += self._try(lambda: self._base("Stop", critical=True))
            self._hl_moving = False
        for exc in errors:
            log.error("Gen3 at %s: stopping failed: %s", self.host, exc)
        return errors

    def _hl_tick(self) -> bool:
        """High-level cycle: feedback and fault banks, then the watchdog, then the newest command."""
        now = time.monotonic()
        try:
            state = self._to_state(*self._refresh_feedback())
            self._hl_last_fb_s = now
        except Exception as exc:
            if now - self._hl_last_fb_s <= self.config.feedback_loss_s:
                return True  # a lost datagram; the watchdog still runs below on the next good cycle
            self._latch(
                KortexLinkError(
                    f"no feedback from the Gen3 at {self.host} for {now - self._hl_last_fb_s:.3f} s: {exc!r}"
                )
            )
            state = None
        with self._tcp_lock:  # read the command under the Base lock: a concurrent stop() always lands after
            with self._state_lock:
                err, cmd = self._error, self._cmd
            if err is not None:
                if self._hl_moving:
                    self._halt_high_level()
                return True
            if not cmd.armed or cmd.value is None:
                return True
            age = now - cmd.t_s
            if age > self.config.watchdog_s:
                self._watchdog_expired(cmd, age, moving=self._hl_moving)
                return True
            if cmd.seq == self._hl_sent_seq or state is None:
                return True
            try:
                check_velocity_heading(
                    state.q_rad, cmd.value, self.config.watchdog_s + 2.0 / self._rate_hz(), self._lo, self._hi
                )
            except KortexLimitError as exc:
                self._latch(exc)
                self._halt_high_level()
                return True
            self._base("SendJointSpeedsCommand", self._speeds_msg(cmd.value))
            self._hl_sent_seq, self._hl_moving = cmd.seq, bool(np.any(cmd.value != 0.0))
        return True

    def _watchdog_expired(self, cmd: _Command, age_s: float, *, moving: bool) -> None:
        if not (moving or cmd.driving(self._sp)):
            with self._state_lock:  # the arm was left still: nothing to stop, just stop watching
                if self._cmd.seq == cmd.seq:
                    self._cmd = _Command(seq=cmd.seq + 1)
            return
        action = "zero speed and Stop() sent" if self.mode == "high_level" else "holding position, Stop() sent"
        self._latch(
            KortexWatchdogError(
                f"no command from the control loop for {age_s * 1000:.0f} ms (deadline "
                f"{self.config.watchdog_s * 1000:.0f} ms): {action}. rearm() to command again"
            )
        )
        if self.mode == "high_level":
            self._halt_high_level()
        else:
            self._ll_stop_requested = True

    # ---- low-level servoing --------------------------------------------------------------------------

    def _enter_low_level(self) -> None:
        """Kinova's order: measure, build the first frame from the measurement, switch mode, send it."""
        base_pb2, cyclic_pb2 = self._api.Base_pb2, self._api.BaseCyclic_pb2
        fb, t_ns = self._refresh_feedback()
        state = self._to_state(fb, t_ns)
        self._raise_latched()
        frame = cyclic_pb2.Command()
        frame.frame_id = self._frame_id
        for measured in fb.actuators:
            actuator = frame.actuators.add()
            actuator.flags = 1  # servo enable
            actuator.position = measured.position  # first frame = measured positions, in the arm's own units
            actuator.command_id = self._frame_id
        self._sp = state.q_rad.copy()
        with self._state_lock:
            self._cmd = _Command(seq=self._cmd.seq + 1)
            self._ll_seq = self._cmd.seq
        self._ll_stop_requested = False
        self._base("SetServoingMode", self._servoing_msg(base_pb2.LOW_LEVEL_SERVOING))
        self._frame = frame
        self._send_frame()
        self._ll_last_t = self._ll_last_ok = time.monotonic()

    def _send_frame(self) -> Any:
        link = self._link
        assert link is not None
        with self._udp_lock:
            fb = link.base_cyclic.Refresh(self._frame, 0, self._options(self.config.cyclic_timeout_ms))
            t_ns = time.monotonic_ns()
        with self._state_lock:
            self._fb, self._fb_t_ns = fb, t_ns
        return fb

    def _leave_low_level(self) -> None:
        self._stop_stream_thread()
        errors = self._try(lambda: self._base("Stop", critical=True))
        self._base("SetServoingMode", self._servoing_msg(self._api.Base_pb2.SINGLE_LEVEL_SERVOING), critical=True)
        for exc in errors:
            log.debug("Stop() while leaving low-level servoing: %s", exc)

    def _ll_emergency_exit(self) -> None:
        """From the cyclic thread: hand the arm back to the base's own loop, which holds it."""
        for step in (
            lambda: self._base("Stop", critical=True),
            lambda: self._base(
                "SetServoingMode", self._servoing_msg(self._api.Base_pb2.SINGLE_LEVEL_SERVOING), critical=True
            ),
        ):
            for exc in self._try(step):
                log.error("Gen3 at %s: leaving low-level servoing: %s", self.host, exc)

    def _ll_tick(self) -> bool:
        """One 1 kHz frame: advance the setpoint, send it, check the answer."""
        now = time.monotonic()
        period = 1.0 / self.config.cyclic_rate_hz
        dt = min(now - self._ll_last_t, 2.0 * period)  # a late tick never turns into a big step
        self._ll_last_t = now
        with self._state_lock:
            err, cmd = self._error, self._cmd
        if err is None and cmd.armed and now - cmd.t_s > self.config.watchdog_s:
            self._watchdog_expired(cmd, now - cmd.t_s, moving=False)
            err = self._error
        self._sp = self._next_setpoint(cmd, err is None and cmd.armed, now, dt)
        self._fill_frame(self._sp)
        try:
            fb = self._send_frame()
        except Exception as exc:
            if now - self._ll_last_ok > self.config.feedback_loss_s:
                self._latch(
                    KortexLinkError(
                        f"no low-level frame acknowledged by the Gen3 at {self.host} for "
                        f"{now - self._ll_last_ok:.3f} s: {exc!r}"
                    )
                )
                self._ll_emergency_exit()
                return False
            return True
        self._ll_last_ok = now
        faults = fault_summary(fb, self._api.Common_pb2.ARMSTATE_IN_FAULT)
        if faults:
            self._note_fault(faults)
            self._ll_emergency_exit()
            return False
        if self._ll_stop_requested:
            self._ll_stop_requested = False
            for exc in self._try(lambda: self._base("Stop", critical=True)):
                log.debug("Stop() in low-level servoing: %s", exc)
        return True

    def _next_setpoint(self, cmd: _Command, active: bool, now: float, dt: float) -> np.ndarray:
        sp = self._sp
        assert sp is not None
        if not active or cmd.value is None:
            return sp  # hold
        if cmd.seq != self._ll_seq:  # a new command starts a new segment from where the setpoint is
            self._ll_seq, self._seg_start, self._seg_t0, self._seg_T = cmd.seq, sp.copy(), now, cmd.interval_s
        if cmd.kind == "velocity":
            desired = sp + cmd.value * dt
        else:
            alpha = 1.0 if self._seg_T <= 0 else min(1.0, (now - self._seg_t0) / self._seg_T)
            assert self._seg_start is not None
            desired = self._seg_start + alpha * (cmd.value - self._seg_start)
        limit = self._caps * max(dt, 1e-6)
        return np.clip(sp + np.clip(desired - sp, -limit, limit), self._lo, self._hi)

    def _fill_frame(self, sp: np.ndarray) -> None:
        self._frame_id = next_frame_id(self._frame_id)
        frame = self._frame
        frame.frame_id = self._frame_id
        for actuator, deg in zip(frame.actuators, _deg_wrapped(sp), strict=True):
            actuator.position = deg
            actuator.command_id = self._frame_id

    def _execute_and_wait(self, execute: Callable[[], Any], what: str, timeout_s: float | None) -> None:
        """Subscribe, execute, wait for ACTION_END at most timeout_s; Stop() on timeout, fault or interrupt."""
        base_pb2 = self._api.Base_pb2
        timeout_s = self.config.action_timeout_s if timeout_s is None else float(timeout_s)
        done = threading.Event()
        events: list[int] = []

        def on_action(notification: Any) -> None:  # on the API's thread
            if notification.action_event in (base_pb2.ACTION_END, base_pb2.ACTION_ABORT):
                events.append(notification.action_event)
                done.set()

        handle = self._base("OnNotificationActionTopic", on_action, base_pb2.NotificationOptions())
        try:
            execute()
            deadline = time.monotonic() + timeout_s
            while not done.wait(0.05):
                if self.read_state().fault:
                    raise KortexFaultError(f"{what}: the Gen3 at {self.host} went into fault; Stop() sent")
                if time.monotonic() > deadline:
                    raise KortexActionError(f"{what} did not end within {timeout_s:g} s; Stop() sent")
        except BaseException:
            self._try(lambda: self._base("Stop", critical=True))  # never leave an action running
            raise
        finally:
            for exc in self._try(lambda: self._base("Unsubscribe", handle)):
                log.warning("unsubscribing from action notifications: %s", exc)
        if events[0] == base_pb2.ACTION_ABORT:
            raise KortexActionError(f"{what} was aborted by the Gen3 at {self.host}")
        self.read_state()  # keep the unwrapping of continuous joints current after a long move


def _enum_name(enum: Any, value: int) -> str:
    try:
        return enum.Name(value)
    except ValueError:
        return str(value)
