"""Sessions end to end through the CLI: plan, run, status, resume, recover, operator prompts and pauses, bad
input, the log's provenance, the Net F/T box on the dry run's path and the hardware path on the kortex_api
double. Everything runs on 127.0.0.1 or on no network at all; waits are bounded, nothing timed is asserted."""

from __future__ import annotations

import importlib
import itertools
import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from typer.testing import CliRunner

from drivers import kinematics as kin
from drivers.clock import SimClock
from drivers.sim.netft_server import SimNetFTServer
from protocols import record
from protocols.schema import load_protocol
from runner import __version__
from runner.cli import app
from runner.lab.devices import NetFTSimRig, RigSpec, build_sim
from runner.lab.journal import Journal
from runner.lab.operator import AutoOperator
from runner.lab.session import SessionRunner, create_session, git_revision, trial_meta
from runner.log.writer import TrialLog
from runner.trial.phases import FINISHED, TrialSetup, plan_joint_targets, run_trial, sensor_mount, valve_transform

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"
FAKES = Path(__file__).parent / "fakes"
VALVE = Path(sys.executable).parent / "valve"
FAST = ["--set", "controller.duration_s=1", "--set", "controller.stop.hold_s=0"]
# Trial 1 of the hardware grid (θy0 = −15°) peaks near 0.31 N·m and trips this; trial 2 (−10°) does not.
TRIP_FIRST = ["--set", "safety.max_torque_nm=0.25"]
USER, PASSWORD = "lab-operator-7", "pw-Zq81-not-admin"
# On the wall clock the doubles (the Gen3's 1 kHz frames, the box's 1 kHz stream) share this process's GIL
# with the loop; on a loaded test machine that stalls the loop for tens of ms. Loosen only those limits:
# the checks themselves are tested on the simulated clock (test_safety.py).
WALL = ["safety.sensor_stale_s=0.5", "safety.max_overrun_streak=100"]


def valve(*args: str, input: str | None = None):
    return CliRunner().invoke(app, [str(a) for a in args], input=input)


def journal(directory: Path) -> list[dict]:
    return Journal(directory / "journal.jsonl").entries()


def states(directory: Path) -> dict[str, str]:
    out = json.loads(valve("status", directory, "--json").output)
    return {t["trial_id"]: t["state"] for t in out["trials"]}


def metadata(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {m.name: m.metadata for m in make_reader(f).iter_metadata()}


def messages(path: Path, topic: str) -> list[dict]:
    with open(path, "rb") as f:
        return [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def finished_logs(directory: Path) -> dict[str, int]:
    """trial_id -> how many complete logs in the directory say it finished."""
    count: dict[str, int] = {}
    for path in directory.glob("*.mcap"):
        meta = metadata(path)
        if meta.get(record.META_OUTCOME, {}).get("status") == FINISHED:
            tid = meta[record.META_TRIAL]["trial_id"]
            count[tid] = count.get(tid, 0) + 1
    return count


# plan -------------------------------------------------------------------------------------------


def test_plan_expands_the_grid_with_checks_and_an_estimate() -> None:
    res = valve("plan", HARDWARE)
    assert res.exit_code == 0, res.output
    ids = [t.trial_id for t in load_protocol(HARDWARE).trials()]
    assert len(ids) == 18 and all(i in res.output for i in ids)
    assert "≈ 17.0 min" in res.output  # 18 × (moves + settling + 47 s of correction), as the dry run measures
    assert "3 valve-position prompt(s)" in res.output


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("valve_positions[1].position_m=[1.6,0.2,0.2]", "unreachable"),
        ("safety.max_correction_deg=12", "beyond safety.max_correction_deg"),
        ("controller.spin_rate_rad_s=0.65", "reaches the joint-speed cap"),
    ],
)
def test_a_plan_problem_refuses_the_run_before_anything_starts(tmp_path: Path, override: str, needle: str) -> None:
    assert valve("plan", HARDWARE, "--set", override).exit_code == 2
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--yes", "--out", out, "--set", override)
    assert res.exit_code == 2 and needle in res.output and str(HARDWARE) in res.output
    assert not out.exists()


