"""The SIVIA worker pool over Zenoh (§VII-B): real worker processes, a real router, faults."""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest

from shared.estimators.horizon import HorizonProblem, LocalSolver
from shared.intervals import interval as iv
from shared.map.drivable import DrivableMap
from shared.map.road import RoadContractor
from shared.protocol import keys
from shared.protocol.messages import ServiceStatus, SiviaResult
from shared.transport.bus import Bus, BusError
from shared.transport.pool import WorkerPool
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario
from tests.test_horizon import EPS, round_problem, x0_around


@pytest.fixture(scope="module")
def run():
    return simulate(load_scenario("paris-short"))


def serve_map(bus: Bus, run) -> None:
    msg = run.map_data()
    bus.queryable(keys.map_key(msg.map_id), lambda _req: msg)


def problem_at(
    run, now: int, eps=EPS, macro: int = 10, method: str = "slices"
) -> tuple[HorizonProblem, np.ndarray]:
    return round_problem(
        run, now, eps=np.asarray(eps, dtype=float), macro=macro, map_id=run.city.map_id, method=method
    )


def covers(boxes: np.ndarray, truth: np.ndarray) -> bool:
    return bool(iv.box_contains(boxes, np.broadcast_to(truth, (boxes.shape[0], 3))).any())


def start_workers(procs, bus: Bus, names: list[str], run=None):
    """Start workers and wait for their tokens; with ``run``, also until each has loaded its map
    (the first job for a map is answered ``map_loading`` while the worker fetches it)."""
    ps = {w: procs.start("-m", "services.sivia_worker", "--instance", w) for w in names}
    for w, p in ps.items():
        assert bus.wait_alive(keys.alive(keys.POOL, "sivia_worker", w), timeout=90), procs.stop(p)
    if run is not None:
        prob, truth = problem_at(run, 600)
        for w, p in ps.items():
            deadline = time.monotonic() + 60
            while True:
                job = prob.job("prime", "car1", x0_around(truth)[None], 1.0, 100)
                try:
                    replies = bus.get(
                        keys.sivia_job("car1", w), SiviaResult, payload=job, timeout=10, wait=True
                    )
                except BusError:
                    replies = []  # busy (a first compile, say): ask again
                if replies and replies[0][1].status == "solved":
                    break
                assert time.monotonic() < deadline, procs.stop(p)
                time.sleep(0.1)
    return ps


def test_pool_matches_the_local_result_and_uses_every_worker(bus, router, procs, run):
    serve_map(bus, run)
    start_workers(procs, bus, ["a", "b"], run)
    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    road = RoadContractor(dmap, dims=(0, 1), planar=True)
    pool = WorkerPool(bus, "car1", LocalSolver(road))
    try:
        assert pool.workers == ["a", "b"]
        p, truth = problem_at(run, 1000)
        local = LocalSolver(road)(p, x0_around(truth), 30.0)
        res = pool(p, x0_around(truth), 30.0)
        assert res.workers_used == 2 and res.workers_lost == 0 and not res.timed_out
        assert covers(res.boxes, truth)
        # the same set up to how the frontier was split: hulls agree within a couple of ε
        h_pool, h_local = iv.box_hull(res.boxes), iv.box_hull(local.boxes)
        assert np.abs(h_pool - h_local).max() < 2.0
    finally:
        pool.close()


