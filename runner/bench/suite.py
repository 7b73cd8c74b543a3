"""`valve bench`: the project's performance figures, measured on this machine (docs/performance.md).

Every figure is a median and a p99 over repetitions (for a throughput, higher being better, the
"p99" is the value 99 % of the repetitions reach: the 1st percentile). `run_bench()` returns a flat
dict (the `--json` keys); nothing here prints.

Figures and targets (`TARGETS`):
- control_step_us: one `runner.trial.control.haptic_step` (law + kinematics + the eq. 20 solve), per call, in
  the conditions of the trial's loop on the wall clock (`runner.trial.loop.wall_clock_loop`);
- loop_100hz / loop_1khz: the trial itself (`runner.trial.phases.run_trial`) on the wall clock with the
  simulated arm, every message logged, and the reader taking a simulated Net F/T box that streams
  7000 Hz over loopback from another process (as the real box is another device): |period error|
  as a fraction of the period, overruns. As `valve run` runs it: the loop thread and the reader's
  receiver under SCHED_FIFO when permitted (drivers/rt.py). Beside it, the 1 kHz loop with another
  process busy on a core (_loaded), and both under the default scheduler (_default_sched);
- loop_100hz_live: the 100 Hz loop again with `valve run --live`'s tee, the Foxglove server on 127.0.0.1 and a
  client in another process subscribed to every channel; `..._delta_frac` is its p99 minus the plain loop's,
  measured right after it in the same run (skipped without the `live` extra);
- netft_7khz_lost: records lost by the reader at 7 kHz (runner.bench.netft, when it is there);
- dryrun_speed_factor: simulated seconds per wall second of `valve run protocols/paper-hardware.toml
  --sim` in a child process (the 18-trial grid, two trial processes, every log written);
- sweep_speed_factor: simulated correction-phase seconds per wall second of `valve sweep` (the batch engine, a
  local pool on the cores) over SWEEP_CONDITIONS conditions of the hardware trial, in a child process; and
  sweep_vs_dryrun_ratio, its ratio to dryrun_speed_factor measured in the same run (bench_sweep);
- replay_speed_factor: simulated seconds per wall second of `valve replay` over the dry run's logs (the 18 of
  the grid; --quick: a third of them) in a child process, as many logs at a time as the dry run runs trials;
  a log that does not replay exactly fails the bench. Beside it, replay_vs_dryrun_ratio: its factor over the dry run's;
- mcap_write_msgs_per_s: the dry run's own messages, written again by `runner.log.writer.TrialLog`;
- analysis_msgs_per_s: `analysis.load.load_logs` over the dry run's logs, messages per second.
Peers, each skipped (and said so) when its package is not installed: Pinocchio (`pin`) for the
kinematics, protobuf for the log encoding, the `NetFT` package for the reader. Traffic goes only to
127.0.0.1.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import resource
import select
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

LOOPBACK = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[2]
PROTOCOL = ROOT / "protocols" / "paper-hardware.toml"
NETFT_RATE_HZ = 7000.0

# The figures the issue sets targets for: key -> (comparison, target).
TARGETS: dict[str, tuple[str, float]] = {
    "control_step_us_p99": ("<=", 100.0),
    "loop_100hz_period_error_p99_frac": ("<=", 0.05),
    "loop_1khz_period_error_p99_frac": ("<=", 0.20),
    "netft_7khz_lost": ("<=", 0.0),
    "dryrun_speed_factor": (">=", 300.0),
    "sweep_speed_factor": (">=", 5000.0),
    "sweep_vs_dryrun_ratio": (">=", 30.0),
    "replay_speed_factor": (">=", 1.0),  # replaying the trials takes less time than running them did
    "mcap_write_msgs_per_s": (">=", 100_000.0),
    "analysis_msgs_per_s": (">=", 200_000.0),
    # the 100 Hz loop with --live and a client subscribed to every channel, against the same loop without it
    "loop_100hz_live_period_error_p99_delta_frac": ("<=", 0.01),
}
# The wall-clock loops a full run measures (loop_{name}_* keys; the quick run skips the inline writer).
LOOP_NAMES = ("100hz", "1khz", "1khz_loaded", "1khz_default_sched", "1khz_default_sched_loaded", "1khz_inline_writer",
              "100hz_live")  # fmt: skip
# Every key that must be present and finite in a run (the peers' keys come and go with their packages).
REQUIRED_KEYS: tuple[str, ...] = (
    "control_step_us_median", "control_step_us_p99",
    "kinematics_us_median", "kinematics_us_p99",
    "loop_100hz_period_error_median_frac", "loop_100hz_period_error_p99_frac", "loop_100hz_overruns",
    "loop_100hz_ticks", "loop_100hz_compute_p99_s",
    "loop_1khz_period_error_median_frac", "loop_1khz_period_error_p99_frac", "loop_1khz_overruns",
    "loop_1khz_ticks", "loop_1khz_compute_p99_s",
    "loop_1khz_loaded_period_error_p99_frac",
    "loop_1khz_loaded_overruns", "loop_1khz_default_sched_period_error_p99_frac",
    "loop_1khz_default_sched_loaded_period_error_p99_frac",
    "netft_7khz_lost",
    "dryrun_speed_factor", "dryrun_speed_factor_p99", "dryrun_wall_s", "dryrun_sim_s",
    "sweep_speed_factor", "sweep_vs_dryrun_ratio", "sweep_wall_s", "sweep_sim_s", "sweep_conditions",
    "replay_speed_factor", "replay_speed_factor_p99", "replay_wall_s", "replay_vs_dryrun_ratio",
    "mcap_write_msgs_per_s", "mcap_write_msgs_per_s_p99",
    "mcap_library_write_msgs_per_s", "mcap_write_speedup_vs_library",
    "mcap_process_caller_msgs_per_s",
    "json_encode_msgs_per_s", "json_encode_msgs_per_s_p99",
    "analysis_msgs_per_s", "analysis_msgs_per_s_p99",
)  # fmt: skip

Progress = Callable[[str], None]


# Statistics ---------------------------------------------------------------------------------------


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (nearest rank: a value that occurred); NaN for no values."""
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100.0 * len(ordered)) - 1))]


