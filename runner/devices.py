"""Build the drivers a trial runs on from its protocol: the simulated ones here (the embedded default)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.clock import Clock
from drivers.sim.arm import SimArm
from drivers.sim.world import ContactParams, SensorNoise, SimWrenchSensor, ValveWorld
from protocols.schema import Protocol, Trial
from runner.trial import sensor_mount, valve_transform


@dataclass
class SimDevices:
    arm: SimArm
    sensor: SimWrenchSensor
    world: ValveWorld


def build_sim(protocol: Protocol, trial: Trial, clock: Clock, *, q0_rad: np.ndarray | None = None) -> SimDevices:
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


def rate_constant(protocol: Protocol) -> float:
    """β·k·r_G·r_V (1/s): the small-misalignment decay rate of ‖n‖ under the law (docs/model.md)."""
    s = protocol.sim
    return protocol.controller.beta * s.k_n_per_m * s.r_g_m * s.r_v_m


def time_constant_s(protocol: Protocol) -> float:
    return 1.0 / rate_constant(protocol) if rate_constant(protocol) > 0 else math.inf
