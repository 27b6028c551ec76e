"""A minimal client of Foxglove's WebSocket protocol (subprotocol ``foxglove.sdk.v1``), for the tests
and ``bench/view.py``: read the advertised channels, subscribe to some, receive their messages.

A message frame is binary: opcode 0x01, the subscription id (uint32 LE), the log time (uint64 LE,
ns), the payload.
"""

from __future__ import annotations

import json
import struct
import time
from typing import Any

from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"


class FoxgloveClient:
    def __init__(self, url: str, timeout: float = 10.0) -> None:
        self._conn = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=timeout, max_size=None)
        self.ws: ClientConnection = self._conn.__enter__()
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self.subs: dict[int, str] = {}  # subscription id -> topic

    def _handle_text(self, text: str) -> None:
        msg = json.loads(text)
        if msg.get("op") == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch

    def wait_channels(self, topics: set[str], timeout: float = 15.0) -> bool:
        deadline = time.monotonic() + timeout
        while not topics <= set(self.channels) and time.monotonic() < deadline:
            try:
                frame = self.ws.recv(timeout=max(0.05, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                self._handle_text(frame)
        return topics <= set(self.channels)

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def receive(self, duration: float) -> list[tuple[float, str, int, bytes]]:
        """(arrival monotonic s, topic, log time ns, payload) of every message for ``duration``."""
        out = []
        deadline = time.monotonic() + duration
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                break
            now = time.monotonic()
            if isinstance(frame, str):
                self._handle_text(frame)
            elif frame[:1] == b"\x01":
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                out.append((now, self.subs.get(sid, "?"), log_time, bytes(frame[13:])))
        return out

    def close(self) -> None:
        self._conn.__exit__(None, None, None)
