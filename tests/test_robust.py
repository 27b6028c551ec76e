"""Robust pose estimation on the data horizon (§V, §VI-B), offline on simulated runs with the
positioner's real fixes: the truth stays inside at the promised rate, the heading converges, a
wrong fix is absorbed by q = 1 and named, and q = 0 cannot absorb it."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from shared.estimators.horizon import (
    LEARNED_MODEL,
    RobustConfig,
    RobustEstimator,
    RoundResult,
    _arc_hull,
    _heading_shift,
    _slice_hulls,
)
from shared.estimators.pipeline import robust_rounds
from shared.integrity.risk import misses_allowed
from shared.intervals.interval import pose_contains
from shared.protocol.messages import Fix


def summary(records) -> dict:
    domains = [r for r in records if not r.empty]
    widths = np.array([r.widths for r in domains])
    return {
        "rounds": len(records),
        "domains": len(domains),
        "misses": sum(not r.inside for r in domains),
        "R": max(r.pose.R for r in records),
        "heading_deg": np.degrees(widths[:, 2]) if len(domains) else np.array([]),
    }


# paris-loop: tests/test_report.py runs the whole chain (positioner, rounds, predictor) for q = 0 and 1
@pytest.mark.parametrize(("name", "every", "budget"), [("paris-short", 2, 0.25)])
def test_domains_hold_the_truth_at_the_promised_rate(offline_run, name, every, budget):
    run, fixes = offline_run(name)
    records = list(robust_rounds(run, fixes, RobustConfig(q=1), every=every, budget_s=budget))
    s = summary(records)
    print(
        f"{name}: {s['rounds']} rounds, {s['domains']} domains, {s['misses']} miss the truth"
        f" (R = {s['R']:.2g});"
        f" heading width p50 {np.median(s['heading_deg']):.1f}°, min {s['heading_deg'].min():.1f}°"
    )
    assert s["domains"] >= 0.8 * s["rounds"]
    assert s["misses"] <= misses_allowed(s["domains"], s["R"]), "more misses than the risk R explains"
    # the heading converges from [−π, π] (the first rounds); its floor is the gyro bound times the
    # span of the history (0.004 rad/s: 23° per 100 s), long here because the fixes are 10-80 m boxes
    assert np.median(s["heading_deg"]) < 45.0
    assert s["heading_deg"].min() < (20.0 if name == "paris-loop" else 40.0)


def clean_fixes(run, r: float, every: int = 30, half: float = 3.0, seed: int = 4) -> list[Fix]:
    """One fix per epoch: every ``every`` samples a ±half box around the truth (randomly placed),
    the others insufficient — a controlled history for fault injection."""
    tr = run.track
    rng = np.random.default_rng(seed)
    step = round(run.scenario.odometry.rate_hz / run.scenario.gnss.rate_hz)
    out = []
    for i, ep in enumerate(run.epochs):
        k = i * step
        if k % every == 0 and k >= 200:
            c = np.array([tr.e[k], tr.n[k], tr.u[k]]) + rng.uniform(-0.8 * half, 0.8 * half, 3)
            hull = np.stack([c - half, c + half], axis=-1).reshape(-1)
            out.append(Fix(t=ep.t, status="ok", n_sats=4, risk=r, hull=hull, boxes=np.zeros((0, 4))))
        else:
            out.append(Fix(t=ep.t, status="insufficient", n_sats=1, risk=r, boxes=np.zeros((0, 4))))
    return out


def moved(bad_t: float, by: float = 25.0):
    """A fix filter that moves the fix of time ``bad_t`` ``by`` metres off in e and n."""

    def inject(_i: int, fix: Fix) -> Fix:
        if fix.t != bad_t:
            return fix
        h = fix.hull.copy()
        h[:4] += by
        return fix.model_copy(update={"hull": h})

    return inject


def test_one_wrong_fix_q1_keeps_the_truth_and_names_it_q0_excludes_it(offline_run):
    run, _ = offline_run("paris-short")
    bad_t = run.epochs[96].t  # a fix in the middle of the buffer at the last round
    inject = moved(bad_t)

    first = {}
    for q in (0, 1):
        cfg = RobustConfig(q=q)
        fixes = clean_fixes(run, cfg.r)
        recs = robust_rounds(run, fixes, cfg, every=1, budget_s=2.0, fix_filter=inject, start_t=bad_t + 6.0)
        first[q] = next(recs)
    q1, q0 = first[1], first[0]
    assert q1.inside and not q1.empty
    assert q1.pose.outlier_t == [bad_t], "the wrong fix was not named"
    # q = 0 cannot absorb it: its q-relaxed set is empty, a 1-relaxed round names the fix, and the
    # round without it holds the truth again (the fix is reported as dropped)
    assert q0.inside and not q0.empty
    assert bad_t in q0.pose.dropped_t


def test_a_fix_at_another_risk_raises_an_alarm(offline_run):
    run, _ = offline_run("paris-short")
    est = RobustEstimator(run.scenario.odometry.bounds(), None, RobustConfig())
    fixes = clean_fixes(run, est.r * 3)
    for f in fixes:
        est.on_fix(f)
    assert est.risk_mismatches == sum(f.status == "ok" for f in fixes)


def test_heading_branches():
    box = np.array([[0.0, 1.0], [0.0, 1.0], [3.0 + 2 * math.pi, 3.4 + 2 * math.pi]])
    shift = _heading_shift(box)
    # midpoint 3.2 + 2π → 3.2 − 2π: the same headings, shifted by 4π
    assert shift == -4 * math.pi
    assert -math.pi <= 0.5 * (box[2, 0] + box[2, 1]) + shift < math.pi
    boxes = np.array([[[0.0, 1.0], [0.0, 1.0], [3.0, 3.4]]])
    assert pose_contains(boxes, np.array([0.5, 0.5, 3.2 - 2 * math.pi]))  # the same heading, other branch
    assert not pose_contains(boxes, np.array([0.5, 0.5, 0.0]))
    assert not pose_contains(np.zeros((0, 3, 2)), np.zeros(3))


@pytest.mark.timing
def test_rounds_that_overrun_teach_the_next_ones_to_end_in_time(offline_run):
    """A host that adds a fixed tail after the solvers (here 20 ms a call; a cut round calls them twice,
    its restart hedging the cut step: 40 ms a round) makes the first round late; the next rounds keep
    that time back and end within the budget. The solver stands in for one that uses all the time it
    is given and returns the whole initial domain (a budget-stopped SIVIA's pending boxes): the
    round's timing is then the estimator's alone, not how far a real SIVIA got. It keeps
    the CPU busy meanwhile, as a solver does: after an idle sleep this VM runs the next milliseconds
    of Python several times slower (cold caches), which would add its own tail."""
    run, _ = offline_run("paris-short")
    est = RobustEstimator(run.scenario.odometry.bounds(), None, RobustConfig())

    def slow_host(p, x0, budget_s):
        end = time.perf_counter() + budget_s + 0.02  # all its time, and a tail
        while time.perf_counter() < end:
            pass
        return RoundResult(x0[None].copy(), timed_out=True)

    fixes = clean_fixes(run, est.r)
    k = 0
    late = []
    for fix in fixes:
        while k < len(run.odometry) and run.odometry[k].t <= fix.t:
            est.on_odometry(run.odometry[k])
            k += 1
        est.on_fix(fix)
        if fix.t < 20.0:
            continue
        pose = est.estimate(budget_s=0.15, solver=slow_host)
        if pose is not None:
            late.append(pose.compute_ms > 150.0 + 5.0)
        if len(late) == 12:
            break
    assert len(late) == 12 and est.counts["overruns"] >= 1
    assert not any(late[3:]), f"rounds still late after learning: {late}"
    assert est.counts["overruns"] <= 3 and 0.02 < est.reserve_s <= 0.3 * 0.15


def test_a_wrong_new_fix_excluded_at_q0_keeps_the_prior(offline_run):
    """The last domain was built before the wrong fix came: after the fault exclusion names it, the
    round starts again from that domain propagated, not from the wide one."""
    run, _ = offline_run("paris-short")
    cfg = RobustConfig(q=0)
    fixes = clean_fixes(run, cfg.r, half=8.0)  # boxes wider than the domain the history makes
    ok_t = [f.t for f in fixes if f.status == "ok"]
    bad_t = ok_t[len(ok_t) * 3 // 4]
    inject = moved(bad_t)

    recs = list(robust_rounds(run, fixes, cfg, every=1, budget_s=2.0, fix_filter=inject))
    i = next(k for k, r in enumerate(recs) if bad_t in r.pose.dropped_t)
    before, after = recs[i - 1], recs[i]
    assert after.inside and not after.empty
    area = [float(np.prod(r.widths[:2])) for r in (before, after)]
    # from the prior: about the last domain (+3 % here); from the wide domain it would be +23 %
    assert area[1] <= 1.1 * area[0], f"the round after the exclusion started wide: {area}"


def test_rounds_over_fixes_hundreds_of_metres_wide_finish_at_an_eps_matched_to_them(offline_run):
    """On a real street the fixes are 100–300 m boxes. At ε = 0.5 m / 2° a round over them cannot
    finish in any budget (its boundary alone is thousands of boxes per heading slice) and a cut
    round cannot decide; ε scaled with the fixes (``eps_share``, as ``setloc eval`` sets it with a
    learned model) finishes them in a budget in work (64 kernel calls a solve: the same on any
    host), still holding the truth, and its answer is no wider than the cut one (the fine rounds
    get 0.5 s each: a loaded host only cuts them sooner, wider)."""
    run, _ = offline_run("paris-short")
    rounds: dict[float, list] = {}
    for share in (0.0, LEARNED_MODEL["eps_share"]):
        cfg = RobustConfig(q=1, eps_share=share, density=0.1)  # as bench/real_width.py: 300 m boxes
        fixes = clean_fixes(run, cfg.r, half=150.0)
        work = {"budget_s": 0.5} if share == 0.0 else {"budget_s": 30.0, "max_calls": 64}
        recs = robust_rounds(run, fixes, cfg, every=2, **work)
        rounds[share] = [r for _, r in zip(range(8), recs, strict=False)]
    fine, scaled = rounds[0.0], rounds[LEARNED_MODEL["eps_share"]]
    assert len(fine) == len(scaled) == 8
    assert all(r.inside for r in fine + scaled), "a round lost the truth"
    finished = [not r.pose.timed_out for r in scaled]
    area = [float(np.median([np.prod(r.widths[:2]) for r in recs])) for recs in (fine, scaled)]
    print(
        f"fixes 300 m wide: rounds finished at ε 0.5 m {sum(not r.pose.timed_out for r in fine)}/8, "
        f"scaled {sum(finished)}/8; area median {area[0]:.0f} → {area[1]:.0f} m²"
    )
    assert sum(finished) >= 6, finished
    assert area[1] <= 1.05 * area[0], area


def test_rounds_cut_while_eps_follows_the_budget_hold_the_truth(offline_run):
    """Over fixes hundreds of metres wide, every round cut by a budget in work (12 kernel calls: the
    same cut on any host) while ε follows the prior and the budget (``eps_domain_share``,
    ``eps_follows_budget``, as with a learned model): a coarser ε changes the answer's precision,
    never its soundness — every round holds the truth."""
    run, _ = offline_run("paris-short")
    cfg = RobustConfig(q=1, density=0.1).for_learned_model()
    assert cfg.eps_follows_budget and cfg.eps_domain_share > 0.0
    fixes = clean_fixes(run, cfg.r, half=150.0)
    recs = [
        r
        for _, r in zip(
            range(12), robust_rounds(run, fixes, cfg, every=2, budget_s=30.0, max_calls=12), strict=False
        )
    ]
    assert len(recs) == 12 and all(r.pose.timed_out for r in recs)
    assert all(r.inside for r in recs), "a round lost the truth"


def _first_problem(est: RobustEstimator, run, fixes: list[Fix], span_s: float = 0.0):
    """Feed ``est`` the run's odometry and ``fixes`` in data order until it has a round's problem whose
    odometry spans more than ``span_s``; that problem."""
    k = 0
    for fix in fixes:
        while k < len(run.odometry) and run.odometry[k].t <= fix.t:
            est.on_odometry(run.odometry[k])
            k += 1
        est.on_fix(fix)
        p = est.problem()
        if p is not None and p.t - p.odom[0, 0] > span_s:
            return p
    raise AssertionError("the fixes never made a round's problem")


def test_eps_grows_with_the_domain_a_step_starts_from_and_with_the_cut_rounds(offline_run):
    """``_for_domain``: ε is at least ``eps_domain_share`` of the initial boxes' median (e, n) width
    (never below the problem's), times the factor the cut rounds taught; the heading's up to its cap."""
    run, _ = offline_run("paris-short")
    cfg = RobustConfig(q=1, density=0.1, eps_domain_share=1 / 32, eps_follows_budget=True)
    est = RobustEstimator(run.odometry_bounds(), run.drivable_map(), cfg)
    p = _first_problem(est, run, clean_fixes(run, cfg.r, half=150.0))
    narrow = np.array([[0.0, 1.0], [0.0, 1.0], [-0.1, 0.1]])
    assert np.array_equal(est._for_domain(p, narrow).eps, p.eps)
    wide = np.array([[0.0, 3200.0], [0.0, 1600.0], [-3.0, 3.0]])
    grown = est._for_domain(p, wide).eps
    assert grown[0] == pytest.approx(max(p.eps[0], 2400.0 / 32), rel=1e-9)
    assert p.eps[2] <= grown[2] <= cfg.eps_heading_max
    est.eps_scale = 4.0
    assert est._for_domain(p, narrow).eps[0] == pytest.approx(4.0 * p.eps[0])
    est.eps_scale = 1.0
    est.estimate(budget_s=30.0, solver=est.local_solver(max_calls=1))  # cut: coarser next time
    assert est.eps_scale == 2.0
    est.estimate(budget_s=30.0)  # finished within half its budget: finer again
    assert est.eps_scale == pytest.approx(1.6)
    est.reset()
    assert est.eps_scale == 1.0


def test_a_prior_whose_heading_spans_the_circle_still_holds_its_positions(offline_run):
    """Fixes hundreds of metres wide leave the heading unknown (the Hong Kong drive: every domain's
    headings spanned 360°). The last domain is then still a prior on the position: slices over
    [−π, π], each holding every propagated box that meets it modulo 2π — so every pose of the
    propagated domain lies in a root (sampled) — and the lineage goes on."""
    from shared.estimators.horizon_contractor import propagate

    run, _ = offline_run("paris-short")
    cfg = RobustConfig(q=1, density=0.1)
    est = RobustEstimator(run.odometry_bounds(), run.drivable_map(), cfg)
    p = _first_problem(est, run, clean_fixes(run, cfg.r, half=150.0), span_s=5.0)
    t_last = float(p.odom[-40, 0])
    tr = min(run.truth, key=lambda m: abs(m.t - t_last))
    rng = np.random.default_rng(3)
    boxes = np.empty((6, 3, 2))
    for i in range(6):  # boxes about the truth, headings over the whole circle and beyond it
        c = np.array([tr.e, tr.n]) + rng.uniform(-40.0, 40.0, 2)
        boxes[i, :2] = np.column_stack([c - 30.0, c + 30.0])
        h0 = -math.pi + i * 1.3
        boxes[i, 2] = (h0, h0 + 1.5 if i < 5 else h0 + 7.0)
    est.last = est._pose(t_last, boxes, p.o, False)
    est.last.chain = t_last
    wide = est._wide_x0(p)
    roots = est._prior(p, wide)
    assert roots is not None and roots.shape[0] > 0
    assert roots[:, 2, 0].min() >= -math.pi - 1e-9 and roots[:, 2, 1].max() <= math.pi + 1e-9
    moved = propagate(boxes, p.odom, est.bounds, t_last, p.macro)
    for b in moved:  # sampled poses of each propagated box, the heading taken modulo 2π
        pts = rng.uniform(b[:, 0], b[:, 1], (200, 3))
        pts[:, 2] = (pts[:, 2] + math.pi) % (2 * math.pi) - math.pi
        inside_wide = np.all((pts[:, :2] >= wide[:2, 0]) & (pts[:, :2] <= wide[:2, 1]), axis=1)
        for x in pts[inside_wide]:
            assert any(np.all((x >= r[:, 0]) & (x <= r[:, 1])) for r in roots), f"{x} in no root"


def test_a_learned_error_model_sets_what_the_configuration_leaves_at_its_defaults():
    """``setloc eval`` and the live horizon (an ``error_model`` in its map source) take the same
    settings for fixes hundreds of metres wide: the buffer's spacing ratio and ε's share of the
    fixes, unless the configuration sets them itself (from a file or the environment)."""
    from services.horizon.service import HorizonServiceConfig

    learned = RobustConfig().for_learned_model()
    assert (learned.density, learned.eps_share) == (LEARNED_MODEL["density"], LEARNED_MODEL["eps_share"])
    assert (learned.q, learned.budget_s) == (RobustConfig().q, RobustConfig().budget_s)  # nothing else
    given = HorizonServiceConfig.model_validate({"robust": {"density": 0.5, "eps_share": 0.0}})
    kept = given.robust.for_learned_model()
    assert (kept.density, kept.eps_share) == (0.5, 0.0)
    partly = HorizonServiceConfig.model_validate({"robust": {"eps_share": 0.01}}).robust.for_learned_model()
    assert (partly.density, partly.eps_share) == (LEARNED_MODEL["density"], 0.01)


def test_slice_hulls_equal_the_dense_test_of_every_box_against_every_slice():
    """The prior's per-slice (e, n) hulls, each box visiting only the slices it meets, are those of
    the dense (k, m) test (a box meets a slice when ``lo ≤ slice_hi`` and ``slice_lo ≤ hi``), with two
    heading intervals per box, boxes on the whole circle, touching ends and slices no box meets."""
    from shared.estimators.heading_slices import heading_slices

    rng = np.random.default_rng(5)
    for _ in range(200):
        k = int(rng.integers(1, 40))
        sl = heading_slices(-math.pi, math.pi, float(rng.uniform(0.05, 1.0)))
        en = np.sort(rng.uniform(-50.0, 50.0, (k, 2, 2)), axis=2)
        spans = []
        for _ in range(2):
            a = rng.uniform(-4.0, 4.0, k)
            a[: k // 4] = rng.choice(sl[:, 1], k // 4)  # ends exactly on slice edges
            spans.append((a, a + rng.uniform(0.0, 1.5, k)))
        full = rng.random(k) < 0.1
        lo, hi = _slice_hulls(en, sl, spans, full)
        meet = np.repeat(full[:, None], sl.shape[0], axis=1)
        for a, b in spans:
            meet |= (a[:, None] <= sl[None, :, 1]) & (sl[None, :, 0] <= b[:, None])
        want_lo = np.where(meet[..., None], en[:, None, :, 0], np.inf).min(axis=0)
        want_hi = np.where(meet[..., None], en[:, None, :, 1], -np.inf).max(axis=0)
        assert np.array_equal(lo, want_lo) and np.array_equal(hi, want_hi)


def _with_rates(run, fixes: list[Fix], seed: int = 8) -> list[Fix]:
    """``fixes`` each with the range rates of eight random satellites for the true velocity (the
    track's speed along its heading), every error inside its ±0.2 m/s bound."""
    tr, rng = run.track, np.random.default_rng(seed)
    step = round(run.scenario.odometry.rate_hz / run.scenario.gnss.rate_hz)
    out = []
    for i, fix in enumerate(fixes):
        k = min(i * step, tr.e.size - 1)
        x = np.array([tr.e[k], tr.n[k], tr.u[k]])
        v = np.array([tr.v[k] * math.cos(tr.psi[k]), tr.v[k] * math.sin(tr.psi[k]), 0.0])
        az, el = rng.uniform(0, 2 * np.pi, 8), rng.uniform(np.radians(15), np.radians(80), 8)
        pos = x + 2.2e7 * np.c_[np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)]
        vel = rng.normal(0.0, 2000.0, (8, 3))
        u = (pos - x) / np.linalg.norm(pos - x, axis=1)[:, None]
        rate = ((vel - v) * u).sum(axis=1) + 120.0 + rng.uniform(-0.2, 0.2, 8)
        rows = np.c_[pos, vel, rate, np.full(8, -0.2), np.full(8, 0.2)]
        out.append(fix.model_copy(update={"rates": rows, "rates_q": 0}))
    return out


def test_range_rates_cut_the_heading_and_keep_the_truth(offline_run):
    """Fixes 300 m wide leave the heading open for a long time; the newest fix's range rates with the
    odometry's speed cut it at once (the rounds' headings far narrower), every domain holds the
    truth, and the domain still claims at most R (its fixes' risk and the rates')."""
    run, _ = offline_run("paris-short")
    widths, areas = {}, {}
    for heading_risk in (0.0, 1e-4):
        cfg = RobustConfig(q=1, eps_share=LEARNED_MODEL["eps_share"], density=0.1, heading_risk=heading_risk)
        fixes = _with_rates(run, clean_fixes(run, cfg.r, half=150.0))
        recs = [
            r for _, r in zip(range(10), robust_rounds(run, fixes, cfg, every=2, budget_s=30.0), strict=False)
        ]
        assert len(recs) == 10 and all(r.inside and not r.empty for r in recs), "a round lost the truth"
        assert all(heading_risk < r.pose.R <= cfg.R * (1 + 1e-9) for r in recs)
        widths[heading_risk] = float(np.median([np.degrees(r.widths[2]) for r in recs]))
        areas[heading_risk] = float(np.median([np.prod(r.widths[:2]) for r in recs]))
    print(
        f"heading width median {widths[0.0]:.0f}° → {widths[1e-4]:.0f}°, "
        f"area {areas[0.0]:.0f} → {areas[1e-4]:.0f} m²"
    )
    assert widths[1e-4] < 0.5 * widths[0.0]
    assert areas[1e-4] <= areas[0.0]


def test_the_arc_hull_of_allowed_heading_slices_wraps_the_circle():
    edges = np.linspace(-math.pi, math.pi, 37)
    sl = np.c_[edges[:-1], edges[1:]]
    allowed = np.zeros(36, bool)
    allowed[[0, 1, 34, 35]] = True  # around ±π
    lo, hi = _arc_hull(sl, allowed)
    assert lo == pytest.approx(sl[34, 0]) and hi == pytest.approx(sl[1, 1] + 2 * math.pi)
    allowed[:] = False
    allowed[[10, 11, 20]] = True  # two arcs: the hull over the shorter way round holds both
    lo, hi = _arc_hull(sl, allowed)
    assert lo == pytest.approx(sl[10, 0]) and hi == pytest.approx(sl[20, 1])
    assert _arc_hull(sl, np.ones(36, bool)) == (sl[0, 0], sl[-1, 1])


def test_a_heading_risk_must_leave_risk_for_the_fixes():
    with pytest.raises(ValueError, match="heading_risk"):
        RobustConfig(R=1e-3, heading_risk=1e-3)
    assert RobustConfig(heading_risk=1e-4).r < RobustConfig().r
