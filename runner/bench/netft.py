"""The Net F/T benchmark (issue 5): a simulated box streams at 7000 Hz, the reader takes it, while a
100 Hz dry-run loop uses the reader.

The box (`drivers.sim.netft_server.SimNetFTServer`) runs on 127.0.0.1 with ephemeral ports, by default
in a separate process (multiprocessing, "spawn") so that it does not share this process's GIL, as the
real box does not; `box_in_process=True` runs it in this process instead (a harsher test: box, receiver
and loop then share one GIL). Nothing here ever talks to any other address.

The loop is the dry run's correction phase on the wall clock (`MonotonicClock`), built like the dry run
builds it (`runner.lab.devices.build_sim` on the paper-hardware protocol's first trial, at `loop_hz`): a
`SimArm` starting at the grasp pose with the gripper closed, a `ValveWorld` contact, and per tick what
`runner.trial.phases` does in its correction phase —
  read the arm; drain the reader and write every sample to an MCAP `TrialLog` (/ft/wrench), as the
  logger of a hardware run does; take the reader's newest sample into the valve frame and run the safety
  checks on it and on the reader's health(); run `runner.trial.control.haptic_step` on the simulated contact
  torque (so the dry run converges as it should: the box streams noise only); send the joint targets;
  log the joint state, the command, the controller state and the loop timing.
Safety trips are counted, not acted on, so the benchmark always runs for its full duration.

Accounting, besides the reader's own counters (rdt_sequence): `expected` is the number of records the
box produced between the first and the last sample delivered, from their ft_sequence (the box's 7000 Hz
clock), and `missing = expected - delivered`: a record lost anywhere (network, socket buffer, the box's
pending buffer at a lease renewal, the simulated box falling behind) shows up there, whether or not
rdt_sequence saw a gap. `worst_delay_s` is the largest arrival delay relative to the box's schedule,
above that of the least delayed record (so it measures backlog, not the constant offset).

`bench_netft()` returns a dict (nothing is printed: a `valve bench` command renders it).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import signal
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal

from drivers.netft import INTERNAL_RATE_HZ, SEQ_MASK

LOOPBACK = "127.0.0.1"  # the only address the benchmark uses
QUICK_DURATION_S = 3.0
BOX_START_TIMEOUT_S = 30.0  # a spawned interpreter importing the simulated box
BOX_STOP_TIMEOUT_S = 10.0
STOP_SEEN_TIMEOUT_S = 1.0
# Mini40 static noise (reference/hardware.md): the box streams noise around zero, like an unloaded sensor.
NOISE_FORCE_N = 0.015
NOISE_TORQUE_NM = 0.0006
DEFAULT_BUFFER_SIZE = 10  # records per datagram in buffered mode (comrdtbsiz)
PROTOCOL_FILE = "paper-hardware.toml"

BenchMode = Literal["realtime", "buffered"]
Progress = Callable[[float, dict[str, Any]], None]

WORKLOAD = (
    "dry-run correction phase on the wall clock (paper-hardware protocol, first trial): SimArm + ValveWorld + "
    "haptic_step + safety checks; every reader sample drained each tick and logged to MCAP"
)


# The box, in another process or in this one ----------------------------------------------------
def _serve_box(conn: Any, box_kw: dict[str, Any]) -> None:
    """Child process: run the simulated box until told to stop (or the parent goes away)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent ends us
    from drivers.sim.netft_server import SimNetFTServer

    try:
        with SimNetFTServer(LOOPBACK, 0, **box_kw) as box:
            conn.send(("ready", box.port, box.http_port))
            while box.error is None:
                try:
                    if conn.poll(0.2):
                        conn.recv()  # "stop": the reader has closed, its stop may still be in flight
                        break
                except (EOFError, OSError):  # the parent died: stop streaming
                    return
            _wait_stream_end(box)
            stats, error = asdict(box.stats), box.error
        conn.send(("done", stats, None if error is None else repr(error)))
    except Exception as exc:
        with contextlib.suppress(OSError):
            conn.send(("error", repr(exc)))


def _wait_stream_end(box: Any) -> None:
    """Give the reader's stop (sent as it closed) a bounded time to reach the box and end the stream."""
    deadline = time.monotonic() + STOP_SEEN_TIMEOUT_S
    while box.streaming and box.error is None and time.monotonic() < deadline:
        time.sleep(0.005)


