"""The two device seams: an arm and a wrench sensor.

The trial code, the control loop and the safety checks only ever see these Protocols; the
Kortex, Net F/T and simulated drivers implement them unchanged. Everything crossing this
seam is SI (rad, rad/s, N, N·m, s) with host monotonic timestamps in ns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

N_JOINTS = 7

# RDT status word (ATI Net F/T): 0 healthy; anything else is a warning or an error.
STATUS_OK = 0


@dataclass(frozen=True, slots=True)
class JointState:
    """Measured joint state of the arm."""

    q_rad: np.ndarray  # (7,) joint positions, unwrapped
    qd_rad_s: np.ndarray  # (7,) joint velocities
    t_mono_ns: int  # host monotonic time the state was read
    tau_nm: np.ndarray | None = None  # (7,) joint torques, when the arm reports them
    fault: bool = False  # the arm reports a fault (e.g. Kortex ARMSTATE_IN_FAULT)


@dataclass(frozen=True, slots=True)
class WrenchSample:
    """One force/torque sample in the sensor's own frame."""

    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    t_mono_ns: int  # host monotonic arrival time (stamped in the receiver)
    rdt_sequence: int = 0  # per-stream datagram sequence (Net F/T), or a sample counter
    ft_sequence: int = 0  # the sensor's internal sample counter
    status: int = STATUS_OK  # device status word; 0 is healthy


@dataclass(slots=True)
class SensorHealth:
    """What the runner's safety checks need to know about a wrench sensor."""

    ok: bool  # no device error and the newest sample is fresh
    age_s: float  # age of the newest sample (inf before the first one)
    status: int = STATUS_OK
    reason: str = ""  # empty when ok
    counters: dict[str, int] = field(default_factory=dict)  # received, lost, malformed, ...


@runtime_checkable
class Arm(Protocol):
    """A joint-space arm. Commands are rad/s or rad; a command past a limit raises before it is sent."""

    n_joints: int

    def read_state(self) -> JointState: ...

    def send_joint_velocities(self, qd_rad_s: np.ndarray) -> None: ...

    def send_joint_positions(self, q_rad: np.ndarray) -> None: ...

    def set_gripper(self, closed_fraction: float) -> None:
        """0 = fully open, 1 = fully closed."""
        ...

    def stop(self) -> None:
        """Stop all motion now. Safe to call at any time, any number of times."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class WrenchSensor(Protocol):
    """A six-axis force/torque sensor."""

    def latest(self) -> WrenchSample | None:
        """The newest sample, or None before the first one."""
        ...

    def drain(self) -> list[WrenchSample]:
        """Every sample since the previous drain (for logging all of them), oldest first."""
        ...

    def health(self) -> SensorHealth: ...

    def close(self) -> None: ...
