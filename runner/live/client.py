"""A minimal Foxglove WebSocket client (ws-protocol, subprotocol foxglove.sdk.v1), on the `websockets` package.

What `valve bench` subscribes with (a viewer in another process, as Foxglove would be), and what the tests
connect with. The protocol, as the SDK's server speaks it:
- text frames, server → client: {"op": "serverInfo", ...} first, then {"op": "advertise", "channels": [{"id",
  "topic", "encoding", "schemaName", "schema", "schemaEncoding"}, ...]} (possibly more than one);
- text frame, client → server: {"op": "subscribe", "subscriptions": [{"id": subscription id, "channelId"}]};
- binary frames, server → client, messageData: opcode 0x01, uint32 LE subscription id, uint64 LE log time
  (ns), then the message's bytes.

    python -m runner.live.client ws://127.0.0.1:PORT   subscribe to every channel; on EOF of stdin, print
                                                       {"messages": {topic: n}} as one JSON line and exit
"""

from __future__ import annotations

import asyncio
import json
import struct
import sys
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01
_HEAD = struct.Struct("<BIQ")


def parse_message_data(frame: bytes) -> tuple[int, int, bytes]:
    """(subscription id, log time ns, payload) of a binary messageData frame; ValueError for another opcode."""
    if len(frame) < _HEAD.size or frame[0] != OP_MESSAGE_DATA:
        raise ValueError(f"not a messageData frame (opcode {frame[:1].hex() or 'none'}, {len(frame)} bytes)")
    _, sub, log_time = _HEAD.unpack_from(frame)
    return sub, log_time, frame[_HEAD.size :]


async def connect(url: str, **kwargs: Any) -> Any:
    import websockets

    return await websockets.connect(url, subprotocols=[SUBPROTOCOL], **kwargs)


async def handshake(ws: Any, topics: set[str] | None = None, timeout_s: float = 10.0) -> tuple[dict, dict[str, dict]]:
    """(serverInfo, {topic: advertised channel}) once serverInfo and every topic in `topics` (or one advertise,
    when `topics` is None) have arrived."""
    info: dict | None = None
    channels: dict[str, dict] = {}

    async def read() -> None:
        nonlocal info
        while info is None or not channels or (topics is not None and not topics <= channels.keys()):
            msg = await ws.recv()
            if isinstance(msg, bytes):
                continue
            op = json.loads(msg)
            if op.get("op") == "serverInfo":
                info = op
            elif op.get("op") == "advertise":
                channels.update({c["topic"]: c for c in op["channels"]})

    await asyncio.wait_for(read(), timeout_s)
    assert info is not None
    return info, channels


async def subscribe(ws: Any, channels: dict[str, dict], topics: list[str] | None = None) -> dict[int, str]:
    """Subscribe to `topics` (default: all advertised); returns {subscription id: topic}."""
    chosen = list(channels) if topics is None else topics
    subs = {i: topic for i, topic in enumerate(chosen, start=1)}
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": channels[topic]["id"]} for i, topic in subs.items()
    ]}))  # fmt: skip
    return subs


async def _count_until_eof(url: str) -> dict[str, int]:
    counts: dict[str, int] = {}
    async with await connect(url) as ws:
        _, channels = await handshake(ws)
        subs = await subscribe(ws, channels)
        print(json.dumps({"subscribed": sorted(subs.values())}), flush=True)
        eof = asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
        while not eof.done():
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.2)
            except TimeoutError:
                continue
            if isinstance(frame, bytes) and frame[:1] == b"\x01":
                topic = subs.get(parse_message_data(frame)[0], "?")
                counts[topic] = counts.get(topic, 0) + 1
    return counts


if __name__ == "__main__":
    result = asyncio.run(_count_until_eof(sys.argv[1]))
    print(json.dumps({"messages": result}), flush=True)