def test_a_worker_killed_mid_round_loses_its_chunk_not_the_truth(bus, router, procs, run):
    serve_map(bus, run)
    ps = start_workers(procs, bus, ["w1", "w2"], run)
    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    road = RoadContractor(dmap, dims=(0, 1), planar=True)
    pool = WorkerPool(bus, "car1", LocalSolver(road))
    try:
        # a heavy round (the 3D SIVIA, fine ε, per-sample steps) so that the kill lands in the middle of it
        p, truth = problem_at(run, 1000, eps=(0.05, 0.05, np.radians(0.2)), macro=1, method="sivia")
        budget = 4.0
        killer = threading.Timer(0.8, lambda: ps["w1"].send_signal(signal.SIGKILL))
        killer.start()
        t0 = time.monotonic()
        res = pool(p, x0_around(truth), budget)
        elapsed = time.monotonic() - t0
        killer.join()
        assert elapsed < budget + 0.5, f"the round overran its deadline: {elapsed:.2f} s"
        assert res.workers_lost == 1 and res.workers_used >= 1
        assert covers(res.boxes, truth), "the round lost the true pose"
        assert pool.counts["workers_lost"] == 1
        # the next round: only the remaining worker
        deadline = time.monotonic() + 10
        while pool.workers != ["w2"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pool.workers == ["w2"]
        p2, truth2 = problem_at(run, 1150)
        res2 = pool(p2, x0_around(truth2), 5.0)
        assert res2.workers_used == 1 and res2.workers_lost == 0 and covers(res2.boxes, truth2)
    finally:
        pool.close()


def test_a_frozen_worker_is_suspended_then_used_again_when_it_answers(bus, router, procs, run, wait_for):
    """A worker that stops answering (frozen here; cut off by the network alike) while its token lives
    on costs one round its chunk; the next rounds do not wait for it; once it answers a probe it is
    used again."""
    serve_map(bus, run)
    ps = start_workers(procs, bus, ["f1"], run)
    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    road = RoadContractor(dmap, dims=(0, 1), planar=True)
    pool = WorkerPool(bus, "car1", LocalSolver(road), probe_period_s=0.2)
    try:
        ps["f1"].send_signal(signal.SIGSTOP)
        p, truth = problem_at(run, 1000)
        budget = 1.0
        t0 = time.monotonic()
        res = pool(p, x0_around(truth), budget)
        assert time.monotonic() - t0 < budget + 0.3 and res.workers_lost == 1
        assert covers(res.boxes, truth), "the round lost the true pose"
        assert pool.suspended == ["f1"] and pool.workers == []
        time.sleep(1.0)  # probes time out meanwhile: a timeout is no answer
        assert pool.suspended == ["f1"] and pool.workers == []
        p2, truth2 = problem_at(run, 1100)
        t0 = time.monotonic()
        res2 = pool(p2, x0_around(truth2), budget)
        assert time.monotonic() - t0 < budget + 0.3 and res2.workers_used == 0 and res2.workers_lost == 0
        assert covers(res2.boxes, truth2) and not res2.timed_out, "in process, the round has its whole budget"
        ps["f1"].send_signal(signal.SIGCONT)
        assert wait_for(lambda: pool.workers == ["f1"], timeout=10), "the worker was not probed back"
        p3, truth3 = problem_at(run, 1200)
        res3 = pool(p3, x0_around(truth3), 5.0)
        assert res3.workers_used == 1 and pool.counts["workers_resumed"] == 1 and covers(res3.boxes, truth3)
    finally:
        pool.close()


def test_no_worker_means_in_process(bus, run):
    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    pool = WorkerPool(bus, "car1", LocalSolver(RoadContractor(dmap, dims=(0, 1), planar=True)))
    try:
        p, truth = problem_at(run, 600)
        res = pool(p, x0_around(truth), 5.0)
        assert res.workers_used == 0 and covers(res.boxes, truth) and pool.counts["local_rounds"] == 1
    finally:
        pool.close()


def test_worker_rejects_bad_jobs_with_a_reason(bus, router, procs, run, wait_for):
    serve_map(bus, run)
    start_workers(procs, bus, ["x"])
    p, truth = problem_at(run, 600)
    job = p.job("j1", "car1", x0_around(truth)[None], 1.0, 1000)
    key = keys.sivia_job("car1", "x")
    [(_, first)] = bus.get(key, SiviaResult, payload=job, timeout=20, wait=True)
    assert first.status == "map_loading" and first.boxes.shape == job.boxes.shape  # the chunk, whole
    assert wait_for(lambda: bus.get(key, SiviaResult, payload=job, timeout=5)[0][1].status == "solved", 30)
    [(_, ok)] = bus.get(key, SiviaResult, payload=job, timeout=5)
    assert ok.job_id == "j1" and covers(ok.boxes.reshape(-1, 3, 2), truth)
    stale = job.model_copy(update={"deadline": time.time() - 1.0})
    [(_, st)] = bus.get(key, SiviaResult, payload=stale, timeout=5)
    assert st.status == "stale" and st.boxes.shape == job.boxes.shape
    wrong_vehicle = job.model_copy(update={"vehicle": "car2"})
    with pytest.raises(Exception, match="is for 'car2'"):
        bus.get(key, SiviaResult, payload=wrong_vehicle, timeout=5)
    bad_q = job.model_copy(update={"q": 50})
    with pytest.raises(Exception, match="q = 50"):
        bus.get(key, SiviaResult, payload=bad_q, timeout=5)
    unknown_map = job.model_copy(update={"map_id": "nowhere"})

    def rejected() -> bool:
        try:
            bus.get(key, SiviaResult, payload=unknown_map, timeout=5)
        except Exception as err:
            return "nowhere" in str(err)
        return False

    assert wait_for(rejected, timeout=30), "a map nobody serves was not reported"
    with pytest.raises(Exception, match="invalid"):
        bus.get(key, SiviaResult, payload=b"\x00garbage", timeout=5)

    def status() -> ServiceStatus:
        [(_, st)] = bus.get(keys.status(keys.POOL, "sivia_worker", "x"), ServiceStatus, timeout=5, wait=True)
        return st

    assert wait_for(lambda: status().counters.get("jobs_rejected", 0) >= 2, timeout=10)
    assert status().counters["dropped"] >= 1
