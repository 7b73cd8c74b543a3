"""The Foxglove WebSocket server of the live view (the official `foxglove-sdk`; the `live` extra).

One channel per topic of the trial log, with the log's topic name, JSON encoding and JSON Schema (bytes
identical to the log's), plus /trial: a client sees what the log holds, so one layout serves both. The
server is the SDK's (`foxglove.start_server`; clients negotiate the `foxglove.sdk.v1` subprotocol); its
channels live in a `foxglove.Context` of their own, so nothing else in the process logs to it.

/trial is latched: when a client subscribes to it, the current trial's metadata is sent again (the SDK's
Python API names clients, not their sinks, so it goes to every subscriber of /trial; the ones already
subscribed get a copy). Each client has the SDK's bounded backlog (`backlog` messages, the oldest dropped
when it fills): a client that does not read loses messages, and the publisher thread never waits for it.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import select
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from runner.live.feed import TRIAL_TOPIC, WAKE_S, channel_schemas

INSTALL_HINT = "the live view needs the `live` extra: pip install -e '.[live]' (foxglove-sdk)"
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
DEFAULT_BACKLOG = 1024  # messages per client (the SDK's default)


class LiveUnavailable(RuntimeError):
    """The live server cannot start (the extra is missing, the port is taken, ...): the message says why."""


def require_sdk() -> Any:
    """The foxglove module, or LiveUnavailable with the install hint."""
    try:
        import foxglove
    except ImportError as exc:
        raise LiveUnavailable(f"{INSTALL_HINT} ({exc})") from None
    return foxglove


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def ws_url(host: str, port: int) -> str:
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


class _Listener:
    """The SDK's ServerListener: notes a subscription to /trial (handled in the publisher thread) and
    keeps the number of clients subscribed to anything."""

    def __init__(self) -> None:
        self.relatch = threading.Event()
        self._subs: dict[int, int] = {}
        self._lock = threading.Lock()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._subs[client.id] = self._subs.get(client.id, 0) + 1
        if channel.topic == TRIAL_TOPIC:
            self.relatch.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            left = self._subs.get(client.id, 0) - 1
            if left > 0:
                self._subs[client.id] = left
            else:
                self._subs.pop(client.id, None)

    @property
    def clients(self) -> int:
        return len(self._subs)


class FoxgloveSink:
    """The feed's sink that publishes on a Foxglove WebSocket server (started here, stopped by close())."""

    def __init__(
        self, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "valve", backlog: int = DEFAULT_BACKLOG
    ) -> None:
        foxglove = require_sdk()
        self.context = foxglove.Context()
        self.listener = _Listener()
        self._latched: tuple[int, bytes] | None = None
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=port, context=self.context, server_listener=self.listener,
                message_backlog_size=backlog,
            )  # fmt: skip
        except Exception as exc:  # the SDK raises a RuntimeError naming the OS error (e.g. the port in use)
            raise LiveUnavailable(f"the live server could not listen on {host}:{port}: {exc}") from None
        self.host = host
        self.port = self.server.port
        self.channels = {
            topic: foxglove.Channel(
                topic, schema=foxglove.Schema(name=name_, encoding="jsonschema", data=schema),
                message_encoding="json", context=self.context,
            )
            for topic, (name_, schema) in channel_schemas().items()
        }  # fmt: skip

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port)

    @property
    def clients(self) -> int:
        return self.listener.clients

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        channel = self.channels.get(topic)
        if channel is None:
            return
        if topic == TRIAL_TOPIC:
            self._latched = (log_time_ns, data)
        channel.log(data, log_time=log_time_ns)

    def tick(self) -> None:
        if self.listener.relatch.is_set():
            self.listener.relatch.clear()
            if self._latched is not None:
                self.channels[TRIAL_TOPIC].log(self._latched[1], log_time=self._latched[0])

    def close(self) -> None:
        self.server.stop()


# The server in a process of its own ---------------------------------------------------------------
#
# What `valve run --live` uses. The SDK's Channel.log holds the GIL while it runs, and inside it waits on
# the server's own locks, which its (normal-priority) network threads hold: on a busy host that stalled a
# real-time 100 Hz loop by milliseconds through the GIL (docs/live.md). So the server, its threads and its
# locks live in a child process; the loop's process hands it the decimated messages through a pipe.
#
# Parent → child, on the child's stdin: frames of <topic index u8, data length u32, log time u64> + data
# (topic index: the order of channel_schemas()). Child → parent, on its stdout: one JSON line when it
# listens ({"ok": true, "port": P} or the error), then {"clients": n} whenever that changes. EOF on stdin:
# the child stops the server and exits.

