"""The predictor (§VII-B): a valid pose domain at every odometry sample after initialization, late
robust estimates caught up, modes and protection levels; the service over Zenoh with its ring
buffer, JSON answers and ``setloc pose --at``."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from shared.estimators.horizon import RobustConfig, RobustEstimator
from shared.estimators.predictor import Predictor, PredictorConfig, protection_levels
from shared.intervals import interval as iv
from shared.intervals.interval import merge_boxes, pose_contains
from shared.map.drivable import DrivableMap
from shared.protocol import keys
from shared.protocol.messages import Odometry, PoseDomain
from tests.conftest import ROOT
from tests.test_robust import clean_fixes


@pytest.fixture(scope="module")
def robust_stream(offline_run):
    """paris-short with clean fixes: the odometry, and the robust estimates each tagged with the
    odometry index at which it arrives (0.4 s after its data time, as a late estimator would)."""
    run, _ = offline_run("paris-short")
    dm = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    est = RobustEstimator(run.scenario.odometry.bounds(), dm, RobustConfig())
    est.warm_up()
    fixes = clean_fixes(run, est.r)
    arrivals = []
    for k, odo in enumerate(run.odometry):
        est.on_odometry(odo)
        if k % 10 == 0:
            est.on_fix(fixes[k // 10])
            pose = est.estimate(budget_s=0.3)
            if pose is not None and pose.boxes.shape[0]:
                arrivals.append((k + 8, pose))
    return run, dm, est, arrivals


def truth_at(run, k):
    tr = run.track
    return np.array([tr.e[k], tr.n[k], tr.psi[k]])


def test_every_sample_gets_a_valid_domain_and_the_modes_follow(robust_stream):
    run, dm, _est, arrivals = robust_stream
    pred = Predictor(run.scenario.odometry.bounds(), dm, PredictorConfig(degraded_after_s=2.0))
    pred.warm_up()
    by_k = dict(arrivals)
    last_k = arrivals[len(arrivals) // 2][0]  # the robust estimates stop halfway
    modes = []
    for k, odo in enumerate(run.odometry):
        pose = pred.on_odometry(odo)
        assert pose is not None and pose.t == odo.t
        modes.append(pose.mode)
        if pose.mode != "initializing":
            assert pose_contains(pose.boxes, truth_at(run, k)), (
                f"truth outside the predicted domain at {odo.t}"
            )
            assert pose.boxes.shape[0] <= 64 and pose.pl is not None and pose.pl.horizontal > 0
            # the age of the newest fix with a position: the robust estimate's own, and since then
            assert pose.age_s == pytest.approx(pose.t - pred.robust.t + pred.robust.age_s)
        if k in by_k and k <= last_k:
            assert pred.on_robust(by_k[k])  # a late estimate, caught up from its data time
    assert modes[0] == "initializing"
    assert {"robust", "predicting", "degraded"} <= set(modes)
    assert modes[-1] == "degraded"
    assert pred.counts["catch_ups"] > 0


def test_older_robust_estimates_are_not_taken(robust_stream):
    run, dm, _est, arrivals = robust_stream
    pred = Predictor(run.scenario.odometry.bounds(), dm)
    k0, first = arrivals[3]
    for odo in run.odometry[: k0 + 1]:
        pred.on_odometry(odo)
    assert pred.on_robust(first)
    assert not pred.on_robust(arrivals[2][1])  # older than the one already used
    assert not pred.on_robust(first.model_copy(update={"boxes": np.zeros((0, 6)), "t": first.t + 1}))


def test_merge_keeps_every_box_covered():
    rng = np.random.default_rng(0)
    c = rng.uniform(0, 100, (500, 3))
    boxes = np.stack([c - 0.5, c + 0.5], axis=-1)
    merged = merge_boxes(boxes, 16)
    assert merged.shape[0] == 16
    corners = np.concatenate([boxes[..., 0], boxes[..., 1]])
    inside = np.stack([iv.box_contains(merged, np.broadcast_to(p, (16, 3))).any() for p in corners])
    assert inside.all()


def test_protection_levels_of_a_box():
    box = np.array([[[-2.0, 2.0], [-1.0, 1.0], [-0.1, 0.2]]])
    pl = protection_levels(box, np.array([0.0, 0.0, 0.0]))
    assert pl.horizontal == pytest.approx(np.hypot(2, 1)) and pl.along == 2.0 and pl.cross == 1.0
    assert pl.heading == pytest.approx(0.2)
    pl90 = protection_levels(box, np.array([0.0, 0.0, np.pi / 2]))
    assert pl90.along == pytest.approx(1.0) and pl90.cross == pytest.approx(2.0)


def test_predictor_service_ring_buffer_json_and_cli(bus, router, procs, robust_stream, wait_for, endpoint):
    run, _dm, _est, arrivals = robust_stream
    proc = procs.start("-m", "services.predictor", "--vehicle", "car8", "--set", 'scenario="paris-short"')
    assert bus.wait_alive(keys.alive("car8", "predictor", "0"), timeout=90), procs.stop(proc)
    poses: list[PoseDomain] = []
    arrived = threading.Condition()

    def on_pose(p, _k):
        with arrived:
            poses.append(p)
            arrived.notify_all()

    def wait_poses(count: int, timeout: float = 10.0) -> bool:
        with arrived:
            return arrived.wait_for(lambda: len(poses) >= count, timeout)

    bus.subscribe(keys.stream("car8", "pose"), PoseDomain, on_pose)
    odo_pub = bus.publisher(keys.stream("car8", "odom"), Odometry, block=True)
    rob_pub = bus.publisher(keys.stream("car8", "pose/robust"), PoseDomain, block=True)
    assert odo_pub.wait_matching(10) and rob_pub.wait_matching(10)
    by_k = dict(arrivals)
    n = 500
    # Each sample is answered before the next one is sent (as at the live 20 Hz), and a robust estimate
    # is sent once the sample it arrives at has been answered. Zenoh runs each subscriber's callback on
    # its own thread: odom and pose/robust are not taken in the order they were sent, so with samples
    # still queued a robust estimate could overtake them and be taken as newer than the state.
    for k, odo in enumerate(run.odometry[:n]):
        odo_pub.put(odo)
        assert wait_poses(k + 1), f"{len(poses)} poses for {k + 1} samples: " + procs.stop(proc)
        if k in by_k:
            rob_pub.put(by_k[k])
    with arrived:
        assert [p.t for p in poses] == [o.t for o in run.odometry[:n]]
        for p in poses:
            if p.mode != "initializing":
                k = round(p.t * 20)
                assert pose_contains(p.boxes, truth_at(run, k)), f"truth outside at {p.t}"
        assert any(p.mode != "initializing" for p in poses)

    def latest() -> PoseDomain:
        [(_, pose)] = bus.get(keys.stream("car8", "pose"), PoseDomain, timeout=5)
        return pose

    # the service publishes a pose, then files it in its ring buffer: the last one is filed shortly
    assert wait_for(lambda: latest().t == run.odometry[n - 1].t, timeout=10), latest().t
    latest_pose = latest()
    t_mid = run.odometry[300].t + 0.01
    [(_, at)] = bus.get(f"{keys.stream('car8', 'pose')}?t={t_mid}", PoseDomain, timeout=5)
    assert at.t == run.odometry[300].t
    with pytest.raises(Exception, match="not in the pose buffer"):
        bus.get(f"{keys.stream('car8', 'pose')}?t=-50", PoseDomain, timeout=5)
    [(_, js)] = bus.get(f"{keys.stream('car8', 'pose')}?format=json", PoseDomain, timeout=5)
    raw = [
        r.ok.payload.to_bytes()
        for r in bus.session.get(f"{keys.stream('car8', 'pose')}?format=json", timeout=5)
    ]
    assert json.loads(raw[0])["t"] == latest_pose.t and js.t == latest_pose.t
    cli = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "pose", "--vehicle", "car8", "--at", str(t_mid), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout.splitlines()[0])["t"] == run.odometry[300].t
    missing = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "pose", "--vehicle", "car8", "--at", "-50"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert missing.returncode == 1 and "not in the pose buffer" in missing.stderr
    assert proc.poll() is None


def test_compiled_summary_matches_the_reference():
    from shared.estimators.predictor import summary

    rng = np.random.default_rng(3)
    c = rng.uniform(-20, 20, (50, 3))
    h = rng.uniform(0.1, 3.0, (50, 3))
    boxes = np.stack([c - h, c + h], axis=-1)
    point, hull, pl = summary(boxes)
    vol = iv.box_volume(boxes)
    assert np.allclose(point, (vol[:, None] * 0.5 * (boxes[..., 0] + boxes[..., 1])).sum(0) / vol.sum())
    assert np.array_equal(hull, iv.box_hull(boxes))
    ref = protection_levels(boxes, point)
    assert np.allclose(pl, [ref.horizontal, ref.along, ref.cross, ref.heading])


BOUNDS = {"dv_rel": 0.02, "dv_abs": 0.05, "dw": 0.01}


def _carried(config: PredictorConfig, gap_s: float, speed: float = 5.0, seed: int = 0):
    """A predictor with a state of random boxes (no map), odometry at ``speed`` up to t = 2 s, then
    nothing for ``gap_s``: the state before the gap, the predictor, the pose after it."""
    rng = np.random.default_rng(seed)
    pred = Predictor(BOUNDS, None, config)
    for k in range(21):
        pred.on_odometry(Odometry(t=0.05 * k, speed=speed, yaw_rate=0.0))
    lo = rng.uniform(-50.0, 50.0, (6, 3))
    boxes = np.stack([lo, lo + rng.uniform(0.5, 20.0, (6, 3))], axis=-1)
    boxes[:, 2] = np.clip(boxes[:, 2], -3.0, 3.0)
    robust = PoseDomain(t=1.0, source="horizon", mode="robust", boxes=boxes.reshape(-1, 6), R=1e-3, chain=0.5)
    assert pred.on_robust(robust)
    for k in range(21, 41):
        pred.on_odometry(Odometry(t=0.05 * k, speed=speed, yaw_rate=0.0))
    before, t_before = pred.boxes.copy(), pred.t
    after = pred.on_odometry(Odometry(t=t_before + gap_s, speed=speed, yaw_rate=0.0))
    return before, t_before, pred, after


@pytest.mark.parametrize("gap_s,speed", [(10.0, 5.0), (1.0, 15.0), (25.0, 0.0)])
def test_a_domain_carried_across_an_odometry_gap_holds_every_pose_the_dynamics_allow(gap_s, speed):
    """Across a gap the state is carried by the dynamics alone: from any pose it held, any heading and
    any displacement up to the reach (min of top speed and last speed plus acceleration) lands in
    the carried domain, which claims the robust estimate's risk (its mode by its age); points on the
    reach's edge and inside it."""
    before, _, pred, after = _carried(PredictorConfig(), gap_s, speed)
    assert after is not None and after.R == 1e-3 and after.chain == 0.5
    assert after.mode == ("degraded" if gap_s + 1.0 > 3.0 else "predicting")  # by the estimate's age
    assert pred.counts["gaps_carried"] == 1 and pred.counts["odometry_gaps"] == 1
    reach = pred.gap_reach(gap_s)
    v0 = speed * (1 + BOUNDS["dv_rel"]) + BOUNDS["dv_abs"]
    assert reach >= min(20.0 * gap_s, v0 * gap_s + 4.0 * gap_s**2)
    rng = np.random.default_rng(1)
    boxes = after.boxes.reshape(-1, 3, 2)
    for _ in range(3000):
        b = before[rng.integers(before.shape[0])]
        start = rng.uniform(b[:2, 0], b[:2, 1])
        ang, r = rng.uniform(-np.pi, np.pi), reach * (1.0 if rng.random() < 0.3 else np.sqrt(rng.random()))
        pose = np.array([start[0] + r * np.cos(ang), start[1] + r * np.sin(ang), rng.uniform(-np.pi, np.pi)])
        assert pose_contains(boxes, pose), (pose, reach)


def test_a_gap_longer_than_the_carry_starts_again():
    for limit, gap in ((5.0, 6.0), (0.0, 2.0)):  # longer than the limit; 0: nothing is carried
        cfg = PredictorConfig(gap_carry_max_s=limit)
        _, _, pred, after = _carried(cfg, gap)
        assert after is not None and after.mode == "initializing" and after.R == 1.0
        assert pred.counts["gaps_carried"] == 0 and pred.counts["odometry_gaps"] == 1