def _spread(prefix: str, values: list[float], *, higher_is_better: bool = False, unit: str = "") -> dict[str, float]:
    """{prefix_median, prefix_p99}: for a throughput, the p99 is the 1st percentile (the slow end)."""
    tail = percentile(values, 1.0 if higher_is_better else 99.0)
    if higher_is_better:
        return {f"{prefix}{unit}": percentile(values, 50.0), f"{prefix}{unit}_p99": tail}
    return {f"{prefix}{unit}_median": percentile(values, 50.0), f"{prefix}{unit}_p99": tail}


def steal_s() -> float:
    """CPU time the hypervisor gave to others while this VM's vCPUs wanted it (/proc/stat "steal", all
    CPUs, in s); NaN where it is not reported. No scheduling inside the VM can win that time back, so a
    loop figure measured while steal grew says more about the host than about the loop."""
    with contextlib.suppress(OSError, ValueError):
        return steal_from_proc_stat(Path("/proc/stat").read_text(), os.sysconf("SC_CLK_TCK"))
    return math.nan


def steal_from_proc_stat(text: str, ticks_per_s: int) -> float:
    """The "steal" column of /proc/stat's aggregate line (user nice system idle iowait irq softirq steal …)."""
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == "cpu" and len(fields) > 8:
            return int(fields[8]) / ticks_per_s
    return math.nan


def machine() -> dict[str, Any]:
    """What the figures were measured on (and how busy it was)."""
    import numpy as np

    cpu = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "cpu": cpu or platform.processor(),
        "cores": os.cpu_count() or 0,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else [],
    }


def _reference_work(n: int) -> float:
    """A fixed workload of the kind a dry-run tick does (float arithmetic, calls, small lists and a dict),
    using nothing of this project; its result keeps it from being optimised away."""
    acc = 0.0
    for i in range(n):
        x = [math.sin(i * 1e-3 + j) for j in range(7)]
        d = {"t_s": i * 0.01, "q": x, "s": sum(v * v for v in x)}
        acc += math.sqrt(d["s"]) + len(d["q"])
    return acc


def reference_ms(reps: int = 5, n: int = 10_000) -> float:
    """The median time of `_reference_work(n)` in ms: the same code on every machine and day, so a reader
    can tell a slower host from slower code. This VM's host changed the same dry-run tick by 3.2× in a day."""
    return percentile(_timed_calls(lambda _i: _reference_work(n), reps), 50.0) / 1e3


# One control step ---------------------------------------------------------------------------------


def _grasp_case(rate_hz: int | None = None, duration_s: float | None = None, extra: tuple[str, ...] = ()):
    from drivers import kinematics as kin
    from protocols.schema import load_protocol
    from runner.trial.phases import plan_joint_targets, valve_transform

    overrides = list(extra)
    if rate_hz is not None:
        overrides.append(f"controller.rate_hz={rate_hz}")
    if duration_s is not None:
        overrides.append(f"controller.duration_s={duration_s:g}")
    protocol = load_protocol(PROTOCOL, overrides)
    trial = protocol.trials()[-1]  # valve C, θy0 = +15°
    q_pre, q_grasp = plan_joint_targets(protocol, trial, kin.HOME_Q_RAD)
    return protocol, trial, q_pre, q_grasp, valve_transform(trial.valve.position_m, trial.valve.rpy_deg)


def _timed_calls(fn: Callable[[int], object], n: int) -> list[float]:
    """Per-call times in µs of fn(i) for i in range(n), after a warm-up."""
    clock = time.perf_counter_ns
    for i in range(min(200, n)):
        fn(i)
    out = []
    for i in range(n):
        t0 = clock()
        fn(i)
        out.append((clock() - t0) / 1e3)
    return out