_FRAME = struct.Struct("<BIQ")
_PENDING_MAX = 1 << 20  # bytes waiting for a full pipe; beyond this new messages are dropped (and counted)
START_TIMEOUT_S = 30.0


class FoxgloveProcessSink:
    """FoxgloveSink's job, in a child process fed through a non-blocking pipe: publish() only appends to a
    buffer, and tick() (once per wake of the feed) hands the buffer to the pipe in one write, or as much of
    it as the pipe takes. A child that falls behind fills the pipe; then messages are dropped, never waited
    for."""

    def __init__(
        self, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "valve", backlog: int = DEFAULT_BACKLOG
    ) -> None:
        require_sdk()
        self._topics = {topic: i for i, topic in enumerate(channel_schemas())}
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        args = json.dumps({"host": host, "port": port, "name": name, "backlog": backlog})
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from runner.live.server import _server_main; _server_main()", args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, cwd=root, start_new_session=True,
        )  # fmt: skip
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._out = self._proc.stdin.fileno()
        self._in = self._proc.stdout
        self._pending = bytearray()
        self.dropped = 0  # messages the pipe had no room for
        self._clients = 0
        self._asked_ns = 0
        reply = self._read_reply(START_TIMEOUT_S)
        if not reply.get("ok"):
            self._stop()
            raise LiveUnavailable(reply.get("error") or f"the live server process exited ({self._proc.poll()})")
        os.set_blocking(self._out, False)
        self.host, self.port = host, int(reply["port"])

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port)

    @property
    def clients(self) -> int:
        return self._clients

    def _read_reply(self, timeout_s: float) -> dict[str, Any]:
        ready, _, _ = select.select([self._in], [], [], timeout_s)
        line = self._in.readline() if ready else b""
        return json.loads(line) if line else {}

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        index = self._topics.get(topic)
        if index is None:
            return
        if len(self._pending) > _PENDING_MAX:
            self.dropped += 1
            return
        self._pending += _FRAME.pack(index, len(data), log_time_ns)
        self._pending += data

    def tick(self) -> None:
        if self._pending:
            try:
                n = os.write(self._out, self._pending)
            except BlockingIOError:
                n = 0
            except OSError:  # the child is gone: the run goes on without the live view
                self.dropped += 1
                n = len(self._pending)
            del self._pending[:n]  # a frame cut by a partial write goes on in the next tick
        now = time.monotonic_ns()
        if now - self._asked_ns < 500_000_000:  # the client count, twice a second (a syscall less per wake)
            return
        self._asked_ns = now
        while select.select([self._in], [], [], 0)[0]:
            line = self._in.readline()
            if not line:
                break
            with contextlib.suppress(ValueError):
                self._clients = int(json.loads(line).get("clients", self._clients))

    def close(self) -> None:
        if self._pending:  # the rest, waiting for the child now that nothing else does
            with contextlib.suppress(OSError):
                os.set_blocking(self._out, True)
                os.write(self._out, self._pending)
        self._stop()

    def _stop(self) -> None:
        with contextlib.suppress(OSError):
            self._proc.stdin.close()  # type: ignore[union-attr]
        try:
            self._proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        with contextlib.suppress(OSError):
            self._in.close()


def _server_main() -> None:
    """The live server process (FoxgloveProcessSink): frames from stdin, replies on stdout."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the session handles Ctrl-C, then closes our stdin
    args = json.loads(sys.argv[1])
    out = sys.stdout

    def reply(**fields: Any) -> None:
        out.write(json.dumps(fields) + "\n")
        out.flush()

    try:
        sink = FoxgloveSink(host=args["host"], port=args["port"], name=args["name"], backlog=args["backlog"])
    except LiveUnavailable as exc:
        reply(ok=False, error=str(exc))
        return
    reply(ok=True, port=sink.port)
    topics = list(channel_schemas())
    fd = sys.stdin.fileno()
    buf = bytearray()
    clients = 0
    try:
        while True:
            if select.select([fd], [], [], WAKE_S)[0]:
                chunk = os.read(fd, 1 << 16)
                if not chunk:  # the parent closed the pipe (or died): done
                    return
                buf += chunk
                pos = 0
                while len(buf) - pos >= _FRAME.size:
                    index, n, log_time_ns = _FRAME.unpack_from(buf, pos)
                    end = pos + _FRAME.size + n
                    if end > len(buf):
                        break
                    sink.publish(topics[index], log_time_ns, bytes(buf[pos + _FRAME.size : end]))
                    pos = end
                del buf[:pos]
            sink.tick()
            if sink.clients != clients:
                clients = sink.clients
                reply(clients=clients)
    finally:
        sink.close()
