"""The simulated valve world: a valve at T_V^R, a contact model (the paper's springs by default), an F/T sensor.

The world reads the *true* tool pose from the simulated arm, so kinematic calibration error and
joint compliance show up in the torques exactly as they would on hardware. The sensor adds the
ATI Mini40's noise, bias and saturation from a seeded generator: a run is reproducible.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.base import STATUS_OK, SensorHealth, WrenchSample
from drivers.clock import Clock
from drivers.sim.arm import SimArm
from drivers.sim.valve import (
    _gripper_torque_scalars,
    _spin_angle_scalars,
    gripper_torque,
    gripper_torque_batch,
    spin_angle_batch,
)
from drivers.wrench import SensorMountFrame, valve_to_sensor

# RDT status bit for saturation / A/D error (hardware.md §2), reused so the runner's checks agree.
STATUS_SATURATED = 0x80020000
_FT_INTERNAL_RATE_HZ = 7000
_NOISE_BLOCK = 1024  # rows of sensor noise drawn at a time
_ZERO3 = (0.0, 0.0, 0.0)
_NO_WRENCH = np.zeros(6)
_NO_WRENCH.flags.writeable = False


@dataclass(frozen=True, slots=True)
class ContactParams:
    k_n_per_m: float
    r_g_m: float
    r_v_m: float
    capture_radius_m: float = 0.03  # the fingers close on the valve only if the tool point is this close


class ContactModel(Protocol):
    """The physics of the grasp: the wrench the gripper applies to a freely turning valve.

    The gripper's pose in {V} is R_G(n1, n2)·Rz(θ) at p_G; the answer is (F, τ) on the valve in {V},
    τ about the valve origin, at the valve's quasi-static equilibrium angle.
    """

    def wrench_on_valve(
        self, theta: float, n1: float, n2: float, p_g: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]: ...


class SpringContact:
    """The paper's closed-form spring model (eqs. 1–13): the default, and fast."""

    def __init__(self, params: ContactParams) -> None:
        self.params = params
        c = params
        # The world's scalar path (`_wrench_scalars`) skips gripper_torque's checks once these passed.
        self._valid = all(math.isfinite(v) and v > 0.0 for v in (c.k_n_per_m, c.r_g_m, c.r_v_m))

    def wrench_on_valve(self, theta: float, n1: float, n2: float, p_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.params
        tau = gripper_torque(theta, n1, n2, k=c.k_n_per_m, r_g=c.r_g_m, r_v=c.r_v_m, p_g=p_g)  # eq. 13
        return 2.0 * c.k_n_per_m * p_g, tau  # f⁺ + f⁻ (eqs. 11–12), τ_G

    def _wrench_scalars(self, theta: float, n1: float, n2: float, p_g: tuple[float, float, float]):
        """`wrench_on_valve` as two 3-tuples; None where the checked path must run (it raises)."""
        px, py, pz = p_g
        if not (self._valid and math.isfinite(theta + n1 + n2 + px + py + pz)):
            return None
        c = self.params
        k2 = 2.0 * c.k_n_per_m
        tau = _gripper_torque_scalars(theta, n1, n2, c.k_n_per_m, c.r_g_m, c.r_v_m, px, py, pz)  # eq. 13
        return (k2 * px, k2 * py, k2 * pz), tau  # f⁺ + f⁻ (eqs. 11–12), τ_G


class ValveWorld:
    """Contact between the simulated gripper and a freely turning valve.

    `t_valve_in_base` may be replaced, not changed in place: its scalars are cached per array.
    """

    def __init__(
        self,
        arm: SimArm,
        t_valve_in_base: np.ndarray,
        contact: ContactParams,
        mount: SensorMountFrame,
        *,
        model: ContactModel | None = None,
    ) -> None:
        self.arm = arm
        self.t_valve_in_base = np.asarray(t_valve_in_base, dtype=float)
        self.contact = contact
        self.model: ContactModel = model if model is not None else SpringContact(contact)
        self.mount = mount
        self.in_contact = False
        self._grasp_point: tuple[float, float, float] | None = None  # where the fingers centred the valve, in {V}
        self._valve_src: np.ndarray | None = None
        self._valve_rows: list[list[float]] = []

    def _valve(self) -> list[list[float]]:
        if self._valve_src is not self.t_valve_in_base:
            self._valve_rows = self.t_valve_in_base.tolist()[:3]
            self._valve_src = self.t_valve_in_base
        return self._valve_rows

    def wrench_on_valve(self) -> tuple[np.ndarray, np.ndarray]:
        """(F, τ) the gripper applies to the valve, in {V}, τ about the valve origin."""
        force, tau = self._wrench_scalars()
        return np.array(force), np.array(tau)

    def _wrench_scalars(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """`wrench_on_valve` as two 3-tuples (the per-tick path: no array is made)."""
        arm = self.arm
        if arm.gripper_closed_fraction < 0.5:
            self._grasp_point = None
            self._set_contact(False)
            return _ZERO3, _ZERO3
        # T_G^V = (T_V^R)⁻¹ T_G^R in scalars (kin.gripper_in_valve): R_Vᵀ R_G and R_Vᵀ (p − o_V)
        ((x0, x1, x2), _, (z0, z1, z2)), (px, py, pz) = arm._true_tool_pose_scalars()
        (r00, r01, r02, v0), (r10, r11, r12, v1), (r20, r21, r22, v2) = self._valve()
        dx, dy, dz = px - v0, py - v1, pz - v2
        p = (r00 * dx + r10 * dy + r20 * dz, r01 * dx + r11 * dy + r21 * dz, r02 * dx + r12 * dy + r22 * dz)
        if self._grasp_point is None:
            # Closing fingers centre the valve between them: the valve's mount takes up a small
            # position error (as from a kinematic calibration error), so the grasp point is the origin.
            self._grasp_point = p
        grasp = self._grasp_point
        p_g = (p[0] - grasp[0], p[1] - grasp[1], p[2] - grasp[2])
        g22 = r02 * z0 + r12 * z1 + r22 * z2
        if math.sqrt(grasp[0] ** 2 + grasp[1] ** 2 + grasp[2] ** 2) > self.contact.capture_radius_m or g22 <= 0.0:
            self._set_contact(False)  # the fingers missed the valve
            return _ZERO3, _ZERO3
        n1, n2, theta = _spin_angle_scalars(
            r00 * x0 + r10 * x1 + r20 * x2, r01 * x0 + r11 * x1 + r21 * x2, r02 * x0 + r12 * x1 + r22 * x2,
            r00 * z0 + r10 * z1 + r20 * z2, r01 * z0 + r11 * z1 + r21 * z2, g22,
        )  # fmt: skip
        model = self.model
        fast = model._wrench_scalars(theta, n1, n2, p_g) if type(model) is SpringContact else None
        if fast is not None:
            force, tau = fast
        else:
            f, t = model.wrench_on_valve(theta, n1, n2, np.array(p_g))
            force = tuple(np.asarray(f, dtype=float).tolist())
            tau = tuple(np.asarray(t, dtype=float).tolist())
        self.in_contact = True
        t0, t1, t2 = tau  # the arm takes −τ (in the base frame) on the gripper: see _set_contact
        arm._set_external_torque(
            r00 * -t0 + r01 * -t1 + r02 * -t2, r10 * -t0 + r11 * -t1 + r12 * -t2, r20 * -t0 + r21 * -t1 + r22 * -t2
        )
        return force, tau

    def _set_contact(self, on: bool, force=None, tau=None, p_g=None) -> None:
        """Hand the arm the wrench that deflects it: the contact torque, −τ on the gripper.

        Only the torque: the force 2k·p_G that eqs. 11–12 give for an off-centre grip is carried by
        the valve's mount, not by the arm's joints. (Feeding it to the joints as well couples the
        1.5 kN/m-order contact springs to a ~1.6 kN/m-order arm and the one-tick-lagged quasi-static
        iteration diverges; the torque loop's gain, 2k·r_G·r_V / 400 N·m/rad ≈ 0.003, is tiny.)
        """
        self.in_contact = on
        if not on:
            self.arm.external_wrench_in_base = _NO_WRENCH
            return
        r = self.t_valve_in_base[:3, :3]
        self.arm.external_wrench_in_base = np.concatenate([np.zeros(3), r @ -tau])

    def sensor_reading(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free (force, torque) in the sensor frame."""
        return valve_to_sensor(*self.wrench_on_valve(), self.mount)


@dataclass(frozen=True, slots=True)
class SensorNoise:
    force_sigma_n: float = 0.015
    torque_sigma_nm: float = 0.0006
    force_bias_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_bias_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    saturation_force_n: float = 40.0
    saturation_torque_nm: float = 2.0


class SimWrenchSensor:
    """A simulated Mini40 implementing `drivers.base.WrenchSensor`.

    rate_hz = 0 gives one sample per distinct clock time (one per control tick); a positive rate
    gives every sample that falls due between two reads, each with its own noise.
    """

    def __init__(
        self,
        clock: Clock,
        world: ValveWorld,
        *,
        noise: SensorNoise | None = None,
        rate_hz: float = 0.0,
        seed: int = 0,
        stale_after_s: float = 0.05,
        buffer_len: int = 100_000,
    ) -> None:
        self._clock = clock
        self._world = world
        self._noise = noise or SensorNoise()
        self._rate_hz = float(rate_hz)
        self._rng = np.random.default_rng(seed)
        self._stale_ns = int(stale_after_s * 1e9)
        self._buffer: deque[WrenchSample] = deque(maxlen=buffer_len)
        self._latest: WrenchSample | None = None
        self._last_t_ns: int | None = None
        self._seq = 0
        self._t0_ns = clock.now_ns()
        n = self._noise
        self._bias = [*map(float, n.force_bias_n), *map(float, n.torque_bias_nm)]
        self._sigma = np.array([n.force_sigma_n] * 3 + [n.torque_sigma_nm] * 3)
        self._limit = [float(n.saturation_force_n)] * 3 + [float(n.saturation_torque_nm)] * 3
        self.saturated_samples = 0
        self._noise_rows: list[list[float]] = []  # drawn ahead in blocks; the same stream as one draw per read
        self._noise_next = 0

    def _sample_times(self, now: int) -> list[int]:
        if self._rate_hz <= 0.0:
            return [] if now == self._last_t_ns else [now]
        period = 1e9 / self._rate_hz
        last = self._t0_ns - period if self._last_t_ns is None else self._last_t_ns
        count = int((now - last) // period)
        count = min(count, self._buffer.maxlen or count)
        return [int(last + (i + 1) * period) for i in range(count)]

    def _make(self, t_ns: int, clean: list[float], noise: list[float]) -> WrenchSample:
        # Scalars, written out: six values per sample do not pay for numpy's per-call overhead.
        (c0, c1, c2, c3, c4, c5), (b0, b1, b2, b3, b4, b5), (e0, e1, e2, e3, e4, e5) = clean, self._bias, noise
        v0, v1, v2, v3, v4, v5 = c0 + b0 + e0, c1 + b1 + e1, c2 + b2 + e2, c3 + b3 + e3, c4 + b4 + e4, c5 + b5 + e5
        saturated = False
        if max(abs(v0), abs(v1), abs(v2)) >= self._limit[0] or max(abs(v3), abs(v4), abs(v5)) >= self._limit[3]:
            value = [v0, v1, v2, v3, v4, v5]
            for i, lim in enumerate(self._limit):
                if value[i] >= lim or value[i] <= -lim:
                    saturated = True
                    value[i] = lim if value[i] > 0 else -lim
            v0, v1, v2, v3, v4, v5 = value
        if saturated:
            self.saturated_samples += 1
        self._seq += 1
        ft_sequence = (t_ns - self._t0_ns) * _FT_INTERNAL_RATE_HZ // 1_000_000_000
        status = STATUS_SATURATED if saturated else STATUS_OK
        # positional: force_n, torque_nm, t_mono_ns, rdt_sequence, ft_sequence, status
        return WrenchSample((v0, v1, v2), (v3, v4, v5), t_ns, self._seq, ft_sequence, status)

    def _update(self) -> None:
        now = self._clock.now_ns()
        times = self._sample_times(now)
        if not times:
            return
        world = self._world  # the pose does not change between two reads
        if type(world) is ValveWorld and "sensor_reading" not in world.__dict__ and world.mount.is_identity:
            force_s, torque_s = world._wrench_scalars()  # = sensor_reading(), without the arrays
            clean = [*force_s, *torque_s]
        else:  # another world, a mounted sensor, or a sensor_reading replaced (tests inject faults there)
            force, torque = world.sensor_reading()
            clean = [*force.tolist(), *torque.tolist()]
        noise = self._noise_block(len(times))
        for t_ns, e in zip(times, noise, strict=True):
            self._buffer.append(self._make(t_ns, clean, e))
        self._latest = self._buffer[-1]
        self._last_t_ns = times[-1]

    def _noise_block(self, n: int) -> list[list[float]]:
        """The next n rows of σ-scaled normal noise. Drawn _NOISE_BLOCK rows at a time: numpy's
        Generator yields the same values in the same order however the draws are split, so this is
        the stream one draw of n rows per read gave, at a fraction of the per-call cost."""
        i = self._noise_next
        if i + n <= len(self._noise_rows):
            self._noise_next = i + n
            return self._noise_rows[i : i + n]
        out = self._noise_rows[i:]
        need = n - len(out)
        block = max(_NOISE_BLOCK, need)
        self._noise_rows = (self._rng.normal(0.0, 1.0, (block, 6)) * self._sigma).tolist()
        self._noise_next = need
        return out + self._noise_rows[:need]

    # -- WrenchSensor -------------------------------------------------------------------------
    def latest(self) -> WrenchSample | None:
        if self._last_t_ns != self._clock.now_ns():
            self._update()
        return self._latest

    def drain(self) -> list[WrenchSample]:
        if self._last_t_ns != self._clock.now_ns():
            self._update()
        out = list(self._buffer)
        self._buffer.clear()
        return out

    def health(self) -> SensorHealth:
        now = self._clock.now_ns()
        if self._latest is None:
            return SensorHealth(ok=False, age_s=float("inf"), reason="no sample yet")
        age_s = (now - self._latest.t_mono_ns) * 1e-9
        status = self._latest.status
        counters = {"received": self._seq, "lost": 0, "saturated": self.saturated_samples}
        if status != STATUS_OK:
            return SensorHealth(False, age_s, status, f"sensor status 0x{status:08x} (saturation)", counters)
        if now - self._latest.t_mono_ns > self._stale_ns:
            return SensorHealth(False, age_s, status, f"newest sample is {age_s * 1e3:.0f} ms old", counters)
        return SensorHealth(True, age_s, status, "", counters)

    def close(self) -> None:
        self._buffer.clear()


# -- batched twins: N valve worlds and sensors (tests/test_sweep_twins.py holds them to the classes above) --


def tool_in_valve_batch(cols: np.ndarray, p: np.ndarray, t_valve_rows: np.ndarray) -> tuple[np.ndarray, ...]:
    """T_G^V's x and z columns (3, N) and the tool point (3, N), in {V}, for N tool poses (cols (3, 3, N), p (3, N))
    and valve poses (3, 4, N): `ValveWorld._wrench_scalars`'s R_Vᵀ R_G and R_Vᵀ (p − o_V), summed in its order."""
    r3 = t_valve_rows[:, :3]  # r[k, i]
    gx = (r3 * cols[0][:, None]).sum(axis=0)
    gz = (r3 * cols[2][:, None]).sum(axis=0)
    p_v = (r3 * (p - t_valve_rows[:, 3])[:, None]).sum(axis=0)
    return gx, gz, p_v


def contact_batch(cols, p, t_valve_rows, grasp_in_valve, contact: dict[str, np.ndarray]):
    """`ValveWorld._wrench_scalars` for N closed grippers: (force (3, N), τ (3, N) on the valve in {V}, the torque
    −R_V τ the arm takes (3, N), in_contact (N,), true (n1, n2)). `grasp_in_valve` (3, N): where the fingers
    centred the valve; `contact`: k_n_per_m, r_g_m, r_v_m, capture_radius_m as (N,) arrays."""
    gx, gz, p_v = tool_in_valve_batch(cols, p, t_valve_rows)
    p_g = p_v - grasp_in_valve
    g = grasp_in_valve
    on = (np.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2) <= contact["capture_radius_m"]) & (gz[2] > 0.0)
    z2 = np.where(on, gz[2], 1.0)
    n1, n2, theta, frame = spin_angle_batch(gx[0], gx[1], gx[2], gz[0], gz[1], z2, with_frame=True)
    k = contact["k_n_per_m"]
    tau = np.stack(gripper_torque_batch(theta, n1, n2, k, contact["r_g_m"], contact["r_v_m"], *p_g,
                                        frame=frame))  # eq. 13  # fmt: skip
    k2 = 2.0 * k
    force = np.stack([k2 * p_g[0], k2 * p_g[1], k2 * p_g[2]])  # f⁺ + f⁻ (eqs. 11–12)
    if not on.all():  # the fingers missed: no wrench
        force = np.where(on, force, 0.0)
        tau = np.where(on, tau, 0.0)
    r = t_valve_rows
    t0, t1, t2 = tau
    on_arm = r[:, 0] * -t0 + r[:, 1] * -t1 + r[:, 2] * -t2
    return force, tau, on_arm, on, (n1, n2)


class SensorNoiseBatch:
    """The seeded noise of N `SimWrenchSensor`s: condition i's rows are those its sensor draws with
    `default_rng(seeds[i])` (one row of 6 per sample, σ-scaled), in the same order."""

    def __init__(self, seeds, sigma: np.ndarray) -> None:
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        self._sigma = np.asarray(sigma, dtype=float)  # (N, 6)

    def rows_padded(self, columns: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """The next counts[k] rows of each condition columns[k], as (len(columns), max(counts), 6): each
        condition's rows first, zeros after them (its generator advances by its own count only)."""
        cols, counts = columns.tolist(), [int(c) for c in counts]
        out = np.zeros((len(cols), max(counts, default=0), 6))
        for j, (i, c) in enumerate(zip(cols, counts, strict=True)):
            self._rngs[i].standard_normal(out=out[j, :c])  # normal(0, 1)'s draws, in place
            out[j, :c] *= self._sigma[i]
        return out

    def block(self, n: int, columns: np.ndarray) -> np.ndarray:
        """The next n rows of the conditions `columns`, as (n, 6, len(columns)): a view of (len(columns), n, 6),
        where each condition's draws land in place, contiguous (written across the conditions, they cost ~70 %
        more). standard_normal's draws are normal(0, 1)'s, the same numbers."""
        cols = columns.tolist()
        out = np.empty((len(cols), n, 6))
        for j, i in enumerate(cols):
            self._rngs[i].standard_normal(out=out[j])
        out *= self._sigma[cols][:, None, :]
        return out.transpose(1, 2, 0)


def sensor_sample_batch(clean: np.ndarray, bias: np.ndarray, noise: np.ndarray, limit: np.ndarray):
    """`SimWrenchSensor._make` for N samples: clean (6, N) + bias (6, N) + noise (6, N), clamped at ±limit (6, N);
    (values, saturated (N,))."""
    v = clean + bias + noise
    saturated = (np.abs(v) >= limit).any(axis=0)
    return np.clip(v, -limit, limit), saturated
