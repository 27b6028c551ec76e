"""The router restarted mid-run under the live stack on paris-short (feeder, recorder, positioner,
horizon, a SIVIA worker, predictor, integrity monitor), with the processes as peers (the local
stack) and as clients (the multi-host layout): every process reconnects by itself, the poses lost
are those of the outage only, the recorder writes every message it received, the integrity
monitor raises ``stale_pose`` and clears it. Prints the outage and the recovery time."""

from __future__ import annotations

import json
import time

import msgpack
import numpy as np
import pytest

from shared.intervals.interval import pose_contains
from shared.protocol import keys
from tests.test_stack_e2e import Listener, V, start_stack

pytestmark = pytest.mark.soak  # a minute of the live stack per layout: make test-soak


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_a_router_restart_is_survived(bus, procs, wait_for, tmp_path, monkeypatch, mode):
    monkeypatch.setenv("SETLOC_BUS__MODE", mode)
    router = procs.start("-m", "deploy.cli", "router")
    assert bus.wait_alive("setloc/pool/alive/router/0", timeout=20), procs.stop(router)
    lis = Listener(bus)
    rec_dir = tmp_path / "run"
    extra = (
        (
            "recorder",
            ["-m", "services.recorder", "--vehicle", V, "--set", f'run_dir="{rec_dir}"'],
            keys.alive(V, "recorder", "0"),
        ),
    )
    started = start_stack(procs, bus, "paris-short", speed=1.0, extra=extra)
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
        integ = list(lis.integrity)
    # every odometry sample the listener saw outside the outage has its pose; the lost ones are the outage's
    got = {p.t for _, p in poses}
    missing = [t for t, at in odo_at.items() if t not in got]
    outside = [t for t in missing if not down_at - 0.5 <= odo_at[t] <= up_at + recovered + 0.5]
    assert not outside, f"{len(outside)} poses lost outside the outage"
    claimed = [p for _, p in poses if p.mode != "initializing"]
    assert claimed and all(
        pose_contains(p.boxes, np.array([truth[p.t].e, truth[p.t].n, truth[p.t].heading]))
        for p in claimed
        if p.t in truth
    ), "a pose misses the truth"
    stale = [m.t for m in integ if "stale_pose" in m.alarms]
    assert stale, "the integrity monitor did not raise stale_pose"
    assert "stale_pose" not in integ[-1].alarms, "stale_pose not cleared"
    # the recorder: what it counted as received is what its log holds
    procs.stop(started["recorder"])
    counted = sum(json.loads((rec_dir / "recording.json").read_text())["messages"].values())
    with (rec_dir / "bus.msgpack").open("rb") as fh:
        logged = sum(1 for _ in msgpack.Unpacker(fh, raw=False))
    assert logged == counted, (logged, counted)
    print(
        f"\nrouter restart ({mode}s): down {up_at - down_at:.1f} s, first pose {recovered:.2f} s after it "
        f"came back; {len(missing)} of {len(odo_at)} poses lost, all in the outage; recorder "
        f"{logged} messages = {counted} received; stale_pose raised and cleared"
    )