class _BoxProcess:
    def __init__(self, box_kw: dict[str, Any]) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold threads and locks
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve_box, args=(child, box_kw), name="netft-sim-box", daemon=True)
        self._proc.start()
        child.close()
        self.stats: dict[str, Any] = {}  # set before _ready(): a failed start calls close(), which fills them
        self.error: str | None = None
        self.port, self.http_port = self._ready()

    def _ready(self) -> tuple[int, int]:
        try:
            if not self._conn.poll(BOX_START_TIMEOUT_S):
                raise RuntimeError(f"the simulated box process did not start within {BOX_START_TIMEOUT_S:g} s")
            msg = self._conn.recv()
        except EOFError:
            self._proc.join(BOX_STOP_TIMEOUT_S)
            msg = (
                "error",
                f"it exited with code {self._proc.exitcode} before it was ready (a script that calls "
                "bench_netft needs the `if __name__ == '__main__':` guard: the box is a spawned process)",
            )
        except BaseException:
            self.close()
            raise
        if msg[0] != "ready":
            self.close()
            raise RuntimeError(f"the simulated box process failed: {msg[1]}")
        return msg[1], msg[2]

    def close(self) -> None:
        """Stop the box and collect its stats; the process is gone afterwards, whatever happened."""
        try:
            self._conn.send("stop")
            if self._conn.poll(BOX_STOP_TIMEOUT_S):
                msg = self._conn.recv()
                if msg[0] == "done":
                    self.stats, self.error = msg[1], msg[2]
                else:
                    self.error = msg[1]
        except (EOFError, OSError) as exc:
            self.error = self.error or f"box process link: {exc!r}"
        finally:
            self._proc.join(BOX_STOP_TIMEOUT_S)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(BOX_STOP_TIMEOUT_S)
            self._conn.close()


class _BoxInProcess:
    def __init__(self, box_kw: dict[str, Any]) -> None:
        from drivers.sim.netft_server import SimNetFTServer

        self._box = SimNetFTServer(LOOPBACK, 0, **box_kw)
        self._box.start()
        self.port, self.http_port = self._box.port, self._box.http_port
        self.stats: dict[str, Any] = {}
        self.error: str | None = None

    def close(self) -> None:
        _wait_stream_end(self._box)
        self._box.stop()
        self.stats = asdict(self._box.stats)
        self.error = None if self._box.error is None else repr(self._box.error)


@contextlib.contextmanager
def _box(box_kw: dict[str, Any], in_process: bool) -> Iterator[_BoxProcess | _BoxInProcess]:
    box = _BoxInProcess(box_kw) if in_process else _BoxProcess(box_kw)
    try:
        yield box
    finally:
        box.close()


# Accounting ---------------------------------------------------------------------------------------
class _Accounting:
    """Delivered samples against the box's ft_sequence clock."""

    def __init__(self) -> None:
        self.delivered = 0
        self.ft_first: int | None = None
        self.ft_span = 0  # box ticks (7000 Hz) from the first delivered sample to the latest
        self.delay_min = math.inf
        self.delay_max = -math.inf

    def add(self, ft_sequence: int, t_mono_ns: int) -> None:
        self.delivered += 1
        if self.ft_first is None:
            self.ft_first = ft_sequence
        k = (ft_sequence - self.ft_first) & SEQ_MASK
        self.ft_span = max(self.ft_span, k)
        delay = t_mono_ns - k * (1e9 / INTERNAL_RATE_HZ)  # arrival minus the box's schedule, plus a constant
        self.delay_min = min(self.delay_min, delay)
        self.delay_max = max(self.delay_max, delay)

    def expected(self, rate_hz: float) -> int:
        return 0 if self.ft_first is None else round(self.ft_span * rate_hz / INTERNAL_RATE_HZ) + 1

    def worst_delay_s(self) -> float:
        return (self.delay_max - self.delay_min) / 1e9 if self.delivered else math.nan


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100.0 * len(ordered)) - 1))]


def _rmem_max() -> int | None:
    try:
        return int(Path("/proc/sys/net/core/rmem_max").read_text())
    except (OSError, ValueError):
        return None


