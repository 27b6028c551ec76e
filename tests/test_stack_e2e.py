"""The whole stack in real time on paris-short, real processes over a real router: feeder,
positioner, horizon, one SIVIA worker, predictor, integrity monitor. A pose for every odometry
sample, the truth inside every domain after initialization, the latency odometry → pose measured;
then the horizon is stopped (predicting, then degraded, with the staleness alarm) and restarted."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from shared.intervals.interval import pose_contains
from shared.map.segments import RoadNetwork
from shared.protocol import keys
from shared.protocol.messages import Integrity, Odometry, PoseDomain, RoadMatch, Truth
from shared.protocol.runlog import write_info
from tests.conftest import setloc_cli
from tests.foxglove_ws import FoxgloveClient
from tests.test_view import start_view

V = "car9"
pytestmark = pytest.mark.slow  # a whole stack in real time: a minute or more each


def start_stack(
    procs, bus, scenario: str, speed: float, duration: float | None = None, extra=(), feeder: bool = True
):
    scn = f'scenario="{scenario}"'
    started = {}
    for name, argv, ready in (
        *extra,
        (
            "sivia_worker",
            ["-m", "services.sivia_worker", "--instance", "e2e"],
            keys.alive(keys.POOL, "sivia_worker", "e2e"),
        ),
        (
            "positioner",
            ["-m", "services.positioner", "--vehicle", V, "--set", scn],
            keys.alive(V, "positioner", "0"),
        ),
        ("horizon", ["-m", "services.horizon", "--vehicle", V, "--set", scn], keys.alive(V, "horizon", "0")),
        (
            "predictor",
            ["-m", "services.predictor", "--vehicle", V, "--set", scn],
            keys.alive(V, "predictor", "0"),
        ),
        (
            "integrity",
            ["-m", "services.integrity", "--vehicle", V, "--set", scn],
            keys.alive(V, "integrity", "0"),
        ),
    ):
        started[name] = procs.start(*argv)
        assert bus.wait_alive(ready, timeout=120), procs.stop(started[name])
    if not feeder:  # the test publishes the sensor streams itself
        return started
    feeder_args = ["-m", "sim_feeder", "--vehicle", V, "--set", scn, "--set", f"speed={speed}"]
    if duration is not None:
        feeder_args += ["--set", f"duration_s={duration}"]
    started["feeder"] = procs.start(*feeder_args, "--set", "wait_subscribers_s=5")
    return started


def recorder(rec_dir) -> tuple[str, list[str], str]:
    """The recorder as an ``extra`` process of :func:`start_stack`, writing into ``rec_dir``."""
    argv = ["-m", "services.recorder", "--vehicle", V, "--set", f'run_dir="{rec_dir}"']
    return "recorder", argv, keys.alive(V, "recorder", "0")


def recording_counts(rec_dir) -> tuple[int, int]:
    """(records in the recorder's log, messages it counted as received) of a stopped recorder."""
    counted = sum(json.loads((rec_dir / "recording.json").read_text())["messages"].values())
    with (rec_dir / "bus.msgpack").open("rb") as fh:
        logged = sum(1 for _ in msgpack.Unpacker(fh, raw=False))
    return logged, counted


class Listener:
    def __init__(self, bus):
        self.lock = threading.Lock()
        self.odom_at: dict[float, float] = {}
        self.truth: dict[float, Truth] = {}
        self.poses: list[tuple[float, PoseDomain]] = []
        self.integrity: list[tuple[float, Integrity]] = []  # (arrival, message), as the poses
        self.roads: dict[float, RoadMatch] = {}
        bus.subscribe(keys.stream(V, "odom"), Odometry, self._odom)
        bus.subscribe(keys.stream(V, "road"), RoadMatch, self._road)
        bus.subscribe(keys.stream(V, "truth"), Truth, self._truth)
        bus.subscribe(keys.stream(V, "pose"), PoseDomain, self._pose)
        bus.subscribe(keys.stream(V, "integrity"), Integrity, self._integrity)

    def _odom(self, m, _k):
        with self.lock:
            self.odom_at[m.t] = time.monotonic()

    def _truth(self, m, _k):
        with self.lock:
            self.truth[m.t] = m

    def _pose(self, m, _k):
        with self.lock:
            self.poses.append((time.monotonic(), m))

    def _integrity(self, m, _k):
        with self.lock:
            self.integrity.append((time.monotonic(), m))

    def _road(self, m, _k):
        with self.lock:
            self.roads[m.t] = m


def test_real_time_stack_on_paris_short(bus, router, procs, offline_run, wait_for, tmp_path):
    run, _ = offline_run("paris-short")
    lis = Listener(bus)
    rec_dir = tmp_path / "run"
    extra = (
        recorder(rec_dir),
        (
            "cpf",
            ["-m", "services.cpf", "--vehicle", V, "--set", 'scenario="paris-short"'],
            keys.alive(V, "cpf", "0"),
        ),
    )
    started = start_stack(procs, bus, "paris-short", speed=1.0, extra=extra)
    feeder = started["feeder"]
    view = procs.start("-m", "deploy.cli", "watch", "--vehicle", V, "--once", "--duration", "50")
    probe = procs.start("tests/procs/latency_probe.py", V, "50")  # a plain Zenoh subscriber, same window
    # setloc view's Foxglove feed while the stack runs: the domain's SceneUpdates at the pose rate
    viewer, _, fox_port = start_view(procs, "--duration", "40", vehicle=V)

    def left_initialization() -> bool:  # the domains are empty before (~22 s)
        with lis.lock:
            return any(p.mode != "initializing" for _, p in lis.poses[-20:])

    assert wait_for(left_initialization, timeout=60), "no pose left initialization"
    client = FoxgloveClient(f"ws://127.0.0.1:{fox_port}")
    try:
        assert client.wait_channels({f"/setloc/{V}/domain"}, timeout=30), sorted(client.channels)
        client.subscribe([f"/setloc/{V}/domain"])
        got = [g for g in client.receive(5.0) if g[1] == f"/setloc/{V}/domain"]
    finally:
        client.close()
    fox_rate = (len(got) - 1) / (got[-1][0] - got[0][0])
    cubes = [len(SceneUpdate.FromString(g[3]).entities[0].cubes) for g in got]
    print(
        f"\nsetloc view: {len(got)} SceneUpdates in 5 s, {fox_rate:.1f} /s, cubes {min(cubes)}–{max(cubes)}"
    )
    assert 16.0 <= fox_rate <= 24.0 and 0 < max(cubes) <= 300
    assert wait_for(lambda: feeder.poll() is not None, timeout=150), "the feeder did not finish"
    assert view.wait(timeout=30) == 0 and probe.wait(timeout=30) == 0
    assert "Traceback" not in procs.stop(viewer)
    shown = view.stdout.read().decode()
    for what in ("mode", "protection levels", "alarms", "road", "odom → pose p50", "last robust round"):
        assert what in shown, f"setloc watch shows no {what!r}:\n{shown}"
    # the latency the view shows is the stack's: the independent subscriber's, within the noise
    shown_p99 = float(re.search(r"odom → pose p99\s*│\s*([0-9.]+) ms", shown).group(1))
    independent = json.loads(probe.stdout.read().decode().strip().splitlines()[-1])
    print(f"\nsetloc watch: odom → pose p99 {shown_p99:.2f} ms; an independent subscriber: {independent}")
    assert independent["n"] > 500
    assert shown_p99 <= 2.0 * independent["p99_ms"] + 10.0, (shown_p99, independent)
    time.sleep(1.0)
    n_odo = len(run.odometry)
    with lis.lock:
        poses = list(lis.poses)
        assert len(lis.odom_at) == n_odo
        by_t = {p.t: (at, p) for at, p in poses}
        assert set(by_t) == set(lis.odom_at), "not one pose per odometry sample"
        lat, after_init, inside = [], 0, 0
        for t, (at, p) in by_t.items():
            lat.append(at - lis.odom_at[t])
            if p.mode != "initializing":
                after_init += 1
                tr = lis.truth[t]
                inside += pose_contains(p.boxes, np.array([tr.e, tr.n, tr.heading]))
        integ = [m for _, m in lis.integrity]
    lat_ms = np.array(lat) * 1e3
    print(
        f"\n{len(by_t)} poses for {n_odo} odometry samples; {after_init} after initialization,"
        f" {inside} hold the truth; latency odometry → pose p50 {np.percentile(lat_ms, 50):.2f} ms,"
        f" p99 {np.percentile(lat_ms, 99):.2f} ms, max {lat_ms.max():.1f} ms"
    )
    assert after_init > 0.3 * n_odo, "the predictor never left initialization"
    assert inside == after_init, "the truth left the published domain"
    last = integ[-1]
    assert last.counters["truth_outside"] == 0 and last.counters["truth_inside"] > 0
    assert (
        sum(last.counters[r] for r in ("nominal", "misleading", "hazardously_misleading", "unavailable")) > 0
    )
    [(_, q)] = bus.get(keys.stream(V, "integrity"), Integrity, timeout=5)
    assert q.counters["poses"] >= len(by_t)
    # road identification: a match for every pose, holding the segments under the truth
    roads = RoadNetwork.build(offline_run("paris-short")[0].map_data().roads)
    with lis.lock:
        matches = dict(lis.roads)
    assert set(matches) == set(by_t), "not one road match per pose"
    claimed = [t for t, (_, p) in by_t.items() if p.mode != "initializing"]
    held = sum(
        set(roads.segments[i].id for i in roads.under(lis.truth[t].e, lis.truth[t].n))
        <= set(matches[t].segments)
        for t in claimed
    )
    unique = sum(matches[t].unique for t in claimed)
    print(
        f"\nroad: {len(matches)} matches; of {len(claimed)} claimed, {unique} unique, {held} hold the truth's"
    )
    assert held == len(claimed) and all(matches[t].R == by_t[t][1].R for t in claimed)
    shown = setloc_cli("pose", "--vehicle", V, timeout=60)
    assert shown.returncode == 0 and "road " in shown.stdout, shown.stdout + shown.stderr

    # the recording makes a report: latency measured at the recorder, the CPF beside the SMHF
    procs.stop(started["recorder"])
    write_info(rec_dir, kind="realtime", scenario="paris-short", vehicle=V)
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "report", str(rec_dir)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads((rec_dir / "summary.json").read_text())
    smhf, cpf = summary["smhf_q1"], summary["cpf"]
    print(out.stdout)
    assert smhf["consistency"] == 1.0 and smhf["availability"] == 1.0
    assert smhf["latency_ms"]["p50"] > 0 and smhf["latency_ms"]["n"] >= after_init
    assert smhf["deadline_misses"] is not None
    assert cpf["epochs"] > 0.5 * n_odo and cpf["latency_ms"]["p99"] > 0
    assert summary["roads"]["smhf_q1"]["true_in_set_share"] == 1.0  # the recorder kept the map's roads

    # the same run replayed through the pipeline (setloc eval --live-run): the live rounds' inputs
    # (the same fixes in the same horizons) and their misses within the binomial bound
    replay = tmp_path / "replay"
    out = setloc_cli("eval", "--live-run", str(rec_dir), "--out", str(replay), timeout=300)
    assert out.returncode == 0, out.stderr
    print(out.stdout)
    agree = json.loads((replay / "agreement.json").read_text())
    assert agree["live_rounds"] > 50 and agree["matched_share"] >= 0.95, agree
    # 100 % in the runs seen; not asserted exactly: whether a deadline-cut round names an outlier can
    # depend on how far it got, and an outlier leaves the buffer
    assert agree["same_buffer_share"] >= 0.95, agree
    replayed = json.loads((replay / "summary.json").read_text())["smhf_q1"]
    assert replayed["availability"] == 1.0
    assert replayed["misses"] <= replayed["misses_allowed_at_risk"]


def hull_area(p: PoseDomain) -> float:
    h = p.hull.reshape(3, 2)
    return float((h[0, 1] - h[0, 0]) * (h[1, 1] - h[1, 0]))


@pytest.mark.soak  # a fault over a minute of the live stack: make test-soak, beside the others
def test_horizon_stopped_then_restarted(bus, router, procs, wait_for):
    lis = Listener(bus)
    started = start_stack(procs, bus, "paris-loop", speed=2.0, duration=200.0)

    def seen(pred, since: float = 0.0) -> bool:
        with lis.lock:
            return any(at >= since and pred(p) for at, p in lis.poses)

    assert wait_for(lambda: seen(lambda p: p.mode == "robust"), timeout=120), "no robust pose at all"
    time.sleep(2.0)
    procs.stop(started["horizon"])
    t_kill = time.monotonic()
    time.sleep(4.0)  # 8 s of data at 2x: past the predictor's degraded_after_s (3 s)
    assert wait_for(lambda: seen(lambda p: p.mode == "degraded", t_kill), timeout=30), "never degraded"

    def alarmed() -> bool:
        with lis.lock:
            return any("robust_stale" in i.alarms and "gone:horizon/0" in i.alarms for _, i in lis.integrity)

    assert wait_for(alarmed, timeout=10), "the integrity monitor raised no staleness alarm"
    started["horizon"] = procs.start(
        "-m", "services.horizon", "--vehicle", V, "--set", 'scenario="paris-loop"'
    )
    assert bus.wait_alive(keys.alive(V, "horizon", "0"), timeout=60)
    t_back = time.monotonic()
    assert wait_for(lambda: seen(lambda p: p.mode == "robust", t_back + 0.5), timeout=90), (
        "never robust again"
    )
    with lis.lock:
        poses = list(lis.poses)
        truth = dict(lis.truth)
    outage = [p for at, p in poses if t_kill + 1.0 <= at <= t_back]
    assert outage, f"no pose while the horizon was down ({t_back - t_kill:.1f} s; {len(poses)} poses in all)"
    assert {p.mode for p in outage} <= {"predicting", "degraded"}
    areas = [hull_area(p) for p in outage]
    assert areas[-1] > areas[0], "the domain did not grow while predicting"
    for _, p in poses:
        if p.mode != "initializing" and p.t in truth:
            tr = truth[p.t]
            assert pose_contains(p.boxes, np.array([tr.e, tr.n, tr.heading])), f"truth outside at {p.t}"
    print(f"\noutage: {len(outage)} poses, hull area {areas[0]:.0f} → {areas[-1]:.0f} m²")