# run, status, resume ----------------------------------------------------------------------------


def test_overrides_are_recorded_and_resume_reuses_them(tmp_path: Path) -> None:
    out = tmp_path / "s"
    args = ["--limit", "3", *FAST, *TRIP_FIRST, "--set", "safety.on_trip=continue"]
    res = valve("run", HARDWARE, "--sim", "--yes", "--out", out, *args)
    assert res.exit_code == 1, res.output  # one trial did not finish
    session = json.loads((out / "session.json").read_text())
    assert session["overrides"] == ["controller.duration_s=1", "controller.stop.hold_s=0",
                                    "safety.max_torque_nm=0.25", "safety.on_trip=continue"]  # fmt: skip
    assert session["limit"] == 3 and len(session["trials"]) == 3
    first, second, third = session["trials"]
    assert states(out) == {first: "aborted", second: "finished", third: "finished"}
    assert "safety_pause" not in {e.get("kind") for e in journal(out)}  # on_trip = continue: no pause

    res = valve("resume", out, "--yes")
    assert res.exit_code == 1, res.output  # the same experiment trips the same way: the overrides came back
    again = metadata(out / f"{first}.mcap")
    assert again[record.META_PROTOCOL]["sha256"] == session["protocol_sha256"]
    assert again[record.META_TRIAL]["attempt"] == "2" and again[record.META_OUTCOME]["status"] == "aborted"
    assert metadata(out / f"{first}.attempt1.mcap")[record.META_TRIAL]["attempt"] == "1"  # kept, renamed
    started = [e["trial_id"] for e in journal(out) if e["state"] == "started"]
    assert started == [first, second, third, first]  # only the unfinished trial ran again
    moved = [e for e in journal(out) if e["state"] == "moved_aside"]
    assert [(m["from"], m["to"]) for m in moved] == [(f"{first}.mcap", f"{first}.attempt1.mcap")]


