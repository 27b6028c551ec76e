"""The router restarted mid-run under the live stack on paris-short (feeder, recorder, positioner,
horizon, a SIVIA worker, predictor, integrity monitor), with the processes as peers (the local
stack) and as clients (the multi-host layout): every process reconnects by itself, the poses lost
are those of the outage only, the recorder writes every message it received, the integrity
monitor counts ``stale_pose`` while poses do not reach it and clears it. Peers keep the links they
made to each other and lose next to nothing; clients reach each other only through the router, so
the odometry of the outage is lost and the predictor and the horizon start again after it (nothing
is carried across an odometry gap). Prints the outage and the recovery time."""

from __future__ import annotations

import time

import numpy as np
import pytest

from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.messages import ServiceStatus
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario
from tests.test_stack_e2e import Listener, V, recorder, recording_counts, start_stack

pytestmark = pytest.mark.soak  # a minute of the live stack per layout: make test-soak


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_a_router_restart_is_survived(bus, procs, wait_for, tmp_path, monkeypatch, mode):
    monkeypatch.setenv("SETLOC_BUS__MODE", mode)
    router = procs.start("-m", "deploy.cli", "router")
    assert bus.wait_alive("setloc/pool/alive/router/0", timeout=20), procs.stop(router)
    lis = Listener(bus)
    rec_dir = tmp_path / "run"
    started = start_stack(procs, bus, "paris-short", speed=1.0, extra=(recorder(rec_dir),))
    feeder = started["feeder"]
    # wait for the predictor's robust poses, then restart the router
    assert wait_for(lambda: any(p.mode == "robust" for _, p in list(lis.poses)), timeout=60)
    time.sleep(2.0)
    procs.stop(router)
    down_at = time.monotonic()
    time.sleep(3.0)
    router = procs.start("-m", "deploy.cli", "router")
    up_at = time.monotonic()

    def back() -> bool:
        with lis.lock:
            return any(at > up_at for at, _ in lis.poses)

    assert wait_for(back, timeout=30), "no pose after the router came back"
    with lis.lock:
        recovered = min(at for at, _ in lis.poses if at > up_at) - up_at
    assert wait_for(lambda: feeder.poll() is not None, timeout=120), "the feeder did not finish"
    time.sleep(1.0)
    for name in ("positioner", "horizon", "predictor", "integrity", "recorder", "sivia_worker"):
        assert started[name].poll() is None, f"{name} died:\n{procs.stop(started[name])}"
    with lis.lock:
        poses = list(lis.poses)
        odo_at = dict(lis.odom_at)
        truth = dict(lis.truth)
        integ_at = list(lis.integrity)
        integ = [m for _, m in integ_at]
    # a pose for every odometry sample of the scenario but those of the outage (data time follows
    # wall time at speed 1: the outage's data times from the samples seen around it)
    got = {p.t for _, p in poses}
    every = [o.t for o in simulate(load_scenario("paris-short")).odometry]
    t_down = max(t for t, at in odo_at.items() if at <= down_at)
    t_up = t_down + (up_at + recovered - down_at)
    missing = [t for t in every if t not in got]
    outside = [t for t in missing if not t_down - 0.5 <= t <= t_up + 0.5]
    assert not outside, f"{len(outside)} poses lost outside the outage: {outside[:10]}"
    claimed = [p for _, p in poses if p.mode != "initializing"]
    assert claimed and all(
        pose_contains(p.boxes, np.array([truth[p.t].e, truth[p.t].n, truth[p.t].heading]))
        for p in claimed
        if p.t in truth
    ), "a pose misses the truth"
    # the monitor's own view: stale_pose counted while poses did not reach it (its alarms published
    # meanwhile reach nobody through a router that is down), none once they are back
    t_back = min(p.t for at, p in poses if at > up_at)
    t_end = max(p.t for _, p in poses) - 1.0  # after the feeder's end it is raised again
    # counted before the outage: what arrived before the router went down (by arrival, not data time:
    # the stale messages published between the monitor's reconnection and the first new pose carry
    # the last pose's data time and already count the outage)
    stale_before = max(
        (m.counters.get("stale_pose", 0) for at, m in integ_at if at < down_at),
        default=0,
    )
    back = [m for m in integ if t_back + 2.0 <= m.t <= t_end]
    # cleared: what stays is the timer's own hiccups (no pose for two odometry periods, 0.1 s, on a
    # busy machine), never a run of them as long as an outage's
    runs = "".join("s" if "stale_pose" in m.alarms else "." for m in back).split(".")
    assert back and max(map(len, runs)) <= 10, f"stale_pose not cleared: {max(map(len, runs))} in a row"
    stale_outage = back[-1].counters.get("stale_pose", 0) - stale_before
    if mode == "client":  # everything goes through the router: the monitor saw the gap
        assert stale_outage > 0, stale_outage
    robust_after = sum(p.mode == "robust" for at, p in poses if at > up_at)
    [(_, pst)] = bus.get(keys.status(V, "predictor", "0"), ServiceStatus, timeout=5, wait=True)
    gaps = pst.counters.get("odometry_gaps", 0)
    if mode == "peer":
        assert robust_after > 0 and gaps == 0, (robust_after, pst.counters)
    else:  # the odometry of the outage is lost: the state is carried across it by the dynamics alone
        assert gaps == 1, pst.counters
    # the recorder: what it counted as received is what its log holds
    procs.stop(started["recorder"])
    logged, counted = recording_counts(rec_dir)
    assert logged == counted, (logged, counted)
    print(
        f"\nrouter restart ({mode}s): down {up_at - down_at:.1f} s, first pose {recovered:.2f} s after it "
        f"came back; {len(missing)} of {len(every)} poses lost, all in the outage; recorder "
        f"{logged} messages = {counted} received; the monitor counted stale_pose {stale_outage} times in "
        f"the outage, cleared after it; {robust_after} robust poses after it "
        f"({gaps} odometry gap, carried {pst.counters.get('gaps_carried', 0)})"
    )
