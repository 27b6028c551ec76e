"""Overload: paris-loop's sensor streams published at 10× their rate for 30 s (200 Hz odometry, 20 Hz
GNSS), between 10 s and 20 s at their own rate, into the live stack (positioner, horizon, a SIVIA
worker, predictor, integrity monitor). Queues stay bounded (the positioner keeps the newest epochs,
the horizon runs a round for the newest fix), what was dropped is counted, the latency odometry →
pose comes back within seconds after it, and a round over its budget is counted, not hidden.
Prints the latency per phase and the counts."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.messages import GnssEpoch, Odometry, PoseDomain, ServiceStatus, Truth
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario
from tests.test_hostile import rss_mb
from tests.test_stack_e2e import V, start_stack

pytestmark = pytest.mark.soak  # a minute of the live stack under 10× load: make test-soak

PHASES = [(10.0, 1.0), (300.0, 10.0), (20.0, 1.0)]  # (data seconds, speed)


def wall_of(t: float) -> float:
    """Wall seconds from the start at which data time ``t`` is due."""
    w, t0 = 0.0, 0.0
    for span, speed in PHASES:
        if t <= t0 + span:
            return w + (t - t0) / speed
        w, t0 = w + span / speed, t0 + span
    return w + (t - t0)


def test_ten_times_the_rate_for_30_s(bus, router, procs, wait_for):
    run = simulate(load_scenario("paris-loop"))
    started = start_stack(procs, bus, "paris-loop", speed=1.0, feeder=False)
    lock = threading.Lock()
    odo_at: dict[float, float] = {}
    poses: list[tuple[float, PoseDomain]] = []

    def on_pose(p, _k):
        with lock:
            poses.append((time.monotonic(), p))

    bus.subscribe(keys.stream(V, "pose"), PoseDomain, on_pose)
    pubs = {
        "odom": bus.publisher(keys.stream(V, "odom"), Odometry, block=True),
        "truth": bus.publisher(keys.stream(V, "truth"), Truth, block=True),
        "gnss/epoch": bus.publisher(keys.stream(V, "gnss/epoch"), GnssEpoch, block=True),
    }
    assert all(p.wait_matching(10) for p in pubs.values())
    services = ["positioner", "horizon", "predictor", "integrity"]
    rss0 = {s: rss_mb(started[s].pid) for s in services}
    truth = {}
    t_end = sum(span for span, _ in PHASES)
    start = time.monotonic()
    for t, stream, msg in run.events():
        if t > t_end:
            break
        delay = start + wall_of(t) - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pubs[stream].put(msg)
        if stream == "odom":
            with lock:
                odo_at[t] = time.monotonic()
        elif stream == "truth":
            truth[t] = msg
    time.sleep(2.0)
    rss1 = {s: rss_mb(started[s].pid) for s in services}
    for s in services:
        assert started[s].poll() is None, f"{s} died:\n{procs.stop(started[s])}"
    with lock:
        got = list(poses)
    lat = {}
    bounds = [(0.0, 10.0), (10.0, 310.0), (310.0, 330.0)]
    for (a, b), name in zip(bounds, ("before", "10×", "after"), strict=True):
        ms = np.array([(at - odo_at[p.t]) * 1e3 for at, p in got if a <= p.t < b and p.t in odo_at])
        lat[name] = (
            (ms.size, np.percentile(ms, 50), np.percentile(ms, 99)) if ms.size else (0, np.nan, np.nan)
        )
    # back within seconds: the last 15 s after the overload as fast as before it
    tail = np.array([(at - odo_at[p.t]) * 1e3 for at, p in got if 315.0 <= p.t < 330.0 and p.t in odo_at])
    assert tail.size > 0.9 * 15 * 20, tail.size
    assert np.percentile(tail, 99) < 50.0, np.percentile(tail, 99)
    claimed = [p for _, p in got if p.mode != "initializing" and p.t in truth]
    assert claimed and all(
        pose_contains(p.boxes, np.array([truth[p.t].e, truth[p.t].n, truth[p.t].heading])) for p in claimed
    ), "a pose misses the truth"
    counts = {}
    for s in ("positioner", "horizon", "predictor"):
        [(_, st)] = bus.get(keys.status(V, s, "0"), ServiceStatus, timeout=5, wait=True)
        counts[s] = {k: v for k, v in st.counters.items() if v and k not in ("in", "out")}
    horizon = counts["horizon"]
    assert horizon.get("rounds_skipped", 0) > 0 or counts["positioner"].get("epochs_dropped_late", 0) > 0
    for s in services:
        assert rss1[s] < 1.5 * rss0[s] + 50.0, f"{s}: RSS {rss0[s]:.0f} → {rss1[s]:.0f} MB"
    print(
        "\noverload: odometry → pose "
        + "; ".join(f"{k}: {n} poses, p50 {p50:.1f} / p99 {p99:.1f} ms" for k, (n, p50, p99) in lat.items())
        + f"; positioner {counts['positioner']}; horizon {horizon}; RSS "
        + ", ".join(f"{s} {rss0[s]:.0f} → {rss1[s]:.0f} MB" for s in services)
    )
