"""Off the map (predictor, integrity monitor): a straight road with a 30 m piece missing from the map.
The vehicle drives through the gap; the domain empties, the predictor dead-reckons without the map from
an older robust estimate (holding the truth), refuses robust estimates meanwhile, and takes the map
again once its domain lies on it; the monitor raises ``off_map``."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import trimesh

from shared.estimators.predictor import Predictor, PredictorConfig
from shared.integrity.monitor import IntegrityMonitor
from shared.intervals.interval import pose_contains
from shared.map.drivable import DrivableMap
from shared.protocol.messages import Odometry, PoseDomain
from sim_feeder.city import _triangulate

SPEED, RATE, GAP = 5.0, 20.0, (100.0, 130.0)
BOUNDS = {"dv_rel": 0.01, "dv_abs": 0.03, "dw": 0.004}


def road_with_a_gap() -> DrivableMap:
    """A 20 m wide road along n = 0 from e = −20 to 300 m, without e ∈ (100, 130) m."""
    road = shapely.union_all(
        [shapely.box(-20.0, -10.0, GAP[0], 10.0), shapely.box(GAP[1], -10.0, 300.0, 10.0)]
    )
    verts, faces = _triangulate(road, 8.0)
    mesh = trimesh.Trimesh(np.column_stack([verts, np.full(len(verts), 1.9)]), faces, process=False)
    return DrivableMap.from_mesh(mesh, "gap")


def truth(t: float) -> np.ndarray:
    return np.array([10.0 + SPEED * t, 0.0, 0.0])


def robust_at(t: float, fix_t: list[float]) -> PoseDomain:
    """A robust estimate around the truth (as a horizon would give on a right map)."""
    c = truth(t)
    box = np.array([c[0] - 2.0, c[0] + 2.0, c[1] - 1.5, c[1] + 1.5, -0.02, 0.02])
    return PoseDomain(t=t, source="horizon", mode="robust", boxes=box[None], R=1e-3, fix_t=fix_t)


@pytest.fixture(scope="module")
def drive():
    pred = Predictor(BOUNDS, road_with_a_gap(), PredictorConfig(off_map_lookback_s=6.0))
    mon = IntegrityMonitor()
    out = []
    for k in range(int(50 * RATE)):
        t = k / RATE
        pose = pred.on_odometry(Odometry(t=t, speed=SPEED, yaw_rate=0.0))
        integ = mon.judge(pose)
        taken = None
        if k % 10 == 0 and t > 1.0:  # a robust estimate 0.5 s late, of fixes over the last 2 s
            taken = pred.on_robust(robust_at(t - 0.5, [t - 2.5, t - 1.5, t - 0.5]))
        out.append((t, pose, integ, taken))
    return pred, out


def test_the_domain_empties_in_the_gap_and_the_predictor_says_off_map(drive):
    pred, out = drive
    t_leave = (GAP[0] - 10.0) / SPEED  # the truth leaves the map at 18 s
    flagged = [t for t, p, _, _ in out if p.off_map]
    assert pred.counts["off_map"] == 1 and flagged
    t_detect = flagged[0]
    # the domain's front is cut by the end of the road: it empties within a few seconds
    assert t_leave < t_detect < t_leave + 4.0
    for _, p, integ, _ in out:
        if p.off_map:
            assert p.mode == "degraded" and "off_map" in integ.alarms
    # while off the map, every domain holds the truth (dead reckoning without the map)
    for t, p, _, _ in out:
        if p.off_map:
            assert pose_contains(p.boxes, truth(t)), f"truth outside the off-map domain at {t:.2f} s"


def test_robust_estimates_are_refused_until_the_domain_is_back_on_the_map(drive):
    pred, out = drive
    flagged = [t for t, p, _, _ in out if p.off_map]
    t_back = flagged[-1] + 1.0 / RATE
    t_enter = (GAP[1] - 10.0) / SPEED  # the truth is on the map again at 24 s
    assert pred.counts["back_on_map"] == 1
    assert t_enter < t_back < t_enter + 4.0
    print(f"\nthe truth is on the map again at {t_enter:.2f} s; the map is taken again at {t_back:.2f} s")
    refused = [t for t, _, _, taken in out if taken is False and flagged[0] <= t]
    assert refused and pred.counts["off_map_refused"] >= len([t for t in refused if t <= t_back])
    # the first estimate taken after it has all its fixes after the domain came back
    taken_after = [t for t, _, _, taken in out if taken and t > flagged[-1]]
    assert taken_after and taken_after[0] - 2.5 > flagged[-1]
    # and the alarm is held a while after, then cleared
    last = [integ for t, _, integ, _ in out if t > flagged[-1] + 12.0]
    assert last and all("off_map" not in i.alarms for i in last)


def test_no_pose_claims_a_domain_without_the_truth_after_the_detection(drive):
    _, out = drive
    t_detect = next(t for t, p, _, _ in out if p.off_map)
    wrong = [
        t
        for t, p, _, _ in out
        if t >= t_detect and p.mode != "initializing" and not pose_contains(p.boxes, truth(t))
    ]
    assert wrong == []
    # before it, the map cut the truth out of the domain: the detection delay, claims with the truth outside
    before = [
        t
        for t, p, _, _ in out
        if t < t_detect and p.mode != "initializing" and not pose_contains(p.boxes, truth(t))
    ]
    print(
        f"\noff the map at 18.00 s, detected at {t_detect:.2f} s; "
        f"{len(before)} poses before it miss the truth"
    )
