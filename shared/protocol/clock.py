"""The data clock of one process: every message's data time ``t`` checked against the stream's own
past, the process's other streams and the wall clock, so that one message cannot move a process's
time (a sample at ``t = 1e12`` is dropped, not believed).

A process holds one anchor: the newest accepted data time and the wall time it came at. A message on
stream ``s`` at wall time ``w`` is

- ``repeat`` / ``backwards`` when ``t`` is equal to / older than the last accepted ``t`` of ``s``;
- ``future`` when it runs ahead of the anchor by more than the wall time since allows:
  ``t − t_anchor > (w − w_anchor)·rate_max + lead_s`` (``rate_max``: data seconds per wall second,
  generous enough for replays run faster than real time);
- ``stale`` when it is more than ``lag_s`` behind the anchor;
- otherwise accepted (and it moves the anchor forward).

A clock that really changed (a feeder restarted at zero, a receiver whose time jumped for good) is
adopted, not fought: the rejected messages of a stream that agree among themselves (increasing, at
most ``rate_max`` against the wall) for ``confirm_s`` and ``confirm_n`` messages, while *no* stream of
the process was accepted on the old clock for ``confirm_s``, become the new anchor; every stream
starts again from it, and the verdict says ``reset`` so that the process drops the state built on
the old clock. While any other stream still runs on the old clock, a jumped stream stays rejected:
one stream does not outvote the others.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

Kind = Literal["ok", "repeat", "backwards", "future", "stale"]
FAULTS: tuple[Kind, ...] = ("repeat", "backwards", "future", "stale")


class ClockConfig(BaseModel):
    """How far a message's data time may stray from the process's clock."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    lead_s: float = Field(5.0, gt=0.0)  # ahead of the anchor, beyond what the wall time since allows
    lag_s: float = Field(120.0, gt=0.0)  # behind the newest accepted data time
    rate_max: float = Field(50.0, gt=0.0)  # data seconds per wall second (replays run faster)
    confirm_s: float = Field(2.0, ge=0.0)  # a new clock: consistent this long, the old one silent
    confirm_n: int = Field(3, ge=1)
    alarm_s: float = Field(10.0, gt=0.0)  # a fault stays in :meth:`DataClock.alarms` this long


@dataclass
class Verdict:
    """What :meth:`DataClock.check` found: ``ok`` (deliver it), the fault's kind, and whether the
    process's clock was just reset to this message's (the state built on the old one is void)."""

    ok: bool
    kind: Kind
    reset: bool = False
    detail: str = ""


@dataclass
class _Candidate:
    t: float
    wall: float
    since: float
    n: int = 1


@dataclass
class _State:
    anchor_t: float | None = None
    anchor_wall: float = 0.0
    accepted_wall: float = -math.inf  # the last accepted message, any stream
    last: dict[str, float] = field(default_factory=dict)  # stream → last accepted t
    candidate: dict[str, _Candidate] = field(default_factory=dict)
    faults: dict[tuple[str, str], float] = field(default_factory=dict)  # (kind, stream) → wall time
    resets: list[tuple[float, float, float]] = field(default_factory=list)  # (wall, old t, new t)


