"""Interruption with real signals: `valve` in a subprocess, os.kill / os.killpg, bounded waits, no timing.

- the first SIGINT (or SIGTERM) ends the running trial safely: the log is finished, the journal says why,
  the arm was stopped, nothing more starts, no traceback;
- a second one stops at once, still through the trial's stop-the-arm path;
- SIGINT at a prompt stops before anything moves;
- a terminal's Ctrl-C (the whole process group) during a parallel dry run: the workers ignore it;
- SIGKILL in the middle of a trial leaves a .part that `valve recover` salvages, and `valve resume`
  completes the grid with every trial logged exactly once as finished.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson
import pytest
from mcap.reader import make_reader

from protocols import record
from runner.lab.interrupt import ForcedStop, Interrupts, PromptInterrupted
from runner.lab.journal import Journal

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"
VALVE = Path(sys.executable).parent / "valve"
WAIT_S = 60.0  # an upper bound for a subprocess to reach a state; never a measured duration
# Short trials; the limits a loaded test machine would trip on the wall clock are loosened (test_safety.py
# tests the checks themselves).
SETS = ["--set", "controller.duration_s=1", "--set", "controller.stop.hold_s=0", "--set", "safety.sensor_stale_s=0.5",
        "--set", "safety.max_overrun_streak=100"]  # fmt: skip


def wait_for(pred: Callable[[], Any], what: str, proc: subprocess.Popen | None = None, timeout: float = WAIT_S) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"the process ended (rc {proc.returncode}) before {what}:\n{out}\n{err}")
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def entries(out: Path) -> list[dict]:
    return Journal(out / "journal.jsonl").entries()


def last_state(out: Path, trial_id: str) -> dict:
    return [e for e in entries(out) if e["trial_id"] == trial_id][-1]


def started(out: Path, n: int = 1) -> list[str]:
    ids = [e["trial_id"] for e in entries(out) if e["state"] == "started"]
    return ids if len(ids) >= n else []


def metadata(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {m.name: m.metadata for m in make_reader(f).iter_metadata()}


def events(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[record.EVENTS])]


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_process_left_behind():
    """A failed assertion must not leave a run going: kill what this test started, by its pid."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is None:
            if getattr(proc, "own_group", False):
                os.killpg(proc.pid, signal.SIGKILL)  # its pool workers too: the group is the one it leads
            else:
                proc.kill()
            proc.communicate(timeout=WAIT_S)


def popen(cmd: list[str], **kw: Any) -> subprocess.Popen:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, **kw)
    _STARTED.append(proc)
    return proc


def valve(*args: object, stdin: Any = subprocess.DEVNULL, group: bool = False) -> subprocess.Popen:
    proc = popen([str(VALVE), *map(str, args)], stdin=stdin, start_new_session=group)
    proc.own_group = group  # type: ignore[attr-defined]
    return proc


def finish(proc: subprocess.Popen) -> str:
    out, err = proc.communicate(timeout=WAIT_S)
    text = out + err
    assert "Traceback" not in text, text
    return text


def _assert_ended_safely(out: Path, trial_id: str, signame: str) -> Path:
    end = last_state(out, trial_id)
    assert end["state"] == "aborted" and end["reason"] == f"interrupted by the operator ({signame})", end
    log = out / f"{trial_id}.mcap"
    assert log.is_file() and not (out / f"{trial_id}.mcap.part").exists()  # the log was finished and renamed
    outcome = metadata(log)[record.META_OUTCOME]
    assert outcome["status"] == "aborted" and signame in outcome["reason"]
    texts = [e["text"] for e in events(log)]
    assert texts[-1] == "arm stopped" and end["reason"] in texts
    stopped = [e for e in entries(out) if e["state"] == "session_stopped"]
    assert stopped[-1]["interrupted"] is True
    return log


# ------------------------------------------------------------------------------------------------


def test_first_sigint_during_a_wall_clock_dry_run_ends_the_trial_safely(tmp_path: Path) -> None:
    """The wall-clock dry run with the real Net F/T reader on its path (--sensor netft-sim)."""
    out = tmp_path / "s"
    proc = valve("run", HARDWARE, "--sim", "--sensor", "netft-sim", "--yes", "--limit", "2", "--out", out, *SETS)
    (first,) = wait_for(lambda: started(out), "the first trial to start", proc)[:1]
    wait_for(lambda: (out / f"{first}.mcap.part").exists(), "the trial's log to open", proc)
    os.kill(proc.pid, signal.SIGINT)
    text = finish(proc)
    assert proc.returncode == 130, text
    log = _assert_ended_safely(out, first, "SIGINT")
    second = json.loads((out / "session.json").read_text())["trials"][1]
    assert last_state(out, second)["state"] == "planned"  # nothing started after the interrupt
    with open(log, "rb") as f:
        wrench = [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[record.FT_WRENCH])]
    seq = [w["rdt_sequence"] for w in wrench]
    assert seq and all(b > a for a, b in itertools.pairwise(seq))  # the reader's samples, in order
    assert "interrupted (SIGINT)" in text and f"valve resume {out}" in text


