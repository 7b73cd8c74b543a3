"""Replay: today's trial code on a log's recorded inputs must give the logged commands, on every kind of log.

The logs are made here by the real trial on the real drivers (simulated clock, wall clock, the simulated Net F/T
box through the real reader, the kortex_api double), then replayed; a changed line of the law must be caught.
Nothing timed is asserted; everything runs on 127.0.0.1 or on no network at all.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from typer.testing import CliRunner

from drivers import kinematics as kin
from drivers.base import Arm, WrenchSensor
from drivers.clock import MonotonicClock, SimClock
from drivers.replay import ReplayEnd, replay_devices
from protocols import record
from protocols.schema import ProtocolError, load_protocol, protocol_from_dict
from runner.cli import app
from runner.lab.devices import NetFTSimRig, RigSpec, build_sim
from runner.lab.operator import AutoOperator
from runner.lab.session import SessionRunner, create_session
from runner.log.tape import read_trial_log
from runner.replay.compare import replay_log
from runner.trial import control
from runner.trial.phases import ABORTED, FAILED, FINISHED, plan_joint_targets, run_trial
from runner.trial.safety import SafetyMonitor
from tests.test_dryrun import _log, _setup
from tests.test_session import WALL, _hardware_args, box, gen3  # noqa: F401 (fixtures)

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"
SAMPLE = ROOT / "data" / "sample"
OLD_LOG = ROOT / "data" / "fixtures" / "log-1.0" / "A_tx+0_ty-15_r0.mcap"  # the sample of an earlier revision
SHORT = ["controller.duration_s=1", "controller.stop.hold_s=0", "arm.approach_offset_m=0.01"]


def valve(*args, input: str | None = None):
    return CliRunner().invoke(app, [str(a) for a in args], input=input)


def _trial(tmp_path: Path, extra=(), *, clock=None, at_pregrasp=False, wrap=None, name="t.mcap", index=0, **kw):
    """One trial of the hardware grid on the simulated drivers, logged; returns (log path, result)."""
    protocol = load_protocol(HARDWARE, [*SHORT, *extra])
    trial = protocol.trials()[index]
    clock = clock or SimClock()
    q0 = plan_joint_targets(protocol, trial, kin.HOME_Q_RAD)[0] if at_pregrasp else None
    devices = build_sim(protocol, trial, clock, q0_rad=q0)
    if wrap is not None:
        devices.arm, devices.sensor = wrap(devices.arm, devices.sensor)
    with _log(tmp_path, protocol, trial, name) as log:
        result = run_trial(_setup(protocol, trial, clock, log, devices, **kw))
    return Path(result.path), result


def _exact(report) -> None:
    """Every compared field of every tick equal, bit for bit, and the trial ended as logged."""
    assert report.first_difference is None, report.first_difference.describe()
    assert report.ticks_compared == report.ticks_logged > 0
    assert report.commands_compared > 0
    assert report.max_diff and all(v == 0.0 for v in report.max_diff.values()), report.max_diff


def _messages(path: Path, topic: str) -> list[dict]:
    with open(path, "rb") as f:
        return [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def _rewrite(src: Path, dst: Path, *, drop=(), meta=lambda name, data: data) -> Path:
    """A copy of a log in file order, without the `drop` topics, with metadata passed through `meta`."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        w = Writer(out)
        w.start()
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic in drop:
                continue
            if channel.id not in channels:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, meta(m.name, dict(m.metadata)))
        w.finish()
    return dst


# logs of every kind replay bit for bit ---------------------------------------------------------------


def test_the_shipped_sample_logs_replay_exactly() -> None:
    res = valve("replay", SAMPLE)
    assert res.exit_code == 0, res.output
    assert "2 log(s): 2 same, 0 differ" in res.output
    for path in sorted(SAMPLE.glob("*.mcap")):
        _exact(replay_log(path))


def test_a_log_of_record_format_1_0_replays_and_analyses(tmp_path: Path) -> None:
    """A log an earlier revision wrote (format 1.0: no /trial/setup): its inputs are derived, and match."""
    assert read_trial_log(OLD_LOG).version == "1.0"
    report = replay_log(OLD_LOG)
    _exact(report)
    assert any(n.startswith("1.0 log:") for n in report.notes)
    res = valve("analyze", OLD_LOG, "--out", tmp_path / "report", "--no-figures")
    assert res.exit_code == 0, res.output


