"""Clock faults on a running predictor and integrity monitor (real processes over a router): one
odometry sample at t = 1e12, a repeated and a backwards sample, then the feeder restarted with its
time going back. Each is dropped and counted by kind, named in the integrity alarms, and the predictor
recovers by itself; no pose it publishes claims a risk while its domain misses the truth."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.messages import Integrity, Odometry, PoseDomain, ServiceStatus
from tests.test_predictor import robust_stream, truth_at  # noqa: F401 (a fixture)

V = "car6"


def test_clock_faults_are_dropped_named_and_recovered_from(bus, router, procs, robust_stream, wait_for):  # noqa: F811
    run, _dm, _est, arrivals = robust_stream
    scn = 'scenario="paris-short"'
    pred = procs.start("-m", "services.predictor", "--vehicle", V, "--set", scn)
    integ = procs.start("-m", "services.integrity", "--vehicle", V)
    for name, proc in (("predictor", pred), ("integrity", integ)):
        assert bus.wait_alive(keys.alive(V, name, "0"), timeout=90), procs.stop(proc)
    lock = threading.Lock()
    poses: list[PoseDomain] = []
    alarms: list[tuple[float, set[str]]] = []

    def on_pose(p, _k):
        with lock:
            poses.append(p)

    def on_integrity(m: Integrity, _k):
        with lock:
            alarms.append((m.t, set(m.alarms)))

    bus.subscribe(keys.stream(V, "pose"), PoseDomain, on_pose)
    bus.subscribe(keys.stream(V, "integrity"), Integrity, on_integrity)
    odo_pub = bus.publisher(keys.stream(V, "odom"), Odometry, block=True)
    rob_pub = bus.publisher(keys.stream(V, "pose/robust"), PoseDomain, block=True)
    assert odo_pub.wait_matching(10) and rob_pub.wait_matching(10)
    by_k = dict(arrivals)
    odo = run.odometry

    def drive(ks, inject=None):
        """Samples ``ks`` at 20 Hz of wall time, the robust estimates at their arrival; ``inject[k]``
        is sent after sample k."""
        for k in ks:
            odo_pub.put(odo[k])
            if k in by_k:
                rob_pub.put(by_k[k])
            if inject and k in inject:
                odo_pub.put(inject[k])
            time.sleep(0.05)

    faults = {
        360: Odometry(t=1e12, speed=5.0, yaw_rate=0.0),  # a valid sample from a clock gone wrong
        380: odo[380],  # repeated
        390: odo[350],  # from the past
    }
    drive(range(300, 440), faults)  # the first robust estimate arrives at sample 338
    assert wait_for(lambda: len(poses) >= 130, timeout=10)
    with lock:
        before = list(poses)
    assert max(p.t for p in before) == odo[439].t, "a pose at the faulty time, or none after it"
    assert [p.t for p in before] == sorted({p.t for p in before}), "poses out of order or repeated"
    assert any(p.mode == "robust" for p in before if p.t > odo[361].t), "the predictor did not go on"

    drive(range(250, 420))  # the feeder restarted: its time starts again, 10 s back
    assert wait_for(lambda: poses[-1].t == odo[419].t, timeout=10), poses[-1].t

    def status() -> ServiceStatus:
        [(_, st)] = bus.get(keys.status(V, "predictor", "0"), ServiceStatus, timeout=5, wait=True)
        return st

    st = status()
    assert st.counters.get("clock_resets") == 1, st.counters
    for kind in ("future", "repeat", "backwards"):
        assert st.drops.get(f"clock {kind} on odom", 0) >= 1, st.drops
    with lock:
        after = [p for p in poses[len(before) :]]
        seen = set().union(*(a for _, a in alarms))
    # the reset took the confirmation time (2 s, ~40 samples) and dropped the old state
    first = after[0]
    assert odo[280].t <= first.t <= odo[300].t and first.mode == "initializing", (first.t, first.mode)
    assert any(p.mode == "robust" for p in after), "no robust estimate taken after the reset"
    assert {"clock_future:odom", "clock_repeat:odom", "clock_backwards:odom", "clock_reset"} <= seen, seen
    # nothing claimed that did not hold: every domain with a risk holds the truth at its time
    for p in before + after:
        if p.mode != "initializing":
            k = round(p.t * 20)
            assert pose_contains(p.boxes, truth_at(run, k)), f"truth outside at t = {p.t} ({p.mode})"
    assert pred.poll() is None and integ.poll() is None
    robust_again = min(p.t for p in after if p.mode == "robust") - odo[250].t
    print(
        f"\nclock faults: dropped {', '.join(f'{k} {v}' for k, v in sorted(st.drops.items()))}; after "
        f"the restart the first pose {first.t - odo[250].t:.2f} s in (initializing), robust "
        f"{robust_again:.2f} s in; {len(before) + len(after)} poses, 0 misses"
    )


@pytest.mark.parametrize("jump_s", [3600.0])
def test_a_jump_for_good_is_adopted_as_a_new_clock(bus, router, procs, wait_for, jump_s):
    """A receiver whose time jumps forward an hour and stays there: dropped at first, then, with no
    stream left on the old clock, taken as the clock (the state starts again: initializing)."""
    pred = procs.start("-m", "services.predictor", "--vehicle", V, "--set", 'scenario="paris-short"')
    assert bus.wait_alive(keys.alive(V, "predictor", "0"), timeout=90), procs.stop(pred)
    poses: list[PoseDomain] = []
    bus.subscribe(keys.stream(V, "pose"), PoseDomain, lambda p, _k: poses.append(p))
    pub = bus.publisher(keys.stream(V, "odom"), Odometry, block=True)
    assert pub.wait_matching(10)
    for k in range(120):
        t = 0.05 * k + (jump_s if k >= 40 else 0.0)
        pub.put(Odometry(t=t, speed=0.0, yaw_rate=0.0))
        time.sleep(0.05)
    assert wait_for(lambda: poses and poses[-1].t == pytest.approx(0.05 * 119 + jump_s), timeout=10)
    ts = [p.t for p in poses]
    jumped = [t for t in ts if t >= jump_s]
    assert ts == sorted(ts) and 30 <= len([t for t in ts if t < jump_s]) <= 40
    assert jumped[0] >= jump_s + 0.05 * 75, "adopted before the confirmation time"
    print(f"\nclock jump +{jump_s:g} s for good: adopted {jumped[0] - jump_s - 2.0:.2f} s of data after it")
    [(_, st)] = bus.get(keys.status(V, "predictor", "0"), ServiceStatus, timeout=5, wait=True)
    assert st.counters.get("clock_resets") == 1 and st.drops.get("clock future on odom", 0) >= 30


def test_a_recorder_killed_outright_loses_at_most_its_flush_period(bus, router, procs, tmp_path):
    """SIGKILL mid-run: the log reads back with everything sent until flush_period_s (0.5 s) before
    the kill, in order, nothing else; ``setloc report`` reads the folder."""
    from shared.protocol.messages import Truth
    from shared.protocol.runlog import read_run, write_info
    from tests.conftest import setloc_cli

    folder = tmp_path / "run"
    rec = procs.start("-m", "services.recorder", "--vehicle", V, "--set", f'run_dir="{folder}"')
    assert bus.wait_alive(keys.alive(V, "recorder", "0"), timeout=60), procs.stop(rec)
    write_info(folder, kind="realtime", vehicle=V, scenario="synthetic")
    pubs = {
        name: bus.publisher(keys.stream(V, name), model, block=True)
        for name, model in (("odom", Odometry), ("truth", Truth), ("pose", PoseDomain))
    }
    assert all(p.wait_matching(10) for p in pubs.values())
    sent: list[tuple[float, str, float]] = []  # (monotonic, stream, t)
    box = np.array([[-2.0, 2.0], [-2.0, 2.0], [-0.1, 0.1]])
    for k in range(80):  # 4 s at 20 Hz, a straight line at 1 m/s
        t = 0.05 * k
        pubs["odom"].put(Odometry(t=t, speed=1.0, yaw_rate=0.0))
        pubs["truth"].put(Truth(t=t, e=t, n=0.0, u=0.0, heading=0.0, speed=1.0))
        b = box + np.array([[t, t], [0.0, 0.0], [0.0, 0.0]])
        pubs["pose"].put(PoseDomain(t=t, source="predictor", mode="robust", boxes=b.reshape(1, 6), R=1e-3))
        sent.append((time.monotonic(), "odom", t))
        time.sleep(0.05)
    killed_at = time.monotonic()
    rec.kill()
    rec.wait(timeout=10)
    run = read_run(folder)
    got = [(keys.parse(k)[1], m.t) for _, k, m in run.records]
    odo_t = [t for s, t in got if s == "odom"]
    assert odo_t == sorted(odo_t) and odo_t == [t for _, _, t in sent[: len(odo_t)]], "lost or reordered"
    must = [t for at, _, t in sent if at < killed_at - 0.5 - 0.2]  # flush period, and scheduling
    lost_s = (len(sent) - len(odo_t)) * 0.05
    assert len(odo_t) >= len(must), f"lost {lost_s:.2f} s of odometry"
    print(f"\nrecorder SIGKILL: {len(odo_t)} of {len(sent)} odometry samples kept, {lost_s:.2f} s lost")
    report = setloc_cli("report", str(folder))
    assert report.returncode == 0, report.stdout + report.stderr