def bench_control_step(n: int) -> dict[str, float]:
    """haptic_step on the states of a correction (joints and torques near the grasp), one call at a time."""
    import numpy as np

    from runner.trial.control import _haptic_step_reference, haptic_step

    protocol, _, _, q_grasp, t_valve = _grasp_case()
    ctrl, tool = protocol.controller, protocol.arm.tool_offset_m
    rng = np.random.default_rng(0)
    qs = [q_grasp + rng.normal(0.0, 0.02, 7) for _ in range(256)]
    taus = [np.array([*rng.normal(0.0, 0.2, 2), 0.0]) for _ in range(256)]

    def step(i: int) -> object:
        return haptic_step(qs[i & 255], taus[i & 255], t_valve, beta=ctrl.beta, spin_rate=ctrl.spin_rate_rad_s,
                           tool_offset_m=tool)  # fmt: skip

    def reference(i: int) -> object:
        return _haptic_step_reference(qs[i & 255], taus[i & 255], t_valve, beta=ctrl.beta,
                                      spin_rate=ctrl.spin_rate_rad_s, tool_offset_m=tool)  # fmt: skip

    out = _spread("control_step", _timed_calls(step, n), unit="_us")
    out.update(_spread("control_step_reference", _timed_calls(reference, max(1, n // 4)), unit="_us"))
    return out


# Kinematics, and Pinocchio beside it --------------------------------------------------------------


def gen3_pinocchio_model(tool_offset_m: float):
    """The Gen3 from the DH table of drivers/kinematics.py as a Pinocchio model (benchmark only):
    joint i turns about z of frame i−1; T_i = Rz(θ0_i)·Tz(d_i)·Rx(α_i) after the joint's own turn.
    Returns (model, data, the tool frame's id)."""
    import numpy as np
    import pinocchio as pin

    from drivers import kinematics as kin

    def rx(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])

    def rz(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    model = pin.Model()
    placement = pin.SE3(rx(math.pi), np.zeros(3))  # base → 0
    parent = 0
    for i in range(kin.N_JOINTS):
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint_{i + 1}")
        placement = pin.SE3(rz(kin._THETA0_L[i]) @ rx(float(kin._ALPHA[i])), np.array([0.0, 0.0, kin._D_L[i]]))
    tool = placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, tool_offset_m]))
    frame = model.addFrame(pin.Frame("tool", parent, tool, pin.FrameType.OP_FRAME))
    return model, model.createData(), frame


def bench_kinematics(n: int) -> tuple[dict[str, float], dict[str, str]]:
    """FK + the tool-point Jacobian: ours (scalar, as the control step uses it, and as arrays) and Pinocchio's."""
    import numpy as np

    from drivers import kinematics as kin

    tool = kin.ROBOTIQ_2F85_OFFSET_M
    rng = np.random.default_rng(1)
    qs = [kin.HOME_Q_RAD + rng.normal(0.0, 0.3, 7) for _ in range(256)]
    out = _spread("kinematics", _timed_calls(lambda i: kin.kinematics_scalar(qs[i & 255], tool), n), unit="_us")
    out.update(_spread("kinematics_arrays", _timed_calls(lambda i: kin.kinematics(qs[i & 255], tool), n), unit="_us"))
    skipped: dict[str, str] = {}
    try:
        import pinocchio as pin
    except ImportError:
        skipped["pinocchio"] = "not installed (pip install pin)"
        return out, skipped
    model, data, frame = gen3_pinocchio_model(tool)
    rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def pin_step(i: int) -> object:
        jac = pin.computeFrameJacobian(model, data, qs[i & 255], frame, rf)  # runs the FK it needs
        return data.oMf[frame], jac

    err = 0.0
    for q in qs[:32]:  # the model agrees with ours before it is timed
        jac = pin.computeFrameJacobian(model, data, q, frame, rf)
        t, j = kin.kinematics(q, tool)
        err = max(err, float(np.max(np.abs(data.oMf[frame].homogeneous - t))), float(np.max(np.abs(jac - j))))
    out.update(_spread("pinocchio_kinematics", _timed_calls(pin_step, n), unit="_us"))
    out["pinocchio_max_abs_diff"] = err
    out["kinematics_vs_pinocchio_ratio"] = out["kinematics_us_median"] / out["pinocchio_kinematics_us_median"]
    return out, skipped


# The dry run --------------------------------------------------------------------------------------


def _sim_seconds(session_dir: Path) -> tuple[float, int]:
    """Simulated seconds and trials finished, from the session's journal."""
    total, finished = 0.0, 0
    journal = session_dir / "journal.jsonl"
    for line in journal.read_text(encoding="utf-8").splitlines():
        entry = json.loads(line)
        if entry.get("trial_id") and entry.get("state") == "finished":
            total += float(entry.get("duration_s", 0.0))
            finished += 1
    return total, finished


def bench_dryrun(reps: int, work: Path, progress: Progress | None = None) -> tuple[dict[str, float], Path]:
    """`valve run protocols/paper-hardware.toml --sim` in a child process, `reps` times; the last session stays."""
    factors, walls, cpus = [], [], []
    sim_s, trials = 0.0, 0
    session = work / "dryrun-0"
    for rep in range(reps):
        session = work / f"dryrun-{rep}"
        usage0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", "from runner.cli import main; main()", "run", str(PROTOCOL), "--sim", "--out",
             str(session), "--yes"],
            cwd=ROOT, capture_output=True, text=True, timeout=900, env=_child_env(),
        )  # fmt: skip
        wall = time.perf_counter() - t0
        usage1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            tail = proc.stderr[-2000:] or proc.stdout[-2000:]
            raise RuntimeError(f"the dry run failed (exit {proc.returncode}): {tail}")
        sim_s, trials = _sim_seconds(session)
        factors.append(sim_s / wall)
        walls.append(wall)
        cpus.append((usage1.ru_utime + usage1.ru_stime) - (usage0.ru_utime + usage0.ru_stime))
        if progress is not None:
            progress(f"dry run {rep + 1}/{reps}: {sim_s:.0f} s simulated in {wall:.2f} s ({sim_s / wall:.0f}×)")
    out = _spread("dryrun_speed_factor", factors, higher_is_better=True)
    out.update({
        "dryrun_wall_s": percentile(walls, 50.0), "dryrun_sim_s": sim_s, "dryrun_trials": trials,
        "dryrun_cpu_s": percentile(cpus, 50.0), "dryrun_runs": reps,
        # what two fully busy cores would give for the CPU it took: the factor on an idle machine
        "dryrun_cpu_bound_speed_factor": sim_s / (percentile(cpus, 50.0) / 2.0),
    })  # fmt: skip
    return out, session


# The sweep ---------------------------------------------------------------------------------------

SWEEP_CONDITIONS = (40, 25)  # θx0 × θy0 over ±15°: 1000 conditions of the hardware trial (47 s of correction each)


