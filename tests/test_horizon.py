"""The horizon contractor (Alg. 5–6): the true pose survives, heading converges, q = 1 absorbs a bad fix."""

from __future__ import annotations

import numpy as np
import pytest

from shared.estimators.horizon import HorizonProblem
from shared.estimators.horizon_contractor import HorizonContractor
from shared.intervals import interval as iv
from shared.intervals.sivia import DimensionFirst, LargestFirst, sivia
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario


@pytest.fixture(scope="module")
def run():
    return simulate(load_scenario("paris-short"))


def setup_round(run, now: int, span: int = 300, every: int = 30, half: float = 3.0, seed: int = 0):
    """Fixes: true positions (with a random offset inside their ±half box) every `every` samples."""
    tr = run.track
    odo = np.array([[o.t, o.speed, o.yaw_rate] for o in run.odometry])
    idx = np.arange(now - span, now + 1, every)
    rng = np.random.default_rng(seed)
    centre = np.column_stack([tr.e[idx], tr.n[idx]]) + rng.uniform(-0.8 * half, 0.8 * half, (idx.size, 2))
    boxes = np.stack([centre - half, centre + half], axis=-1)
    truth = np.array([tr.e[now], tr.n[now], tr.psi[now]])
    return odo[idx[0] : now + 1], tr.t[idx], boxes, truth, idx


def round_problem(run, now: int, seed: int = 0, **fields) -> tuple[HorizonProblem, np.ndarray]:
    """The round of :func:`setup_round` (q = 1, ε 0.5 m / 2°) as a :class:`HorizonProblem`, with
    ``fields`` overriding its defaults; and the true pose."""
    odo, fix_t, boxes, truth, _ = setup_round(run, now, seed=seed)
    base = {"q": 1, "eps": EPS}
    p = HorizonProblem(
        t=float(odo[-1, 0]),
        odom=odo,
        bounds=run.scenario.odometry.bounds(),
        fix_t=fix_t,
        fixes=boxes,
        **{**base, **fields},
    )
    return p, truth


def x0_around(truth, half=20.0):
    return np.array(
        [
            [truth[0] - half, truth[0] + half],
            [truth[1] - half, truth[1] + half],
            [truth[2] - np.pi, truth[2] + np.pi],
        ]
    )


EPS = np.array([0.5, 0.5, np.radians(2.0)])


def solve(hc, x0, eps=EPS):
    return sivia(x0, hc, eps, bisector=DimensionFirst(2, np.radians(5), LargestFirst(eps)), max_boxes=20000)


def covers(sp, truth) -> bool:
    return bool(iv.box_contains(sp.boxes, np.broadcast_to(truth, (sp.boxes.shape[0], 3))).any())


@pytest.mark.parametrize("now", [600, 1000, 1150])
def test_true_pose_survives_and_heading_converges(run, now):
    odo, fix_t, boxes, truth, _ = setup_round(run, now)
    hc = HorizonContractor(odo, run.scenario.odometry.bounds(), fix_t, boxes, q=1)
    sp = solve(hc, x0_around(truth))
    assert covers(sp, truth)
    h = sp.hull
    assert h[2, 1] - h[2, 0] < np.radians(40.0), "the heading did not converge from ±π"
    assert (h[:2, 1] - h[:2, 0]).max() < 15.0


def test_contractor_never_drops_the_truth(run):
    odo, fix_t, boxes, truth, _ = setup_round(run, 1000)
    hc = HorizonContractor(odo, run.scenario.odometry.bounds(), fix_t, boxes, q=0)
    rng = np.random.default_rng(1)
    lo = truth - rng.uniform(0, 1, (256, 3)) * [5.0, 5.0, 0.3]
    hi = truth + rng.uniform(0, 1, (256, 3)) * [5.0, 5.0, 0.3]
    out = hc(np.stack([lo, hi], axis=-1))
    assert iv.box_contains(out, np.broadcast_to(truth, (256, 3))).all()
    assert not hc.last_failed.any()


def test_one_wrong_fix_q1_keeps_the_truth_q0_does_not(run):
    odo, fix_t, boxes, truth, _ = setup_round(run, 1000)
    bad = boxes.copy()
    bad[4] += 15.0  # one fix 15 m off in e and n
    b = run.scenario.odometry.bounds()
    sp1 = solve(HorizonContractor(odo, b, fix_t, bad, q=1), x0_around(truth))
    assert covers(sp1, truth)
    hc0 = HorizonContractor(odo, b, fix_t, bad, q=0)
    sp0 = solve(hc0, x0_around(truth))
    assert sp0.empty or not covers(sp0, truth)
    # which fix is wrong: the one that fails for every box of the q = 1 domain
    hc1 = HorizonContractor(odo, b, fix_t, bad, q=1)
    hc1(sp1.boxes)
    assert np.flatnonzero(hc1.last_failed.all(axis=0)).tolist() == [4]


def test_bad_input():
    odo = np.column_stack([np.arange(11) * 0.05, np.ones(11), np.zeros(11)])
    b = {"dv_rel": 0.01, "dv_abs": 0.03, "dw": 0.004}
    with pytest.raises(ValueError, match="odometry span"):
        HorizonContractor(odo, b, np.array([2.0]), np.zeros((1, 2, 2)), q=0)
    with pytest.raises(ValueError, match="q"):
        HorizonContractor(odo, b, np.array([0.2]), np.zeros((1, 2, 2)), q=1)


def test_robust_estimator_core_end_to_end_on_clean_fixes(run):
    from shared.estimators.horizon import RobustConfig, RobustEstimator
    from shared.map.drivable import DrivableMap
    from shared.protocol.messages import Fix

    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    cfg = RobustConfig(q=1)
    est = RobustEstimator(run.scenario.odometry.bounds(), dmap, cfg)
    est.warm_up()
    tr = run.track
    rng = np.random.default_rng(4)
    assert est.estimate() is None  # no history yet
    for k, odo in enumerate(run.odometry[:1101]):
        est.on_odometry(odo)
        if k % 30 == 0 and k >= 500:
            c = np.array([tr.e[k], tr.n[k], tr.u[k]]) + rng.uniform(-2, 2, 3)
            hull = np.stack([c - 3.0, c + 3.0], axis=-1).reshape(-1)
            est.on_fix(
                Fix(t=float(tr.t[k]), status="ok", n_sats=3, risk=cfg.r, hull=hull, boxes=np.zeros((0, 4)))
            )
    pose = est.estimate(budget_s=5.0)
    assert pose is not None and pose.o == len(est.positions) and pose.q == 1
    truth = np.array([tr.e[1100], tr.n[1100], tr.psi[1100]])
    b = pose.boxes.reshape(-1, 3, 2)
    assert iv.box_contains(b, np.broadcast_to(truth, (b.shape[0], 3))).any()
    assert pose.R < 1e-3 and est.risk_mismatches == 0
    assert np.degrees(pose.hull[5] - pose.hull[4]) < 40.0
