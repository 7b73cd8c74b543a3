"""Where the driver gets its limits, timing and credentials: `KortexConfig` and `KortexCredentials`.

Caps and limits may only be tighter than the hardware's (reference/hardware.md §1). Credentials come from
the environment or a config file, never from the command line or code defaults, and never appear in repr().
"""

from __future__ import annotations

import logging
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from drivers import rt
from drivers.base import N_JOINTS
from drivers.kortex.errors import KortexCredentialsError

log = logging.getLogger("drivers.kortex")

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
    # A critical call (Stop, zero speeds, servoing mode) waits this long for a Base call in flight, then is
    # sent anyway: the in-flight call's bytes are out by then, so the stop still lands after it.
    critical_wait_ms: int = 50
    connect_timeout_s: float = 3.0  # TCP connect to the arm (the socket's own default is minutes)
    action_timeout_s: float = 30.0  # bounded wait on a move's ACTION_END
    settle_timeout_s: float = 5.0  # after ClearFaults, the longest wait for the base to leave ARMSTATE_IN_FAULT
    # Kinova's CreateSessionInfo (messages/Session/CreateSessionInfo.md), values as in Kinova's examples:
    # - session_inactivity_timeout: "inactivity period allowed before the session times out and closes on its
    #   own". It is also the period of kortex_api's connection-timeout callback: the SessionManager's thread
    #   calls it when no frame has come back for this long (so after 60 s, not 2 s);
    # - connection_inactivity_timeout: "inactivity period allowed before the robot stops any movements
    #   initiated from this session". The arm's own stop for a host that froze; kortex_api sends a KeepAlive
    #   every 150 ms while nothing else is sent, so only a process that stopped running trips it.
    session_inactivity_timeout_ms: int = 60000
    connection_inactivity_timeout_ms: int = 2000
    tcp_port: int = TCP_PORT
    udp_port: int = UDP_PORT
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
            "critical_wait_ms",
            "connect_timeout_s",
            "action_timeout_s",
            "settle_timeout_s",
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
        for name in ("tcp_port", "udp_port"):
            port = getattr(self, name)
            if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
                raise ValueError(f"KortexConfig.{name} = {port!r}: must be a port number, 1..65535")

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


