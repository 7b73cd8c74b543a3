"""The dry run end to end: simulated drivers → trial → loop → MCAP logs, and the CLI on top."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from drivers import kinematics as kin
from drivers.clock import MonotonicClock, SimClock
from protocols import record
from protocols.schema import load_protocol
from runner.cli import app
from runner.lab.devices import build_sim
from runner.lab.session import run_sim_trial, trial_meta
from runner.log.writer import TrialLog
from runner.trial.phases import (
    ABORTED,
    FAILED,
    FINISHED,
    TrialSetup,
    plan_joint_targets,
    run_trial,
    sensor_mount,
    valve_transform,
)

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "protocols" / "paper-table1.toml"
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"


def _read(path: Path, topic: str) -> list[dict]:
    with open(path, "rb") as f:
        return [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def _setup(protocol, trial, clock, log, devices, **kw) -> TrialSetup:
    t_v = valve_transform(trial.valve.position_m, trial.valve.rpy_deg)
    return TrialSetup(protocol, trial, devices.arm, devices.sensor, clock, log, t_v, sensor_mount(protocol), **kw)


def _log(tmp_path: Path, protocol, trial, name: str = "t.mcap") -> TrialLog:
    return TrialLog(tmp_path / name, trial_meta=trial_meta(protocol, trial, "sim"),
                    protocol_json=protocol.to_json(), protocol_sha256=protocol.sha256())  # fmt: skip


def test_table1_case_converges_like_the_paper(tmp_path: Path) -> None:
    """Case 1 of Table I: ‖n‖ < 0.003, torque radius < 1.3e-3 N·m, convergence in 20–30 s."""
    protocol = load_protocol(TABLE1)
    trial = protocol.trials()[0]
    result = run_sim_trial(protocol, trial, str(tmp_path))
    assert result.status == FINISHED, result.reason
    assert result.final_n < 0.003
    assert result.final_tau_radius_nm < 1.3e-3
    assert 20.0 <= result.convergence_time_s <= 30.0
    states = _read(Path(result.path), record.CONTROLLER_STATE)
    v = np.array([s["V"] for s in states])
    assert v[0] > 100 * v[-1]  # the law did the work, not the initial pose


def test_hardware_case_ends_within_half_a_degree(tmp_path: Path) -> None:
    protocol = load_protocol(HARDWARE)
    trial = protocol.trials()[5]  # valve A, θy0 = +15°, the largest misalignment
    assert trial.case.tilt_y0_deg == 15.0
    result = run_sim_trial(protocol, trial, str(tmp_path))
    assert result.status == FINISHED, result.reason
    assert abs(result.final_tilt_x_deg) < 0.5 and abs(result.final_tilt_y_deg) < 0.5
    states = _read(Path(result.path), record.CONTROLLER_STATE)
    assert states[0]["tilt_y_deg"] == pytest.approx(15.0, abs=0.2)  # started where the protocol said


def test_calibration_error_leaves_a_residual_tilt_in_fk(tmp_path: Path) -> None:
    """With joint offsets, the torques vanish at the true alignment, where FK still reads a tilt."""
    protocol = load_protocol(HARDWARE, ["sim.calibration_offsets_deg=[0,0.5,0,-0.8,0,0.6,0]"])
    result = run_sim_trial(protocol, protocol.trials()[5], str(tmp_path))
    assert result.status == FINISHED, result.reason
    assert 1.0 < abs(result.final_tilt_y_deg) < 3.0
    assert result.final_tau_radius_nm < 2e-3  # the true misalignment is gone: no torque left


def _short(extra: list[str] = ()) -> object:
    return load_protocol(TABLE1, ["controller.duration_s=2", "controller.stop.hold_s=0", *extra])


def test_a_seed_makes_the_dry_run_deterministic(tmp_path: Path) -> None:
    protocol = _short()
    trial = protocol.trials()[3]
    a = run_sim_trial(protocol, trial, str(tmp_path / "a"))
    b = run_sim_trial(protocol, trial, str(tmp_path / "b"))
    wa, wb = _read(Path(a.path), record.FT_WRENCH), _read(Path(b.path), record.FT_WRENCH)
    assert wa == wb and len(wa) > 100
    assert _read(Path(a.path), record.CONTROLLER_STATE) == _read(Path(b.path), record.CONTROLLER_STATE)
    other = load_protocol(TABLE1, ["controller.duration_s=2", "controller.stop.hold_s=0", "seed=7"])
    c = run_sim_trial(other, other.trials()[3], str(tmp_path / "c"))
    assert _read(Path(c.path), record.FT_WRENCH) != wa  # another seed, other noise


def test_log_holds_the_record_contract(tmp_path: Path) -> None:
    protocol = _short()
    trial = protocol.trials()[0]
    result = run_sim_trial(protocol, trial, str(tmp_path))
    path = Path(result.path)
    assert path.suffix == ".mcap" and not Path(str(path) + ".part").exists()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(record.TOPICS) <= set(topics)
        for topic, spec in record.TOPICS.items():
            schema = summary.schemas[topics[topic].schema_id]
            assert schema.encoding == "jsonschema" and topics[topic].message_encoding == "json"
            assert json.loads(schema.data)["required"] == list(spec.fields)
        counts = {topics[t].id: 0 for t in topics}
        for _, channel, message in reader.iter_messages():
            assert isinstance(message.log_time, int)
            msg = orjson.loads(message.data)
            assert set(record.TOPICS[channel.topic].fields) <= set(msg), channel.topic
            counts[channel.id] += 1
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    ticks = counts[topics[record.LOOP_TIMING].id]
    assert counts[topics[record.JOINT_STATE].id] == ticks == counts[topics[record.JOINT_COMMAND].id]
    assert counts[topics[record.FT_WRENCH].id] == ticks  # sensor_rate_hz = 0: one sample per tick
    assert 0 < counts[topics[record.CONTROLLER_STATE].id] < ticks  # only while correcting
    assert set(record.TRIAL_KEYS) <= set(meta[record.META_TRIAL])
    assert meta[record.META_TRIAL]["trial_id"] == trial.trial_id
    assert json.loads(meta[record.META_PROTOCOL]["json"]) == protocol.to_dict()
    assert meta[record.META_OUTCOME]["status"] == FINISHED
    phases = [e["text"] for e in _read(path, record.EVENTS) if e["kind"] == record.EVENT_PHASE]
    assert phases == ["approach", "descend", "grasp", "correct", "release", "retract"]


def test_sensor_rate_logs_every_sample(tmp_path: Path) -> None:
    protocol = _short(["sim.sensor_rate_hz=1000"])
    result = run_sim_trial(protocol, protocol.trials()[0], str(tmp_path))
    wrench = _read(Path(result.path), record.FT_WRENCH)
    ticks = len(_read(Path(result.path), record.LOOP_TIMING))
    assert len(wrench) == pytest.approx(10 * ticks, rel=0.01)  # 1 kHz sensor, 100 Hz loop
    seq = [w["rdt_sequence"] for w in wrench]
    assert seq == list(range(1, len(seq) + 1))


def test_same_trial_code_runs_on_the_wall_clock(tmp_path: Path) -> None:
    """A short trial on MonotonicClock, the arm starting at its pre-grasp pose to keep it brief."""
    protocol = load_protocol(
        TABLE1, ["controller.duration_s=0.3", "controller.stop.hold_s=0", "arm.approach_offset_m=0.01"]
    )
    trial = protocol.trials()[0]
    clock = MonotonicClock()
    q_pre, _ = plan_joint_targets(protocol, trial, kin.HOME_Q_RAD)
    devices = build_sim(protocol, trial, clock, q0_rad=q_pre)
    with _log(tmp_path, protocol, trial) as log:
        result = run_trial(_setup(protocol, trial, clock, log, devices))
    assert result.status == FINISHED, result.reason
    timing = _read(Path(result.path), record.LOOP_TIMING)
    periods = np.array([t["period_s"] for t in timing[1:]])
    assert np.all(periods > 0)  # real time passed between ticks, unlike the simulated clock
    t = np.array([x["t_s"] for x in timing])
    assert np.all(np.diff(t) > 0)


def test_safety_trip_stops_the_arm_and_aborts(tmp_path: Path) -> None:
    protocol = load_protocol(HARDWARE, ["safety.max_torque_nm=0.05", "controller.duration_s=5"])
    trial = protocol.trials()[5]
    clock = SimClock()
    devices = build_sim(protocol, trial, clock)
    with _log(tmp_path, protocol, trial) as log:
        result = run_trial(_setup(protocol, trial, clock, log, devices))
    assert result.status == ABORTED
    assert "max_torque_nm" in result.reason
    assert devices.arm.stopped
    with open(result.path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta[record.META_OUTCOME]["status"] == ABORTED
    assert "max_torque_nm" in meta[record.META_OUTCOME]["reason"]


def test_operator_interrupt_aborts_safely(tmp_path: Path) -> None:
    protocol = _short()
    trial = protocol.trials()[0]
    clock = SimClock()
    devices = build_sim(protocol, trial, clock)
    calls = iter(range(10**6))
    with _log(tmp_path, protocol, trial) as log:
        result = run_trial(_setup(protocol, trial, clock, log, devices, stop_requested=lambda: next(calls) > 50))
    assert result.status == ABORTED and "interrupted" in result.reason
    assert devices.arm.stopped


class _Exploding:
    def __init__(self, inner, after: int) -> None:
        self.inner, self.left = inner, after

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def drain(self):
        self.left -= 1
        if self.left < 0:
            raise RuntimeError("sensor cable pulled")
        return self.inner.drain()


def test_an_exception_stops_the_arm_and_keeps_the_log(tmp_path: Path) -> None:
    protocol = _short()
    trial = protocol.trials()[0]
    clock = SimClock()
    devices = build_sim(protocol, trial, clock)
    devices.sensor = _Exploding(devices.sensor, after=31)  # one drain before the loop, then one per tick
    log = _log(tmp_path, protocol, trial)
    with pytest.raises(RuntimeError, match="cable"):
        run_trial(_setup(protocol, trial, clock, log, devices))
    assert devices.arm.stopped
    path = tmp_path / "t.mcap"
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta[record.META_OUTCOME]["status"] == FAILED
    assert len(_read(path, record.LOOP_TIMING)) == 30


def test_cli_run_writes_one_log_per_trial_and_a_journal(tmp_path: Path) -> None:
    out = tmp_path / "session"
    res = CliRunner().invoke(
        app, ["run", str(TABLE1), "--sim", "--out", str(out), "--limit", "2", "--jobs", "2", "--yes",
              "--set", "controller.duration_s=2", "--set", "controller.stop.hold_s=0"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.glob("*.mcap")) == ["sim_case01_r0.mcap", "sim_case02_r0.mcap"]
    journal = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines()]
    assert [j["state"] for j in journal if j["trial_id"] == "sim_case02_r0"] == ["planned", "started", "finished"]
    session = json.loads((out / "session.json").read_text())
    expected = load_protocol(TABLE1, ["controller.duration_s=2", "controller.stop.hold_s=0"])
    assert session["protocol_sha256"] == expected.sha256()
    assert "sim_case01_r0" in res.output


def test_cli_run_reports_a_bad_protocol_value(tmp_path: Path) -> None:
    args = ["run", str(TABLE1), "--sim", "--out", str(tmp_path / "x"), "--set", "controller.rate_hz=0"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2
    assert "controller.rate_hz" in res.output
    assert not (tmp_path / "x").exists()  # nothing half written


def test_cli_refuses_to_reuse_a_session_directory(tmp_path: Path) -> None:
    args = ["run", str(TABLE1), "--sim", "--out", str(tmp_path), "--limit", "1", "--set", "controller.duration_s=1",
            "--set", "controller.stop.hold_s=0"]  # fmt: skip
    (tmp_path / "something").write_text("x")
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2 and "not empty" in res.output


def test_planned_poses_respect_joint_limits() -> None:
    protocol = load_protocol(HARDWARE)
    for trial in protocol.trials():
        q_pre, q_grasp = plan_joint_targets(protocol, trial, kin.HOME_Q_RAD)
        for q in (q_pre, q_grasp):
            kin.check_joint_limits(q)
            t_gv = kin.gripper_in_valve(kin.forward_kinematics(q, protocol.arm.tool_offset_m),
                                        valve_transform(trial.valve.position_m, trial.valve.rpy_deg))  # fmt: skip
            assert math.degrees(kin.tilt_from_n(*kin.misalignment_from_rotation(t_gv[:3, :3]))[1]) == pytest.approx(
                trial.case.tilt_y0_deg, abs=1e-3
            )


def test_the_unattended_dry_run_does_not_wait_for_a_valve_change(tmp_path: Path) -> None:
    """Three trials at valve A on two workers: A3 starts when A1 ends, so B1 starts (when A2 ends) while A3
    still runs. On a rig a person moves the valve between them, so there the session waits; here the
    workers are simulated rigs and nobody moves anything. The valve prompt is still asked and logged."""
    out = tmp_path / "session"
    sets = ["grid.tilt_y0_deg=[-5.0,5.0,10.0]", "controller.duration_s=2"]
    res = CliRunner().invoke(app, ["run", str(HARDWARE), "--sim", "--out", str(out), "--limit", "4", "--jobs", "2",
                                   "--yes", *[a for s in sets for a in ("--set", s)]])  # fmt: skip
    assert res.exit_code == 0, res.output
    journal = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines()]
    events = [(j["state"], j["trial_id"]) for j in journal]
    a3, b1 = "A_tx+0_ty+10_r0", "B_tx+0_ty-5_r0"
    assert events.index(("started", b1)) < events.index(("finished", a3))
    prompts = [j for j in journal if j["state"] == "prompt" and j.get("trial") == b1]
    assert prompts and "position B" in prompts[0]["reason"]  # the valve prompt was asked (and answered by --yes)
