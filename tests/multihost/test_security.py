"""TLS and access control on the transport: the pipeline runs over mutual TLS through a router that
grants each role its keys; a session with a certificate of the right CA but no role cannot publish a
pose or submit SIVIA jobs; a viewer can still query the pose; a foreign certificate cannot connect."""

from __future__ import annotations

import json
import threading
import time
import urllib.request

import numpy as np
import pytest

from deploy.certs import make_certs
from shared.protocol import keys
from shared.protocol.messages import Odometry, PoseDomain, SiviaResult
from shared.transport.bus import Bus, BusConfig, BusError
from tests.conftest import free_port
from tests.multihost.conftest import ZENOH
from tests.test_view import start_view

pytestmark = pytest.mark.multihost
V = "car1"


def session(ep: str, certs, role: str, **more) -> Bus:
    cfg = BusConfig(
        config_file=str(ZENOH / "client-tls.json5"), connect=[ep], tls_dir=str(certs), tls_role=role, **more
    )
    return Bus(cfg)


def test_tls_and_access_control_on_the_pipeline(tmp_path, procs, wait_for):
    certs = make_certs(
        tmp_path / "certs",
        ["localhost", "127.0.0.1"],
        ["sensor", "estimator", "worker", "viewer", "intruder"],
    )
    foreign = make_certs(tmp_path / "foreign", ["localhost"], ["viewer"], ca_name="another CA")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    env = {"SETLOC_BUS__TLS_DIR": str(certs)}
    router = procs.start(
        "-m",
        "deploy.cli",
        "router",
        "--zenoh-config",
        str(ZENOH / "router-tls.json5"),
        "--listen",
        ep,
        env=env,
        clean=True,
    )
    client_env = dict(env, SETLOC_BUS__CONNECT=ep, SETLOC_BUS__CONFIG_FILE=str(ZENOH / "client-tls.json5"))
    with session(ep, certs, "viewer") as viewer:
        assert viewer.wait_alive(keys.alive(keys.POOL, "router", "0"), timeout=20), procs.stop(router)
        worker = procs.start("-m", "services.sivia_worker", "--instance", "w1", env=client_env, clean=True)
        assert viewer.wait_alive(keys.alive(keys.POOL, "sivia_worker", "w1"), timeout=90), procs.stop(worker)
        seen: list[PoseDomain] = []
        lock = threading.Lock()

        def on_pose(p: PoseDomain, _k: str) -> None:
            with lock:
                seen.append(p)

        viewer.subscribe(keys.stream(V, "pose"), PoseDomain, on_pose)
        vehicle = procs.start(
            "-m",
            "deploy.cli",
            "up",
            "--stack",
            "vehicle-host",
            "--quiet",
            "--run-dir",
            str(tmp_path / "run"),
            env=client_env,
            clean=True,
        )
        # the whole pipeline over TLS: the predictor's poses reach the viewer; the viewer's query is answered
        assert wait_for(lambda: any(p.mode != "initializing" for p in list(seen)), timeout=180), procs.stop(
            vehicle
        )
        answers = viewer.get(keys.stream(V, "pose"), PoseDomain, timeout=5)
        assert answers and answers[0][1].source == "predictor", "an authorised viewer cannot query the pose"
        # setloc view in the viewer role: the map and the domains reach it over TLS
        view, http, _ = start_view(procs, "--duration", "60", vehicle=V, env=client_env)

        def view_shows() -> bool:
            with urllib.request.urlopen(f"http://127.0.0.1:{http}/stats.json", timeout=5) as r:
                shown = json.load(r)
            return bool(shown["maps"]) and shown["frames"] > 10

        assert wait_for(view_shows, timeout=60), procs.stop(view)
        procs.stop(view)

        with session(ep, certs, "intruder") as intruder:  # signed by the CA, but no role
            fake = PoseDomain(
                t=1.0,
                source="intruder",
                mode="robust",
                boxes=np.array([[1e5, 1e5 + 1, 0, 1, 0, 1]]),
                R=0.5,
            )
            pub = intruder.publisher(keys.stream(V, "pose"), PoseDomain)
            for _ in range(20):
                pub.put(fake)
                time.sleep(0.05)
            # a job as the horizon would send it: the worker never sees it
            with session(ep, certs, "estimator") as estimator:
                job = sivia_job()
                ok = estimator.get(keys.sivia_job(V, "w1"), SiviaResult, payload=job, timeout=10)
                assert ok and ok[0][1].job_id == job.job_id, "the estimator's own job got no answer"
                try:
                    denied = intruder.get(keys.sivia_job(V, "w1"), SiviaResult, payload=job, timeout=3)
                except BusError:
                    denied = []
                assert denied == [], "an unauthorised session submitted a SIVIA job"
                assert intruder.get(keys.stream(V, "pose"), PoseDomain, timeout=2) == [], (
                    "the intruder read the pose"
                )
            # nor fake a worker (a token that would join every horizon's pool)
            with session(ep, certs, "viewer") as other:
                other.token(keys.alive(keys.POOL, "sivia_worker", "phantom"))
                time.sleep(0.5)
                workers = viewer.alive(keys.alive(keys.POOL, "sivia_worker", "x").rsplit("/", 1)[0] + "/*")
                assert workers == [keys.alive(keys.POOL, "sivia_worker", "w1")], workers
            time.sleep(1.0)
        with lock:
            assert seen and not any(p.source == "intruder" for p in seen), (
                "an unauthorised pose was delivered"
            )
        # only the estimators publish poses, only the sensor side publishes sensor streams (other
        # sessions than the viewer's own: a session sees its own puts)
        odom: list[Odometry] = []
        viewer.subscribe(keys.stream(V, "odom"), Odometry, lambda m, _k: odom.append(m))
        for role in ("viewer", "sensor", "worker"):
            with session(ep, certs, role) as other:
                pub = other.publisher(keys.stream(V, "pose"), PoseDomain)
                forged = PoseDomain(
                    t=2.0, source=role, mode="robust", boxes=np.array([[0.0, 1, 0, 1, 0, 1]]), R=0.5
                )
                for _ in range(10):
                    pub.put(forged)
                    time.sleep(0.02)
        with session(ep, certs, "estimator") as other:
            pub = other.publisher(keys.stream(V, "odom"), Odometry)
            for _ in range(10):
                pub.put(Odometry(t=99999.5, speed=50.0, yaw_rate=0.0))
                time.sleep(0.02)
        time.sleep(0.5)
        with lock:
            wrong = {p.source for p in seen} & {"viewer", "sensor", "worker"}
            assert not wrong, f"a pose from {wrong} was delivered"
        assert odom and not any(m.t == 99999.5 for m in odom), "an estimator published odometry"
    # a certificate from another CA does not get a session at all
    t0 = time.monotonic()
    with pytest.raises(BusError):  # the router is there: the client gives up when its wait is over
        session(ep, foreign, "viewer", connect_timeout_ms=2000).close()
    assert time.monotonic() - t0 < 10
    procs.stop(vehicle)


