"""Anytime soundness (DESIGN §5.4): less compute may only widen a domain, never lose the truth.

Budgets here are in work (kernel calls), not time, so that every cut is the same on every machine:
for random rounds and budgets b₁ < b₂, the hull of the answer at b₁ holds every box of the answer
at b₂, and every pose a brute-force sampler finds consistent with the round survives both — for the
solver alone (heading slices, the paper's 3D SIVIA) and for a whole round of the estimator (its prior,
its restart, its hedge of a cut step).
"""

from __future__ import annotations

import copy
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared.estimators import heading_slices as hs
from shared.estimators.horizon import HorizonProblem, LocalSolver, RobustConfig, RobustEstimator
from shared.estimators.pipeline import Latency, SmhfPipeline
from shared.estimators.positioner import PositionerConfig
from shared.intervals import interval as iv
from shared.intervals.interval import pose_contains
from shared.map.drivable import DrivableMap
from shared.map.pose_road import pose_road
from shared.protocol.messages import Odometry, PoseDomain, decode_json
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario
from tests.test_heading_slices import problem, sample_consistent
from tests.test_horizon import x0_around
from tests.test_robust import clean_fixes, moved

SETTINGS = settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def hull_holds(outer: np.ndarray, inner: np.ndarray) -> bool:
    """Whether every box of ``inner`` (k, 3, 2) lies in the hull of ``outer``."""
    if not inner.shape[0]:
        return True
    if not outer.shape[0]:
        return False
    h = iv.box_hull(outer)
    return bool(((inner[:, :, 0] >= h[None, :, 0]) & (inner[:, :, 1] <= h[None, :, 1])).all())


def calls_to_converge(solve) -> int:
    """The kernel calls a solve needs to converge (the smallest budget that does not stop it)."""
    k = 1
    while not solve(k).converged:
        k *= 2
    return k


@pytest.fixture(scope="module")
def run():
    return simulate(load_scenario("paris-short"))


@pytest.fixture(scope="module")
def road(run):
    return pose_road(DrivableMap.from_mesh(run.city.drivable, run.city.map_id), 0.25)


@pytest.fixture(scope="module")
def consistent(run, road):
    """Rounds of paris-short (some with wrong fixes) and the poses a sampler finds consistent."""
    out = {}
    for now, seed, wrong in [(600, 0, ()), (1000, 1, (3,)), (800, 3, (5,)), (1150, 2, (0, 4))]:
        p, truth = problem(run, now, seed, wrong)
        _, raster = road
        occ = (raster.occupancy, raster.x0, raster.y0, raster.cell)
        rng = np.random.default_rng(seed)
        poses = np.concatenate([sample_consistent(p, truth, 4000, rng, occ) for _ in range(3)])
        out[(now, seed, wrong)] = (p, truth, poses)
    return out


@SETTINGS
@given(case=st.integers(0, 3), cuts=st.lists(st.floats(0.0, 1.0), min_size=2, max_size=4))
def test_a_smaller_slice_budget_only_widens(consistent, road, case, cuts):
    p, truth, poses = list(consistent.values())[case]
    contractor, raster = road
    x0 = x0_around(truth)

    def solve(k):
        return hs.solve_slices(p, x0, contractor, raster, max_calls=k)

    full = calls_to_converge(solve)
    budgets = sorted({round(c * full) for c in cuts} | {full})
    results = [solve(k) for k in budgets]
    assert results[-1].converged
    for a, b in itertools.pairwise(results):
        assert hull_holds(a.boxes, b.boxes), f"budgets {budgets}: a larger one left its hull"
    for k, r in zip(budgets, results, strict=True):
        lost = [x for x in poses if not pose_contains(r.boxes, x)]
        assert not lost, f"{len(lost)} consistent poses lost at {k} of {full} calls"