def test_sigterm_behaves_like_the_first_ctrl_c(tmp_path: Path) -> None:
    out = tmp_path / "s"
    proc = valve("run", HARDWARE, "--sim", "--realtime", "--yes", "--limit", "1", "--out", out, *SETS)
    (first,) = wait_for(lambda: started(out), "the trial to start", proc)[:1]
    wait_for(lambda: (out / f"{first}.mcap.part").exists(), "the trial's log to open", proc)
    os.kill(proc.pid, signal.SIGTERM)
    text = finish(proc)
    assert proc.returncode == 143, text
    _assert_ended_safely(out, first, "SIGTERM")


def test_sigint_at_a_prompt_stops_before_anything_moves(tmp_path: Path) -> None:
    out = tmp_path / "s"
    proc = valve("run", HARDWARE, "--sim", "--limit", "1", "--out", out, *SETS, stdin=subprocess.PIPE)
    proc.stdin.write("y\n")  # the plan; the valve prompt then waits for a person
    proc.stdin.flush()
    wait_for(lambda: any(e.get("kind") == "valve_position" for e in entries(out)) if out.exists() else False,
             "the valve prompt", proc)  # fmt: skip
    os.kill(proc.pid, signal.SIGINT)
    text = finish(proc)
    assert proc.returncode == 130, text
    answer = [e for e in entries(out) if e["state"] == "answer" and e.get("kind") == "valve_position"]
    assert answer and answer[0]["answer"] == "interrupted by the operator (SIGINT)" and answer[0]["yes"] is False
    assert not started(out) and not list(out.glob("*.mcap*"))


