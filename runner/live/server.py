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

import ipaddress
import threading
from typing import Any

from runner.live.feed import TRIAL_TOPIC, channel_schemas

INSTALL_HINT = "the live view needs the `live` extra: pip install -e '.[live]' (foxglove-sdk)"
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
SUBPROTOCOL = "foxglove.sdk.v1"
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
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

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
