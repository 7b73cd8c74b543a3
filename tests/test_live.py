"""The live view (issue 19): the feed, the Foxglove WebSocket server, --live on a real run, replay-live.

The server is the real foxglove-sdk server on 127.0.0.1 (an ephemeral port); the client is the real
`websockets` package speaking ws-protocol (subprotocol foxglove.sdk.v1). The `live` extra is needed
(CI installs it); without it these tests are skipped, except the one that checks the install hint.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import orjson
import pytest
from mcap.reader import make_reader

from protocols import record
from runner.live.feed import TRIAL_TOPIC, Decimator, LiveFeed, channel_schemas

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample" / "A_tx+0_ty+15_r0.mcap"
PROTOCOL = ROOT / "protocols" / "paper-hardware.toml"
# A short wall-clock trial: faster moves (≈ 5 s in all), 1.5 s of correction at 100 Hz.
SHORT = ["--limit", "1", "--set", "controller.duration_s=1.5", "--set", "arm.max_joint_speed_rad_s=1.1",
         "--set", "safety.max_joint_speed_rad_s=1.2"]  # fmt: skip


def _has_sdk() -> bool:
    try:
        import foxglove  # noqa: F401
        import websockets  # noqa: F401
    except ImportError:
        return False
    return True


needs_live = pytest.mark.skipif(not _has_sdk(), reason="the live extra is not installed (pip install -e '.[live]')")


def _valve(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "from runner.cli import main; main()", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)  # fmt: skip


def _live_url(proc: subprocess.Popen, timeout_s: float = 60.0) -> tuple[str, list[str]]:
    """The ws:// URL the command printed (it listens on an ephemeral port), and the lines before it."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"live: (ws://127\.0\.0\.1:\d+)", line)
        if m:
            return m.group(1), lines
    proc.kill()
    raise AssertionError("no live URL printed:\n" + "".join(lines))


