"""The horizon process over Zenoh with a real worker: rounds on each fix, pose/robust published,
the pool used, the risk alarm raised, bad input counted."""

from __future__ import annotations

import threading
import time

import numpy as np

from shared.estimators.horizon import RobustConfig
from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.messages import Fix, Odometry, PoseDomain, ServiceStatus
from shared.transport.bus import Bus
from tests.test_pool import serve_map, start_workers
from tests.test_robust import clean_fixes


def test_horizon_service_with_a_worker(bus: Bus, router, procs, offline_run, wait_for):
    run, _ = offline_run("paris-short")
    serve_map(bus, run)
    start_workers(procs, bus, ["hw"], run)
    proc = procs.start("-m", "services.horizon", "--vehicle", "car7", "--set", 'scenario="paris-short"')
    assert bus.wait_alive(keys.alive("car7", "horizon", "0"), timeout=90), procs.stop(proc)
    poses: list[PoseDomain] = []
    lock = threading.Lock()

    def on_pose(p, _k):
        with lock:
            poses.append(p)

    bus.subscribe(keys.stream("car7", "pose/robust"), PoseDomain, on_pose)
    odo_pub = bus.publisher(keys.stream("car7", "odom"), Odometry, block=True)
    fix_pub = bus.publisher(keys.stream("car7", "fix"), Fix, block=True)
    assert odo_pub.wait_matching(10) and fix_pub.wait_matching(10)
    r = RobustConfig().r
    fixes = clean_fixes(run, r)
    step = 10
    oi = 0
    for i in range(20, 90):
        while oi <= i * step:
            odo_pub.put(run.odometry[oi])
            oi += 1
        fix_pub.put(fixes[i])
        time.sleep(0.1)
    fix_pub.put(fixes[90].model_copy(update={"risk": 3 * r}))  # a positioner at another risk
    fix_pub.put_raw(b"\x00garbage")
    assert wait_for(lambda: len(poses) >= 5, timeout=30), procs.stop(proc)
    time.sleep(1.0)
    tr = run.track
    with lock:
        domains = [p for p in poses if p.boxes.shape[0]]
        assert len(domains) >= 5
        for p in domains:
            k = round(p.t * 20)
            assert pose_contains(p.boxes, np.array([tr.e[k], tr.n[k], tr.psi[k]])), f"truth outside at {p.t}"
            assert p.source == "horizon" and p.mode == "robust" and p.o >= 3 and p.q == 1
        assert any(p.workers_used == 1 for p in domains), "the worker was never used"
        assert all(p.workers_lost == 0 for p in domains)

    def status() -> ServiceStatus:
        [(_, st)] = bus.get(keys.status("car7", "horizon", "0"), ServiceStatus, timeout=5, wait=True)
        return st

    assert wait_for(lambda: status().counters.get("alarm_risk_mismatch", 0) >= 1, timeout=10)
    st = status()
    assert st.counters["out"] >= 5 and st.counters["dropped"] >= 1 and st.counters.get("errors", 0) == 0
    assert proc.poll() is None