class DataClock:
    """The data clock of one process (see the module docstring); thread-safe."""

    def __init__(self, config: ClockConfig | None = None) -> None:
        self.config = config or ClockConfig()
        self._lock = threading.Lock()
        self._s = _State()

    @property
    def now(self) -> float | None:
        """The newest accepted data time (None before the first message)."""
        return self._s.anchor_t

    def check(self, stream: str, t: float, wall: float | None = None) -> Verdict:
        """Judge one message of ``stream`` at data time ``t`` (received at monotonic ``wall``)."""
        cfg = self.config
        w = time.monotonic() if wall is None else wall
        if not cfg.enabled:
            return Verdict(True, "ok")
        with self._lock:
            s = self._s
            kind, detail = self._judge(stream, t, w)
            if kind == "ok":
                self._accept(stream, t, w)
                s.candidate.pop(stream, None)
                return Verdict(True, "ok")
            s.faults[(kind, stream)] = w
            if self._confirms(stream, t, w):
                old = s.anchor_t
                s.last.clear()
                s.candidate.clear()
                s.anchor_t = None
                self._accept(stream, t, w)
                s.resets.append((w, float(old if old is not None else math.nan), t))
                return Verdict(True, kind, reset=True, detail=f"clock reset: data time {old:.3f} → {t:.3f} s")
            return Verdict(False, kind, detail=detail)

    def _judge(self, stream: str, t: float, w: float) -> tuple[Kind, str]:
        cfg, s = self.config, self._s
        if not math.isfinite(t):
            return "future", f"t = {t} is not a time"
        last = s.last.get(stream)
        if last is not None and t <= last:
            if t == last:
                return "repeat", f"t = {t:.3f} s again"
            return "backwards", f"t = {t:.3f} s after {last:.3f} s"
        if s.anchor_t is None:
            return "ok", ""
        allowed = (w - s.anchor_wall) * cfg.rate_max + cfg.lead_s
        if t - s.anchor_t > allowed:
            return "future", (
                f"t = {t:.3f} s is {t - s.anchor_t:.3f} s ahead of the clock ({s.anchor_t:.3f} s), "
                f"{w - s.anchor_wall:.3f} s of wall time since allow {allowed:.3f} s"
            )
        if t < s.anchor_t - cfg.lag_s:
            return "stale", f"t = {t:.3f} s is {s.anchor_t - t:.3f} s behind the clock ({s.anchor_t:.3f} s)"
        return "ok", ""

    def _accept(self, stream: str, t: float, w: float) -> None:
        s = self._s
        s.last[stream] = t
        s.accepted_wall = w
        if s.anchor_t is None or t > s.anchor_t:
            s.anchor_t, s.anchor_wall = t, w

    def _confirms(self, stream: str, t: float, w: float) -> bool:
        """Grow ``stream``'s candidate clock with this rejected message; True when it takes over."""
        cfg, s = self.config, self._s
        c = s.candidate.get(stream)
        if c is not None and t > c.t and t - c.t <= (w - c.wall) * cfg.rate_max + cfg.lead_s:
            c.t, c.wall, c.n = t, w, c.n + 1
        else:
            c = s.candidate[stream] = _Candidate(t, w, w)
        return c.n >= cfg.confirm_n and w - c.since >= cfg.confirm_s and w - s.accepted_wall >= cfg.confirm_s

    def alarms(self, wall: float | None = None) -> list[str]:
        """``clock_<kind>:<stream>`` for every fault of the last ``alarm_s``, and ``clock_reset`` after a
        reset of the last ``alarm_s``, sorted."""
        w = time.monotonic() if wall is None else wall
        with self._lock:
            out = {
                f"clock_{k}:{st}" for (k, st), at in self._s.faults.items() if w - at <= self.config.alarm_s
            }
            if any(w - at <= self.config.alarm_s for at, _, _ in self._s.resets):
                out.add("clock_reset")
        return sorted(out)

    def resets(self) -> int:
        with self._lock:
            return len(self._s.resets)


class SampleGaps:
    """Gaps in one sensor stream: a sample more than ``factor`` times the stream's usual period (and
    at least ``min_s``) after the one before. Odometry is held between samples (sample i drives
    [tᵢ, tᵢ₊₁]); over a gap that holds nothing: the motion is unknown, no domain may be carried over it."""

    def __init__(self, factor: float = 5.0, min_s: float = 0.5) -> None:
        self.factor, self.min_s = factor, min_s
        self.period: float | None = None  # running estimate from the intervals that were no gap
        self.last: float | None = None

    def threshold(self) -> float:
        return max(self.min_s, self.factor * self.period) if self.period is not None else math.inf

    def observe(self, t: float) -> float | None:
        """Take the next sample's time (in order); the gap's length when it follows one, else None."""
        last, self.last = self.last, t
        if last is None or t <= last:
            return None
        dt = t - last
        if dt > self.threshold():
            return dt
        self.period = dt if self.period is None else 0.9 * self.period + 0.1 * dt
        return None
