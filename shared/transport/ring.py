"""A ring buffer of messages by data time, answering ``setloc/<veh>/<stream>?t=T`` queries."""

from __future__ import annotations

import bisect
import collections
import math
import threading
from typing import Generic, TypeVar

from shared.protocol.messages import Message
from shared.transport.bus import QueryRejected, Request

M = TypeVar("M", bound=Message)


class TimeRing(Generic[M]):
    """The messages of the last ``span_s`` data seconds (thread-safe); :meth:`answer` serves a query:
    the newest message, or with ``t`` the one in force at ``t`` (a clear rejection when it is not held)."""

    def __init__(self, span_s: float, what: str) -> None:
        self.span_s, self.what = float(span_s), what
        self.items: collections.deque[M] = collections.deque()
        self.times: collections.deque[float] = collections.deque()
        self.lock = threading.Lock()

    def append(self, msg: M) -> None:
        with self.lock:
            self.items.append(msg)
            self.times.append(msg.t)
            while self.times and self.times[0] < msg.t - self.span_s:
                self.items.popleft()
                self.times.popleft()

    def clear(self) -> None:
        with self.lock:
            self.items.clear()
            self.times.clear()

    def answer(self, req: Request) -> M:
        with self.lock:
            if not self.items:
                raise QueryRejected(f"no {self.what} yet")
            if "t" not in req.params:
                return self.items[-1]
            try:
                t = float(req.params["t"])
            except ValueError:
                t = math.nan
            if not math.isfinite(t):
                raise QueryRejected(f"t={req.params['t']!r} is not a time")
            i = bisect.bisect_right(self.times, t) - 1
            if i < 0 or t > self.times[-1] + 1.0:
                held = f"{self.times[0]:g} to {self.times[-1]:g} s"
                raise QueryRejected(f"t={t:g} is not in the {self.what} buffer (it holds {held})")
            return self.items[i]