def _log_schemas(path: Path) -> dict[str, tuple[str, str, bytes, str]]:
    """topic -> (schema name, schema encoding, schema bytes, message encoding), as the MCAP log has them."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding,
                      summary.schemas[c.schema_id].data, c.message_encoding)
            for c in summary.channels.values()}  # fmt: skip


# The feed -----------------------------------------------------------------------------------------


class _Collect:
    def __init__(self) -> None:
        self.got: list[tuple[str, int, bytes]] = []

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self.got.append((topic, log_time_ns, data))

    def tick(self) -> None:
        pass

    def close(self) -> None:
        pass


class _Stuck(_Collect):
    """A sink that never returns from its first publish until released: a stuck client, at worst."""

    def __init__(self) -> None:
        super().__init__()
        self.release = threading.Event()

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self.release.wait(30.0)


def test_decimator_spaces_data_channels_and_windows_events():
    d = Decimator(50.0)  # 20 ms
    times = [i * 5_000_000 for i in range(200)]  # 1 s at 200 Hz
    sent = [t for t in times if d.admit(record.CONTROLLER_STATE, t)]
    assert len(sent) == 50
    assert all(b - a >= 20_000_000 for a, b in itertools.pairwise(sent))
    # events: a burst goes through whole, up to the rate in any one second
    burst = [d.admit(record.EVENTS, 1_000_000_000 + i) for i in range(60)]
    assert burst == [True] * 50 + [False] * 10
    assert d.admit(record.EVENTS, 2_000_000_001)  # a second later there is room again
    with pytest.raises(ValueError, match="> 0"):
        Decimator(0.0)


def test_feed_decimates_on_the_log_clock_in_time_order():
    sink = _Collect()
    feed = LiveFeed([sink], rate_hz=10.0, clock="log")
    msgs = [(record.CONTROLLER_STATE, 10_000_000 * i, orjson.dumps({"t_s": i * 0.01})) for i in range(300)]
    for m in msgs:
        feed.offer(*m)
    feed.close()
    times = [t for topic, t, _ in sink.got]
    assert times == sorted(times) and len(times) == 30  # 3 s of log time at 10 msg/s
    assert {d for _, _, d in sink.got} <= {d for _, _, d in msgs}  # the log's own bytes, unchanged
    assert feed.stats.offered == 300 and feed.stats.decimated == 270


def test_a_stuck_sink_never_blocks_offer_and_drops_are_counted():
    sink = _Stuck()
    feed = LiveFeed([sink], queue_size=100)
    t0 = time.perf_counter()
    for i in range(10_000):
        feed.offer(record.LOOP_TIMING, i, b'{"t_s":0.0}')
    elapsed = time.perf_counter() - t0
    # the publisher took at most one batch before it stuck; the rest stayed queued or was dropped
    assert feed.stats.dropped >= 10_000 - 2 * 100
    assert feed.pending <= 100
    assert elapsed < 5.0  # not a speed check: a blocking offer would wait for the sink's 30 s
    sink.release.set()
    feed.close()


def test_feed_counts_overruns_and_sensor_loss_from_every_message():
    feed = LiveFeed([_Collect()], rate_hz=1.0)  # almost everything decimated: the counts still see it all
    feed.attach(type("Log", (), {})(), {"trial_id": "T"})
    for i in range(100):
        over = i % 10 == 0
        feed.offer(record.LOOP_TIMING, i, orjson.dumps({"t_s": i * 0.01, "tick": i, "overrun": over}))
    for seq in [*range(1, 51), *range(56, 101)]:  # 5 records lost in the middle
        feed.offer(record.FT_WRENCH, seq * 1_000_000, orjson.dumps({"t_s": 0.0, "rdt_sequence": seq}))
        if seq % 20 == 0:
            time.sleep(0.03)  # several batches: the loss is counted across them too
    feed.close()
    st = feed.stats
    assert (st.ticks, st.overruns) == (100, 10)
    assert (st.wrench, st.wrench_lost) == (95, 5)
    assert st.last_t_s == pytest.approx(0.99)


def test_the_tap_sees_exactly_the_logs_bytes(tmp_path):
    import hashlib

    from runner.log.writer import ProcessTrialLog, TrialLog

    protocol_json = "{}"
    args = {"trial_meta": {"trial_id": "t"}, "protocol_json": protocol_json,
            "protocol_sha256": hashlib.sha256(protocol_json.encode()).hexdigest()}  # fmt: skip
    for cls in (TrialLog, ProcessTrialLog):
        path = tmp_path / f"{cls.__name__}.mcap"
        tapped: list[tuple[str, int, bytes]] = []
        log = cls(path, **args)
        log.tap = lambda *m, _t=tapped: _t.append(m)
        for i in range(50):
            log.write(record.LOOP_TIMING, 1_000 + i, {"t_s": i * 0.01, "tick": i, "period_s": 0.01, "compute_s": 0.0,
                                                     "lateness_s": 0.0, "overrun": False})  # fmt: skip
            log.event(2_000 + i, i * 0.01, record.EVENT_MESSAGE, "", f"e{i}")
        log.finish({"status": "finished"})
        with open(path, "rb") as f:
            written = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in make_reader(f).iter_messages(
                log_time_order=False)]  # fmt: skip
        assert sorted(tapped) == sorted(written) and len(tapped) == 100


def test_the_live_channels_are_the_logs_topics_and_schemas():
    schemas = channel_schemas()
    logged = _log_schemas(SAMPLE)
    assert set(schemas) == set(record.TOPICS) | {TRIAL_TOPIC}
    for topic, (name, _, data, encoding) in logged.items():
        assert schemas[topic] == (name, data) and encoding == record.MESSAGE_ENCODING
    trial = json.loads(schemas[TRIAL_TOPIC][1])
    assert set(record.TRIAL_KEYS) <= set(trial["properties"])


def test_live_trials_run_in_this_process_not_a_pool(tmp_path):
    from protocols.schema import load_protocol
    from runner.lab.devices import RigSpec, SimRig
    from runner.lab.operator import AutoOperator
    from runner.lab.session import SessionRunner, _Inline, _Pool, create_session

    protocol = load_protocol(PROTOCOL, [])
    trials = protocol.trials()[:2]
    session = create_session(tmp_path / "s", protocol, trials, RigSpec())
    try:
        def runner(on_log):
            return SessionRunner(session, protocol, SimRig(protocol), AutoOperator(), jobs=2, on_log=on_log)

        assert isinstance(runner(None)._executor(trials), _Pool)
        assert isinstance(runner(lambda log, meta: None)._executor(trials), _Inline)
    finally:
        session.close()


def test_live_without_the_extra_says_how_to_install(monkeypatch):
    from typer.testing import CliRunner

    from runner.cli import app

    monkeypatch.setitem(sys.modules, "foxglove", None)  # `import foxglove` now raises ImportError
    result = CliRunner().invoke(app, ["replay-live", str(SAMPLE), "--no-wait"])
    assert result.exit_code == 2
    assert "pip install -e '.[live]'" in result.output
    assert "Traceback" not in result.output


def test_a_host_that_is_not_loopback_is_warned_about(capsys):
    from runner.cli.live import LiveOptions, check_live
    from runner.live.server import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.7")
    if _has_sdk():
        check_live(LiveOptions(live=True, host="192.0.2.7"))  # checks only: nothing listens
        assert "open to that network" in capsys.readouterr().out


# The server and a real client ---------------------------------------------------------------------


async def _read_topics(url: str, topics: list[str], n: int, timeout_s: float) -> tuple[dict, dict, list]:
    from runner.live.client import connect, handshake, parse_message_data, subscribe

    got: list[tuple[str, int, bytes]] = []
    async with await connect(url) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        info, channels = await handshake(ws, set(record.TOPICS) | {TRIAL_TOPIC})
        subs = await subscribe(ws, channels, topics)

        async def read() -> None:
            while sum(t == topics[0] for t, _, _ in got) < n:
                frame = await ws.recv()
                if isinstance(frame, bytes):
                    sub, t, data = parse_message_data(frame)
                    got.append((subs[sub], t, data))

        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(read(), timeout_s)
    return info, channels, got


@needs_live
def test_live_run_streams_the_trial_to_a_websocket_client(tmp_path):
    out = tmp_path / "session"
    proc = _valve("run", str(PROTOCOL), "--sim", "--realtime", "--yes", "--out", str(out), "--live",
                  "--live-port", "0", *SHORT)  # fmt: skip
    try:
        url, _ = _live_url(proc)
        info, channels, got = asyncio.run(_read_topics(url, [record.CONTROLLER_STATE, TRIAL_TOPIC, record.EVENTS],
                                                       20, 90.0))  # fmt: skip
        output = proc.communicate(timeout=120)[0]
    finally:
        proc.kill()
    assert proc.returncode == 0, output
    assert info["op"] == "serverInfo" and info["name"] == "valve"
    # the channels are the log's: topic names, JSON encoding, the JSON Schemas byte for byte
    log_path = out / "A_tx+0_ty-15_r0.mcap"
    for topic, (name, schema_encoding, schema, encoding) in _log_schemas(log_path).items():
        c = channels[topic]
        assert (c["schemaName"], c["schemaEncoding"], c["schema"].encode(), c["encoding"]) == (
            name, schema_encoding, schema, encoding)  # fmt: skip
    states = [(t, orjson.loads(d)) for topic, t, d in got if topic == record.CONTROLLER_STATE]
    assert len(states) >= 20
    fields = set(record.TOPICS[record.CONTROLLER_STATE].fields)
    assert all(set(m) == fields for _, m in states)
    stamps, t_s = [t for t, _ in states], [m["t_s"] for _, m in states]
    assert stamps == sorted(stamps) and t_s == sorted(t_s) and len(set(t_s)) == len(t_s)
    # each one is a message of the log, at its log time, as the log encoded it
    with open(log_path, "rb") as f:
        logged = {(m.log_time, bytes(m.data)) for _, c, m in make_reader(f).iter_messages(
            topics=[record.CONTROLLER_STATE])}  # fmt: skip
    assert {(t, d) for topic, t, d in got if topic == record.CONTROLLER_STATE} <= logged
    # decimated: ≤ 50 a second of log time (and so of wall time, on the wall clock)
    assert (stamps[-1] - stamps[0]) * 1e-9 >= (len(stamps) - 1) / 50.0 - 1e-6
    trial = [orjson.loads(d) for topic, _, d in got if topic == TRIAL_TOPIC]
    assert trial and trial[0]["trial_id"] == "A_tx+0_ty-15_r0" and trial[0]["driver"] == "sim"
    events = [orjson.loads(d) for topic, _, d in got if topic == record.EVENTS]
    assert any(e["kind"] == record.EVENT_PHASE and e["text"] == "correct" for e in events)


@needs_live
def test_trial_start_a_safety_trip_and_the_end_reach_events_as_they_happen(tmp_path):
    """A trial that trips (max_torque_nm below the contact torque): the client sees, on /events, the trial
    start, its phases, the trip (kind "safety", with the reason) and the trial's end, while the run goes on."""
    from runner.live.client import connect, handshake, parse_message_data, subscribe

    proc = _valve("run", str(PROTOCOL), "--sim", "--realtime", "--yes", "--out", str(tmp_path / "s"), "--live",
                  "--live-port", "0", "--set", "safety.max_torque_nm=0.05", *SHORT)  # fmt: skip
    events: list[dict] = []

    async def read() -> None:
        async with await connect(url) as ws:
            _, channels = await handshake(ws, {record.EVENTS})
            await subscribe(ws, channels, [record.EVENTS])
            while not any(e["text"].endswith("aborted") or " aborted: " in e["text"] for e in events):
                frame = await asyncio.wait_for(ws.recv(), 60.0)
                if isinstance(frame, bytes):
                    events.append(orjson.loads(parse_message_data(frame)[2]))

    try:
        url, _ = _live_url(proc)
        asyncio.run(read())
        output = proc.communicate(timeout=120)[0]
    finally:
        proc.kill()
    assert proc.returncode == 1, output  # a trial that did not finish
    texts = [(e["kind"], e["text"]) for e in events]
    assert (record.EVENT_MESSAGE, "trial A_tx+0_ty-15_r0 started (1 of 1)") in texts
    assert (record.EVENT_PHASE, "approach") in texts
    trips = [t for k, t in texts if k == record.EVENT_SAFETY]
    assert any("exceeds max_torque_nm" in t for t in trips), texts
    assert texts[-1][0] == record.EVENT_SAFETY and texts[-1][1].startswith("trial A_tx+0_ty-15_r0 aborted: torque")
    assert texts.index((record.EVENT_PHASE, "approach")) < texts.index(next(x for x in texts if x[0] == "safety"))