@SETTINGS
@given(case=st.integers(0, 3), steps=st.lists(st.integers(0, 60), min_size=2, max_size=4))
def test_a_smaller_sivia_budget_only_widens(consistent, road, case, steps):
    p, truth, poses = list(consistent.values())[case]
    contractor, raster = road
    q = HorizonProblem(**{**p.__dict__, "method": "sivia"})
    x0 = x0_around(truth, half=8.0)
    budgets = sorted(set(steps))
    results = [q.solve(x0, contractor, raster, max_boxes=20000, max_calls=k) for k in budgets]
    for a, b in itertools.pairwise(results):
        assert hull_holds(a.boxes, b.boxes)
    near = poses[(np.abs(poses[:, :2] - truth[:2]) <= 8.0).all(axis=1)]
    for k, r in zip(budgets, results, strict=True):
        lost = [x for x in near if not pose_contains(r.boxes, x)]
        assert not lost, f"{len(lost)} consistent poses lost after {k} contractor calls"


def estimator_at(run, q: int, bad: int | None, until: float) -> tuple[RobustEstimator, np.ndarray]:
    """An estimator fed paris-short's odometry and clean fixes up to ``until`` (the ``bad``-th from
    the newest moved 25 m off: 1, the newest), with converged rounds on the way (its prior), and the
    true pose at its last sample."""
    cfg = RobustConfig(q=q)
    est = RobustEstimator(run.scenario.odometry.bounds(), run.drivable_map(), cfg)
    fixes = clean_fixes(run, cfg.r)
    ok_t = [f.t for f in fixes if f.status == "ok" and f.t < until]
    inject = moved(ok_t[-bad]) if bad else (lambda _i, f: f)
    k = 0
    for i, fix in enumerate(fixes):
        if fix.t > until:
            break
        while k < len(run.odometry) and run.odometry[k].t <= fix.t:
            est.on_odometry(run.odometry[k])
            k += 1
        est.on_fix(inject(i, fix))
        if fix.t < until - 8.0:
            est.estimate(budget_s=30.0)
    truth = next(m for m in run.truth if abs(m.t - est.odometry.array()[-1, 0]) < 1e-6)
    return est, np.array([truth.e, truth.n, truth.heading])


@pytest.mark.slow
@pytest.mark.parametrize(
    ("q", "bad", "until", "prior_off"),
    [
        *[(1, None, 40.0, 0.0), (1, 1, 46.0, 0.0), (1, 3, 58.0, 0.0), (0, 2, 52.0, 0.0), (0, 1, 64.0, 0.0)],
        *[(1, None, 40.0, 30.0), (0, None, 52.0, 25.0)],
    ],
)
def test_a_smaller_round_budget_only_widens_and_keeps_the_truth(run, q, bad, until, prior_off):
    """Whole rounds of the estimator on one state, each solve stopped after k kernel calls: a cut step
    is hedged by a restart, a prior or a fix goes only on a finished answer. ``prior_off``: the last
    domain (the prior) moved that far east, off the truth — a wrong round before this one: the
    finished round rejects it and restarts, a cut one cannot tell and must hold the restart too."""
    est, truth = estimator_at(run, q, bad, until)
    assert est.last is not None, "no prior to start from"
    if prior_off:
        b = est.last.boxes.reshape(-1, 3, 2).copy()
        b[:, 0] += prior_off
        est.last = est.last.model_copy(update={"boxes": b.reshape(-1, 6), "hull": iv.box_hull(b).reshape(-1)})
        assert not pose_contains(b, truth)
    keep = {id(x): x for x in (est.road, est.raster)}
    answers = []
    for k in (0, 1, 2, 4, 8, 16, 10**6):
        e = copy.deepcopy(est, memo=dict(keep))
        pose = e.estimate(
            budget_s=30.0, solver=LocalSolver(e.road, e.raster, e.config.max_boxes, max_calls=k)
        )
        assert pose is not None
        answers.append((k, pose.boxes.reshape(-1, 3, 2), pose.timed_out))
    assert not answers[-1][2], "the unbounded round did not finish"
    for (k1, a, _), (k2, b, _) in itertools.pairwise(answers):
        assert hull_holds(a, b), f"the round at {k1} calls does not hold the round at {k2} calls"
    for k, boxes, _ in answers:
        assert pose_contains(boxes, truth), f"the truth lost at {k} calls a solve"