def bench_sweep(reps: int, work: Path, dryrun_factor: float, progress: Progress | None = None) -> dict[str, Any]:
    """`valve sweep` of SWEEP_CONDITIONS hardware-trial conditions in a child process (the batch engine on a local
    pool of the cores), `reps` times: simulated correction seconds per wall second, and its ratio to the dry run's
    factor measured in this run (the dry run counts every simulated second of its trials, moves included; the
    sweep only its correction phases, though it simulates the moves too)."""
    nx, ny = SWEEP_CONDITIONS
    spec = work / "sweep-bench.toml"
    spec.write_text(f'name = "bench"\nprotocol = "{PROTOCOL}"\n[axes]\n'
                    f"tilt_x0_deg = {{ start = -15.0, stop = 15.0, num = {nx} }}\n"
                    f"tilt_y0_deg = {{ start = -15.0, stop = 15.0, num = {ny} }}\n", encoding="utf-8")  # fmt: skip
    factors, walls, cpus, sim_s, kernel = [], [], [], 0.0, ""
    for rep in range(reps):
        out = work / f"sweep-{rep}"
        usage0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", "from runner.cli import main; main()", "sweep", str(spec), "--out", str(out)],
            cwd=ROOT, capture_output=True, text=True, timeout=1800, env=_child_env(),
        )  # fmt: skip
        wall = time.perf_counter() - t0
        usage1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append((usage1.ru_utime + usage1.ru_stime) - (usage0.ru_utime + usage0.ru_stime))
        if proc.returncode != 0:
            tail = proc.stdout[-2000:] + proc.stderr[-2000:]
            raise RuntimeError(f"the sweep failed (exit {proc.returncode}): {tail}")
        meta = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
        sim_s, kernel = float(meta["simulated_correction_s"]), str(meta.get("kernel", ""))
        factors.append(sim_s / wall)
        walls.append(wall)
        if progress is not None:
            progress(f"sweep {rep + 1}/{reps}: {sim_s:.0f} s of correction in {wall:.1f} s ({sim_s / wall:.0f}×)")
    factor = percentile(factors, 50.0)
    return {"sweep_speed_factor": factor, "sweep_speed_factor_p99": percentile(factors, 1.0),
            "sweep_wall_s": percentile(walls, 50.0), "sweep_sim_s": sim_s, "sweep_conditions": nx * ny,
            "sweep_kernel": kernel,  # the batch engine's ticks: numba (the fast extra) or numpy
            "sweep_vs_dryrun_ratio": factor / dryrun_factor if dryrun_factor > 0 else math.nan,
            # what two fully busy cores would give for the CPU it took (as dryrun_cpu_bound_speed_factor): on a
            # shared machine, the ratio of the two says more than the wall-clock one
            "sweep_cpu_s": percentile(cpus, 50.0),
            "sweep_cpu_bound_speed_factor": sim_s / (percentile(cpus, 50.0) / 2.0)}  # fmt: skip


def bench_replay(logs: list[Path], reps: int, progress: Progress | None = None) -> dict[str, float]:
    """`valve replay LOGS` in a child process, `reps` times: the logs' simulated seconds per wall second."""
    from runner.log.tape import read_trial_log

    sim_s = 0.0
    for path in logs:  # the span of each trial's ticks on its clock: what a replay covers
        ticks = read_trial_log(path).ticks
        sim_s += (ticks[-1].log_time_ns - ticks[0].log_time_ns) * 1e-9 if ticks else 0.0
    factors, walls = [], []
    for rep in range(reps):
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", "from runner.cli import main; main()", "replay", *map(str, logs)],
            cwd=ROOT, capture_output=True, text=True, timeout=900, env=_child_env(),
        )  # fmt: skip
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            tail = proc.stdout[-2000:] or proc.stderr[-2000:]
            raise RuntimeError(f"the replay of the dry run's logs failed (exit {proc.returncode}): {tail}")
        factors.append(sim_s / wall)
        walls.append(wall)
        if progress is not None:
            progress(f"replay {rep + 1}/{reps}: {len(logs)} logs, {sim_s:.0f} s simulated in {wall:.2f} s "
                     f"({sim_s / wall:.0f}×)")  # fmt: skip
    out = _spread("replay_speed_factor", factors, higher_is_better=True)
    out.update({"replay_wall_s": percentile(walls, 50.0), "replay_sim_s": sim_s, "replay_logs": len(logs)})
    return out


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("MPLBACKEND", "Agg")
    return env


# Writing and reading logs -------------------------------------------------------------------------


def _log_messages(path: Path) -> list[tuple[str, int, dict[str, Any]]]:
    """(topic, log time, message) of a log, as the runner hands them to the writer (arrays as numpy)."""
    import numpy as np
    import orjson
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            msg = orjson.loads(message.data)
            for k, v in msg.items():
                if isinstance(v, list) and len(v) == 7:
                    msg[k] = np.array(v)  # the joint vectors are arrays in the runner
            out.append((channel.topic, message.log_time, msg))
    return out


def _trial_log_args(path: Path) -> dict[str, Any]:
    import hashlib

    protocol_json = '{"bench": true}'
    return {"trial_meta": {"trial_id": path.stem}, "protocol_json": protocol_json,
            "protocol_sha256": hashlib.sha256(protocol_json.encode()).hexdigest()}  # fmt: skip