@needs_live
def test_trial_metadata_is_latched_for_a_client_that_comes_later():
    from runner.live.server import FoxgloveSink

    sink = FoxgloveSink(port=0)
    feed = LiveFeed([sink])
    try:
        feed.attach(type("Log", (), {})(), {"trial_id": "B_tx+0_ty+5_r0", "driver": "sim"})
        time.sleep(0.2)  # published before anyone listened
        url = f"ws://127.0.0.1:{sink.port}"
        _, _, got = asyncio.run(_read_topics(url, [TRIAL_TOPIC], 1, 10.0))
    finally:
        feed.close()
    assert [orjson.loads(d)["trial_id"] for _, _, d in got] == ["B_tx+0_ty+5_r0"]


@needs_live
def test_a_client_that_never_reads_does_not_slow_the_loop(tmp_path):
    """A client subscribes to every channel, then never reads, over a small receive buffer; the feed is not
    decimated and the sensor streams 50 samples a tick, so its socket and then its backlog at the server
    fill within the trial. The loop keeps its period (its overrun count stays at an idle run's), and the
    stuck client, when it finally reads, has lost messages (the server dropped them, the loop did not wait)."""
    import websockets

    from runner.lab.session import log_outcome

    out = tmp_path / "session"
    proc = _valve("run", str(PROTOCOL), "--sim", "--realtime", "--yes", "--out", str(out), "--live",
                  "--live-port", "0", "--live-rate", "100000", "--set", "sim.sensor_rate_hz=5000", *SHORT)  # fmt: skip
    received = 0
    try:
        url, _ = _live_url(proc)
        port = int(url.rsplit(":", 1)[1])

        async def stuck() -> int:
            from runner.live.client import handshake, subscribe

            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.connect(("127.0.0.1", port))
            async with websockets.connect(url, sock=sock, subprotocols=["foxglove.sdk.v1"], max_queue=1,
                                          max_size=None) as ws:  # fmt: skip
                _, channels = await handshake(ws, set(record.TOPICS) | {TRIAL_TOPIC})
                await subscribe(ws, channels)
                while proc.poll() is None:  # never reads while the trial runs
                    await asyncio.sleep(0.1)
                n = 0
                with contextlib.suppress(Exception):
                    while True:
                        await asyncio.wait_for(ws.recv(), 1.0)
                        n += 1
                return n

        received = asyncio.run(stuck())
        output = proc.communicate(timeout=120)[0]
    finally:
        proc.kill()
    assert proc.returncode == 0, output
    log = out / "A_tx+0_ty-15_r0.mcap"
    _, _, outcome = log_outcome(log)
    assert outcome["status"] == "finished"
    ticks, overruns = int(outcome["ticks"]), int(outcome["overruns"])
    with open(log, "rb") as f:
        logged = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
    assert received < logged  # messages were dropped on the way to the stuck client
    # A loop that waited for the client would stall until it read (never, here): the trial would hang or trip
    # on its overrun streak. A busy shared host alone costs a handful of overruns; 5 % is far from both.
    assert overruns <= max(5, ticks // 20), f"{overruns} overruns in {ticks} ticks"


@needs_live
def test_replay_live_streams_a_shipped_sample_log():
    proc = _valve("replay-live", str(SAMPLE), "--speed", "0", "--live-port", "0", "--hold", "2")
    try:
        url, _ = _live_url(proc)
        with open(SAMPLE, "rb") as f:
            reader = make_reader(f)
            logged = [(m.log_time, bytes(m.data)) for _, c, m in reader.iter_messages(topics=[record.CONTROLLER_STATE])]
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}[record.META_TRIAL]
        _, _, got = asyncio.run(_read_topics(url, [record.CONTROLLER_STATE, TRIAL_TOPIC], len(logged), 60.0))
        output = proc.communicate(timeout=60)[0]
    finally:
        proc.kill()
    assert proc.returncode == 0, output
    # the sample is 10 Hz: nothing to decimate; every state arrives, in order, as logged
    assert [(t, d) for topic, t, d in got if topic == record.CONTROLLER_STATE] == logged
    trial = [orjson.loads(d) for topic, _, d in got if topic == TRIAL_TOPIC]
    assert trial and all(m == meta for m in trial)  # latched: sent again when /trial's subscription came in
    assert "done:" in output


