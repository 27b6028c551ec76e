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


def road_with_gaps(*gaps: tuple[float, float], end: float = 300.0) -> DrivableMap:
    """A 20 m wide road along n = 0 from e = −20 m to ``end``, without the ``gaps`` (e from, to)."""
    road = shapely.box(-20.0, -10.0, end, 10.0)
    for a, b in gaps:
        road = road.difference(shapely.box(a, -11.0, b, 11.0))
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


def drive_on(drivable: DrivableMap, duration: float, odometry_gap: tuple[float, float] | None = None, **cfg):
    """The predictor and the monitor along the road at 5 m/s: (t, pose, integrity, robust taken?)."""
    pred = Predictor(BOUNDS, drivable, PredictorConfig(off_map_lookback_s=6.0, **cfg))
    mon = IntegrityMonitor()
    out = []
    for k in range(int(duration * RATE)):
        t = k / RATE
        if odometry_gap is not None and odometry_gap[0] <= t < odometry_gap[1]:
            continue
        pose = pred.on_odometry(Odometry(t=t, speed=SPEED, yaw_rate=0.0))
        integ = mon.judge(pose)
        taken = None
        if k % 10 == 0 and t > 1.0:  # a robust estimate 0.5 s late, of fixes over the last 2 s
            taken = pred.on_robust(robust_at(t - 0.5, [t - 2.5, t - 1.5, t - 0.5]))
        out.append((t, pose, integ, taken))
    return pred, out


@pytest.fixture(scope="module")
def drive():
    return drive_on(road_with_gaps(GAP), 50.0)


def claims_without_truth(out, since: float = -1.0) -> list[float]:
    """Times of the poses from ``since`` that claim a domain without the truth."""
    return [
        t
        for t, p, _, _ in out
        if t >= since and p.mode != "initializing" and not pose_contains(p.boxes, truth(t))
    ]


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


def test_a_second_gap_starts_from_a_state_built_after_the_return():
    # back on the map at ~24.5 s; a second gap at e ∈ (160, 175) m, which the truth enters at 30 s:
    # the dead reckoning starts from a state after the return (those of the first detection delay
    # were dropped) and holds the truth
    pred, out = drive_on(road_with_gaps(GAP, (160.0, 175.0)), 45.0)
    flagged = [t for t, p, _, _ in out if p.off_map]
    assert pred.counts["off_map"] == 2 and pred.counts["back_on_map"] == 2, pred.counts
    second = [t for t in flagged if t > 29.0]
    assert second and 30.0 < second[0] < 34.0
    assert claims_without_truth(out, since=second[0]) == []


def test_giving_up_then_a_probation_before_any_claim():
    # the road ends at e = 100 m for good: dead reckoning for off_map_max_s, then no claim; every
    # estimate taken later empties on its probation (the vehicle is off the road): never a claim
    pred, out = drive_on(road_with_gaps(end=GAP[0]), 45.0, off_map_max_s=8.0)
    t_detect = next(t for t, p, _, _ in out if p.off_map)
    gave_up = next(t for t, p, _, _ in out if t > t_detect and p.mode == "initializing")
    assert gave_up == pytest.approx(t_detect + 8.0, abs=0.2)
    later = [(p, i) for t, p, i, _ in out if t > gave_up]
    assert all(p.mode == "initializing" and p.R == 1.0 and p.off_map for p, _ in later)
    assert all("off_map" in i.alarms for _, i in later)
    assert pred.counts["probations"] >= 1 and claims_without_truth(out, since=t_detect) == []


def test_an_odometry_gap_while_off_the_map_keeps_the_estimates_after_it_on_probation():
    pred, out = drive_on(road_with_gaps(end=GAP[0]), 40.0, odometry_gap=(21.0, 23.0))
    after = [p for t, p, _, _ in out if t >= 23.0]
    assert pred.counts["odometry_gaps"] == 1 and pred.counts["probations"] >= 1
    assert all(p.mode == "initializing" and p.off_map for p in after)  # still off the road
    assert claims_without_truth(out, since=19.0) == []


def test_after_giving_up_a_right_estimate_claims_again_after_its_probation():
    # give up 2 s into the 30 m gap: the truth comes back onto the road at 24 s, a new estimate
    # lasts its probation there, and claims again, holding the truth
    pred, out = drive_on(road_with_gaps(GAP), 55.0, off_map_max_s=2.0)  # the road ends at 58 s
    t_detect = next(t for t, p, _, _ in out if p.off_map)
    back = [t for t, p, _, _ in out if t > t_detect and p.mode != "initializing" and not p.off_map]
    assert back, "never claimed again"
    assert claims_without_truth(out, since=t_detect) == []
    on_probation = [t for t, p, _, _ in out if t_detect + 2.0 < t < back[0] and p.boxes.shape[0]]
    assert on_probation and pred.counts["probations"] >= 1
    print(f"\ngave up at {t_detect + 2.0:.2f} s; claims again at {back[0]:.2f} s after a probation")