def state_before_261(q: int | None = None, **config) -> tuple[RobustEstimator, np.ndarray]:
    """The horizon of paris-loop before its round at t = 261.6 s, rebuilt from ``data/cut_chain_261
    .json`` (a run with rounds cut at 20 ms and a positioner at 0.1 s): its odometry, its fixes (the
    lineage's own after 213.1 s, solved inside its poses; the newest, at 261.5 s, 9–11 m off the
    truth) and its last domain; with the true pose at 261.6 s."""
    data = json.loads((Path(__file__).parent / "data" / "cut_chain_261.json").read_text())
    scn = load_scenario("paris-loop")
    scn.route.duration_s = 1.0
    city = simulate(scn)
    est = RobustEstimator(
        city.odometry_bounds(),
        city.drivable_map(),
        RobustConfig(q=data["q"] if q is None else q, **config),
    )
    for t, speed, yaw_rate in data["odometry"]:
        est.on_odometry(Odometry(t=t, speed=speed, yaw_rate=yaw_rate))
    for f in data["fixes"]:
        est.positions.add(f["t"], np.array(f["box"]), f["prior"], f["chain"])
    est.last = decode_json(json.dumps(data["last"]), PoseDomain)
    return est, np.array(data["truth"])


@pytest.mark.parametrize("q", [0, 1])
def test_a_wrong_fix_of_the_lineage_own_is_held_by_a_cut_round(q):
    """The round at 261.6 s of paris-loop that lost the truth live: no independent fix since the
    lineage began, so no restart can hedge a cut step; the finished round proves the q-step empty and
    answers with its relaxation inside the prior (naming the fix at 261.5 s). Cut at 0–1 kernel calls,
    the q-step alone was the answer and the truth was outside it; now it is hedged by that relaxation,
    and every answer holds the next, larger budget's."""
    est, truth = state_before_261(q)
    keep = {id(x): x for x in (est.road, est.raster)}
    answers = []
    for k in (0, 1, 2, 4, 8, 10**6):
        e = copy.deepcopy(est, memo=dict(keep))
        pose = e.estimate(budget_s=30.0, solver=e.local_solver(max_calls=k))
        assert pose is not None
        answers.append((k, pose.boxes.reshape(-1, 3, 2)))
        assert pose_contains(answers[-1][1], truth), f"the truth lost at {k} calls a solve"
    assert not pose.timed_out, "the unbounded round did not finish"
    for (k1, a), (k2, b) in itertools.pairwise(answers):
        assert hull_holds(a, b), f"the round at {k1} calls does not hold the round at {k2} calls"


def test_a_hedged_answer_is_covered_by_at_most_max_boxes():
    """A cut step and its hedge each answer up to ``max_boxes``; their union is covered by at most
    that many hulls (a pose message holds at most 20,000 boxes: two full answers crashed the round),
    the truth still inside."""
    est, truth = state_before_261(0, max_boxes=16)
    hedged = 0
    for k in (0, 1, 2, 4):
        e = copy.deepcopy(est, memo={id(x): x for x in (est.road, est.raster)})
        pose = e.estimate(budget_s=30.0, solver=e.local_solver(max_calls=k))
        assert pose is not None and 0 < pose.boxes.shape[0] <= 16, (k, pose.boxes.shape)
        assert pose_contains(pose.boxes, truth), f"the truth lost at {k} calls a solve"
        hedged += e.counts["relaxed_hedges"]
    assert hedged, "no round was hedged: the union was not tested"