@needs_live
def test_replay_live_refuses_what_is_not_a_trial_log(tmp_path):
    from typer.testing import CliRunner

    from runner.cli import app

    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap")
    result = CliRunner().invoke(app, ["replay-live", str(bad), "--no-wait"])
    assert result.exit_code == 2 and "not a readable MCAP log" in result.output and "Traceback" not in result.output


# The terminal panel -------------------------------------------------------------------------------


def _run_in_pty(args: list[str], cols: int = 100, rows: int = 40, timeout_s: float = 120.0) -> tuple[int, str, float]:
    """`valve ARGS` on a real pseudo-terminal (stdin, stdout and stderr): (exit code, all it wrote, wall s)."""
    import os
    import pty
    import struct
    import termios
    from fcntl import ioctl

    master, slave = pty.openpty()
    ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
    env = {**os.environ, "TERM": "xterm-256color", "COLUMNS": str(cols), "LINES": str(rows)}
    env.pop("NO_COLOR", None)
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-c", "from runner.cli import main; main()", *args], cwd=ROOT,
                            stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True)  # fmt: skip
    os.close(slave)
    chunks: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the process closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    code = proc.wait(10.0)
    os.close(master)
    return code, b"".join(chunks).decode("utf-8", "replace"), time.monotonic() - t0