def bench_mcap_write(messages: list[tuple[str, int, dict[str, Any]]], reps: int, work: Path) -> dict[str, float]:
    """The run's message mix written by TrialLog (flushed every ~1 s of trial time, as the trial does), by
    mcap's own Writer as the log used to (orjson + Writer.add_message), and by ProcessTrialLog."""
    import orjson
    from mcap.writer import CompressionType, Writer

    from protocols import record
    from runner.log.writer import ProcessTrialLog, TrialLog

    flush_every = 500  # ≈ 1 s of the dry run's correction at 100 Hz (5 messages a tick)
    n = len(messages)

    def write_with(cls: type, name: str) -> tuple[float, float]:
        path = work / name
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        t0 = time.perf_counter()
        log = cls(path, **_trial_log_args(path))
        write = log.write
        for i, (topic, t, msg) in enumerate(messages):
            write(topic, t, msg)
            if i % flush_every == flush_every - 1:
                log.flush()
        t1 = time.perf_counter()
        log.finish({"status": "finished"})
        return n / (time.perf_counter() - t0), n / (t1 - t0)

    def write_library(name: str) -> float:
        path = work / name
        t0 = time.perf_counter()
        with open(path, "wb") as f:
            w = Writer(f, chunk_size=1 << 20, compression=CompressionType.LZ4)
            w.start()
            ids = {}
            for topic in record.TOPICS.values():
                sid = w.register_schema(topic.schema_name, record.SCHEMA_ENCODING, orjson.dumps(topic.json_schema()))
                ids[topic.name] = [w.register_channel(topic.name, record.MESSAGE_ENCODING, sid), 1]
            for i, (topic, t, msg) in enumerate(messages):
                ch = ids[topic]
                w.add_message(ch[0], t, orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY), t, ch[1])
                ch[1] += 1
                if i % flush_every == flush_every - 1:
                    w.flush()
            w.finish()
        return n / (time.perf_counter() - t0)

    inline = [write_with(TrialLog, f"inline-{r}.mcap")[0] for r in range(reps)]
    library = [write_library(f"library-{r}.mcap") for r in range(max(1, reps))]
    process = [write_with(ProcessTrialLog, f"process-{r}.mcap") for r in range(max(1, reps // 2))]
    out = _spread("mcap_write_msgs_per_s", inline, higher_is_better=True)
    out["mcap_write_messages"] = n
    out["mcap_library_write_msgs_per_s"] = percentile(library, 50.0)
    out["mcap_write_speedup_vs_library"] = out["mcap_write_msgs_per_s"] / out["mcap_library_write_msgs_per_s"]
    out["mcap_process_write_msgs_per_s"] = percentile([p[0] for p in process], 50.0)  # to a finished file
    out["mcap_process_caller_msgs_per_s"] = percentile([p[1] for p in process], 50.0)  # the caller's side only
    return out


def bench_encoding(
    messages: list[tuple[str, int, dict[str, Any]]], reps: int
) -> tuple[dict[str, float], dict[str, str]]:
    """The message mix encoded as the log encodes it (orjson) and as protobuf messages (dynamic descriptors)."""
    import orjson

    opt = orjson.OPT_SERIALIZE_NUMPY
    dicts = [msg for _, _, msg in messages]
    n = len(dicts)

    def rate(fn: Callable[[], int]) -> tuple[float, int]:
        t0 = time.perf_counter()
        size = fn()
        return n / (time.perf_counter() - t0), size

    json_runs = [rate(lambda: sum(len(orjson.dumps(d, option=opt)) for d in dicts)) for _ in range(reps)]
    out = _spread("json_encode_msgs_per_s", [r for r, _ in json_runs], higher_is_better=True)
    out["json_bytes_per_msg"] = json_runs[0][1] / n
    skipped: dict[str, str] = {}
    try:
        classes = protobuf_classes()
    except ImportError:
        skipped["protobuf"] = "not installed (pip install protobuf)"
        return out, skipped
    topics = [topic for topic, _, _ in messages]

    def encode_all() -> int:
        total = 0
        for topic, d in zip(topics, dicts, strict=True):
            total += len(classes[topic](**d).SerializeToString())
        return total

    pb_runs = [rate(encode_all) for _ in range(reps)]
    out.update(_spread("protobuf_encode_msgs_per_s", [r for r, _ in pb_runs], higher_is_better=True))
    out["protobuf_bytes_per_msg"] = pb_runs[0][1] / n
    out["json_vs_protobuf_encode_ratio"] = out["json_encode_msgs_per_s"] / out["protobuf_encode_msgs_per_s"]
    out["json_vs_protobuf_size_ratio"] = out["json_bytes_per_msg"] / out["protobuf_bytes_per_msg"]
    return out, skipped


def protobuf_classes() -> dict[str, type]:
    """One protobuf message class per log topic, from the record format's JSON Schemas (descriptor_pb2 and
    message_factory; no generated code). number → double, integer → int64, array → repeated double."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    from protocols import record

    fd = descriptor_pb2.FileDescriptorProto(name="valve_bench.proto", package="valve_bench", syntax="proto3")
    f = descriptor_pb2.FieldDescriptorProto
    kinds = {"number": f.TYPE_DOUBLE, "integer": f.TYPE_INT64, "string": f.TYPE_STRING, "boolean": f.TYPE_BOOL}
    names = {}
    for topic in record.TOPICS.values():
        name = topic.schema_name.split(".")[-1]
        names[topic.name] = name
        m = fd.message_type.add(name=name)
        for number, (field, schema) in enumerate(topic.fields.items(), start=1):
            if schema["type"] == "array":
                m.field.add(name=field, number=number, type=f.TYPE_DOUBLE, label=f.LABEL_REPEATED)
            else:
                m.field.add(name=field, number=number, type=kinds[schema["type"]], label=f.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    get = getattr(message_factory, "GetMessageClass", None)
    out = {}
    for topic, name in names.items():
        desc = pool.FindMessageTypeByName(f"valve_bench.{name}")
        out[topic] = get(desc) if get is not None else message_factory.MessageFactory(pool).GetPrototype(desc)
    return out


def bench_analysis(paths: list[Path], reps: int) -> dict[str, float]:
    """analysis.load over the logs (the analysis's topics decoded, every message scanned and counted)."""
    from analysis.load import load_logs

    rates = []
    for _ in range(reps):
        t0 = time.perf_counter()
        logs, skipped = load_logs(paths)
        dt = time.perf_counter() - t0
        if skipped:
            raise RuntimeError(f"analysis skipped {skipped[0].path}: {skipped[0].reason}")
        rates.append(sum(log.n_messages for log in logs) / dt)
    out = _spread("analysis_msgs_per_s", rates, higher_is_better=True)
    out["analysis_logs"] = len(paths)
    return out


# The simulated Net F/T box in its own process -----------------------------------------------------

_BOX_SCRIPT = """
import json, signal, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
from dataclasses import asdict
from drivers.sim.netft_server import SimNetFTServer
kw = json.loads(sys.argv[1])
with SimNetFTServer("127.0.0.1", 0, **kw) as box:
    print(json.dumps({"port": box.port, "http_port": box.http_port}), flush=True)
    sys.stdin.read()  # until the parent closes it (or dies)
print(json.dumps({"stats": asdict(box.stats), "error": None if box.error is None else repr(box.error)}), flush=True)
"""


@contextlib.contextmanager
def netft_box(rate_hz: float = NETFT_RATE_HZ, **kw: Any) -> Iterator[dict[str, Any]]:
    """A simulated Net F/T box on 127.0.0.1 in a child process: yields {"port", "http_port"}; its "stats" and
    "error" are added when it has stopped."""
    args = {"rate_hz": float(rate_hz), "noise_force_n": 0.015, "noise_torque_nm": 0.0006, **kw}  # Mini40 noise
    with _json_child(["-c", _BOX_SCRIPT, json.dumps(args)], "the simulated Net F/T box") as info:
        yield info


@contextlib.contextmanager
def _json_child(argv: list[str], what: str) -> Iterator[dict[str, Any]]:
    """`python ARGV` in its own session, answering on stdout with one JSON line when it is ready (yielded as a
    dict) and one when its stdin closes (added to that dict)."""
    proc = subprocess.Popen([sys.executable, *argv], stdin=subprocess.PIPE, stdout=subprocess.PIPE, cwd=ROOT,
                            env=_child_env(), text=True, start_new_session=True)  # fmt: skip
    assert proc.stdout is not None and proc.stdin is not None
    info: dict[str, Any] = {}
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        line = proc.stdout.readline() if ready else ""
        if not line:
            raise RuntimeError(f"{what} did not start (exit {proc.poll()})")
        info.update(json.loads(line))
        yield info
    finally:
        with contextlib.suppress(OSError):
            proc.stdin.close()
        try:
            tail = proc.stdout.read()
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            tail = ""
        with contextlib.suppress(ValueError):
            if tail.strip():
                info.update(json.loads(tail.strip().splitlines()[-1]))


# The loop on the wall clock -----------------------------------------------------------------------


@contextlib.contextmanager
def busy_core() -> Iterator[None]:
    """Another process keeping one core busy (a spinning `python -c`), as on a shared machine: the loop
    has to win its core back for every tick."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
    try:
        yield
    finally:
        proc.kill()
        proc.wait()


def bench_loop(
    rate_hz: int,
    duration_s: float,
    work: Path,
    *,
    writer: str = "process",
    rt_priority: bool = True,
    loaded: bool = False,
    name: str | None = None,
    box: dict[str, Any] | None = None,
    tap: Callable[[Any, dict[str, object]], None] | None = None,
) -> dict[str, float]:
    """One trial of the paper grid (correction of `duration_s`) on the wall clock, as `valve run` runs it on
    the hardware: simulated arm, the reader on a 7 kHz simulated box in another process, every sample and
    state logged (`writer`: "process" for ProcessTrialLog, "inline" for TrialLog), and with `rt_priority`
    the loop thread and the reader's receiver under SCHED_FIFO (drivers/rt.py), when permitted. `loaded`:
    another process keeps a core busy meanwhile. The arm starts at the pre-grasp pose. `box`: a running
    `netft_box()`'s ports, to share one box between loops (each loop's reader starts its own stream).
    `tap(log, meta)`: called once the log is open, as `valve run --live` tees it (bench_loop_live).
    Keys are loop_{name}_*; name defaults to "100hz" / "1khz"."""
    from drivers.clock import MonotonicClock
    from drivers.netft import NetFTReader
    from drivers.rt import PRIORITY_SENSOR
    from runner.lab.devices import build_sim
    from runner.lab.session import trial_meta
    from runner.log.writer import open_trial_log
    from runner.trial.loop import wall_clock_loop
    from runner.trial.phases import TrialSetup, run_trial, sensor_mount

    # Measured, not enforced: a streak of overruns (a busy machine) must not end the trial early.
    protocol, trial, q_pre, _, t_valve = _grasp_case(
        rate_hz, duration_s, ("controller.stop.torque_radius_nm=0", "safety.max_overrun_streak=1000000")
    )
    name = name or ("1khz" if rate_hz == 1000 else f"{rate_hz}hz")
    clock = MonotonicClock()
    devices = build_sim(protocol, trial, clock, q0_rad=q_pre)
    path = work / f"loop-{name}-{writer}.mcap"
    load = busy_core() if loaded else contextlib.nullcontext()
    steal0 = steal_s()
    with netft_box() if box is None else contextlib.nullcontext(box) as box, load:
        reader = NetFTReader(LOOPBACK, port=box["port"], http_port=box["http_port"], rdt_rate_hz=NETFT_RATE_HZ,
                             stale_after_s=max(protocol.safety.sensor_stale_s, 1.5 / rate_hz),
                             rt_priority=PRIORITY_SENSOR if rt_priority else None)  # fmt: skip
        with reader:
            meta = trial_meta(protocol, trial, "sim")
            log = open_trial_log(path, writer=writer, trial_meta=meta, protocol_json=protocol.to_json(),
                                 protocol_sha256=protocol.sha256())  # fmt: skip
            if tap is not None:
                tap(log, meta)
            setup = TrialSetup(protocol, trial, devices.arm, reader, clock, log, t_valve, sensor_mount(protocol))
            with wall_clock_loop(rt_priority) as granted:
                result = run_trial(setup)
            stats = reader.stats
            reader_rt = bool(reader.rt_granted)
    # A safety trip (a starved receiver's stale sensor, on a loaded machine under the default scheduler) is a
    # result, not a failure of the benchmark: the figures cover the ticks that ran, and the trip is reported.
    timing = result.timing
    nan = math.nan
    return {
        f"loop_{name}_status": result.status,
        f"loop_{name}_reason": result.reason,
        f"loop_{name}_realtime_granted": bool(granted) and reader_rt,
        f"loop_{name}_period_error_median_frac": timing.get("period_error_median_frac", nan),
        f"loop_{name}_period_error_p99_frac": timing.get("period_error_p99_frac", nan),
        f"loop_{name}_period_error_max_frac": timing.get("period_error_max_frac", nan),
        f"loop_{name}_overruns": result.overruns,
        f"loop_{name}_ticks": result.ticks,
        f"loop_{name}_skipped_deadlines": timing.get("skipped_deadlines", 0),
        f"loop_{name}_compute_median_s": timing.get("compute_median_s", nan),
        f"loop_{name}_compute_p99_s": timing.get("compute_p99_s", nan),
        f"loop_{name}_netft_received": stats.received,
        f"loop_{name}_netft_lost": stats.lost,
        f"loop_{name}_wall_s": result.wall_s,
        f"loop_{name}_steal_s": steal_s() - steal0,  # the host's, not ours: see steal_s()
    }


# The loop with the live view ----------------------------------------------------------------------


@contextlib.contextmanager
def live_subscriber(url: str) -> Iterator[dict[str, Any]]:
    """A Foxglove WebSocket client in another process (as a viewer would be), subscribed to every channel
    of the server at `url`: yields {"subscribed": [topic, ...]}, and {"messages": {topic: n}} is added once
    it has stopped (runner.live.client)."""
    with _json_child(["-m", "runner.live.client", url], "the live client") as info:
        yield info


def bench_loop_live(duration_s: float, work: Path, *, box: dict[str, Any] | None = None) -> dict[str, Any]:
    """bench_loop(100, ...) as `valve run --live` runs it: the log teed into the live feed, the Foxglove server
    on 127.0.0.1, and one client in another process subscribed to every channel (reading all it gets).
    Keys loop_100hz_live_*, and what the client received and the feed dropped."""
    from runner.live.feed import PRIORITY_PUBLISHER, LiveFeed
    from runner.live.server import FoxgloveProcessSink

    sink = FoxgloveProcessSink(port=0)  # as valve run --live runs it
    feed = LiveFeed([sink], rt_priority=PRIORITY_PUBLISHER)  # as valve run runs it (the loop is real-time)
    with live_subscriber(sink.url) as client:
        out = bench_loop(100, duration_s, work, name="100hz_live", box=box, tap=feed.attach)
        time.sleep(0.2)  # what is still queued reaches the client before it stops
    feed.close()
    out["loop_100hz_live_client_messages"] = sum(client.get("messages", {}).values())
    out["loop_100hz_live_channels_subscribed"] = len(client.get("subscribed", []))
    out["loop_100hz_live_feed_sent"] = sum(feed.stats.sent.values())
    out["loop_100hz_live_feed_dropped"] = feed.stats.dropped
    out["loop_100hz_live_publisher_rt_granted"] = bool(feed.rt_granted)
    return out


def _live_delta(out: dict[str, Any]) -> None:
    """loop_100hz_live_period_error_p99_delta_frac: the live loop's p99 minus the plain one's, same run."""
    live, plain = out.get("loop_100hz_live_period_error_p99_frac"), out.get("loop_100hz_period_error_p99_frac")
    if isinstance(live, float) and isinstance(plain, float):
        out["loop_100hz_live_period_error_p99_delta_frac"] = live - plain


# The Net F/T reader, and the NetFT package beside it ----------------------------------------------


def bench_netft_lost(quick: bool, duration_s: float) -> tuple[dict[str, float], dict[str, str]]:
    """runner.bench.netft (the Net F/T benchmark, when it is there): 7 kHz with a 1 kHz loop using the reader."""
    try:
        from runner.bench.netft import bench_netft
    except ImportError as exc:
        return {"netft_7khz_lost": math.nan}, {"bench_netft": f"runner.bench.netft is not there ({exc})"}
    r = bench_netft(duration_s, NETFT_RATE_HZ, "realtime", 1000, quick=quick)
    return {
        "netft_7khz_lost": r["lost"],
        "netft_7khz_missing": r["missing"],
        "netft_7khz_received": r["received"],
        "netft_7khz_duration_s": r["duration_s"],
        "netft_7khz_worst_delay_s": r["worst_delay_s"],
        "netft_7khz_loop_overruns": r["loop_overruns"],
    }, {}


def _cpu_thread_s() -> float:
    return time.process_time()


def bench_netft_peer(duration_s: float) -> tuple[dict[str, float], dict[str, str]]:
    """Our reader and the NetFT package each alone on the same 7 kHz stream: records taken and this
    process's CPU time per record (the receiver thread's cost, which a control loop shares a GIL with)."""
    from drivers.netft import NetFTReader

    out: dict[str, float] = {}
    with netft_box() as box:
        reader = NetFTReader(LOOPBACK, port=box["port"], http_port=box["http_port"], rdt_rate_hz=NETFT_RATE_HZ)
        with reader:
            reader.drain()
            c0, s0 = _cpu_thread_s(), reader.stats.received
            time.sleep(duration_s)
            c1, s1 = _cpu_thread_s(), reader.stats.received
            lost = reader.stats.lost
    ours = s1 - s0
    out["netft_reader_records_per_s"] = ours / duration_s
    out["netft_reader_cpu_us_per_record"] = (c1 - c0) / max(1, ours) * 1e6
    out["netft_reader_lost"] = lost
    skipped: dict[str, str] = {}
    try:
        import NetFT
    except ImportError:
        skipped["NetFT"] = "not installed (pip install netft)"
        return out, skipped

    class Counted(NetFT.Sensor):  # the package's own receive(), counted
        count = 0

        def receive(self):
            try:
                data = super().receive()
            except OSError:  # the socket closed under the package's thread at the end of the run
                self.stream = False
                return None
            self.count += 1
            return data

    with netft_box() as box:
        sensor = Counted(LOOPBACK)
        sensor.sock.connect((LOOPBACK, box["port"]))  # the package hard-codes port 49152: point it at the box
        sensor.sock.settimeout(1.0)
        sensor.startStreaming()
        time.sleep(0.2)
        c0, s0 = _cpu_thread_s(), sensor.count
        time.sleep(duration_s)
        c1, s1 = _cpu_thread_s(), sensor.count
        sensor.stream = False
        sensor.send(0)
        time.sleep(0.1)
        sensor.sock.close()
    theirs = s1 - s0
    out["netft_package_records_per_s"] = theirs / duration_s
    out["netft_package_cpu_us_per_record"] = (c1 - c0) / max(1, theirs) * 1e6
    ours_cpu, theirs_cpu = out["netft_reader_cpu_us_per_record"], out["netft_package_cpu_us_per_record"]
    out["netft_reader_vs_package_cpu_ratio"] = ours_cpu / theirs_cpu
    return out, skipped


# Everything ---------------------------------------------------------------------------------------


def run_bench(*, quick: bool = False, progress: Progress | None = None, work_dir: Path | None = None) -> dict[str, Any]:
    """All figures (see the module doc). `quick` keeps the run under a minute on this machine."""
    say = progress or (lambda text: None)
    out: dict[str, Any] = {"quick": quick, "machine": machine(), "skipped": {}}
    steal0 = steal_s()
    t_start = time.perf_counter()
    out["machine"]["reference_ms_start"] = reference_ms()
    with contextlib.ExitStack() as stack:
        if work_dir is None:
            work_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="valve-bench-")))
        work = work_dir
        say("control step")
        from runner.trial.loop import wall_clock_loop

        with wall_clock_loop(rt_priority=True):  # as the trial's loop runs it: heap frozen, SCHED_FIFO if permitted
            out.update(bench_control_step(5_000 if quick else 50_000))
        say("kinematics (and Pinocchio)")
        figures, skipped = bench_kinematics(5_000 if quick else 50_000)
        out.update(figures)
        out["skipped"].update(skipped)
        say("dry run of the 18-trial grid (valve run --sim)")
        figures, session = bench_dryrun(1 if quick else 3, work, say)
        out.update(figures)
        say(f"sweep of {SWEEP_CONDITIONS[0] * SWEEP_CONDITIONS[1]} hardware-trial conditions (valve sweep)")
        out.update(bench_sweep(1 if quick else 3, work, out["dryrun_speed_factor"], say))
        cpu_bound = out["sweep_cpu_bound_speed_factor"], out["dryrun_cpu_bound_speed_factor"]
        out["sweep_cpu_bound_vs_dryrun_ratio"] = cpu_bound[0] / cpu_bound[1]
        logs = sorted(session.glob("*.mcap"))
        say("replay of the dry run's logs (valve replay)")
        out.update(bench_replay(logs[:6] if quick else logs, 1 if quick else 3, say))
        out["replay_vs_dryrun_ratio"] = out["replay_speed_factor"] / out["dryrun_speed_factor"]
        say("MCAP writing")
        messages = _log_messages(logs[len(logs) // 2])
        out.update(bench_mcap_write(messages, 3 if quick else 7, work))
        say("log encoding: JSON and protobuf")
        figures, skipped = bench_encoding(messages, 3 if quick else 7)
        out.update(figures)
        out["skipped"].update(skipped)
        say("analysis of the dry run's logs")
        out.update(bench_analysis(logs[:6] if quick else logs, 2 if quick else 5))  # quick: a third of the logs
        loop_s, side_s = (1.5, 1.0) if quick else (20.0, 20.0)  # seconds of correction (plus ~3.5 s of moves)
        with netft_box() as box:  # one box process for every loop (stopped before the Net F/T benches)
            for rate in (100, 1000):
                say(f"{rate} Hz loop on the wall clock with the 7 kHz box, as valve run runs it")
                out.update(bench_loop(rate, loop_s, work, box=box))
                if rate == 100:
                    _bench_live(out, loop_s, work, box, say)
            say("1 kHz loop with another process keeping a core busy")
            out.update(bench_loop(1000, side_s, work, loaded=True, name="1khz_loaded", box=box))
            say("1 kHz loop under the default scheduler (--no-rt-priority), idle and loaded")
            out.update(bench_loop(1000, side_s, work, rt_priority=False, name="1khz_default_sched", box=box))
            out.update(bench_loop(1000, side_s, work, rt_priority=False, loaded=True, name="1khz_default_sched_loaded",
                                  box=box))  # fmt: skip
            if not quick:
                say("1 kHz loop with the log written in the loop's thread (for comparison)")
                out.update(bench_loop(1000, loop_s, work, writer="inline", name="1khz_inline_writer", box=box))
        say("Net F/T at 7 kHz (runner.bench.netft)")
        figures, skipped = bench_netft_lost(quick, 3.0 if quick else 30.0)
        out.update(figures)
        out["skipped"].update(skipped)
        say("Net F/T reader and the NetFT package")
        figures, skipped = bench_netft_peer(1.0 if quick else 10.0)
        out.update(figures)
        out["skipped"].update(skipped)
    out["targets"] = {key: {"target": f"{op} {value:g}", "value": out.get(key), "met": _met(out.get(key), op, value)}
                      for key, (op, value) in TARGETS.items()}  # fmt: skip
    out["machine"]["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else []
    out["machine"]["steal_s"] = steal_s() - steal0  # CPU time the hypervisor took during the whole run
    out["machine"]["reference_ms_end"] = reference_ms()  # the host may have changed meanwhile
    out["bench_wall_s"] = time.perf_counter() - t_start
    return out


def _bench_live(out: dict[str, Any], loop_s: float, work: Path, box: dict[str, Any], say: Progress) -> None:
    """The 100 Hz loop again with --live, right after the plain one (skipped without the live extra)."""
    try:
        import foxglove  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as exc:
        out["skipped"]["live"] = f"the live extra is not installed (pip install -e '.[live]'): {exc}"
        return
    say("100 Hz loop with --live and a client subscribed to every channel")
    out.update(bench_loop_live(loop_s, work, box=box))
    _live_delta(out)


def _met(value: Any, op: str, target: float) -> bool | None:
    if not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return value <= target if op == "<=" else value >= target


def loop_trips(result: dict[str, Any]) -> dict[str, str]:
    """{loop name: why its trial did not finish} for the wall-clock loops that tripped (e.g. a stale sensor)."""
    return {name: f"{result[f'loop_{name}_status']}: {result.get(f'loop_{name}_reason', '')}"
            for name in LOOP_NAMES
            if result.get(f"loop_{name}_status", "finished") != "finished"}  # fmt: skip


def missing_or_not_finite(result: dict[str, Any]) -> list[str]:
    """The required keys that are absent or not finite numbers (empty for a complete run). A loop that
    tripped before its first tick has no timing: its keys are excused, and `loop_trips` names it."""
    tripped = loop_trips(result)
    bad = []
    for key in REQUIRED_KEYS:
        value = result.get(key)
        if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            continue
        loop = max((n for n in LOOP_NAMES if key.startswith(f"loop_{n}_")), key=len, default=None)
        if loop is None or loop not in tripped or key not in result:
            bad.append(key)
    return bad