# The benchmark ------------------------------------------------------------------------------------
def bench_netft(
    duration_s: float = 60.0,
    rate_hz: float = 7000,
    mode: BenchMode = "realtime",
    loop_hz: int = 100,
    *,
    quick: bool = False,
    buffer_size: int | None = None,
    box_in_process: bool = False,
    faults: Any = None,
    lease_s: float = 10.0,
    noise: bool = True,
    log_to_mcap: bool = True,
    progress: Progress | None = None,
    progress_every_s: float = 1.0,
) -> dict[str, Any]:
    """Run the reader against a simulated box at `rate_hz` for `duration_s` (3 s with `quick`) while a
    `loop_hz` dry-run loop uses it; return the counters and timing (see the module doc).

    `mode` is the reader's streaming mode; in buffered mode the box sends `buffer_size` records per datagram
    (default 10). `faults` is a `drivers.sim.netft_server.SimFaults` for the box (its counts come back in
    `box_stats`). `lease_s` is the reader's lease (0: stream until stopped). `progress(elapsed_s, counters)`
    is called about every `progress_every_s` from the loop's thread.
    """
    import numpy as np

    from drivers import kinematics as kin
    from drivers.clock import MonotonicClock
    from drivers.netft import NetFTReader
    from drivers.sim.valve import spin_angle
    from drivers.wrench import sensor_to_valve
    from protocols import record
    from protocols.schema import load_protocol
    from runner.lab.devices import build_sim
    from runner.lab.session import trial_meta
    from runner.log.writer import TrialLog
    from runner.trial.control import haptic_step
    from runner.trial.filters import LowPass
    from runner.trial.loop import FixedRateLoop
    from runner.trial.phases import STOP_FILTER_CUTOFF_HZ, plan_joint_targets, sensor_mount, valve_transform
    from runner.trial.safety import SafetyLimits, SafetyMonitor

    if quick:
        duration_s = QUICK_DURATION_S
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    if mode not in ("realtime", "buffered"):
        raise ValueError(f"mode must be 'realtime' or 'buffered', got {mode!r}")
    if buffer_size is None:
        buffer_size = DEFAULT_BUFFER_SIZE if mode == "buffered" else 1
    if loop_hz != int(loop_hz) or not 1 <= loop_hz <= 1000:
        raise ValueError(f"loop_hz must be a whole number of Hz in 1..1000 (the protocol's rate_hz), got {loop_hz}")

    # The dry run, as runner.lab.devices builds it, already at the grasp pose with the gripper closed.
    import protocols

    protocol = load_protocol(Path(protocols.__file__).with_name(PROTOCOL_FILE), [f"controller.rate_hz={int(loop_hz)}"])
    trial = protocol.trials()[0]
    ctrl, p_arm = protocol.controller, protocol.arm
    clock = MonotonicClock()
    _, q_grasp = plan_joint_targets(protocol, trial, kin.HOME_Q_RAD)
    devices = build_sim(protocol, trial, clock, q0_rad=q_grasp)
    arm, sim_sensor = devices.arm, devices.sensor
    arm.set_gripper(1.0)
    t_valve = valve_transform(trial.valve.position_m, trial.valve.rpy_deg)
    mount = sensor_mount(protocol)
    safety = SafetyMonitor(
        SafetyLimits(
            max_torque_nm=protocol.safety.max_torque_nm,
            max_correction_deg=protocol.safety.max_correction_deg,
            max_joint_speed_rad_s=protocol.safety.max_joint_speed_rad_s,
            max_overrun_streak=protocol.safety.max_overrun_streak,
        )
    )
    lowpass = LowPass(STOP_FILTER_CUTOFF_HZ, ctrl.rate_hz)

    box_kw: dict[str, Any] = {"rate_hz": float(rate_hz), "buffer_size": buffer_size}
    if noise:
        box_kw.update(noise_force_n=NOISE_FORCE_N, noise_torque_nm=NOISE_TORQUE_NM)
    if faults is not None:
        box_kw["faults"] = faults

    acc = _Accounting()
    ages: list[float] = []
    trips = 0
    first_trip = ""
    worst_lateness = 0.0
    elapsed = 0.0
    ft_topic, js_topic, cmd_topic = record.FT_WRENCH, record.JOINT_STATE, record.JOINT_COMMAND
    mono = time.monotonic_ns

    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="valve-bench-")))
        log = None
        if log_to_mcap:
            log = stack.enter_context(
                TrialLog(tmp / "bench.mcap", trial_meta=trial_meta(protocol, trial, "bench"),
                         protocol_json=protocol.to_json(), protocol_sha256=protocol.sha256())
            )  # fmt: skip
        write = log.write if log is not None else (lambda topic, t_ns, msg: None)
        box = stack.enter_context(_box(box_kw, box_in_process))
        reader = stack.enter_context(
            NetFTReader(LOOPBACK, port=box.port, http_port=box.http_port, mode=mode, rdt_rate_hz=float(rate_hz),
                        lease_s=lease_s)
        )  # fmt: skip
        loop = FixedRateLoop(clock, ctrl.rate_hz)
        dt = loop.period_s
        n_ticks = max(1, round(duration_s * ctrl.rate_hz))
        wall0 = time.time_ns()
        clock0 = clock.now_ns()
        q_cmd = arm.read_state().q_rad.copy()
        theta_unwrapped: float | None = None
        next_progress = progress_every_s
        t_start: float | None = None

        def drain() -> None:
            for w in reader.drain():
                acc.add(w.ft_sequence, w.t_mono_ns)
                f, t = w.force_n, w.torque_nm
                write(ft_topic, wall0 + (w.t_mono_ns - clock0), {
                    "t_s": (w.t_mono_ns - clock0) * 1e-9, "fx_n": f[0], "fy_n": f[1], "fz_n": f[2],
                    "tx_nm": t[0], "ty_nm": t[1], "tz_nm": t[2],
                    "rdt_sequence": w.rdt_sequence, "ft_sequence": w.ft_sequence, "status": w.status,
                })  # fmt: skip

        while True:
            tick = loop.wait()
            t_start = tick.t_s if t_start is None else t_start
            elapsed = tick.t_s - t_start
            worst_lateness = max(worst_lateness, tick.lateness_s)
            log_t = wall0 + (tick.t_ns - clock0)
            # sense: the arm, then every reader sample since the last tick, then the newest one
            state = arm.read_state()
            write(js_topic, log_t, {"t_s": tick.t_s, "q_rad": state.q_rad, "qd_rad_s": state.qd_rad_s})
            drain()
            latest = reader.latest()
            if latest is not None:
                ages.append((mono() - latest.t_mono_ns) / 1e9)
                _, torque_ft = sensor_to_valve(np.array(latest.force_n), np.array(latest.torque_nm), mount)
            else:
                torque_ft = None
            reason = (
                safety.check_arm(state)
                or safety.check_sensor(reader.health(), torque_ft)
                or safety.check_timing(loop.overrun_streak)
            )
            # correct: the law on the simulated contact torque
            sim_sensor.drain()
            w_sim = sim_sensor.latest()
            _, torque_v = sensor_to_valve(np.array(w_sim.force_n), np.array(w_sim.torque_nm), mount)
            step = haptic_step(state.q_rad, torque_v, t_valve, beta=ctrl.beta, spin_rate=ctrl.spin_rate_rad_s,
                               tool_offset_m=p_arm.tool_offset_m)  # fmt: skip
            if tick.index == 0:
                safety.set_reference_axis(step.n)
            reason = reason or safety.check_correction(step.n) or safety.check_command(step.qd_rad_s)
            if reason:
                trips += 1
                first_trip = first_trip or f"t={elapsed:.2f} s: {reason}"
            q_cmd = q_cmd + step.qd_rad_s * dt
            if p_arm.command_mode == "velocity":
                arm.send_joint_velocities(step.qd_rad_s)
            else:
                arm.send_joint_positions(q_cmd)
            write(cmd_topic, log_t, {"t_s": tick.t_s, "mode": p_arm.command_mode, "qd_rad_s": step.qd_rad_s,
                                     "q_rad": q_cmd})  # fmt: skip
            n1, n2 = step.n
            tx, ty = float(step.tau_in_valve_nm[0]), float(step.tau_in_valve_nm[1])
            fx, fy = lowpass([tx, ty])
            _, _, theta = spin_angle(step.t_gripper_in_valve[:3, :3])
            theta_unwrapped = (
                theta
                if theta_unwrapped is None
                else theta_unwrapped + math.remainder(theta - theta_unwrapped, math.tau)
            )
            tilt_x, tilt_y = kin.tilt_from_n(n1, n2)
            om = step.omega_base_rad_s
            write(record.CONTROLLER_STATE, log_t, {
                "t_s": tick.t_s, "theta_rad": theta_unwrapped, "n1": n1, "n2": n2,
                "tilt_x_deg": math.degrees(tilt_x), "tilt_y_deg": math.degrees(tilt_y),
                "tau_x_nm": tx, "tau_y_nm": ty, "V": step.v, "V_dot": step.v_dot, "beta": ctrl.beta,
                "omega_base_rad_s": [float(om[0]), float(om[1]), float(om[2])],
                "tau_radius_filtered_nm": math.hypot(fx, fy),
            })  # fmt: skip
            timing = loop.done(tick)
            write(record.LOOP_TIMING, log_t, {
                "t_s": timing.t_s, "tick": timing.index, "period_s": timing.period_s,
                "compute_s": timing.compute_s, "lateness_s": timing.lateness_s, "overrun": timing.overrun,
            })  # fmt: skip
            if progress is not None and elapsed >= next_progress:
                next_progress += progress_every_s
                s = reader.stats
                progress(elapsed, {"received": s.received, "lost": s.lost, "delivered": acc.delivered,
                                   "overruns": loop.stats.overruns})  # fmt: skip
            if tick.index >= n_ticks - 1:  # deadlines a late tick skipped count: the run lasts duration_s
                break
        reader.close()  # sends stop; the receiver has stopped, so the counters are final...
        drain()  # ...and this hands over every record it received: delivered = received - duplicates - late
        final_n = math.hypot(*step.n)
        if log is not None:
            log.finish({"status": "finished", "reason": "benchmark"})
    # Closed in reverse order: the reader (stop sent), the box (its stats collected), the log directory.
    stats = reader.stats
    loop_summary = loop.stats.summary(loop.period_s)
    box_stats = box.stats
    expected = acc.expected(float(rate_hz))
    missing = expected - acc.delivered
    return {
        "mode": mode,
        "rate_hz": float(rate_hz),
        "buffer_size": buffer_size,
        "duration_s": float(duration_s),
        "elapsed_s": elapsed + dt,  # the last tick's start plus its period
        "loop_hz": ctrl.rate_hz,
        "box": "in-process" if box_in_process else "process",
        "workload": WORKLOAD,
        "nominal": round(rate_hz * duration_s),
        "expected": expected,
        "delivered": acc.delivered,
        "missing": missing,
        "received": stats.received,
        "lost": stats.lost,
        "duplicates": stats.duplicates,
        "out_of_order": stats.out_of_order,
        "malformed": stats.malformed,
        "datagrams": stats.datagrams,
        "resyncs": stats.resyncs,
        "restarts": stats.restarts,
        "buffer_overflows": stats.buffer_overflows,
        "start_requests": stats.start_requests,
        "worst_sample_age_s": max(ages) if ages else math.nan,
        "p99_sample_age_s": _percentile(ages, 99.0),
        "median_sample_age_s": _percentile(ages, 50.0),
        "worst_delay_s": acc.worst_delay_s(),
        "loop_ticks": loop.stats.ticks,
        "loop_overruns": loop.stats.overruns,
        "loop_skipped_deadlines": loop.stats.skipped_deadlines,
        "loop_worst_lateness_s": worst_lateness,
        "loop_compute_median_s": loop_summary.get("compute_median_s", math.nan),
        "loop_compute_p99_s": loop_summary.get("compute_p99_s", math.nan),
        "safety_trips": trips,
        "first_trip": first_trip,
        "final_n": final_n,
        "stop_seen": box_stats.get("stops", 0) > 0,
        "box_stats": box_stats,
        "box_error": box.error,
        "rmem_max": _rmem_max(),
        "zero_loss": (
            missing == 0
            and stats.lost == stats.duplicates == stats.out_of_order == stats.malformed == 0
            and stats.buffer_overflows == 0
            and box_stats.get("late_skipped", 0) == 0
            and box.error is None
        ),
    }