def test_the_panel_shows_on_a_terminal_and_piped_output_stays_one_line_per_trial(tmp_path):
    args = ["run", str(PROTOCOL), "--sim", "--realtime", "--yes", *SHORT]
    code, screen, wall_s = _run_in_pty([*args, "--out", str(tmp_path / "tty")])
    assert code == 0, screen
    raw, screen = screen, re.sub(r"\x1b\[[0-9;]*m", "", screen)  # the text without its colours
    # the panel: the trial, k of N, its phase, the angles, the loop, the last event
    assert "trial A_tx+0_ty-15_r0 (1 of 1)" in screen and "phase correct" in screen
    assert re.search(r"θx / θy +[+-]\d+\.\d{3}° / [+-]\d+\.\d{3}°", screen)
    assert re.search(r"loop +\d+ overrun\(s\) in \d+ ticks", screen) and "last event" in screen
    # redrawn in place (cursor up, erase line), at most 10 times a second
    assert "\x1b[1A" in raw and "\x1b[2K" in raw
    frames = screen.count("last event")
    assert 3 <= frames <= 10 * wall_s + 3
    # the session's own lines are there as well, above the panel
    assert "A_tx+0_ty-15_r0 finished" in screen
    piped = _valve(*args, "--out", str(tmp_path / "pipe"))
    out = piped.communicate(timeout=120)[0]
    assert piped.returncode == 0, out
    assert "θx / θy" not in out and "\x1b[" not in out
    assert [line.split()[0] for line in out.splitlines() if "A_tx+0_ty-15_r0" in line and "│" not in line] == [
        "▶", "A_tx+0_ty-15_r0"]  # fmt: skip  (the start line and the end line, as before the panel)


