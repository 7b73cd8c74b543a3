"""The live feed: what a trial logs, offered to the live view without ever making the loop wait.

The loop's side is `LiveFeed.offer(topic, log_time_ns, data)`, the log writer's tap (runner.log.writer): the
message's encoded bytes (the log's own) go on its channel's bounded queue, and when that is full the message
is dropped and counted. Nothing else happens in the loop's thread. A publisher thread wakes every `wake_s`,
drains the queues, keeps the counts the terminal panel shows (overruns, sensor rate and loss: these see
every message), decimates each channel and hands what passes to the sinks (the Foxglove server, the panel),
each channel in time order. A sink that is slow or stuck holds up this thread only: the queues then fill
and drop.

Decimation, per channel, at most `rate_hz` messages per second:
- data channels, `clock="wall"` (a run, on either clock): the time is the wall clock at the drain, so a
  client never gets more than rate_hz a second; of what a channel queued since the last drain, the newest
  message goes when 1/rate_hz has passed since the channel last sent (a live view wants the latest);
- data channels, `clock="log"` (`valve replay-live`, which paces the log itself): each message on its own
  log time, the first after each interval (at --speed X a client gets up to X·rate_hz a second);
- /events and /trial: every message goes, unless rate_hz of them went out in the last second (events come
  in small bursts, a phase change, a prompt, and each one matters).
What is sent is always a message of the log, byte for byte, at its log time.

The publisher runs under SCHED_FIFO just below the trial's loop (`rt_priority`, when permitted, as the
loop is): the ladder of drivers/rt.py ranks threads for the CPU, not for the GIL, and a normal-priority
thread of the loop's process that is descheduled while it holds the GIL (a busy machine) would stall the
real-time loop until it ran again. Under SCHED_FIFO it is not descheduled for normal processes, and it
hands the GIL over within the switch interval (0.5 ms in a wall-clock trial) when the loop wakes. So that
the hand-over is rarely needed at all, it drains right after a tick of the loop has ended (the tick's
/loop/timing message, the last it writes, wakes it), while the loop sleeps, and its work is per channel,
not per message. Measured, a drain at a random time delayed the 100 Hz loop's next tick in ~1.5 % of the
ticks by the length of the drain (p99 period error 0.015–0.023 against 0.001 without the view).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Protocol

import orjson

from drivers import rt
from protocols import record

_log = logging.getLogger(__name__)

TRIAL_TOPIC = "/trial"  # the current trial's metadata (the log's "trial" record), latched by the server
DEFAULT_RATE_HZ = 50.0
DEFAULT_QUEUE = 1 << 14  # messages: ~2 s of a 1 kHz loop with a 7 kHz sensor, should the publisher stall
WAKE_S = 0.02  # the publisher's period: 1/DEFAULT_RATE_HZ (fewer wakes, fewer GIL hand-overs with the loop)
PRIORITY_PUBLISHER = rt.PRIORITY_LOOP - 10  # below the loop, which preempts it for the CPU (drivers/rt.py)
_UNDECIMATED = (record.EVENTS, TRIAL_TOPIC)  # rate-limited by a window, not an interval
_OVERRUN_TRUE = b'"overrun":true'  # orjson's compact form, as the log writes it
_RDT_SEQUENCE = b'"rdt_sequence":'


class Sink(Protocol):
    """Where the publisher thread sends the decimated messages."""

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None: ...

    def tick(self) -> None: ...  # once per wake, after the batch (e.g. re-send what is latched)

    def close(self) -> None: ...


def trial_schema() -> dict:
    """The /trial channel's JSON Schema: the log's "trial" metadata record, every value a string."""
    keys = (*record.TRIAL_KEYS, *record.RUN_KEYS)
    return {
        "title": "valve.Trial",
        "description": "The current trial's metadata, as the log's \"trial\" record (latched: sent to each new client)",
        "type": "object",
        "properties": {k: {"type": "string"} for k in keys},
        "additionalProperties": {"type": "string"},
        "required": ["trial_id"],
    }


def channel_schemas() -> dict[str, tuple[str, bytes]]:
    """topic -> (schema name, JSON Schema bytes): the log's topics exactly as the writer registers them
    (record.TOPICS, so a field the record gains is on the live channel too), then /trial."""
    out = {t.name: (t.schema_name, orjson.dumps(t.json_schema())) for t in record.TOPICS.values()}
    schema = trial_schema()
    out[TRIAL_TOPIC] = (schema["title"], orjson.dumps(schema))
    return out


def encode_event(t_s: float, kind: str, phase: str, text: str) -> bytes:
    """An /events message, as the log encodes it."""
    return orjson.dumps({"t_s": t_s, "kind": kind, "phase": phase, "text": text})


@dataclass
class FeedStats:
    """Counts over every message offered (before decimation), kept by the publisher thread."""

    offered: int = 0
    dropped: int = 0  # the queue was full: the publisher (or a sink) is behind
    sent: dict[str, int] = field(default_factory=dict)  # per channel, after decimation
    decimated: int = 0
    ticks: int = 0  # /loop/timing messages of the current trial
    overruns: int = 0  # of them, overrun: true
    wrench: int = 0  # /ft/wrench messages of the current trial
    wrench_lost: int = 0  # gaps in their rdt_sequence
    wrench_rate_hz: float = 0.0  # over about the last second of log time
    last_t_s: float = 0.0  # the newest t_s seen (the trial's clock)
    _last_seq: int | None = None
    _rate_marks: collections.deque = field(default_factory=lambda: collections.deque(maxlen=256))

    def new_trial(self) -> None:
        self.ticks = self.overruns = self.wrench = self.wrench_lost = 0
        self.wrench_rate_hz = self.last_t_s = 0.0
        self._last_seq = None
        self._rate_marks.clear()


def _rdt_sequence(data: bytes) -> int | None:
    i = data.find(_RDT_SEQUENCE)
    if i < 0:
        return None
    j = i + len(_RDT_SEQUENCE)
    k = j
    while k < len(data) and data[k : k + 1].isdigit():
        k += 1
    return int(data[j:k]) if k > j else None


def _t_s(data: bytes) -> float | None:
    if not data.startswith(b'{"t_s":'):
        return None
    end = data.find(b",", 7)
    try:
        return float(data[7:end])
    except ValueError:
        return None


class Decimator:
    """Per channel: may this message go out at time `now_ns`? (see the module doc)"""

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz > 0:
            raise ValueError(f"the live rate must be > 0 messages/s, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.interval_ns = round(1e9 / rate_hz)
        self._last: dict[str, int] = {}
        self._window: dict[str, collections.deque[int]] = {}

    def admit(self, topic: str, now_ns: int) -> bool:
        if topic in _UNDECIMATED:
            window = self._window.get(topic)
            if window is None:
                window = self._window[topic] = collections.deque()
            while window and now_ns - window[0] >= 1_000_000_000:
                window.popleft()
            if len(window) >= self.rate_hz:
                return False
            window.append(now_ns)
            return True
        last = self._last.get(topic)
        if last is not None and now_ns - last < self.interval_ns:
            return False
        self._last[topic] = now_ns
        return True


class LiveFeed:
    """The bounded queue and the publisher thread between the trial's log and the live view's sinks."""

    def __init__(
        self,
        sinks: Iterable[Sink],
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        queue_size: int = DEFAULT_QUEUE,
        clock: str = "wall",
        wake_s: float = WAKE_S,
        rt_priority: int | None = None,
    ) -> None:
        if clock not in ("wall", "log"):
            raise ValueError(f"clock must be 'wall' or 'log', got {clock!r}")
        self.sinks = list(sinks)
        self.decimator = Decimator(rate_hz)
        self.stats = FeedStats()
        self.queue_size = queue_size
        # One bounded queue per channel, so that the drain works per channel, not per message (the 7 kHz
        # sensor's 70 samples a 10 ms batch cost two reads); in the order their channels first appeared.
        self._queues: dict[str, collections.deque[tuple[int, bytes]]] = {}
        self._by_log_time = clock == "log"
        self._wake_s = min(wake_s, 1.0 / rate_hz)  # a faster rate needs a drain at least as often
        self._rt_priority = rt_priority
        self.rt_granted: bool | None = None  # the publisher under SCHED_FIFO (None: not asked for)
        self._stop = threading.Event()
        # The end of a loop tick (its /loop/timing message is the tick's last): the publisher drains right
        # after it, while the loop sleeps, so that the two rarely want the GIL at once.
        self._tick_end = threading.Event()
        self._want_tick_end = False
        self._lock = threading.Lock()  # one drain at a time (the thread's, or close()'s last one)
        self._thread = threading.Thread(target=self._run, name="live-publisher", daemon=True)
        self._thread.start()

    # -- the loop's side ------------------------------------------------------------------------
    def offer(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Queue one message for the live view, or drop it when its channel's queue is full. Never blocks."""
        q = self._queues.get(topic)
        if q is None:
            q = self._queues.setdefault(topic, collections.deque())
        if len(q) < self.queue_size:
            q.append((log_time_ns, data))
        else:
            self.stats.dropped += 1
        if self._want_tick_end and topic == record.LOOP_TIMING:  # once per drain, not once per tick
            self._want_tick_end = False
            self._tick_end.set()

    @property
    def pending(self) -> int:
        return sum(len(q) for q in list(self._queues.values()))

    # -- what the session adds ------------------------------------------------------------------
    def attach(self, log: object, meta: dict[str, object]) -> None:
        """A trial's log opened: tee it into the feed, and publish its metadata on /trial."""
        meta = {str(k): str(v) for k, v in meta.items()}
        meta.setdefault("log_schema_version", record.LOG_SCHEMA_VERSION)
        self.offer(TRIAL_TOPIC, time.time_ns(), orjson.dumps(meta))
        log.tap = self.offer  # type: ignore[attr-defined]

    def event(self, kind: str, text: str, *, phase: str = "") -> None:
        """A session-level event on /events (a trial starting or ending, a prompt between trials)."""
        self.offer(record.EVENTS, time.time_ns(), encode_event(self.stats.last_t_s, kind, phase, text))

    # -- the publisher thread -------------------------------------------------------------------
    def _run(self) -> None:
        if self._rt_priority is not None:
            self.rt_granted = rt.make_current_thread_fifo(self._rt_priority)  # refused: as the loop was
        while not self._stop.wait(self._wake_s / 2):
            # then until the loop's next tick has ended (at most wake_s: no loop, or one slower than that)
            self._tick_end.clear()
            self._want_tick_end = True
            self._tick_end.wait(self._wake_s)
            self._want_tick_end = False
            try:
                self._drain()
            except Exception:  # a sink's failure must not end the feed (the run goes on without it)
                _log.exception("live view: a sink failed; the run goes on")

    def _drain(self) -> None:
        with self._lock:
            st, admit, now = self.stats, self.decimator.admit, time.monotonic_ns()
            for topic, q in list(self._queues.items()):
                n = len(q)
                if not n:
                    continue
                batch = [q.popleft() for _ in range(n)]
                st.offered += n
                self._count(topic, batch)
                if self._by_log_time or topic in _UNDECIMATED:  # each message on its own time
                    for log_time_ns, data in batch:
                        if admit(topic, log_time_ns if self._by_log_time else now):
                            self._send(topic, log_time_ns, data)
                        else:
                            st.decimated += 1
                else:  # one time for the whole batch: at most its newest message goes
                    if admit(topic, now):
                        self._send(topic, *batch[-1])
                        n -= 1
                    st.decimated += n
            for sink in self.sinks:
                sink.tick()

    def _send(self, topic: str, log_time_ns: int, data: bytes) -> None:
        st = self.stats
        st.sent[topic] = st.sent.get(topic, 0) + 1
        for sink in self.sinks:
            sink.publish(topic, log_time_ns, data)

    def _count(self, topic: str, batch: list[tuple[int, bytes]]) -> None:
        """The panel's counts, over every message (byte searches; no decoding)."""
        st = self.stats
        if topic == record.FT_WRENCH:
            self._count_wrenches(batch)
        elif topic == record.LOOP_TIMING:
            st.ticks += len(batch)
            st.overruns += sum(_OVERRUN_TRUE in data for _, data in batch)
            t = _t_s(batch[-1][1])
            if t is not None:
                st.last_t_s = t
        elif topic == TRIAL_TOPIC:
            st.new_trial()

    def _count_wrenches(self, wrenches: list[tuple[int, bytes]]) -> None:
        """Loss from the gaps in rdt_sequence (only the batch's first and last are read), rate over ~1 s."""
        st = self.stats
        n = len(wrenches)
        st.wrench += n
        first, last = _rdt_sequence(wrenches[0][1]), _rdt_sequence(wrenches[-1][1])
        if first is not None and last is not None:
            start = st._last_seq if st._last_seq is not None else first - 1
            span = (last - start) & 0xFFFFFFFF  # the sequence counts modulo 2**32
            st.wrench_lost += max(0, span - n)
            st._last_seq = last
        t_last = wrenches[-1][0]
        marks = st._rate_marks
        marks.append((t_last, st.wrench))
        while len(marks) > 2 and t_last - marks[1][0] >= 1_000_000_000:
            marks.popleft()
        (t0, n0), (t1, n1) = marks[0], marks[-1]
        if t1 > t0:
            st.wrench_rate_hz = (n1 - n0) / ((t1 - t0) * 1e-9)

    # -- closing --------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the thread, send what is queued, close the sinks."""
        self._stop.set()
        self._thread.join(5.0)
        if self._thread.is_alive():  # a sink is stuck: what is still queued is dropped with it
            _log.warning("live view: the publisher is stuck in a sink; %d queued message(s) not sent", self.pending)
        else:
            with contextlib.suppress(Exception):
                self._drain()
        for sink in self.sinks:
            try:
                sink.close()
            except Exception:
                _log.exception("live view: closing a sink failed")

    def __enter__(self) -> LiveFeed:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
