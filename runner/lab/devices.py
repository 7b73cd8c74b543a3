"""Build the drivers a trial runs on: the simulated ones, the simulated Net F/T box, or the lab's hardware.

A *rig* is what a session runs its trials on. It is a context manager (the hardware is connected for the
whole session and closed on every way out) that hands each trial its `TrialDevices`:
- `SimRig`: a fresh simulated arm, valve world and sensor per trial, on the simulated clock (as fast as
  the host allows, deterministic) or the wall clock (`--realtime`);
- `NetFTSimRig` (`--sim --sensor netft-sim`): the simulated arm and valve, with the real `NetFTReader` on
  the path: a `SimNetFTServer` on 127.0.0.1 (ephemeral ports) streams the world's wrench over RDT. The
  box streams in real time, so this rig runs on the wall clock;
- `HardwareRig` (`--robot H --sensor netft --netft-host N`): `KortexArm` and `NetFTReader`, one of each for
  the session, the arm's speed caps and watchdog derived from the protocol.
The trial code is the same on all three; only the devices and the clock differ.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import numpy as np

from drivers import rt
from drivers.base import Arm, WrenchSensor
from drivers.clock import Clock, MonotonicClock, SimClock
from drivers.sim.arm import SimArm
from drivers.sim.drake_contact import PHYSICS_KINDS, make_contact_model
from drivers.sim.world import ContactParams, SensorNoise, SimWrenchSensor, ValveWorld
from protocols.schema import Protocol as ExperimentProtocol
from protocols.schema import Trial
from runner.trial.phases import sensor_mount, valve_transform

DRIVERS = ("sim", "hardware")
SENSORS = ("sim", "netft-sim", "netft")
NETFT_RDT_PORT, NETFT_HTTP_PORT = 49152, 80
NETFT_SIM_DEFAULT_RATE_HZ = 1000.0  # the box's RDT rate when sim.sensor_rate_hz is 0 ("one per tick")
# The Gen3 watchdog stops the arm after this many control periods without a command, but never sooner than
# WATCHDOG_MIN_S: a Python host blinks for tens of ms (a GC pass, the GIL handed round the driver's 1 kHz
# threads) and the watchdog is there for a host that stalled or died, not one that blinked.
WATCHDOG_PERIODS = 5
WATCHDOG_MIN_S = 0.1


class RigError(ValueError):
    """The devices asked for cannot be used as given (the message says why and what to do)."""


class RigNotReady(RuntimeError):
    """The rig cannot run another trial now (e.g. the arm latched a fault): the operator must act."""


@dataclass
class SimDevices:
    arm: SimArm
    sensor: SimWrenchSensor
    world: ValveWorld


@dataclass
class TrialDevices:
    """What one trial runs on."""

    arm: Arm
    sensor: WrenchSensor
    clock: Clock
    on_tick: Callable[[], None] | None = None  # called once per tick before the sensor is read
    world: ValveWorld | None = None  # the simulated valve, when there is one
    rt_priority: bool = False  # the trial's loop thread under SCHED_FIFO (drivers/rt.py), when permitted


def build_sim(
    protocol: ExperimentProtocol,
    trial: Trial,
    clock: Clock,
    *,
    q0_rad: np.ndarray | None = None,
    physics: str = "spring",
    physics_params: str | Path | None = None,
) -> SimDevices:
    """The simulated arm, valve world and sensor for one trial. physics: the valve's contact model,
    "spring" (the paper's closed form) or "drake" (hydroelastic contact; the optional extra)."""
    sim, arm_cfg = protocol.sim, protocol.arm
    arm = SimArm(
        clock,
        q0_rad=q0_rad,
        tool_offset_m=arm_cfg.tool_offset_m,
        max_joint_speed_rad_s=arm_cfg.max_joint_speed_rad_s,
        joint_stiffness_nm_per_rad=sim.joint_stiffness_nm_per_rad,
        calibration_offsets_rad=np.radians(sim.calibration_offsets_deg),
    )
    world = ValveWorld(
        arm,
        valve_transform(trial.valve.position_m, trial.valve.rpy_deg),
        ContactParams(sim.k_n_per_m, sim.r_g_m, sim.r_v_m),
        sensor_mount(protocol),
        model=None if physics == "spring" else make_contact_model(physics, sim, params_path=physics_params),
    )
    noise = SensorNoise(
        force_sigma_n=sim.force_noise_n,
        torque_sigma_nm=sim.torque_noise_nm,
        force_bias_n=tuple(sim.force_bias_n),
        torque_bias_nm=tuple(sim.torque_bias_nm),
        saturation_force_n=sim.saturation_force_n,
        saturation_torque_nm=sim.saturation_torque_nm,
    )
    stale = max(protocol.safety.sensor_stale_s, 1.5 / protocol.controller.rate_hz)
    sensor = SimWrenchSensor(clock, world, noise=noise, rate_hz=sim.sensor_rate_hz, seed=trial.seed,
                             stale_after_s=stale)  # fmt: skip
    return SimDevices(arm, sensor, world)


def rate_constant(protocol: ExperimentProtocol) -> float:
    """β·k·r_G·r_V (1/s): the small-misalignment decay rate of ‖n‖ under the law (docs/model.md)."""
    s = protocol.sim
    return protocol.controller.beta * s.k_n_per_m * s.r_g_m * s.r_v_m


def time_constant_s(protocol: ExperimentProtocol) -> float:
    return 1.0 / rate_constant(protocol) if rate_constant(protocol) > 0 else math.inf


# Rig selection -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RigSpec:
    """Which devices a session runs on: recorded in session.json, reused by `valve resume`."""

    driver: str = "sim"  # "sim" or "hardware"
    sensor: str = "sim"  # "sim", "netft-sim" or "netft"
    realtime: bool = False  # the all-simulated rig on the wall clock (the others always are)
    robot_host: str = ""
    physics: str = "spring"  # the simulated valve's contact model: "spring" or "drake"
    physics_params: str = ""  # a Drake parameter file (drivers/sim/drake-default.toml when empty)
    netft_host: str = ""
    netft_port: int = NETFT_RDT_PORT
    netft_http_port: int = NETFT_HTTP_PORT
    # On the wall clock, the loop, the sensor's receiver and the arm's streaming thread under SCHED_FIFO
    # (drivers/rt.py's ladder) when the host permits it; the simulated clock ignores it.
    rt_priority: bool = True

    @property
    def wall_clock(self) -> bool:
        return self.realtime or self.sensor != "sim" or self.driver == "hardware"

    @property
    def kind(self) -> str:
        """What resume insists on keeping: the driver, the sensor and the physics, not the addresses."""
        return f"{self.driver}/{self.sensor}" + ("" if self.physics == "spring" else f"/{self.physics}")

    def check(self) -> None:
        """Refuse combinations that make no sense, before anything is touched."""
        if self.driver not in DRIVERS:
            raise RigError(f"unknown driver {self.driver!r}: expected one of {', '.join(DRIVERS)}")
        if self.sensor not in SENSORS:
            raise RigError(f"--sensor {self.sensor!r}: expected one of {', '.join(SENSORS)}")
        if self.physics not in PHYSICS_KINDS:
            raise RigError(f"--physics {self.physics!r}: expected one of {', '.join(PHYSICS_KINDS)}")
        if self.physics != "spring" and self.driver != "sim":
            raise RigError("--physics simulates the valve: it needs --sim")
        if self.driver == "sim":
            if self.sensor == "netft":
                raise RigError("--sensor netft needs the real arm (--robot HOST): the simulated valve has no "
                               "real sensor under it; use --sensor sim or --sensor netft-sim with --sim")  # fmt: skip
            if self.robot_host or self.netft_host:
                raise RigError("--robot/--netft-host name hardware: leave them out of a --sim run")
            return
        if not self.robot_host:
            raise RigError("the hardware run needs --robot HOST (the Gen3's address)")
        if self.sensor != "netft":
            raise RigError(f"--robot with --sensor {self.sensor}: the real arm needs the real sensor "
                           "(--sensor netft --netft-host HOST)")  # fmt: skip
        if not self.netft_host:
            raise RigError("--sensor netft needs --netft-host HOST (the Net F/T box's address)")
        if self.realtime:
            raise RigError("--realtime is for --sim: the hardware always runs on the wall clock")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RigSpec:
        known = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
        return cls(**known)


def preflight(spec: RigSpec) -> None:
    """What can fail before any device is touched: the Kortex API wheel and the credentials."""
    spec.check()
    if spec.driver == "hardware":
        preflight_kortex()


def preflight_kortex() -> None:
    """The Kortex API wheel imports (KortexApiMissingError: why, and the install steps) and the credentials
    resolve (KortexCredentialsError: where they are looked for)."""
    from drivers.kortex import KortexCredentials, load_kortex_api

    load_kortex_api()
    KortexCredentials.resolve()


def open_rig(spec: RigSpec, protocol: ExperimentProtocol, *, start_q_rad: np.ndarray | None = None) -> Rig:
    """The rig for `spec` (a context manager: enter it to connect). start_q_rad: the simulated arm's start."""
    spec.check()
    if spec.driver == "hardware":
        return HardwareRig(spec, protocol)
    physics = {"physics": spec.physics, "physics_params": spec.physics_params or None}
    if spec.sensor == "netft-sim":
        return NetFTSimRig(protocol, start_q_rad=start_q_rad, rt_priority=spec.rt_priority, **physics)
    return SimRig(protocol, realtime=spec.realtime, start_q_rad=start_q_rad, rt_priority=spec.rt_priority, **physics)


class Rig(Protocol):
    driver: str  # "sim" or "hardware" (the log's "driver")
    sensor_kind: str

    def __enter__(self) -> Rig: ...

    def __exit__(self, *exc: object) -> None: ...

    def trial_devices(self, trial: Trial) -> TrialDevices: ...

    def describe(self) -> dict[str, str]: ...

    def check_ready(self) -> None: ...


class _NoContext:
    def __enter__(self):
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        return None

    def check_ready(self) -> None:
        return None


class SimRig(_NoContext):
    """Fresh simulated devices per trial: each trial is independent and seeded."""

    driver, sensor_kind = "sim", "sim"

    def __init__(
        self,
        protocol: ExperimentProtocol,
        *,
        realtime: bool = False,
        start_q_rad: np.ndarray | None = None,
        physics: str = "spring",
        physics_params: str | Path | None = None,
        rt_priority: bool = False,
    ) -> None:
        self.protocol = protocol
        self.realtime = realtime
        self.start_q_rad = start_q_rad
        self.physics, self.physics_params = physics, physics_params
        self.rt_priority = rt_priority and realtime  # the simulated clock has no deadlines to keep

    def trial_devices(self, trial: Trial) -> TrialDevices:
        clock: Clock = MonotonicClock() if self.realtime else SimClock()
        d = build_sim(self.protocol, trial, clock, q0_rad=self.start_q_rad, physics=self.physics,
                      physics_params=self.physics_params)  # fmt: skip
        return TrialDevices(d.arm, d.sensor, clock, world=d.world, rt_priority=self.rt_priority)

    def describe(self) -> dict[str, str]:
        sim = {"driver": "sim", "clock": "wall" if self.realtime else "simulated", "physics": self.physics}
        return {"arm_device": json.dumps(sim), "sensor_device": json.dumps({"driver": "sim"})}


class WrenchSnapshot:
    """The world's wrench for the simulated box: updated by the loop once per tick, read by the box's thread.

    The box calls the source at its own rate from its own thread, so it gets the latest snapshot (an
    immutable tuple, swapped in one reference assignment), never the world's live state."""

    def __init__(self, force_bias_n=(0.0, 0.0, 0.0), torque_bias_nm=(0.0, 0.0, 0.0)) -> None:
        self._bias = (np.asarray(force_bias_n, float), np.asarray(torque_bias_nm, float))
        self._value: tuple[tuple[float, ...], tuple[float, ...]] = ((0.0,) * 3, (0.0,) * 3)

    def update(self, world: ValveWorld) -> None:
        force, torque = world.sensor_reading()
        self._value = (tuple((force + self._bias[0]).tolist()), tuple((torque + self._bias[1]).tolist()))

    def reset(self) -> None:
        self._value = ((0.0,) * 3, (0.0,) * 3)

    def __call__(self, t_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return self._value


class NetFTSimRig:
    """Simulated arm and valve; the wrench reaches the trial through the simulated box and the real reader."""

    driver, sensor_kind = "sim", "netft-sim"

    def __init__(
        self,
        protocol: ExperimentProtocol,
        *,
        start_q_rad: np.ndarray | None = None,
        physics: str = "spring",
        physics_params: str | Path | None = None,
        rt_priority: bool = False,
    ) -> None:
        self.protocol = protocol
        self.start_q_rad = start_q_rad
        self.physics, self.physics_params = physics, physics_params
        self.rt_priority = rt_priority
        sim = protocol.sim
        self.snapshot = WrenchSnapshot(sim.force_bias_n, sim.torque_bias_nm)
        self.clock = MonotonicClock()
        self.server: Any = None
        self.reader: Any = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> NetFTSimRig:
        from drivers.netft import NetFTReader
        from drivers.sim.netft_server import SimFaults, SimNetFTServer

        sim, safety = self.protocol.sim, self.protocol.safety
        f, t = sim.saturation_force_n, sim.saturation_torque_nm
        try:
            self.server = self._stack.enter_context(SimNetFTServer(
                "127.0.0.1", 0, http_port=0, rate_hz=sim.sensor_rate_hz or NETFT_SIM_DEFAULT_RATE_HZ,
                source=self.snapshot, noise_force_n=sim.force_noise_n, noise_torque_nm=sim.torque_noise_nm,
                ranges=(f, f, f, t, t, t), faults=SimFaults(seed=self.protocol.seed),
            ))  # fmt: skip
            self.reader = self._stack.enter_context(NetFTReader(
                "127.0.0.1", port=self.server.port, http_port=self.server.http_port, calibration="http",
                stale_after_s=max(safety.sensor_stale_s, 1.5 / self.protocol.controller.rate_hz),
                rt_priority=rt.PRIORITY_SENSOR if self.rt_priority else None,
            ))  # fmt: skip
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def trial_devices(self, trial: Trial) -> TrialDevices:
        d = build_sim(self.protocol, trial, self.clock, q0_rad=self.start_q_rad, physics=self.physics,
                      physics_params=self.physics_params)  # fmt: skip
        self.snapshot.reset()
        self.reader.drain()  # samples from between trials belong to no trial
        world = d.world
        return TrialDevices(d.arm, self.reader, self.clock, on_tick=lambda: self.snapshot.update(world), world=world,
                            rt_priority=self.rt_priority)  # fmt: skip

    def describe(self) -> dict[str, str]:
        return {
            "arm_device": json.dumps({"driver": "sim", "clock": "wall"}),
            "sensor_device": json.dumps({"driver": "netft-sim", **_reader_facts(self.reader)}),
        }

    def check_ready(self) -> None:
        if self.server is not None and self.server.error is not None:
            raise RigNotReady(f"the simulated Net F/T box failed: {self.server.error!r}")


class HardwareRig:
    """The Gen3 and the Net F/T box, connected once for the session and closed on every way out."""

    driver, sensor_kind = "hardware", "netft"

    def __init__(self, spec: RigSpec, protocol: ExperimentProtocol) -> None:
        self.spec = spec
        self.protocol = protocol
        self.clock = MonotonicClock()
        self.arm: Any = None
        self.reader: Any = None
        self._stack = contextlib.ExitStack()

    def kortex_config(self) -> Any:
        from drivers.kortex import KortexConfig

        p = self.protocol
        cap = min(p.arm.max_joint_speed_rad_s, p.safety.max_joint_speed_rad_s)
        watchdog_s = min(1.0, max(WATCHDOG_MIN_S, WATCHDOG_PERIODS / p.controller.rate_hz))
        return KortexConfig(speed_caps_rad_s=(cap,) * 7, watchdog_s=watchdog_s,
                            rt_priority=rt.PRIORITY_ARM_STREAM if self.spec.rt_priority else None)  # fmt: skip

    def __enter__(self) -> HardwareRig:
        from drivers.kortex import KortexArm
        from drivers.netft import NetFTReader

        s, p = self.spec, self.protocol
        try:
            # The sensor first: a box that does not answer stops the session before the arm is started.
            self.reader = self._stack.enter_context(NetFTReader(
                s.netft_host, port=s.netft_port, http_port=s.netft_http_port, stale_after_s=p.safety.sensor_stale_s,
                rt_priority=rt.PRIORITY_SENSOR if s.rt_priority else None,
            ))  # fmt: skip
            self.arm = self._stack.enter_context(
                KortexArm(s.robot_host, mode=p.arm.command_mode, config=self.kortex_config())
            )
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()  # the arm first (LIFO): Stop(), single-level servoing, sessions closed

    def trial_devices(self, trial: Trial) -> TrialDevices:
        self.reader.drain()
        return TrialDevices(self.arm, self.reader, self.clock, rt_priority=self.spec.rt_priority)

    def describe(self) -> dict[str, str]:
        return {
            "arm_device": json.dumps(self.arm.describe()),
            "sensor_device": json.dumps({"driver": "netft", **_reader_facts(self.reader)}),
        }

    def check_ready(self) -> None:
        err = self.arm.error
        if err is not None:
            raise RigNotReady(
                f"the arm is not ready: {err}. Check it, clear it "
                f"(`valve robot clear-faults --host {self.spec.robot_host}`), then `valve resume` the session"
            )


def _reader_facts(reader: Any) -> dict[str, Any]:
    cal = reader.calibration
    return {
        "host": reader.host,
        "port": reader.port,
        "calibration": None if cal is None else asdict(cal),
        "rdt_rate_hz": reader.rdt_rate_hz,
        "stale_after_s": reader.stale_after_s,
        "prodname": reader.device_info.prodname,
        "rt_granted": reader.rt_granted,  # the receiver thread under SCHED_FIFO (None: not asked for)
    }
