"""The point estimate inside the domain (shared/estimators/point_estimate.py): the odometry's nominal
path, its fit to the fixes' least-squares positions, the projection into the hull that never moves
it away from a truth the hull holds; and the robust estimator and predictor that carry it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.estimators.horizon import RobustConfig, RobustEstimator
from shared.estimators.point_estimate import dead_reckon, fit_path, keep_in, nominal_path
from shared.estimators.predictor import Predictor, protection_levels
from tests.test_robust import clean_fixes


def _odometry(n: int = 101, dt: float = 0.1, v: float = 10.0, w: float = 0.0) -> np.ndarray:
    t = np.arange(n) * dt
    return np.stack([t, np.full(n, v), np.full(n, w)], axis=-1)


def test_nominal_path_follows_a_straight_line_and_a_circle():
    line = nominal_path(_odometry())
    assert line[-1] == pytest.approx([100.0, 0.0, 0.0], abs=1e-9)
    w = 2.0 * math.pi / 10.0  # one turn in 10 s at 10 m/s: a circle of radius 10/w
    circle = nominal_path(_odometry(w=w))
    assert circle[-1, :2] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert circle[-1, 2] == pytest.approx(2.0 * math.pi)
    quarter = circle[25]
    r = 10.0 / w
    assert quarter[:2] == pytest.approx([r, r], rel=1e-3)


def test_dead_reckoning_turns_the_path_by_the_start_heading():
    end = dead_reckon(np.array([5.0, -3.0, math.pi / 2]), _odometry())
    assert end == pytest.approx([5.0, 97.0, math.pi / 2], abs=1e-9)


def test_the_fit_recovers_position_and_heading_from_noisy_fixes():
    """A curved path at an unknown heading and place, fixes every second with 10 m errors (σ), in 50
    draws: the fitted end lies closer to the truth than the fixes do (medians), the heading within a
    few degrees."""
    rng = np.random.default_rng(7)
    odo = _odometry(w=0.05)
    path = nominal_path(odo)
    end_err, fix_err, psi_err = [], [], []
    for _ in range(50):
        theta, origin = rng.uniform(-math.pi, math.pi), rng.uniform(-500.0, 500.0, 2)
        true = dead_reckon(np.array([*origin, theta]), odo)
        c, s = math.cos(theta), math.sin(theta)
        at = path[::10, :2] @ np.array([[c, s], [-s, c]]) + origin  # rotated by θ, moved to the origin
        errors = rng.normal(0.0, 10.0, at.shape)
        fit = fit_path(odo, odo[::10, 0], at + errors, heading=0.0)
        assert fit is not None
        end_err.append(math.hypot(*(fit[:2] - true[:2])))
        fix_err.extend(np.hypot(*errors.T))
        psi_err.append(abs(math.remainder(fit[2] - true[2], 2.0 * math.pi)))
    assert np.median(end_err) < 0.7 * np.median(fix_err)
    assert np.median(psi_err) < math.radians(10.0)


def test_the_fit_needs_a_fix_inside_the_odometry_and_keeps_the_heading_when_still():
    still = _odometry(v=0.0)
    assert fit_path(still, np.array([50.0]), np.array([[1.0, 2.0]]), heading=0.3) is None
    fit = fit_path(still, np.array([2.0, 4.0]), np.array([[1.0, 2.0], [3.0, 4.0]]), heading=0.3)
    assert fit == pytest.approx([2.0, 3.0, 0.3])


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-500, 500), min_size=6, max_size=6),
    st.lists(st.floats(0, 1), min_size=3, max_size=3),
    st.lists(st.floats(-2000, 2000), min_size=2, max_size=2),
    st.floats(-20.0, 20.0),
)
def test_keeping_the_point_in_the_hull_never_moves_it_away_from_a_truth_inside(corners, where, point, psi):
    """Projection onto a convex set is non-expansive: for any truth in the hull, the kept position is
    no farther from it than the point's was."""
    c = np.array(corners).reshape(3, 2)
    hull = np.sort(c, axis=1)
    hull[2] = np.array([-1.0, 1.5]) if c[2, 0] < 0 else np.array([-math.pi, math.pi + 1.0])
    truth = hull[:, 0] + np.array(where) * (hull[:, 1] - hull[:, 0])
    x = np.array([*point, psi])
    kept = keep_in(x, hull)
    assert np.all((hull[:2, 0] <= kept[:2]) & (kept[:2] <= hull[:2, 1]))
    assert math.hypot(*(kept[:2] - truth[:2])) <= math.hypot(*(x[:2] - truth[:2])) + 1e-9
    # the heading (a circle, not convex: no such promise) lands in the hull's interval, turned by
    # whole turns only where it was already in it
    assert abs(kept[2] - 0.5 * (hull[2, 0] + hull[2, 1])) <= math.pi + 1e-9
    if hull[2, 1] - hull[2, 0] < 2.0 * math.pi:
        assert hull[2, 0] <= kept[2] <= hull[2, 1]
    if abs(math.remainder(x[2] - kept[2], 2.0 * math.pi)) > 1e-9:
        assert kept[2] in (hull[2, 0], hull[2, 1])


