"""Wrench frames: from the valve frame {V} to an F/T sensor mounted under the valve, and back.

The sensor frame {S} has orientation R_S^V and origin o (in {V}); `sign` is +1 when the sensor
reads the wrench the valve applies to it (ATI's convention for a load on its tool side) and −1
when mounted the other way up. A torque about the valve origin τ becomes τ − o × F about o.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.vec3 import cross


@dataclass(frozen=True, slots=True)
class SensorMountFrame:
    rotation_sensor_in_valve: np.ndarray  # R_S^V (3×3)
    origin_in_valve_m: np.ndarray  # o (3,)
    sign: float = 1.0
    is_identity: bool = field(init=False)  # computed once: the conversion then costs nothing per sample

    def __post_init__(self) -> None:
        identity = (
            self.sign == 1.0
            and not np.any(self.origin_in_valve_m)
            and np.array_equal(self.rotation_sensor_in_valve, np.eye(3))
        )
        object.__setattr__(self, "is_identity", bool(identity))

    @staticmethod
    def identity() -> SensorMountFrame:
        return SensorMountFrame(np.eye(3), np.zeros(3), 1.0)


def valve_to_sensor(
    force_in_valve_n: np.ndarray, torque_in_valve_nm: np.ndarray, mount: SensorMountFrame
) -> tuple[np.ndarray, np.ndarray]:
    """What the sensor reads, in {S}, for a wrench on the valve given in {V} about its origin."""
    if mount.is_identity:
        return force_in_valve_n, torque_in_valve_nm
    r_t = mount.rotation_sensor_in_valve.T
    torque_about_o = torque_in_valve_nm - cross(mount.origin_in_valve_m, force_in_valve_n)
    return mount.sign * (r_t @ force_in_valve_n), mount.sign * (r_t @ torque_about_o)


def sensor_to_valve(
    force_in_sensor_n: np.ndarray, torque_in_sensor_nm: np.ndarray, mount: SensorMountFrame
) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of valve_to_sensor: the wrench on the valve in {V}, torque about the valve origin."""
    if mount.is_identity:
        return np.asarray(force_in_sensor_n, dtype=float), np.asarray(torque_in_sensor_nm, dtype=float)
    r = mount.rotation_sensor_in_valve
    force = mount.sign * (r @ np.asarray(force_in_sensor_n, dtype=float))
    torque = mount.sign * (r @ np.asarray(torque_in_sensor_nm, dtype=float)) + cross(mount.origin_in_valve_m, force)
    return force, torque
