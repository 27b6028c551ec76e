"""A process's event counters and processing-time statistics: what its ``ServiceStatus`` reports,
kept by the services and by the pipeline stages they call."""

from __future__ import annotations

import threading
from collections import deque

import numpy as np


class Counters:
    """Thread-safe event counters and processing-time statistics of one process."""

    def __init__(self, window: int = 1000) -> None:
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {"in": 0, "out": 0}
        self._times: dict[str, deque[float]] = {}
        self._window = window

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counts[name] = self.counts.get(name, 0) + n

    def timing(self, name: str, seconds: float) -> None:
        """Record one processing time of ``name`` (kept over a sliding window)."""
        with self._lock:
            self._times.setdefault(name, deque(maxlen=self._window)).append(seconds * 1e3)

    def snapshot(self) -> tuple[dict[str, int], dict[str, float]]:
        with self._lock:
            counts = dict(self.counts)
            times = {k: np.fromiter(v, float) for k, v in self._times.items() if v}
        proc: dict[str, float] = {}
        for name, ms in times.items():
            proc[f"{name}_p50"] = float(np.percentile(ms, 50))
            proc[f"{name}_p99"] = float(np.percentile(ms, 99))
            proc[f"{name}_max"] = float(ms.max())
        return counts, proc