def test_robust_rounds_and_the_predictor_carry_the_fitted_point_inside_the_domain(offline_run):
    """Fixes 300 m wide around the truth and least-squares positions 10 m off it (σ): with
    ``point="fitted"`` the robust domains are the same as with the centre, their points far closer to
    the truth and inside them; the predictor carries the point with the odometry, inside each of its
    domains, and its protection levels are about it."""
    run, _ = offline_run("paris-short")
    rng = np.random.default_rng(3)
    tr = run.track
    cfg = RobustConfig(q=1, density=0.1, eps_domain_share=1 / 32, budget_s=5.0)
    fixes = []
    for fix in clean_fixes(run, cfg.r, half=150.0):
        k = int(np.searchsorted(tr.t, fix.t))
        ls = [float(tr.e[k] + rng.normal(0, 10)), float(tr.n[k] + rng.normal(0, 10))]
        fixes.append(fix.model_copy(update={"point": ls}))
    est = {m: RobustEstimator(run.odometry_bounds(), run.drivable_map(), cfg.model_copy(update={"point": m}))
           for m in ("centre", "fitted")}  # fmt: skip
    pred = Predictor(run.odometry_bounds(), run.drivable_map())
    err = {"centre": [], "fitted": [], "predicted": []}
    k = 0
    for fix in fixes:
        while k < len(run.odometry) and run.odometry[k].t <= fix.t:
            p = pred.on_odometry(run.odometry[k])
            if p is not None and p.mode != "initializing":
                hull = np.asarray(p.hull).reshape(3, 2)
                assert p.anchored and np.all((hull[:, 0] <= p.point) & (p.point <= hull[:, 1]))
                levels = protection_levels(p.boxes.reshape(-1, 3, 2), np.array(p.point))
                assert p.pl.horizontal == pytest.approx(levels.horizontal)
                j = int(np.searchsorted(tr.t, p.t))
                err["predicted"].append(math.hypot(p.point[0] - tr.e[j], p.point[1] - tr.n[j]))
            for e in est.values():
                e.on_odometry(run.odometry[k])
            k += 1
        poses = {}
        for m, e in est.items():
            e.on_fix(fix)
            poses[m] = e.estimate()
        c, f = poses["centre"], poses["fitted"]
        if f is None or not f.boxes.shape[0]:
            continue
        assert f.anchored and not c.anchored
        if not (c.timed_out or f.timed_out):
            assert np.array_equal(c.boxes, f.boxes)  # the same domain (rounds finished alike)
        hull = np.asarray(f.hull).reshape(3, 2)
        assert np.all((hull[:2, 0] <= f.point[:2]) & (f.point[:2] <= hull[:2, 1]))
        j = int(np.searchsorted(tr.t, f.t))
        for m, pose in poses.items():
            err[m].append(math.hypot(pose.point[0] - tr.e[j], pose.point[1] - tr.n[j]))
        pred.on_robust(f)
        if len(err["fitted"]) >= 8:
            break
    assert len(err["fitted"]) >= 8 and len(err["predicted"]) >= 20
    assert np.median(err["fitted"]) < 0.5 * np.median(err["centre"])
    assert np.median(err["fitted"]) < 10.0 and np.median(err["predicted"]) < 15.0


def test_without_least_squares_the_last_estimate_is_carried_by_the_odometry():
    """No least-squares position in the odometry the horizon keeps: the round's point is the last
    round's, dead-reckoned (here 10 s north at 5 m/s), kept in the hull; nothing to carry, none."""
    from shared.protocol.messages import Odometry, PoseDomain

    est = RobustEstimator({"dv_rel": 0.01, "dv_abs": 0.1, "dw": 0.01}, None, RobustConfig(point="fitted"))
    for k in range(101):
        est.on_odometry(Odometry(t=100.0 + 0.1 * k, speed=5.0, yaw_rate=0.0))
    hull = np.array([[-100.0, 100.0], [-100.0, 100.0], [-math.pi, math.pi]])
    assert est._fitted_point(110.0, hull, 0.0) is None
    box = np.array([[[0.0, 1.0], [0.0, 1.0], [1.5, 1.6]]]).reshape(1, 6)
    est.last = PoseDomain(t=100.0, source="horizon", mode="robust", boxes=box, point=[3.0, 4.0, math.pi / 2],
                          R=1e-3, anchored=True)  # fmt: skip
    assert est._fitted_point(110.0, hull, 0.0) == pytest.approx([3.0, 54.0, math.pi / 2])
    assert est._fitted_point(110.0, np.array([[-100.0, 100.0], [-100.0, 20.0], [0.0, 3.0]]), 0.0) == (
        pytest.approx([3.0, 20.0, math.pi / 2])
    )


def test_least_squares_positions_are_kept_in_data_time_order():
    """A late fix's position takes its place, a repeated epoch is kept once, a full store drops its
    oldest; a wild future time does not lock the newer ones out (the fit only reads the odometry's
    window)."""
    from shared.protocol.messages import Fix

    est = RobustEstimator({"dv_rel": 0.01, "dv_abs": 0.1, "dw": 0.01}, None, RobustConfig(point="fitted"))

    def offer(t: float) -> None:
        est.on_fix(
            Fix(t=t, status="insufficient", n_sats=0, risk=est.r, boxes=np.zeros((0, 4)), point=[t, 0.0])
        )

    for t in (1.0, 3.0, 1e9, 2.0, 3.0, 4.0):
        offer(t)
    assert [p[0] for p in est.ls_points] == [1.0, 2.0, 3.0, 4.0, 1e9]
    for k in range(300):
        offer(10.0 + k)
    times = [p[0] for p in est.ls_points]
    assert len(times) == est.ls_points.maxlen and times == sorted(times) and times[-1] == 1e9
    offer(0.5)  # older than all a full store keeps
    assert [p[0] for p in est.ls_points] == times
