"""Rounds by heading slices (shared/estimators/heading_slices.py): every pose a brute-force sampler
finds consistent with a round lies in the domain; never empty where the paper's 3D SIVIA (per
sample, fine ε) finds a solution; budgets and caps keep the pending slices whole."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from shared.estimators import heading_slices as hs
from shared.estimators.horizon import HorizonProblem
from shared.intervals import interval as iv
from shared.intervals.interval import pose_contains
from shared.map.drivable import DrivableMap
from shared.map.pose_road import pose_road
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario
from tests.test_horizon import EPS, round_problem, x0_around


@pytest.fixture(scope="module")
def run():
    return simulate(load_scenario("paris-short"))


@pytest.fixture(scope="module")
def road(run):
    road, raster = pose_road(DrivableMap.from_mesh(run.city.drivable, run.city.map_id), 0.25)
    return road, raster


def problem(run, now, seed, wrong=()):
    """A round of paris-short (the road raster in it) with the fixes ``wrong`` moved 8–20 m off."""
    p, truth = round_problem(run, now, seed, raster_cell=0.25)
    rng = np.random.default_rng(seed + 100)
    for k in wrong:
        p.fixes[k] += rng.choice([-1.0, 1.0], 2)[:, None] * rng.uniform(8.0, 20.0, 2)[:, None]
    return p, truth


def sample_consistent(p: HorizonProblem, truth, n, rng, occupied=None):
    """Poses now near the truth whose odometry (drawn within its bounds, integrated backward with the
    model of Eq. 1: position along the heading at the sample's start) meets ≥ o − q fix boxes, every
    position since the oldest fix on an occupied raster cell when ``occupied`` is given."""
    t, v, w = p.odom[:, 0], p.odom[:-1, 1], p.odom[:-1, 2]
    T = np.diff(t)
    b = p.bounds
    dv = b["dv_rel"] * np.abs(v) + b["dv_abs"]
    vs = v + rng.uniform(-1.0, 1.0, (n, v.size)) * dv
    ws = w + rng.uniform(-1.0, 1.0, (n, w.size)) * b["dw"]
    st = np.empty((t.size, n, 3))
    st[-1, :, :2] = truth[:2] + rng.uniform(-4.0, 4.0, (n, 2))
    st[-1, :, 2] = truth[2] + rng.uniform(-0.15, 0.15, n)
    for i in range(T.size - 1, -1, -1):
        psi = st[i + 1, :, 2] - T[i] * ws[:, i]
        st[i, :, 0] = st[i + 1, :, 0] - T[i] * vs[:, i] * np.cos(psi)
        st[i, :, 1] = st[i + 1, :, 1] - T[i] * vs[:, i] * np.sin(psi)
        st[i, :, 2] = psi
    met = np.zeros(n, dtype=int)
    for tk, box in zip(p.fix_t, p.fixes, strict=True):
        j = min(int(np.searchsorted(t, tk, side="right")) - 1, t.size - 2)
        dt = tk - t[j]
        e = st[j, :, 0] + dt * vs[:, j] * np.cos(st[j, :, 2])
        nn = st[j, :, 1] + dt * vs[:, j] * np.sin(st[j, :, 2])
        met += (box[0, 0] <= e) & (e <= box[0, 1]) & (box[1, 0] <= nn) & (nn <= box[1, 1])
    ok = met >= p.o - p.q
    if occupied is not None:
        occ, x0, y0, cell = occupied
        i = np.floor((st[..., 0] - x0) / cell).astype(int)
        j = np.floor((st[..., 1] - y0) / cell).astype(int)
        inside = (i >= 0) & (i < occ.shape[0]) & (j >= 0) & (j < occ.shape[1])
        on = np.zeros(inside.shape, dtype=bool)
        on[inside] = occ[i[inside], j[inside]]
        ok &= on.all(axis=0)
    return st[-1, ok]


@pytest.mark.parametrize("now,seed,wrong", [(600, 0, ()), (1000, 1, (3,)), (1150, 2, (0,)), (800, 3, (5,))])
@pytest.mark.parametrize("with_road", [False, True])
def test_every_pose_the_sampler_finds_consistent_is_in_the_domain(run, road, now, seed, wrong, with_road):
    p, truth = problem(run, now, seed, wrong)
    contractor, raster = road if with_road else (None, None)
    sp = hs.solve_slices(p, x0_around(truth), contractor, raster)
    assert sp.stopped_by == "done"
    rng = np.random.default_rng(seed)
    occ = (raster.occupancy, raster.x0, raster.y0, raster.cell) if with_road else None
    poses = np.concatenate([sample_consistent(p, truth, 4000, rng, occ) for _ in range(3)])
    assert poses.shape[0] >= 20, "the sampler found too few consistent poses to say anything"
    # the same domain given as one initial box per slice, as a prior gives it
    per_slice = hs.solve_slices(p, np.concatenate(p.split(x0_around(truth), 10**6)), contractor, raster)
    for boxes in (sp.boxes, per_slice.boxes):
        missed = [x for x in poses if not pose_contains(boxes, x)]
        assert not missed, f"{len(missed)} of {poses.shape[0]} consistent poses lost, e.g. {missed[0]}"
        assert pose_contains(boxes, truth)


@pytest.mark.parametrize("seed", range(6))
def test_never_empty_where_the_per_sample_sivia_finds_a_solution(run, road, seed):
    rng = np.random.default_rng(seed)
    now = int(rng.integers(500, 1200))
    wrong = tuple(rng.choice(11, size=int(rng.integers(0, 4)), replace=False))
    p, truth = problem(run, now, seed, wrong)
    contractor, raster = road
    fast = hs.solve_slices(p, x0_around(truth), contractor, raster)
    ref_p = HorizonProblem(
        **{**p.__dict__, "macro": 1, "method": "sivia", "eps": np.array([0.3, 0.3, math.radians(1.0)])}
    )
    ref = ref_p.solve(x0_around(truth), contractor, raster, max_boxes=20000)
    if ref.boxes.shape[0]:
        assert fast.boxes.shape[0], (
            f"{len(wrong)} wrong fixes: the 3D SIVIA keeps {ref.boxes.shape[0]} boxes, the slices none"
        )
    if len(wrong) <= p.q:
        assert pose_contains(fast.boxes, truth)


def test_a_budget_keeps_the_unsolved_slices_whole(run, road):
    p, truth = problem(run, 1000, 1)
    contractor, raster = road
    sp = hs.solve_slices(p, x0_around(truth), contractor, raster, budget_s=1e-9, chunk=4)
    assert sp.stopped_by == "time" and sp.n_pending > 0
    assert pose_contains(sp.boxes, truth)
    # every slice of the initial domain is there, whole: 180 of 2°, covering [ψ − π, ψ + π]
    pend = sp.pending[np.argsort(sp.pending[:, 2, 0])]
    assert sp.n_pending == 180 and (pend[1:, 2, 0] == pend[:-1, 2, 1]).all()
    assert pend[0, 2, 0] == truth[2] - np.pi and pend[-1, 2, 1] == truth[2] + np.pi


def test_a_full_slice_keeps_its_pending_cells(run, road, monkeypatch):
    p, truth = problem(run, 1000, 1)
    x0 = x0_around(truth)
    x0[2] = [truth[2] - 0.03, truth[2] + 0.03]
    monkeypatch.setattr(hs, "SLICE_CAP", 8)
    sp = hs.solve_slices(p, x0, None, None)
    assert sp.stopped_by == "boxes" and sp.n_pending > 0
    assert pose_contains(sp.boxes, truth)


def test_slices_share_their_bounds_and_merge_by_cell():
    sl = hs.heading_slices(-math.pi, math.pi, math.radians(2.0))
    assert sl[0, 0] == -math.pi and sl[-1, 1] == math.pi
    assert (sl[1:, 0] == sl[:-1, 1]).all() and sl.shape[0] == 180
    cell = np.array([[0.0, 1.0], [2.0, 3.0]])
    boxes = np.stack(
        [np.vstack([cell, [a, b]]) for a, b in sl[:3]] + [np.array([[1.0, 2.0], [2.0, 3.0], [0.0, 0.1]])]
    )
    m = hs.merge_slices(boxes)
    assert m.shape[0] == 2
    merged = m[(m[:, 0, 0] == 0.0)][0]
    assert merged[2, 0] == sl[0, 0] and merged[2, 1] == sl[2, 1]


def test_a_converged_round_is_narrower_than_eps_or_settled(run, road):
    p, truth = problem(run, 600, 0)
    _, raster = road
    sp = hs.solve_slices(p, x0_around(truth), None, raster)
    assert sp.stopped_by == "done" and sp.n_pending == 0
    w = iv.box_width(sp.boxes)
    # cells wider than ε are settled: they hold ≥ o − q whole regions, so they are few and large
    wide = (w[:, :2] >= EPS[:2]).any(axis=1)
    assert wide.any() and (~wide).any()


def test_a_quadtree_cut_by_its_share_of_the_time_keeps_every_consistent_pose(run, road, monkeypatch):
    """A host measured slow (few cells judged a second): each quadtree call gets little work, stops
    with its unjudged cells whole, and the round still holds every pose the sampler finds."""
    p, truth = problem(run, 800, 3)
    p = dataclasses.replace(p, eps=np.array([0.1, 0.1, p.eps[2]]))  # fine cells: thousands to judge
    contractor, raster = road
    full = hs.solve_slices(p, x0_around(truth), contractor, raster)
    rate = hs.WorkRate()
    rate.per_s = 4000.0
    monkeypatch.setattr(hs, "_JUDGE_RATE", rate)
    sp = hs.solve_slices(p, x0_around(truth), contractor, raster, budget_s=0.05)
    assert sp.stopped_by == "time" and sp.n_pending > 0, sp.stopped_by
    assert sp.n_processed < full.n_processed
    poses = sample_consistent(p, truth, 6000, np.random.default_rng(7), None)
    assert poses.shape[0] >= 20
    missed = [x for x in poses if not pose_contains(sp.boxes, x)]
    assert not missed, f"{len(missed)} of {poses.shape[0]} consistent poses lost, e.g. {missed[0]}"
    assert pose_contains(sp.boxes, truth)


def test_the_judging_rate_follows_a_slower_host_at_once_and_a_faster_one_slowly():
    rate = hs.WorkRate()
    rate.observe(100, 0.001)  # too little work to time
    assert rate.per_s == 0.0
    rate.observe(100_000, 1.0)
    assert rate.per_s == 100_000.0
    rate.observe(30_000, 1.0)  # three times slower: believed at once
    assert rate.per_s == 30_000.0
    rate.observe(100_000, 1.0)  # faster again: a fifth of the way
    assert rate.per_s == pytest.approx(44_000.0)
    rate.per_s = 44_000.0
    # sized from it: a share of the time left, spread over at most ALLOT_SPREAD calls, 64 at least
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(hs, "_JUDGE_RATE", rate)
        assert hs._allotment(None, 0.0, 5) == 0
        share = hs.ALLOT_SHARE * 0.4 / hs.ALLOT_SPREAD
        assert hs._allotment(0.4, 0.0, 100) == int(44_000.0 * share)
        assert hs._allotment(0.4, 0.5, 1) == 64
        mp.setattr(hs, "_JUDGE_RATE", hs.WorkRate())  # not measured yet: the rate assumed
        assert hs._allotment(0.4, 0.0, 1) == int(hs.UNMEASURED_PER_S * (hs.ALLOT_SHARE * 0.4))


def test_a_road_contraction_that_does_not_fit_in_the_time_left_is_left_out(run, road, monkeypatch):
    """Measured slow, the exact road contraction is skipped within a budget: the answer is wider
    (the raster's tests only), holding every pose the contracted one holds."""
    p, truth = problem(run, 800, 3)
    contractor, raster = road
    full = hs.solve_slices(p, x0_around(truth), contractor, raster)
    slow = hs.WorkRate()
    slow.per_s = 1.0  # a box a second: no contraction fits
    monkeypatch.setattr(hs, "_ROAD_RATE", slow)
    calls = []

    def counted(boxes):
        calls.append(boxes.shape[0])
        return contractor(boxes)

    sp = hs.solve_slices(p, x0_around(truth), counted, raster, budget_s=5.0)
    assert sp.stopped_by == "done" and not calls
    h, hf = iv.box_hull(sp.boxes), iv.box_hull(full.boxes)
    assert (h[:, 0] <= hf[:, 0]).all() and (hf[:, 1] <= h[:, 1]).all()
    assert iv.box_volume(sp.boxes).sum() >= iv.box_volume(full.boxes).sum()
    assert hs.solve_slices(p, x0_around(truth), counted, raster).stopped_by == "done" and calls  # no budget
    poses = sample_consistent(p, truth, 6000, np.random.default_rng(8), None)
    assert poses.shape[0] >= 20 and all(pose_contains(sp.boxes, x) for x in poses)