def test_resume_completes_the_grid_and_then_has_nothing_left(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--out", out, "--limit", "2", *FAST, input="y\ny\nn\n")
    assert res.exit_code == 1, res.output  # the operator declined the first grasp; the pause then got EOF
    first, second = json.loads((out / "session.json").read_text())["trials"]
    assert states(out) == {first: "aborted", second: "planned"}
    res = valve("resume", out, "--yes")
    assert res.exit_code == 0, res.output
    assert states(out) == {first: "finished", second: "finished"}
    assert finished_logs(out) == {first: 1, second: 1}
    res = valve("resume", out, "--yes")
    assert res.exit_code == 0 and "nothing to resume" in res.output


def test_status_shows_the_grid(tmp_path: Path) -> None:
    out = tmp_path / "s"
    valve("run", HARDWARE, "--sim", "--out", out, "--limit", "3", *FAST, input="y\ny\nn\n")
    res = valve("status", out)
    assert res.exit_code == 0, res.output
    trials = json.loads((out / "session.json").read_text())["trials"]
    assert all(t in res.output for t in trials)
    assert "1 aborted, 2 planned" in res.output and f"valve resume {out}" in res.output
    assert valve("status", tmp_path / "nowhere").exit_code == 2


def test_resume_refuses_a_changed_protocol_or_another_driver(tmp_path: Path) -> None:
    proto = tmp_path / "p.toml"
    shutil.copy(HARDWARE, proto)
    out = tmp_path / "s"
    valve("run", proto, "--sim", "--out", out, "--limit", "1", *FAST, input="y\ny\nn\n")
    before = len(journal(out))

    res = valve("resume", out, "--yes", "--robot", "127.0.0.1")
    assert res.exit_code == 2 and "ran on sim/sim" in res.output
    res = valve("resume", out, "--yes", "--sensor", "netft-sim")
    assert res.exit_code == 2 and "ran on sim/sim" in res.output

    proto.write_text(proto.read_text().replace("beta = 0.18", "beta = 0.2"))
    res = valve("resume", out, "--yes")
    assert res.exit_code == 2 and "not the protocol this session ran" in res.output
    assert len(journal(out)) == before  # refused before anything was journaled or run

    res = valve("resume", out, "--yes", "--protocol", HARDWARE)  # the same experiment from elsewhere is fine
    assert res.exit_code == 0, res.output


def test_a_session_of_an_unknown_format_is_refused_clearly(tmp_path: Path) -> None:
    out = tmp_path / "s"
    valve("run", HARDWARE, "--sim", "--out", out, "--limit", "1", *FAST, input="y\ny\nn\n")
    meta = json.loads((out / "session.json").read_text())
    (out / "session.json").write_text(json.dumps({**meta, "log_schema_version": "7.2"}))
    res = valve("resume", out, "--yes")
    assert res.exit_code == 2 and "log schema version 7.2" in res.output
    (out / "session.json").write_text(json.dumps({**meta, "format": 99}))
    res = valve("status", out)
    assert res.exit_code == 2 and "session format 99" in res.output


# operator prompts and the pause after a trip ----------------------------------------------------


def test_a_trip_pauses_for_the_operator_who_may_stop_the_session(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--out", out, "--limit", "2", *FAST, *TRIP_FIRST, input="y\ny\nn\n")
    assert res.exit_code == 1, res.output
    first, second = json.loads((out / "session.json").read_text())["trials"]
    assert states(out) == {first: "aborted", second: "planned"}  # the pause held the session; "no" ended it
    pause = [e for e in journal(out) if e.get("kind") == "safety_pause"]
    assert [e["state"] for e in pause] == ["prompt", "answer"] and pause[1]["yes"] is False
    assert "max_torque_nm" in pause[0]["reason"] and pause[0]["trial"] == first
    assert "stopped by the operator" in res.output


def test_the_operator_may_go_on_after_a_trip(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--out", out, "--limit", "2", *FAST, *TRIP_FIRST, input="y\ny\ny\ny\n")
    assert res.exit_code == 1, res.output  # one trial aborted
    first, second = json.loads((out / "session.json").read_text())["trials"]
    assert states(out) == {first: "aborted", second: "finished"}
    kinds = [(e.get("kind"), e.get("answer")) for e in journal(out) if e["state"] == "answer"]
    assert kinds == [("plan", "yes"), ("valve_position", "yes"), ("safety_pause", "yes"), ("grasp", "yes")]
    prompts = [e["text"] for e in messages(out / f"{second}.mcap", record.EVENTS) if e["kind"] == record.EVENT_PROMPT]
    assert prompts[0].startswith(f"Trial {first} aborted: torque") and prompts[0].endswith("answer: yes")


def test_prompts_reach_the_journal_and_the_trial_log(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--out", out, "--limit", "1", *FAST, input="y\ny\ny\n")
    assert res.exit_code == 0, res.output
    (tid,) = json.loads((out / "session.json").read_text())["trials"]
    prompts = [e["text"] for e in messages(out / f"{tid}.mcap", record.EVENTS) if e["kind"] == record.EVENT_PROMPT]
    assert prompts[0].startswith("Put the valve at position A") and prompts[0].endswith("answer: yes")
    assert "does the gripper hold the valve?" in prompts[1] and prompts[2] == "answer: yes"
    asked = [e for e in journal(out) if e["state"] == "prompt"]
    assert [e["kind"] for e in asked] == ["valve_position", "grasp"]


def test_the_end_of_input_at_a_prompt_stops_safely(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--out", out, "--limit", "2", *FAST, input="y\n")
    assert res.exit_code == 1, res.output
    assert set(states(out).values()) == {"planned"}  # no answer at the valve prompt: nothing ran
    assert "no answer (end of input)" in res.output


# bad input ----------------------------------------------------------------------------------------

# (text in the paper's protocol, its replacement, the key the message names, the reason it gives)
BAD = {
    "syntax": ("[controller]", "[controller", "", "invalid TOML"),
    "unknown key": ("max_torque_nm = 1.5", "max_torque = 1.5", "safety.max_torque", "unknown key"),
    "out of range": ("max_torque_nm = 1.5", "max_torque_nm = 2.5", "safety.max_torque_nm", "must be < 2"),
    "wrong type": ("rate_hz = 100", "rate_hz = 'fast'", "controller.rate_hz", "must be an integer"),
    "bad choice": ("[safety]\n", "[safety]\non_trip = 'ignore'\n", "safety.on_trip", "must be one of"),
    "a version key": ('name = "paper-hardware"', 'version = 2\nname = "paper-hardware"', "version", "unknown key"),
}


def _bad_protocol(tmp_path: Path, kind: str) -> tuple[Path, str, str]:
    old, new, key, reason = BAD[kind]
    text = HARDWARE.read_text()
    assert text.count(old) == 1
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new))
    return path, key, reason


@pytest.mark.parametrize("kind", list(BAD))
def test_a_bad_protocol_names_file_key_and_reason_and_nothing_starts(tmp_path: Path, kind: str) -> None:
    path, key, reason = _bad_protocol(tmp_path, kind)
    out = tmp_path / "s"
    for args in (["run", path, "--sim", "--yes", "--out", out], ["plan", path]):
        res = valve(*args)
        assert res.exit_code == 2, res.output
        assert str(path) in res.output and key in res.output and reason in res.output
    assert not out.exists()  # no session directory, no log


def test_a_bad_override_is_refused_like_a_bad_file(tmp_path: Path) -> None:
    res = valve("run", HARDWARE, "--sim", "--yes", "--out", tmp_path / "s", "--set", "controller.duration_s=-3")
    assert res.exit_code == 2 and "controller.duration_s" in res.output and "override" in res.output
    assert not (tmp_path / "s").exists()


def test_bad_flags_are_refused_before_anything_starts(tmp_path: Path) -> None:
    out = tmp_path / "s"
    for args, needle in (
        ([], "choose the devices"),
        (["--sim", "--robot", "127.0.0.1"], "exclude each other"),
        (["--sim", "--sensor", "netft"], "needs the real arm"),
        (["--robot", "127.0.0.1", "--sensor", "netft-sim"], "the real arm needs the real sensor"),
        (["--robot", "127.0.0.1"], "--netft-host"),
    ):
        res = valve("run", HARDWARE, "--yes", "--out", out, *args)
        assert res.exit_code == 2 and needle in res.output, (args, res.output)
    assert not out.exists()


def test_recover_refuses_an_unknown_log_version(tmp_path: Path) -> None:
    part = tmp_path / "t.mcap.part"
    with open(part, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(record.META_TRIAL, {"trial_id": "t", "log_schema_version": "9.0"})
    res = valve("recover", part)
    assert res.exit_code == 2 and "log schema version 9.0" in res.output
    assert not (tmp_path / "t.recovered.mcap").exists()
    res = valve("recover", tmp_path / "none.mcap.part")
    assert res.exit_code == 2 and "no such file" in res.output


# provenance and logging in the trial log ----------------------------------------------------------


def test_the_log_names_host_version_and_git_revision(tmp_path: Path) -> None:
    out = tmp_path / "s"
    assert valve("run", HARDWARE, "--sim", "--yes", "--out", out, "--limit", "1", *FAST).exit_code == 0
    (path,) = out.glob("*.mcap")
    trial = metadata(path)[record.META_TRIAL]
    assert set(record.TRIAL_KEYS) | set(record.RUN_KEYS) <= set(trial)
    assert trial["hostname"] == socket.gethostname() and trial["software_version"] == __version__
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert head and trial["git_revision"].startswith(head) and trial["git_revision"] == git_revision()
    assert trial["session"] == "s" and trial["attempt"] == "1" and trial["sensor"] == "sim"
    session = json.loads((out / "session.json").read_text())
    assert session["hostname"] == trial["hostname"] and session["git_revision"] == trial["git_revision"]


def test_python_logging_from_any_thread_reaches_events(tmp_path: Path) -> None:
    """A driver logging from its own thread mid-trial: the record lands on /events, written by the loop."""
    protocol = load_protocol(HARDWARE, ["controller.duration_s=1"])
    trial = protocol.trials()[0]
    clock = SimClock()
    d = build_sim(protocol, trial, clock)
    drains = [0]
    real_drain = d.sensor.drain

    def drain():
        drains[0] += 1
        if drains[0] == 50:
            t = threading.Thread(target=lambda: logging.getLogger("drivers.netft").warning("cable wiggle %d", 7))
            t.start()
            t.join()
        return real_drain()

    d.sensor.drain = drain
    log = TrialLog(tmp_path / "t.mcap", trial_meta=trial_meta(protocol, trial, "sim"),
                   protocol_json=protocol.to_json(), protocol_sha256=protocol.sha256())  # fmt: skip
    with log:
        result = run_trial(TrialSetup(protocol, trial, d.arm, d.sensor, clock, log,
                                      valve_transform(trial.valve.position_m, trial.valve.rpy_deg),
                                      sensor_mount(protocol)))  # fmt: skip
    assert result.status == FINISHED, result.reason
    logged = [e for e in messages(Path(result.path), record.EVENTS) if e["kind"] == record.EVENT_LOG]
    assert [e["text"] for e in logged] == ["WARNING drivers.netft: cable wiggle 7"]
    assert logged[0]["phase"] == "approach"
    assert not any(isinstance(h, type(run_trial)) for h in logging.getLogger().handlers)


# the simulated Net F/T box on the dry run's path --------------------------------------------------


def test_netft_sim_puts_the_real_reader_on_the_path(tmp_path: Path) -> None:
    """One whole trial: the world's wrench → the simulated box → UDP → NetFTReader → the loop and the log."""
    protocol = load_protocol(HARDWARE, ["controller.duration_s=1", "arm.approach_offset_m=0.01", *WALL])
    trial = protocol.trials()[0]
    q_pre, _ = plan_joint_targets(protocol, trial, kin.HOME_Q_RAD)  # start there: no long approach
    spec = RigSpec(sensor="netft-sim")
    session = create_session(tmp_path / "s", protocol, [trial], spec)
    try:
        with NetFTSimRig(protocol, start_q_rad=q_pre) as rig:
            outcome = SessionRunner(session, protocol, rig, AutoOperator(session.journal)).run([trial])
            server = rig.server
        assert not server.streaming and rig.reader.health().reason.startswith("reader closed")
    finally:
        session.close()
    (r,) = outcome.results
    assert r.status == FINISHED, r.reason
    path = Path(r.path)
    wrench = messages(path, record.FT_WRENCH)
    ticks = len(messages(path, record.LOOP_TIMING))
    assert len(wrench) > 5 * ticks  # the box streams at 1 kHz under a 100 Hz loop
    # Every sample once, in order: ft_sequence (the box's own counter) runs on across stream restarts.
    ft = [w["ft_sequence"] for w in wrench]
    assert all(b > a for a, b in itertools.pairwise(ft))
    # rdt_sequence begins at 1 with each stream: a lease renewal (a long trial, or a slow host's) or a silence
    # restart begins another. Every stream was asked for; within each, a gap only where the reader counted a loss.
    counters = json.loads(metadata(path)[record.META_OUTCOME]["sensor_counters"])
    streams: list[list[int]] = [[]]
    for w in wrench:
        if streams[-1] and w["rdt_sequence"] <= streams[-1][-1]:
            streams.append([])
        streams[-1].append(w["rdt_sequence"])
    assert len(streams) <= counters["start_requests"] + counters["resyncs"]
    assert sum(s[-1] - s[0] + 1 - len(s) for s in streams) <= counters["lost"]
    contact = [w for w in wrench if abs(w["ty_nm"]) > 0.05]
    assert contact, "the valve's reaction torque reached the log through the box"
    assert metadata(path)[record.META_TRIAL]["sensor"] == "netft-sim"


# the hardware path on the kortex_api double and the simulated box on loopback ---------------------


@pytest.fixture
def gen3(monkeypatch, loopback_only):
    monkeypatch.syspath_prepend(str(FAKES))
    monkeypatch.setenv("VALVE_KORTEX_USER", USER)
    monkeypatch.setenv("VALVE_KORTEX_PASSWORD", PASSWORD)
    sim = importlib.import_module("kortex_api._sim")
    protocol = load_protocol(HARDWARE)
    q_pre, _ = plan_joint_targets(protocol, protocol.trials()[0], kin.HOME_Q_RAD)
    robot = sim.register(sim.FakeGen3(username=USER, password=PASSWORD, q_deg=tuple(np.degrees(q_pre))))
    yield robot
    sim.unregister(robot.host)
    assert not [t.name for t in threading.enumerate() if t.name.startswith(("kortex", "fake-gen3"))]


@pytest.fixture
def box():
    with SimNetFTServer("127.0.0.1", 0, http_port=0, rate_hz=1000) as server:
        yield server


def _hardware_args(box, out: Path) -> list[str]:
    return ["--robot", "127.0.0.1", "--sensor", "netft", "--netft-host", "127.0.0.1", "--netft-port", str(box.port),
            "--netft-http-port", str(box.http_port), "--out", str(out)]  # fmt: skip


def test_the_hardware_run_shares_the_trial_logic(tmp_path: Path, gen3, box) -> None:
    out = tmp_path / "s"
    # 20 Hz: the double's 1 kHz frames and the loop share one GIL here; five periods make a 250 ms watchdog.
    args = ["run", HARDWARE, *_hardware_args(box, out), "--yes", "--limit", "1", *FAST,
            "--set", "arm.approach_offset_m=0.01", "--set", "controller.rate_hz=20",
            *(a for w in WALL for a in ("--set", w))]  # fmt: skip
    res = valve(*args, input="y\ny\n")  # --yes skips only the plan: the valve and the grasp need a person
    assert res.exit_code == 0, res.output
    (tid,) = json.loads((out / "session.json").read_text())["trials"]
    assert states(out) == {tid: "finished"}
    answers = [(e["kind"], e["answer"]) for e in journal(out) if e["state"] == "answer"]
    assert answers == [("plan", "yes (--yes)"), ("valve_position", "yes"), ("grasp", "yes")]
    meta = metadata(out / f"{tid}.mcap")
    trial = meta[record.META_TRIAL]
    assert trial["driver"] == "hardware" and trial["sensor"] == "netft"
    arm = json.loads(trial["arm_device"])
    assert arm["host"] == "127.0.0.1" and arm["mode"] == "low_level"  # protocol arm.command_mode = "position"
    assert arm["speed_caps_rad_s"] == [0.6] * 7  # min(arm 0.6, safety 0.7)
    assert arm["watchdog_s"] == pytest.approx(0.25)  # five control periods (at least 100 ms)
    assert json.loads(trial["sensor_device"])["port"] == box.port
    assert len(messages(out / f"{tid}.mcap", record.FT_WRENCH)) > 0
    names = gen3.names()
    assert "Refresh" in names and "SendGripperCommand" in names  # low-level frames, the gripper
    tail = names[names.index("Stop", len(names) - 8) :]
    assert tail[:2] == ["Stop", "SetServoingMode"] and tail.count("disconnect") == 2  # stopped and released
    assert box.stats.stops >= 1  # the reader stopped the stream when the session ended
    for path in [*out.iterdir()]:
        data = path.read_bytes()
        assert PASSWORD.encode() not in data and USER.encode() not in data, path
    assert PASSWORD not in res.output and USER not in res.output


def test_a_bad_protocol_touches_no_device(tmp_path: Path, gen3, box) -> None:
    path, _, _ = _bad_protocol(tmp_path, "out of range")
    res = valve("run", path, *_hardware_args(box, tmp_path / "s"), "--yes")
    assert res.exit_code == 2 and "safety.max_torque_nm" in res.output
    assert gen3.names() == [] and box.stats.starts == 0 and box.stats.http_requests == 0
    assert not (tmp_path / "s").exists()


def test_the_hardware_run_without_kortex_api_fails_first(tmp_path: Path, box) -> None:
    """A clean interpreter without the wheel: the driver's install message, before any device or file."""
    out = tmp_path / "s"
    env = {**os.environ, "VALVE_KORTEX_USER": USER, "VALVE_KORTEX_PASSWORD": PASSWORD}
    proc = subprocess.run([str(VALVE), "run", str(HARDWARE), *_hardware_args(box, out), "--yes"],
                          capture_output=True, text=True, timeout=60, env=env)  # fmt: skip
    text = proc.stdout + proc.stderr
    assert proc.returncode == 2, text
    assert "kortex_api" in text and "pip install" in text and "Traceback" not in text
    assert not out.exists() and box.stats.starts == 0 and box.stats.http_requests == 0


def test_resume_keeps_a_log_that_finished_just_before_a_crash(tmp_path: Path) -> None:
    """Killed between the log's rename and the journal's "finished" line: the log says finished, so the trial
    is journaled finished from it and not run (nor logged) twice."""
    out = tmp_path / "s"
    assert valve("run", HARDWARE, "--sim", "--yes", "--out", out, "--limit", "2", *FAST).exit_code == 0
    first, second = json.loads((out / "session.json").read_text())["trials"]
    lines = (out / "journal.jsonl").read_text().splitlines()
    cut = next(i for i, line in enumerate(lines) if json.loads(line)["trial_id"] == second
               and json.loads(line)["state"] == "finished")  # fmt: skip
    (out / "journal.jsonl").write_text("\n".join(lines[:cut]) + "\n")  # as if killed right there
    assert states(out)[second] == "started"
    res = valve("resume", out, "--yes")
    assert res.exit_code == 0 and "journaled as finished" in res.output and "nothing to resume" in res.output
    assert states(out) == {first: "finished", second: "finished"}
    assert finished_logs(out) == {first: 1, second: 1} and not list(out.glob("*.attempt*"))


def test_a_box_that_does_not_answer_stops_the_session_before_the_arm_starts(tmp_path: Path, gen3) -> None:
    with socket.socket() as s:  # a port nobody listens on: the HTTP calibration and READCALINFO are refused
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "s"
    args = ["--robot", "127.0.0.1", "--sensor", "netft", "--netft-host", "127.0.0.1", "--netft-port", str(port),
            "--netft-http-port", str(port), "--out", str(out)]  # fmt: skip
    res = valve("run", HARDWARE, *args, "--yes", "--limit", "1", *FAST)
    assert res.exit_code == 1 and "could not open the devices" in res.output, res.output
    assert gen3.names() == []  # the sensor is opened first: the arm was never connected
    assert states(out) == {load_protocol(HARDWARE).trials()[0].trial_id: "planned"}
    assert journal(out)[-1]["state"] == "session_stopped" and "NetFTError" in journal(out)[-1]["reason"]


@pytest.mark.parametrize("debug", [False, True], ids=["plain", "debug"])
def test_a_trial_that_fails_is_one_line_and_debug_adds_its_traceback(tmp_path: Path, gen3, box, debug) -> None:
    """The gripper refuses to close: the trial ends failed (journal and end table say why, one line each);
    `--debug` adds the traceback on stderr, stdout stays as it was."""
    double = importlib.import_module("kortex_api._sim")
    gen3.fail_next["SendGripperCommand"] = double.server_error(double.E.ROBOT_IN_FAULT, "gripper refused")
    out = tmp_path / "s"
    args = ["run", HARDWARE, *_hardware_args(box, out), "--yes", "--limit", "1", *FAST,
            "--set", "arm.approach_offset_m=0.01", "--set", "controller.rate_hz=20",
            *(a for w in WALL for a in ("--set", w)), *(["--debug"] if debug else [])]  # fmt: skip
    res = valve(*args, input="y\ny\n")
    assert res.exit_code == 1, res.output
    (tid,) = json.loads((out / "session.json").read_text())["trials"]
    assert states(out) == {tid: "failed"}
    assert "gripper refused" in journal(out)[-2]["reason"], journal(out)[-2:]
    assert "Traceback" not in res.stdout
    if debug:
        assert f"{tid} failed:" in res.stderr and "Traceback" in res.stderr and "gripper refused" in res.stderr
    else:
        assert "Traceback" not in res.stderr