def test_dry_run_logs_replay_bit_for_bit_with_either_admittance(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--out", out, "--yes", "--limit", "1",
                *(a for s in SHORT for a in ("--set", s)))  # fmt: skip
    assert res.exit_code == 0, res.output
    res = valve("replay", out)
    assert res.exit_code == 0 and "1 same" in res.output, res.output
    _exact(replay_log(next(out.glob("*.mcap"))))
    # the rate-limited policy carries state from tick to tick (its references): derived, not logged
    path, result = _trial(tmp_path, ["controller.admittance=rate-limited", "controller.beta_max=0.5"], name="rl.mcap")
    assert result.status == FINISHED
    _exact(replay_log(path))


def test_a_wall_clock_log_replays_bit_for_bit(tmp_path: Path) -> None:
    """--realtime: the loop's real start times, lateness and compute times enter the trial; the log has them."""
    path, result = _trial(tmp_path, WALL, clock=MonotonicClock(), at_pregrasp=True)
    assert result.status == FINISHED, result.reason
    timing = _messages(path, record.LOOP_TIMING)
    assert any(t["lateness_s"] > 0 for t in timing)  # a real clock: the ticks did not start on their deadlines
    assert _messages(path, record.TRIAL_SETUP)[0]["clock"] == record.CLOCK_WALL
    _exact(replay_log(path))


def test_a_netft_sim_log_replays_bit_for_bit(tmp_path: Path) -> None:
    """The simulated box streams 1 kHz over UDP to the real reader under a 100 Hz loop: many samples per tick,
    arriving while the loop works; the torque a tick used is the newest it logged."""
    protocol = load_protocol(HARDWARE, [*SHORT, *WALL])
    trial = protocol.trials()[0]
    q_pre, _ = plan_joint_targets(protocol, trial, kin.HOME_Q_RAD)
    session = create_session(tmp_path / "s", protocol, [trial], RigSpec(sensor="netft-sim"))
    try:
        with NetFTSimRig(protocol, start_q_rad=q_pre) as rig:
            (r,) = SessionRunner(session, protocol, rig, AutoOperator(session.journal)).run([trial]).results
    finally:
        session.close()
    assert r.status == FINISHED, r.reason
    path = Path(r.path)
    assert len(_messages(path, record.FT_WRENCH)) > 3 * len(_messages(path, record.LOOP_TIMING))
    _exact(replay_log(path))


def test_a_hardware_log_through_the_kortex_double_replays_bit_for_bit(tmp_path: Path, gen3, box) -> None:  # noqa: F811
    out = tmp_path / "s"
    args = ["run", HARDWARE, *_hardware_args(box, out), "--yes", "--limit", "1",
            "--set", "controller.duration_s=1", "--set", "controller.stop.hold_s=0",
            "--set", "arm.approach_offset_m=0.01", "--set", "controller.rate_hz=20",
            *(a for w in WALL for a in ("--set", w))]  # fmt: skip
    res = valve(*args, input="y\ny\n")
    assert res.exit_code == 0, res.output
    (path,) = out.glob("*.mcap")
    assert metadata_of(path)[record.META_TRIAL]["driver"] == "hardware"
    res = valve("replay", path)
    assert res.exit_code == 0 and "1 same" in res.output, res.output
    _exact(replay_log(path))