STUCK = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from protocols.schema import load_protocol
    from runner.lab.devices import RigSpec, SimRig
    from runner.lab.interrupt import Interrupts
    from runner.lab.operator import AutoOperator
    from runner.lab.session import SessionRunner, create_session

    out = Path(sys.argv[1])
    protocol = load_protocol(sys.argv[2], ["controller.duration_s=1"])
    trials = protocol.trials()[:1]

    class StuckRig(SimRig):
        # A sensor whose read hangs after a while, as a driver call can: the first signal cannot end the
        # trial at the next tick, because the tick never comes.
        def trial_devices(self, trial):
            d = super().trial_devices(trial)
            self.arm, drain, calls = d.arm, d.sensor.drain, [0]
            def stuck():
                calls[0] += 1
                while calls[0] > 20:
                    (out.parent / "stuck").touch()
                    if irq.requested:
                        (out.parent / "first-seen").touch()
                    time.sleep(0.01)
                return drain()
            d.sensor.drain = stuck
            return d

    with Interrupts() as irq:
        session = create_session(out, protocol, trials, RigSpec(realtime=True))
        rig = StuckRig(protocol, realtime=True)
        try:
            SessionRunner(session, protocol, rig, AutoOperator(session.journal), stop=irq).run(trials)
        except KeyboardInterrupt as exc:
            result = {"exc": type(exc).__name__, "arm_stopped": rig.arm.stopped}
            (out.parent / "result.json").write_text(json.dumps(result))
            sys.exit(irq.exit_code)
    """
)


def test_a_second_sigint_stops_at_once_and_still_stops_the_arm(tmp_path: Path) -> None:
    script = tmp_path / "stuck.py"
    script.write_text(STUCK)
    out = tmp_path / "s"
    proc = popen([sys.executable, str(script), str(out), str(HARDWARE)])
    (trial,) = wait_for(lambda: started(out), "the trial to start", proc)[:1]
    wait_for(lambda: (tmp_path / "stuck").exists(), "the trial's sensor read to hang", proc)
    os.kill(proc.pid, signal.SIGINT)
    wait_for(lambda: (tmp_path / "first-seen").exists(), "the first SIGINT to be seen (the trial is stuck)", proc)
    assert proc.poll() is None  # the first one only asked: the stuck trial could not end yet
    os.kill(proc.pid, signal.SIGINT)
    text = finish(proc)
    assert proc.returncode == 130, text
    result = json.loads((tmp_path / "result.json").read_text())
    assert result == {"exc": "ForcedStop", "arm_stopped": True}
    end = last_state(out, trial)
    assert end["state"] == "failed" and "stopped at once by a second signal" in end["reason"]
    log = out / f"{trial}.mcap"
    assert metadata(log)[record.META_OUTCOME]["status"] == "failed"  # closed on the way out, not left a .part
    assert events(log)[-1]["text"] == "arm stopped"


def test_ctrl_c_to_the_process_group_during_a_parallel_dry_run(tmp_path: Path) -> None:
    """A terminal's Ctrl-C reaches the workers too: they ignore it, the parent stops them through the shared
    event, every started trial ends with a finished log, and resume completes the grid."""
    out = tmp_path / "s"
    proc = valve("run", HARDWARE, "--sim", "--yes", "--jobs", "2", "--limit", "6", "--out", out, group=True)
    wait_for(lambda: started(out, 2), "two trials running in the pool", proc)
    os.killpg(proc.pid, signal.SIGINT)
    text = finish(proc)
    assert proc.returncode == 130, text
    trials = json.loads((out / "session.json").read_text())["trials"]
    ends = {t: last_state(out, t) for t in trials}
    assert {e["state"] for e in ends.values()} <= {"finished", "aborted", "planned"}, ends
    assert [t for t, e in ends.items() if e["state"] == "planned"], "the interrupt came before the last trials"
    for t, e in ends.items():
        if e["state"] == "aborted":
            assert "interrupted by the operator" in e["reason"]
        if e["state"] != "planned":
            assert metadata(out / f"{t}.mcap")[record.META_OUTCOME]["status"] == e["state"]
    assert not list(out.glob("*.part"))
    resumed = valve("resume", out, "--yes")
    assert resumed.wait(WAIT_S) == 0, finish(resumed)
    assert _finished_logs(out) == dict.fromkeys(trials, 1)


def _finished_logs(out: Path) -> dict[str, int]:
    count: dict[str, int] = {}
    for path in out.glob("*.mcap"):
        meta = metadata(path)
        if meta.get(record.META_OUTCOME, {}).get("status") == "finished":
            tid = meta[record.META_TRIAL]["trial_id"]
            count[tid] = count.get(tid, 0) + 1
    return count


def test_sigkill_mid_trial_then_recover_and_resume(tmp_path: Path) -> None:
    """Killed while the first trial waits at its grasp prompt (log open, approach and grasp on disk)."""
    out = tmp_path / "s"
    proc = valve("run", HARDWARE, "--sim", "--limit", "2", "--out", out, *SETS, stdin=subprocess.PIPE)
    proc.stdin.write("y\ny\n")  # the plan, the valve position; the grasp prompt then waits
    proc.stdin.flush()
    wait_for(lambda: any(e.get("kind") == "grasp" for e in entries(out)) if out.exists() else False,
             "the grasp prompt", proc)  # fmt: skip
    running = subprocess.run([str(VALVE), "status", str(out), "--json"], capture_output=True, text=True, check=True)
    assert json.loads(running.stdout)["running_pid"] == proc.pid  # the session lock names its holder
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=WAIT_S)
    first, second = json.loads((out / "session.json").read_text())["trials"]
    part = out / f"{first}.mcap.part"
    assert part.is_file() and not (out / f"{first}.mcap").exists()
    status = subprocess.run([str(VALVE), "status", str(out), "--json"], capture_output=True, text=True, check=True)
    rows = {t["trial_id"]: t for t in json.loads(status.stdout)["trials"]}
    assert rows[first]["state"] == "started" and rows[first]["part"] == part.name
    assert rows[second]["state"] == "planned" and json.loads(status.stdout)["running_pid"] is None  # lock released
    prompts = [(e["state"], e["kind"]) for e in entries(out) if e["state"] in ("prompt", "answer")]
    assert prompts[-1] == ("prompt", "grasp")  # the journal shows the prompt that was waiting when it died

    salvaged = subprocess.run([str(VALVE), "recover", str(part)], capture_output=True, text=True)
    assert salvaged.returncode == 0, salvaged.stdout + salvaged.stderr
    recovered = out / f"{first}.recovered.mcap"
    meta = metadata(recovered)  # the seeking reader: a whole file, summary and all
    assert meta[record.META_TRIAL]["trial_id"] == first and meta[record.META_OUTCOME]["status"] == "failed"
    assert part.name in meta[record.META_OUTCOME]["reason"]
    phases = [e["text"] for e in events(recovered) if e["kind"] == record.EVENT_PHASE]
    assert phases == ["approach", "descend", "grasp"]
    part_bytes = part.read_bytes()

    resumed = valve("resume", out, "--yes")
    text = finish(resumed)
    assert resumed.returncode == 0, text
    assert _finished_logs(out) == {first: 1, second: 1}  # each trial exactly once as finished
    assert (out / f"{first}.attempt1.mcap.part").read_bytes() == part_bytes  # moved aside, never deleted
    assert metadata(out / f"{first}.mcap")[record.META_TRIAL]["attempt"] == "2"
    assert [last_state(out, t)["state"] for t in (first, second)] == ["finished", "finished"]


# The handler itself, in this process, with real signals --------------------------------------------


def test_the_first_signal_asks_and_the_second_forces() -> None:
    before = signal.getsignal(signal.SIGINT)
    with Interrupts() as irq:
        assert not irq.requested
        os.kill(os.getpid(), signal.SIGTERM)
        assert irq.requested and irq.name == "SIGTERM" and irq.exit_code == 143
        assert irq.reason() == "interrupted by the operator (SIGTERM)"
        with pytest.raises(ForcedStop):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before  # handlers restored


def test_a_signal_at_a_prompt_interrupts_the_prompt() -> None:
    with Interrupts() as irq:
        with pytest.raises(PromptInterrupted), irq.immediate():
            os.kill(os.getpid(), signal.SIGINT)
        assert irq.requested and irq.name == "SIGINT"
        with pytest.raises(PromptInterrupted), irq.immediate():  # already asked to stop: no waiting
            pass