def sivia_job():
    """A small valid job (the worker's own warm-up problem, on the scenario's map id)."""
    from shared.estimators.horizon import HorizonProblem

    odo = np.column_stack([np.arange(21) * 0.05, np.ones(21), np.zeros(21)])
    problem = HorizonProblem(
        1.0,
        odo,
        {"dv_rel": 0.01, "dv_abs": 0.03, "dw": 0.004},
        np.array([0.0, 1.0]),
        np.array([[[0.0, 3.0], [0.0, 3.0]], [[0.5, 3.5], [0.0, 3.0]]]),
        1,
        np.array([0.5, 0.5, 0.1]),
    )
    return problem.job("acl-test", V, np.array([[[0.0, 5.0], [0.0, 5.0], [-3.2, 3.2]]]), 1.0, 100)


def test_a_compromised_estimator_under_tls(tmp_path):
    """An authenticated client gone bad (an ``estimator`` certificate of the deployment's CA, the
    role with the most keys) attacks every key it can reach for a minute (``tests/hostile_tls.py``;
    ten minutes: ``bench/hostile_tls.py``): every process stays up, every predictor pose with a
    claim holds the truth, and no process's memory runs away."""
    from tests.hostile_tls import run_attack

    a = run_attack(tmp_path, minutes=1.0, sample_s=10.0)
    assert all(a.alive.values()), a.alive
    assert a.claimed > 0.8 * 20 * a.duration_s, (a.claimed, a.poses)
    assert not a.misses, f"{len(a.misses)} poses missed the truth, first at t = {a.misses[0]}"
    assert sum(a.sent.values()) > 1000, a.sent
    for s, samples in a.rss.items():
        start, end = samples[0][1], samples[-1][1]
        assert end < 1.5 * start + 50.0, f"{s}: RSS {start:.0f} → {end:.0f} MB in a minute"
    print(
        f"\ncompromised estimator under TLS, {a.duration_s:.0f} s: {sum(a.sent.values()):,} messages sent; "
        f"{a.claimed} predictor poses with a claim, 0 misses; RSS "
        + ", ".join(f"{s} {v[0][1]:.0f} → {v[-1][1]:.0f} MB" for s, v in a.rss.items())
    )