def metadata_of(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


# a change of the controller is caught ----------------------------------------------------------------


def test_a_changed_line_of_the_law_is_caught(tmp_path: Path, monkeypatch) -> None:
    path, _ = _trial(tmp_path)
    first_correct = next(t.index for t in read_trial_log(path).ticks if t.phase == "correct")
    omega = control._omega_in_valve

    def law(scale: float):  # one line of eqs. 14–18 changed: β enters `scale` times larger
        return lambda n1, n2, t0, t1, t2, b: omega(n1, n2, t0, t1, t2, b * scale)

    monkeypatch.setattr(control, "_omega_in_valve", law(1 + 1e-7))
    res = valve("replay", path)
    assert res.exit_code == 1, res.output
    out = " ".join(res.output.split())
    assert f"first difference at tick {first_correct} " in out and "correct): /robot/joint_command qd_rad_s[" in out
    assert "logged " in out and "replay " in out and "1 differs" in out
    d = replay_log(path).first_difference
    assert (d.tick, d.topic, d.phase) == (first_correct, record.JOINT_COMMAND, "correct")
    assert d.field.startswith("qd_rad_s[") and d.logged != d.replayed
    # the same change a million times smaller stays within the tolerance: reported, not failed
    monkeypatch.setattr(control, "_omega_in_valve", law(1 + 1e-13))
    report = replay_log(path)
    assert not report.differs and 0.0 < report.max_command_diff_rad_s <= 1e-9


def test_a_change_only_the_logged_state_shows_is_caught(tmp_path: Path, monkeypatch) -> None:
    """ṅ enters only V̇ (eq. 25), not the command: the controller state is compared too."""
    path, _ = _trial(tmp_path)
    n_dot = control._n_dot
    monkeypatch.setattr(control, "_n_dot", lambda *a: tuple(1.5 * v for v in n_dot(*a)))
    report = replay_log(path)
    assert report.differs and report.max_command_diff_rad_s == 0.0
    assert (report.first_difference.topic, report.first_difference.field) == (record.CONTROLLER_STATE, "V_dot")


# how a trial ended is replayed too ------------------------------------------------------------------


def test_a_safety_trip_replays_and_a_removed_check_is_caught(tmp_path: Path, monkeypatch) -> None:
    path, result = _trial(tmp_path, ["safety.max_torque_nm=0.05", "controller.duration_s=5"], index=5)
    assert result.status == ABORTED and "max_torque_nm" in result.reason
    report = replay_log(path)
    _exact(report)
    assert report.replay_ending == report.logged_ending == f"aborted: {result.reason}"
    monkeypatch.setattr(SafetyMonitor, "check_sensor", lambda self, health, torque: None)  # the torque check gone
    report = replay_log(path)
    assert report.differs and report.first_difference.tick == report.ticks_logged - 1
    assert report.first_difference.topic == record.JOINT_COMMAND  # today's code commands where the log stopped


class _After:
    """A driver whose `method` answers `change(its answer)` from its (n+1)-th call on."""

    def __init__(self, inner, method: str, n: int, change) -> None:
        self.inner, self.method, self.n, self.change, self.calls = inner, method, n, change, 0

    def __getattr__(self, name: str):
        attr = getattr(self.inner, name)
        if name != self.method:
            return attr

        def call():
            self.calls += 1
            value = attr()
            return value if self.calls <= self.n else self.change(value)

        return call


def _fault_after(n: int):
    fault = lambda s: type(s)(s.q_rad, s.qd_rad_s, s.t_mono_ns, s.tau_nm, True)  # noqa: E731
    return lambda arm, sensor: (_After(arm, "read_state", n, fault), sensor)


def _unhealthy_after(n: int):
    sick = lambda h: type(h)(False, h.age_s, h.status, "cable unplugged", h.counters)  # noqa: E731
    return lambda arm, sensor: (arm, _After(sensor, "health", n, sick))


@pytest.mark.parametrize(
    ("how", "kw", "reason"),
    [
        ("interrupt", {"stop_requested": (lambda c=iter(range(10**6)): next(c) > 120)}, "interrupted by the operator"),
        ("arm fault", {"wrap": _fault_after(150)}, "arm reports a fault"),
        ("sensor", {"wrap": _unhealthy_after(150)}, "wrench sensor: cable unplugged"),
    ],
)
def test_an_end_from_outside_the_trial_is_served_where_it_came(tmp_path: Path, how, kw, reason) -> None:
    path, result = _trial(tmp_path, **kw)
    assert (result.status, result.reason) == (ABORTED, reason)
    assert metadata_of(path)[record.META_OUTCOME][record.OUTCOME_INTERRUPTED] == str(how == "interrupt")
    report = replay_log(path)
    _exact(report)
    assert report.replay_ending == f"aborted: {reason}"


def test_a_failed_trial_replays_up_to_where_it_failed(tmp_path: Path) -> None:
    from tests.test_dryrun import _Exploding

    with pytest.raises(RuntimeError, match="cable"):
        _trial(tmp_path, wrap=lambda arm, sensor: (arm, _Exploding(sensor, after=31)))
    report = replay_log(tmp_path / "t.mcap")
    assert report.logged_ending.startswith(FAILED) and "cable" in report.logged_ending
    _exact(report)
    assert report.ticks_compared == 31  # the 31st drain (the first tick's is the 2nd) raised in its tick
    assert report.replay_ending.startswith("end of the recorded inputs")


def test_a_truncated_log_replays_up_to_its_last_complete_tick(tmp_path: Path) -> None:
    path, _ = _trial(tmp_path)
    data = path.read_bytes()
    full = read_trial_log(path)
    part = tmp_path / "cut.mcap.part"  # as a killed writer leaves it: cut inside a chunk
    part.write_bytes(data[: int(len(data) * 0.6)])
    cut = read_trial_log(part)
    assert cut.truncated and 0 < len(cut.ticks) < len(full.ticks)
    res = valve("replay", part)
    assert res.exit_code == 0, res.output
    assert "truncated" in res.output and f"last complete tick, {len(cut.ticks) - 1}" in " ".join(res.output.split())
    report = replay_log(part)
    assert report.first_difference is None and report.ticks_compared == len(cut.ticks)
    assert report.replay_ending.startswith("end of the recorded inputs")
    assert valve("recover", part).exit_code == 0  # `valve recover`'s salvage replays as the .part does
    recovered = replay_log(tmp_path / "cut.recovered.mcap")
    assert recovered.first_difference is None and recovered.ticks_compared == len(cut.ticks)


def test_a_log_cut_inside_a_tick_leaves_that_tick_out(tmp_path: Path) -> None:
    path, _ = _trial(tmp_path)
    src = read_trial_log(path)
    k = len(src.ticks) // 2  # keep everything up to tick k's joint command, not its timing
    timing = [i for i, m in enumerate(src.messages) if src.channels[m.channel_id].topic == record.LOOP_TIMING]
    cut_at = timing[k]
    dst = tmp_path / "cut.mcap"
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start()
        ids = {}
        for cid, c in src.channels.items():
            schema = src.schemas[c.schema_id]
            ids[cid] = w.register_channel(c.topic, c.message_encoding, w.register_schema(schema.name, "jsonschema",
                                                                                          schema.data))  # fmt: skip
        for m in src.messages[:cut_at]:
            w.add_message(ids[m.channel_id], m.log_time_ns, bytes(m.data), m.log_time_ns)
        w.add_metadata(record.META_TRIAL, src.trial_meta)
        w.add_metadata(record.META_PROTOCOL, src.metadata[record.META_PROTOCOL])
        w.finish()  # no outcome: the trial's writer never finished
    cut = read_trial_log(dst)
    assert len(cut.ticks) == k and cut.dropped_ticks == 1
    report = replay_log(dst)
    assert report.first_difference is None and report.ticks_compared == k


# refusals --------------------------------------------------------------------------------------------


def _version(version: str):
    return lambda name, data: {**data, "log_schema_version": version} if name == record.META_TRIAL else data


def test_logs_that_cannot_be_replayed_are_refused_naming_what_is_missing(tmp_path: Path) -> None:
    path, _ = _trial(tmp_path)
    cases = {
        "v2.mcap": (_rewrite(path, tmp_path / "v2.mcap", meta=_version("2.0")), "record format 2.0 is not supported"),
        "nowrench.mcap": (_rewrite(path, tmp_path / "nowrench.mcap", drop=(record.FT_WRENCH,)),
                          f"{record.FT_WRENCH} holds no sample"),
        "nosetup.mcap": (_rewrite(path, tmp_path / "nosetup.mcap", drop=(record.TRIAL_SETUP,)), record.TRIAL_SETUP),
        "notiming.mcap": (_rewrite(path, tmp_path / "notiming.mcap", drop=(record.LOOP_TIMING,)),
                          f"tick 0 has no {record.LOOP_TIMING} message"),
        "noprotocol.mcap": (_rewrite(path, tmp_path / "noprotocol.mcap",
                                     meta=lambda n, d: {} if n == record.META_PROTOCOL else d),
                            'no "protocol" metadata record'),
    }
    (tmp_path / "text.mcap").write_text("not a log")
    cases["text.mcap"] = (tmp_path / "text.mcap", "not an MCAP file")
    for name, (p, needle) in cases.items():
        res = valve("replay", p)
        assert res.exit_code == 2, (name, res.output)
        assert needle in " ".join(res.output.split()) and "Traceback" not in res.output, (name, res.output)
    res = valve("replay", path, tmp_path / "v2.mcap")  # the good one is still replayed and shown
    assert res.exit_code == 2 and "1 same" in res.output and "1 not replayed" in res.output


def test_bad_arguments_are_refused_before_anything_is_replayed(tmp_path: Path) -> None:
    path, _ = _trial(tmp_path)
    res = valve("replay", path, "--set", "controller.bogus=1")
    assert res.exit_code == 2 and "controller.bogus" in res.output and "unknown key" in res.output
    res = valve("replay", path, "--set", "controller.beta")
    assert res.exit_code == 2 and "dotted.key=value" in res.output
    res = valve("replay", path, "--tolerance", "-1")
    assert res.exit_code == 2 and "--tolerance" in res.output
    res = valve("replay", path, "--set", "controller.rate_hz=50")  # the measurements' ticks are the log's
    assert res.exit_code == 2 and "measurements were taken at 100 Hz" in " ".join(res.output.split())


# what-ifs ---------------------------------------------------------------------------------------------


def test_a_what_if_writes_its_mcap_and_figure(tmp_path: Path) -> None:
    path, _ = _trial(tmp_path)
    out = tmp_path / "whatif"
    res = valve("replay", path, "--set", "controller.beta=0.3", "--out", out)
    assert res.exit_code == 0, res.output
    assert "WHAT-IF" in res.output and "open loop" in res.output and "what-if" in res.output
    mcap_path, png = out / "t.replay.mcap", out / "t.replay.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = metadata_of(mcap_path)
    assert meta[record.META_REPLAY]["mode"] == "what-if"
    assert json.loads(meta[record.META_REPLAY]["overrides"]) == ["controller.beta=0.3"]
    assert meta[record.META_TRIAL] == metadata_of(path)[record.META_TRIAL]
    for topic in record.TOPICS:  # the original topics, as they were
        assert _messages(mcap_path, topic) == _messages(path, topic), topic
    logged, redone = _messages(path, record.JOINT_COMMAND), _messages(mcap_path, "/replay" + record.JOINT_COMMAND)
    assert len(redone) == len(logged)
    states = _messages(mcap_path, "/replay" + record.CONTROLLER_STATE)
    assert states and all(s["beta"] <= 0.3 for s in states) and max(s["beta"] for s in states) == 0.3
    start = _messages(path, record.CONTROLLER_STATE)[0]["t_s"]
    before = [(a, b) for a, b in zip(logged, redone, strict=True) if a["t_s"] < start]
    during = [(a, b) for a, b in zip(logged, redone, strict=True) if start <= a["t_s"] < start + 0.5]
    assert before and all(a["qd_rad_s"] == b["qd_rad_s"] for a, b in before)  # the moves do not depend on β
    assert during and all(a["qd_rad_s"] != b["qd_rad_s"] for a, b in during)
    res = valve("replay", path, "--set", "controller.beta=0.3", "--out", out)
    assert res.exit_code == 2 and "already exists" in res.output  # nothing overwritten


def test_a_what_if_with_an_invalid_combination_names_it(tmp_path: Path) -> None:
    path, _ = _trial(tmp_path)
    res = valve("replay", path, "--set", "controller.admittance=rate-limited")
    assert res.exit_code == 2 and "controller.beta_max" in res.output
    res = valve("replay", path, "--set", "controller.admittance=rate-limited", "--set", "controller.beta_max=0.5")
    assert res.exit_code == 0 and "WHAT-IF" in res.output, res.output


# the pieces ---------------------------------------------------------------------------------------------


def test_protocols_round_trip_through_their_logged_json() -> None:
    for path in sorted((ROOT / "protocols").glob("*.toml")):
        p = load_protocol(path)
        q = protocol_from_dict(json.loads(p.to_json()), source="log")
        assert q.sha256() == p.sha256() and q.trials() == p.trials(), path
    with pytest.raises(ProtocolError, match=r"controller\.beta = -1.0: must be > 0"):
        protocol_from_dict(json.loads(p.to_json()), source="log", overrides=["controller.beta=-1"])
    resolved = json.loads(p.to_json())  # its cases in the resolved form (tilts and n), checked as a file's are
    resolved["cases"][0]["name"] = "../x"
    with pytest.raises(ProtocolError, match=r"cases\[0\]\.name = \"\.\./x\""):
        protocol_from_dict(resolved, source="log")
    resolved["cases"][0].update(name="ok", tilt_x0_deg=60.0)
    with pytest.raises(ProtocolError, match=r"cases\[0\]\.tilt_x0_deg = 60\.0: must be in \[-45, 45\]"):
        protocol_from_dict(resolved, source="log")


def test_the_replay_drivers_are_an_arm_and_a_sensor_on_the_recorded_clock(tmp_path: Path) -> None:
    path, _ = _trial(tmp_path)
    tape, _ = read_trial_log(path).tape()
    d = replay_devices(tape)
    assert isinstance(d.arm, Arm) and isinstance(d.sensor, WrenchSensor)
    assert np.array_equal(d.arm.read_state().q_rad, tape.start_state.q_rad)  # before the first tick
    d.sensor.drain()
    for tick in tape.ticks:
        d.clock.sleep_until_ns(d.clock.now_ns())
        assert d.clock.now_ns() == tick.t_ns and d.arm.read_state() is tick.state
        assert tuple(d.sensor.drain()) == tick.samples and d.sensor.drain() == []
    with pytest.raises(ReplayEnd, match="ends after tick"):
        d.clock.sleep_until_ns(d.clock.now_ns())