# The layout ---------------------------------------------------------------------------------------


def test_the_layout_plots_fields_the_record_has():
    """docs/foxglove/valve-layout.json: a layout Foxglove and Lichtblick import (their validateLayoutData:
    configById, globalVariables, playbackConfig.speed; every panel of the mosaic configured), whose every
    message path names a topic and a field of the record format (a number path is a reference line)."""
    layout = json.loads((ROOT / "docs" / "foxglove" / "valve-layout.json").read_text(encoding="utf-8"))
    assert isinstance(layout["configById"], dict) and isinstance(layout["globalVariables"], dict)
    assert isinstance(layout["playbackConfig"]["speed"], float | int)

    def leaves(node):
        return [node] if isinstance(node, str) else [*leaves(node["first"]), *leaves(node["second"])]

    panels = leaves(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"])
    assert {p.split("!")[0] for p in panels} == {"Plot", "StateTransitions", "RawMessages"}
    paths = []
    for config in layout["configById"].values():
        paths += [p["value"] for p in config.get("paths", [])]
        paths += [config[k]["value"] for k in ("xAxisPath",) if k in config]
        paths += [config["topicPath"]] if "topicPath" in config else []
    fields = {t: set(topic.fields) for t, topic in record.TOPICS.items()}
    for value in paths:
        with contextlib.suppress(ValueError):
            float(value)
            continue  # a reference line
        m = re.fullmatch(r"(/[a-z_/]+?)(?:\.([a-zA-Z_]+)(?:\[\d\])?)?", value)
        assert m, value
        topic, field = m.groups()
        if topic == TRIAL_TOPIC:
            continue
        assert topic in fields, value
        assert field is None or field in fields[topic], value
    wanted = {"/controller/state.tau_x_nm", "/controller/state.tau_y_nm", "/controller/state.tilt_x_deg",
              "/controller/state.tilt_y_deg", "/controller/state.V", "/controller/state.tau_radius_filtered_nm",
              "/robot/joint_state.qd_rad_s[6]", "/events.text"}  # fmt: skip
    assert wanted <= set(paths)
