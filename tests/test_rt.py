"""SCHED_FIFO for the time-keeping threads (drivers/rt.py): who gets which priority, and what does not.

Where the host does not permit SCHED_FIFO (no root, no CAP_SYS_NICE) the tests that need it are skipped
and the ones that check the refusal run instead. Nothing here times anything.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader

from drivers import rt
from drivers.kortex import KortexConfig, _Periodic
from drivers.netft import NetFTReader
from drivers.sim.netft_server import SimNetFTServer
from protocols import record
from protocols.schema import load_protocol
from runner.lab.devices import HardwareRig, RigSpec, SimRig
from runner.lab.session import TrialJob, execute_trial, trial_meta
from runner.trial.loop import GIL_SWITCH_INTERVAL_S, wall_clock_loop

LOOPBACK = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[1]
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"


def _permitted() -> bool:
    """Whether this host lets a thread take SCHED_FIFO (tried on a scratch thread)."""
    if not rt.supported():
        return False
    out: list[bool] = []
    t = threading.Thread(target=lambda: out.append(rt.make_current_thread_fifo(1)))
    t.start()
    t.join()
    return out[0]


PERMITTED = _permitted()
needs_rt = pytest.mark.skipif(not PERMITTED, reason="SCHED_FIFO not permitted on this host (root or CAP_SYS_NICE)")


def _policy_of_current_thread() -> tuple[int, int]:
    return rt.thread_policy(threading.get_native_id())


def test_the_ladder_puts_the_arm_stream_over_the_sensor_over_the_loop() -> None:
    assert rt.PRIORITY_ARM_STREAM > rt.PRIORITY_SENSOR > rt.PRIORITY_LOOP >= 1
    assert rt.PRIORITY_ARM_STREAM <= 99


@needs_rt
def test_fifo_while_sets_and_restores_the_calling_thread_only() -> None:
    before = _policy_of_current_thread()
    seen_by_other: list[tuple[int, int]] = []
    other = threading.Thread(target=lambda: seen_by_other.append(_policy_of_current_thread()))
    with rt.fifo_while(rt.PRIORITY_LOOP) as granted:
        assert granted is True
        assert _policy_of_current_thread() == (os.SCHED_FIFO, rt.PRIORITY_LOOP)
        # A process started inside begins under the default scheduler (SCHED_RESET_ON_FORK).
        child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                               capture_output=True, text=True, check=True)  # fmt: skip
        assert int(child.stdout) == os.SCHED_OTHER
        other.start()  # so does a thread: only the threads that ask run real-time
        other.join()
    assert seen_by_other == [(os.SCHED_OTHER, 0)]
    assert _policy_of_current_thread() == before


@pytest.mark.skipif(PERMITTED or not rt.supported(), reason="SCHED_FIFO is permitted here")
def test_fifo_while_says_so_when_not_permitted() -> None:
    before = _policy_of_current_thread()
    with rt.fifo_while(rt.PRIORITY_LOOP) as granted:
        assert granted is False
        assert _policy_of_current_thread() == before


@pytest.mark.parametrize("rt_priority", [None, rt.PRIORITY_SENSOR])
def test_reader_receiver_thread_takes_the_priority_it_is_given(rt_priority) -> None:
    with (
        SimNetFTServer(LOOPBACK, 0, rate_hz=1000.0) as box,
        NetFTReader(LOOPBACK, port=box.port, http_port=box.http_port, rt_priority=rt_priority) as reader,
    ):
        assert reader.receiver_native_id is not None
        policy = rt.thread_policy(reader.receiver_native_id)
    if rt_priority is None:
        assert reader.rt_granted is None
        assert policy == (os.SCHED_OTHER, 0)
    elif PERMITTED:
        assert reader.rt_granted is True
        assert policy == (os.SCHED_FIFO, rt.PRIORITY_SENSOR)
    else:
        assert reader.rt_granted is False
        assert policy == (os.SCHED_OTHER, 0)


@pytest.mark.parametrize("bad", [0, 100, -5])
def test_priorities_outside_1_to_99_are_refused_by_name(bad) -> None:
    with pytest.raises(ValueError, match="rt_priority"):
        NetFTReader(LOOPBACK, rt_priority=bad)
    with pytest.raises(ValueError, match="rt_priority"):
        KortexConfig(rt_priority=bad)


@needs_rt
def test_arm_stream_thread_runs_at_its_priority() -> None:
    seen: list[tuple[int, int]] = []

    def step() -> bool:
        seen.append(_policy_of_current_thread())
        return False  # one step, then the thread ends

    stream = _Periodic("kortex-test", 0.001, step, on_crash=lambda exc: None, rt_priority=rt.PRIORITY_ARM_STREAM)
    stream.start()
    stream._thread.join(5.0)
    assert stream.rt_granted is True
    assert seen == [(os.SCHED_FIFO, rt.PRIORITY_ARM_STREAM)]


def test_rigs_ask_for_the_ladder_only_when_told_to() -> None:
    protocol = load_protocol(HARDWARE)
    on = HardwareRig(RigSpec(driver="hardware", sensor="netft", robot_host=LOOPBACK, netft_host=LOOPBACK), protocol)
    off = HardwareRig(RigSpec(driver="hardware", sensor="netft", robot_host=LOOPBACK, netft_host=LOOPBACK,
                              rt_priority=False), protocol)  # fmt: skip
    assert on.kortex_config().rt_priority == rt.PRIORITY_ARM_STREAM
    assert off.kortex_config().rt_priority is None
    # The simulated clock keeps no deadlines: its loop never asks, whatever the spec says.
    trial = protocol.trials()[0]
    assert SimRig(protocol, rt_priority=True).trial_devices(trial).rt_priority is False
    assert SimRig(protocol, realtime=True, rt_priority=True).trial_devices(trial).rt_priority is True


def test_wall_clock_loop_freezes_the_heap_shortens_the_gil_interval_and_restores_both() -> None:
    import gc

    before = sys.getswitchinterval()
    with wall_clock_loop(rt_priority=False) as granted:
        assert granted is None
        assert gc.get_freeze_count() > 0
        assert sys.getswitchinterval() == pytest.approx(min(before, GIL_SWITCH_INTERVAL_S))
    assert gc.get_freeze_count() == 0
    assert sys.getswitchinterval() == before


@pytest.mark.parametrize("rt_priority", [True, False])
def test_a_wall_clock_trial_logs_how_its_loop_was_scheduled(tmp_path: Path, rt_priority: bool) -> None:
    protocol = load_protocol(HARDWARE, ["controller.duration_s=0.3", "controller.rate_hz=50"])
    trial = protocol.trials()[0]
    rig = SimRig(protocol, realtime=True, rt_priority=rt_priority)
    job = TrialJob(protocol, trial, str(tmp_path), trial_meta(protocol, trial, "sim"))
    result = execute_trial(job, rig.trial_devices(trial), stop_requested=lambda: False, stop_reason=None,
                           confirm=None)  # fmt: skip
    assert result.status == "finished", result.reason
    with open(tmp_path / f"{trial.trial_id}.mcap", "rb") as f:
        texts = [m.data.decode() for _, ch, m in make_reader(f).iter_messages(topics=[record.EVENTS])]
    loop_lines = [t for t in texts if "loop thread" in t]
    if not rt_priority:
        assert loop_lines == []
    elif PERMITTED:
        assert len(loop_lines) == 1 and f"SCHED_FIFO {rt.PRIORITY_LOOP}" in loop_lines[0]
    else:
        assert len(loop_lines) == 1 and "not permitted" in loop_lines[0]
    assert _policy_of_current_thread()[0] == os.SCHED_OTHER  # the test's thread is given back its policy


@pytest.mark.skipif(not rt.supported(), reason="Linux only")
def test_giving_the_policy_back_keeps_reset_on_fork_and_never_raises(monkeypatch, caplog) -> None:
    """Linux lets a thread granted SCHED_FIFO by an rtprio limit (no CAP_SYS_NICE) set SCHED_RESET_ON_FORK
    but not clear it: the restore must keep the flag, and a refused restore is logged, not raised (it
    runs after the trial, on the way out)."""
    flag = os.SCHED_RESET_ON_FORK
    calls: list[int] = []
    state = {"policy": os.SCHED_OTHER}

    def fake_set(pid, policy, param):
        calls.append(policy)
        if state["policy"] & flag and not policy & flag:
            raise PermissionError(1, "Operation not permitted")  # the kernel's rule for unprivileged threads
        state["policy"] = policy

    monkeypatch.setattr(os, "sched_setscheduler", fake_set)
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: state["policy"])
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(0))
    with rt.fifo_while(rt.PRIORITY_LOOP) as granted:
        assert granted is True
    assert calls == [os.SCHED_FIFO | flag, os.SCHED_OTHER | flag]
    assert state["policy"] == os.SCHED_OTHER | flag

    def refuse(pid, policy, param):
        if policy & ~flag == os.SCHED_OTHER:
            raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with rt.fifo_while(rt.PRIORITY_LOOP) as granted:
        assert granted is True
    assert "could not give the thread back" in caplog.text