def window_misses(
    q: int, budget_s: float, t0: float, t1: float, fix_budget_s: float = 0.3, round_s: float | None = None
) -> tuple[int, int, int]:
    """paris-loop's data between ``t0`` and ``t1`` through the live pipeline (cold at ``t0``) with
    rounds cut at ``budget_s``, the positioner's at ``fix_budget_s`` and a round's result reaching the
    predictor ``round_s`` after its start (None: as long as it took): (poses claimed, of them missing
    the truth, rounds cut)."""
    scn = load_scenario("paris-loop")
    scn.route.duration_s = t1 + 1.0
    sim = simulate(scn)
    cfg = RobustConfig(q=q, budget_s=budget_s)
    pipe = SmhfPipeline(
        sim.drivable_map(),
        sim.odometry_bounds(),
        cfg,
        PositionerConfig(risk=cfg.r, budget_s=fix_budget_s),
        latency=Latency(round_s=round_s),
    )
    pipe.warm_up()
    truth = {round(m.t, 6): m for m in sim.truth}
    claimed = missed = cut = 0
    for name, msg in pipe.stream(e for e in sim.events() if t0 <= e[0] <= t1):
        if name == "pose/robust":
            cut += int(msg.timed_out)
        if name != "pose" or msg.mode == "initializing":
            continue
        tr = truth[round(msg.t, 6)]
        claimed += 1
        missed += not pose_contains(msg.boxes.reshape(-1, 3, 2), np.array([tr.e, tr.n, tr.heading]))
    return claimed, missed, cut


@pytest.mark.slow
@pytest.mark.parametrize(("q", "t0"), [(0, 150.0), (1, 215.0)])
def test_the_window_that_failed_holds_the_truth_at_the_smallest_budget(q, t0):
    """paris-loop up to 300 s, rounds cut at 20 ms (the window of the issue; cold from ``t0``): before,
    a reflected fix (t = 261.5 s, 27 m off, then another at 289 s) made the initial domain exclude the
    truth (it was the newest fix grown), the cut round published its pending boxes as robust, and the
    positioner, solving inside that domain, confirmed it: here 731 (q = 0) and 148 (q = 1) poses
    claimed their risk with the truth outside, the domain 70–100 m off from 290 s on."""
    claimed, missed, cut = window_misses(q, 0.02, t0, 300.0)
    print(
        f"\nq = {q}, 20 ms rounds, paris-loop {t0:g}–300 s: {claimed} poses claimed, {missed} miss;"
        f" {cut} rounds cut"
    )
    assert claimed > 20 * 30 and cut > 0
    assert missed == 0


def test_a_restarted_horizon_continues_the_lineage_it_is_fed(run):
    """A horizon started beside a running stack gets fixes solved inside the predictor's poses,
    evidence for their lineage alone: without the predictor's pose it never has a round (the restarted
    horizon of the live fault test stayed silent), with it as the prior the lineage goes on and holds
    the truth. A pose of a lineage it ended itself, or one that claims nothing, is not taken."""
    old, _ = estimator_at(run, 1, None, 40.0)
    prior = old.last
    assert prior is not None and prior.chain is not None
    cfg = old.config
    est = RobustEstimator(run.scenario.odometry.bounds(), run.drivable_map(), cfg)
    start = prior.t - 6.0
    odo = [o for o in run.odometry if start <= o.t <= 46.0]
    k = 0
    for fix in clean_fixes(run, cfg.r):
        if not start <= fix.t <= 46.0:
            continue
        while k < len(odo) and odo[k].t <= fix.t:
            est.on_odometry(odo[k])
            k += 1
        est.on_fix(fix.model_copy(update={"prior": True, "chain": prior.chain}))
    assert est.estimate(budget_s=30.0) is None, "a round from fixes that are no evidence for it"
    assert not est.adopt(prior.model_copy(update={"mode": "initializing"}))
    est.ended.append(prior.chain)
    assert not est.adopt(prior)
    est.ended.clear()
    assert est.adopt(prior) and not est.adopt(prior), "taken once, while there is no last domain"
    pose = est.estimate(budget_s=30.0)
    assert pose is not None and pose.boxes.shape[0] and pose.chain == prior.chain
    tr = next(m for m in run.truth if abs(m.t - pose.t) < 1e-6)
    assert pose_contains(pose.boxes.reshape(-1, 3, 2), np.array([tr.e, tr.n, tr.heading]))
