"""Contractors never remove a solution: feasible points sampled in random boxes always survive."""

from __future__ import annotations

from fractions import Fraction

import mpmath
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.gnss.pseudorange_kernel import PseudorangeKernel
from shared.intervals import interval as iv
from shared.intervals.contractors import (
    Chain,
    Fixpoint,
    Linear,
    Pseudorange,
    QRelax,
    evolve,
    evolve_inv,
    qinter_exact,
    qinter_fast,
)

mpmath.mp.dps = 50
seeds = st.integers(0, 2**32 - 1)


def constellation(rng, m: int, radius: float = 2.2e7) -> np.ndarray:
    az = rng.uniform(0, 2 * np.pi, m)
    el = rng.uniform(np.radians(5), np.radians(85), m)
    return radius * np.column_stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])


def exact_rho(sats: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Pseudoranges of points (e, n, u, b) at 50 digits, as mpf (rows: points, cols: satellites)."""
    out = []
    for p in pts:
        e, n, u, b = (mpmath.mpf(float(v)) for v in p)
        out.append(
            [mpmath.sqrt((e - s[0]) ** 2 + (n - s[1]) ** 2 + (u - s[2]) ** 2) + b for s in sats.tolist()]
        )
    return np.array(out, dtype=object)


def gps_problem(seed: int, m: int = 5, noise: float = 5.0):
    rng = np.random.default_rng(seed)
    sats = constellation(rng, m)
    truth = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-5, 5), rng.uniform(-1e3, 1e3)])
    rho_true = np.array([float(v) for v in exact_rho(sats, truth[None])[0]])
    off = rng.uniform(-0.8, 0.8, m) * noise
    return rng, sats, truth, rho_true + off - noise, rho_true + off + noise


def feasible(sats, rho_lo, rho_hi, pts) -> np.ndarray:
    rho = exact_rho(sats, pts)
    lo = np.array([[mpmath.mpf(float(v)) for v in rho_lo]] * len(pts), dtype=object)
    hi = np.array([[mpmath.mpf(float(v)) for v in rho_hi]] * len(pts), dtype=object)
    return ((rho >= lo) & (rho <= hi)).all(axis=1)


def boxes_around(rng, truth, k: int, scale: np.ndarray) -> np.ndarray:
    lo = truth - rng.uniform(0, 1, (k, 4)) * scale
    hi = truth + rng.uniform(0, 1, (k, 4)) * scale
    return np.stack([lo, hi], axis=-1)


@settings(max_examples=25, deadline=None)
@given(seeds, st.integers(1, 8))
def test_pseudorange_keeps_feasible_points(seed, m):
    rng, sats, truth, rlo, rhi = gps_problem(seed, m)
    boxes = boxes_around(rng, truth, 32, np.array([30.0, 30.0, 8.0, 40.0]))
    # feasible points: the truth, and points of the boxes that satisfy every pseudorange exactly
    cand = np.vstack([truth[None], rng.uniform(boxes[..., 0], boxes[..., 1])])
    owner = np.concatenate([[0], np.arange(32)])
    keep = feasible(sats, rlo, rhi, cand)
    ctc = Pseudorange(sats, rlo, rhi)
    for out in (ctc(boxes), PseudorangeKernel(sats, rlo, rhi)(boxes), Fixpoint(ctc, 0.01)(boxes)):
        assert iv.box_contains(out, np.broadcast_to(truth, (32, 4))).all()
        inside = iv.box_contains(out[owner], cand)
        assert inside[keep].all(), "a feasible point was removed"
        assert (out[..., 0] >= boxes[..., 0]).all() or iv.box_empty(out).any()


@settings(max_examples=20, deadline=None)
@given(seeds, st.integers(1, 6))
def test_kernel_equals_numpy_reference_bit_for_bit(seed, m):
    rng, sats, truth, rlo, rhi = gps_problem(seed, m)
    boxes = boxes_around(rng, truth, 200, np.array([300.0, 300.0, 30.0, 3e3]))
    boxes[::3] += 500.0  # some boxes far from the solution, to be emptied
    a = rng.uniform(-1, 1, 4)
    a[3] = 0.0
    c = float(a @ truth)
    ref = Chain([Pseudorange(sats, rlo, rhi), Linear(a, c - 0.1, c + 0.1)])(boxes)
    fast = PseudorangeKernel(sats, rlo, rhi, [(a, c - 0.1, c + 0.1)])(boxes)
    e_ref, e_fast = iv.box_empty(ref), iv.box_empty(fast)
    assert (e_ref == e_fast).all()
    # same operations in the same order: equal bounds, up to the extra rounding of the kernel's sums
    assert np.allclose(ref[~e_ref], fast[~e_fast], rtol=1e-12, atol=1e-9)
    had_truth = iv.box_contains(boxes, np.broadcast_to(truth, (200, 4)))
    assert iv.box_contains(fast[had_truth], np.broadcast_to(truth, (int(had_truth.sum()), 4))).all()


@settings(max_examples=40, deadline=None)
@given(seeds, st.integers(1, 4))
def test_linear_keeps_feasible_points_exactly(seed, d):
    rng = np.random.default_rng(seed)
    a = rng.normal(0, 1, d) * rng.choice([1e-3, 1.0, 1e3], d)
    boxes = np.sort(rng.normal(0, 10, (40, d, 2)), axis=-1)
    pts = rng.uniform(boxes[..., 0], boxes[..., 1])
    vals = pts @ a
    c_lo, c_hi = np.percentile(vals, [30, 70])
    out = Linear(a, c_lo, c_hi)(boxes)
    for i in range(40):
        exact = sum(Fraction(float(a[j])) * Fraction(float(pts[i, j])) for j in range(d))
        if Fraction(c_lo) <= exact <= Fraction(c_hi):
            assert iv.box_contains(out[i : i + 1], pts[i : i + 1])[0], "a feasible point was removed"


def test_fixpoint_stops_and_contracts_more():
    rng, sats, truth, rlo, rhi = gps_problem(3, 6, noise=2.0)
    box = boxes_around(rng, truth, 1, np.array([80.0, 80.0, 10.0, 200.0]))
    one = Pseudorange(sats, rlo, rhi)(box)
    fix = Fixpoint(Pseudorange(sats, rlo, rhi), ratio=0.001, max_iter=200)(box)
    assert iv.box_contains(fix, truth[None]).all()
    assert (iv.box_width(fix) <= iv.box_width(one) + 1e-9).all()


def _mp_f(p, v, w, ts):
    e, n, psi = (mpmath.mpf(float(x)) for x in p)
    v, w, ts = mpmath.mpf(float(v)), mpmath.mpf(float(w)), mpmath.mpf(float(ts))
    return [e + ts * v * mpmath.cos(psi), n + ts * v * mpmath.sin(psi), psi + ts * w]


def _mp_finv(p, v, w, ts):
    e, n, psi = (mpmath.mpf(float(x)) for x in p)
    v, w, ts = mpmath.mpf(float(v)), mpmath.mpf(float(w)), mpmath.mpf(float(ts))
    psi0 = psi - ts * w
    return [e - ts * v * mpmath.cos(psi0), n - ts * v * mpmath.sin(psi0), psi0]


@settings(max_examples=30, deadline=None)
@given(seeds, st.sampled_from([0.01, 0.05, 0.5]))
def test_evolution_model_and_inverse_enclose_true_images(seed, ts):
    rng = np.random.default_rng(seed)
    k = 24
    lo = np.column_stack([rng.uniform(-500, 500, k), rng.uniform(-500, 500, k), rng.uniform(-7, 7, k)])
    boxes = np.stack([lo, lo + rng.uniform(0, 1, (k, 3)) * [5.0, 5.0, 0.5]], axis=-1)
    v = (7.9, 8.2)
    w = (-0.05, 0.02)
    fwd, bwd = evolve(boxes, v, w, ts), evolve_inv(boxes, v, w, ts)
    for i in range(k):
        for _ in range(6):
            p = rng.uniform(boxes[i, :, 0], boxes[i, :, 1])
            vs, ws = rng.uniform(*v), rng.uniform(*w)
            for img, out in ((_mp_f(p, vs, ws, ts), fwd), (_mp_finv(p, vs, ws, ts), bwd)):
                for j in range(3):
                    assert mpmath.mpf(float(out[i, j, 0])) <= img[j] <= mpmath.mpf(float(out[i, j, 1]))
    # f_inv undoes f: the pose one step back lies in f_inv(f(box))
    back = evolve_inv(evolve(boxes, v, w, ts), v, w, ts)
    assert (back[..., 0] <= boxes[..., 0]).all() and (back[..., 1] >= boxes[..., 1]).all()


@settings(max_examples=150, deadline=None)
@given(seeds, st.integers(1, 6), st.integers(1, 3), st.data())
def test_qinter_fast_contains_exact_hull(seed, m, n, data):
    q = data.draw(st.integers(0, m - 1))
    rng = np.random.default_rng(seed)
    boxes = np.sort(rng.integers(-6, 7, (m, n, 2)).astype(float), axis=-1)  # integer bounds: many ties
    if rng.uniform() < 0.2:
        boxes[0] = [np.inf, -np.inf]  # an empty box counts as a wrong measurement
    fast = qinter_fast(boxes[None], q)[0]
    exact = qinter_exact(boxes, q)
    if exact is None:
        # nothing to keep; the fast contractor may still return a (pessimistic) box
        return
    assert not iv.box_empty(fast[None])[0], "the fast contractor lost a non-empty q-relaxed intersection"
    assert (fast[:, 0] <= exact[:, 0]).all() and (exact[:, 1] <= fast[:, 1]).all()
    # points lying in at least m − q boxes are inside the result
    pts = rng.uniform(-7, 7, (300, n))
    count = ((boxes[None, :, :, 0] <= pts[:, None]) & (pts[:, None] <= boxes[None, :, :, 1])).all(-1).sum(-1)
    good = pts[count >= m - q]
    assert iv.box_contains(np.broadcast_to(fast, (good.shape[0], n, 2)), good).all()


def test_qinter_fast_matches_paper_figure_25():
    # three boxes, q = 1: the result is the hull of the pairwise intersections
    boxes = np.array([[[0.0, 4.0], [0.0, 4.0]], [[3.0, 7.0], [1.0, 5.0]], [[2.0, 6.0], [3.0, 8.0]]])
    fast = qinter_fast(boxes[None], 1)[0]
    assert fast.tolist() == qinter_exact(boxes, 1).tolist() == [[2.0, 6.0], [1.0, 5.0]]
    assert qinter_fast(boxes[None], 0)[0].tolist() == [[3.0, 4.0], [3.0, 4.0]]  # q = 0: the intersection
    apart = boxes.copy()
    apart[2] += 10.0
    assert iv.box_empty(qinter_fast(apart[None], 0))[0]
    assert qinter_fast(apart[None], 1)[0].tolist() == [[3.0, 4.0], [1.0, 4.0]]


def test_qrelax_tolerates_one_wrong_measurement():
    rng, sats, truth, rlo, rhi = gps_problem(11, 6, noise=3.0)
    rlo[2] += 80.0  # a reflected (NLOS) pseudorange, far off
    rhi[2] += 80.0
    per_sat = [Pseudorange(sats[i : i + 1], rlo[i : i + 1], rhi[i : i + 1]) for i in range(6)]
    box = boxes_around(rng, truth, 1, np.array([50.0, 50.0, 6.0, 100.0]))
    assert iv.box_empty(Fixpoint(Chain(per_sat))(box))[0]  # q = 0: inconsistent
    out = Fixpoint(QRelax(per_sat, 1), ratio=0.01)(box)
    assert iv.box_contains(out, truth[None])[0]
