"""Interval operations: for random intervals and points inside them, the exact f(point) lies in [f](box).

"Exact" means exact rational arithmetic (fractions) for + − × ÷ and squares, and 60-digit mpmath for
the transcendental functions: the check is against the true value, not numpy's rounded one, so a
bound that is not rounded outward fails. Endpoints are always among the sampled points.
"""

from __future__ import annotations

from fractions import Fraction

import mpmath
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.intervals import interval as iv

mpmath.mp.dps = 60
N = 64  # intervals per example

seeds = st.integers(0, 2**32 - 1)
scales = st.sampled_from([1e-300, 1e-12, 1e-3, 1.0, 3.0, 1e3, 2.2e7, 1e12, 1e150])


def rand_intervals(seed: int, scale: float, positive: bool = False, n: int = N):
    rng = np.random.default_rng(seed)
    a = rng.normal(0.0, scale, n) * rng.choice([1.0, 1e-3, 1e3], n)
    w = np.abs(rng.normal(0.0, scale, n)) * rng.choice([0.0, 1e-9, 1e-3, 1.0], n)
    if positive:
        a = np.abs(a)
    lo, hi = a, a + w
    hi = np.maximum(hi, lo)
    return lo, hi, rng


def points_in(lo, hi, rng, k: int = 4):
    """k points per interval: both endpoints and random interior points."""
    t = rng.uniform(0.0, 1.0, (k - 2, lo.size))
    inner = np.clip(lo + t * (hi - lo), lo, hi)
    return np.vstack([lo, hi, inner])


def F(x: float) -> Fraction:
    return Fraction(float(x))


def lo_ok(lo: float, v: Fraction) -> bool:
    return lo == -np.inf or (np.isfinite(lo) and F(lo) <= v)


def hi_ok(hi: float, v: Fraction) -> bool:
    return hi == np.inf or (np.isfinite(hi) and v <= F(hi))


def assert_encloses(lo, hi, exact_values, what: str) -> None:
    for i, vals in enumerate(exact_values):
        for v in vals:
            assert lo_ok(lo[i], v) and hi_ok(hi[i], v), f"{what}: {v} not in [{lo[i]!r}, {hi[i]!r}] (#{i})"


@settings(max_examples=40, deadline=None)
@given(seeds, scales, scales)
def test_add_sub_mul_enclose_exact(seed, sa, sb):
    alo, ahi, rng = rand_intervals(seed, sa)
    blo, bhi, _ = rand_intervals(seed + 1, sb)
    xa, xb = points_in(alo, ahi, rng), points_in(blo, bhi, rng)
    for name, fn, op in (
        ("add", iv.add, lambda x, y: x + y),
        ("sub", iv.sub, lambda x, y: x - y),
        ("mul", iv.mul, lambda x, y: x * y),
    ):
        lo, hi = fn(alo, ahi, blo, bhi)
        exact = [[op(F(xa[j, i]), F(xb[j, i])) for j in range(xa.shape[0])] for i in range(N)]
        assert_encloses(lo, hi, exact, name)


@settings(max_examples=40, deadline=None)
@given(seeds, scales, scales)
def test_div_and_inv_enclose_exact(seed, sa, sb):
    alo, ahi, rng = rand_intervals(seed, sa)
    blo, bhi, _ = rand_intervals(seed + 7, sb)
    xa, xb = points_in(alo, ahi, rng), points_in(blo, bhi, rng)
    lo, hi = iv.div(alo, ahi, blo, bhi)
    ilo, ihi = iv.inv(blo, bhi)
    (p1lo, p1hi), (p2lo, p2hi) = iv.inv_split(blo, bhi)
    for i in range(N):
        for j in range(xa.shape[0]):
            if xb[j, i] == 0.0:
                continue
            q = F(xa[j, i]) / F(xb[j, i])
            assert lo_ok(lo[i], q) and hi_ok(hi[i], q), ("div", q, lo[i], hi[i])
            r = 1 / F(xb[j, i])
            assert lo_ok(ilo[i], r) and hi_ok(ihi[i], r), ("inv", r, ilo[i], ihi[i])
            in1 = lo_ok(p1lo[i], r) and hi_ok(p1hi[i], r) and p1lo[i] <= p1hi[i]
            in2 = lo_ok(p2lo[i], r) and hi_ok(p2hi[i], r) and p2lo[i] <= p2hi[i]
            assert in1 or in2, ("inv_split", r)


def test_division_by_interval_containing_zero():
    lo, hi = iv.div(np.array([1.0]), np.array([2.0]), np.array([-1.0]), np.array([1.0]))
    assert lo[0] == -np.inf and hi[0] == np.inf
    lo, hi = iv.inv(np.array([0.0]), np.array([2.0]))  # 0 as an endpoint: a half-line
    assert lo[0] <= 0.5 and hi[0] == np.inf
    (a, b), (c, d) = iv.inv_split(np.array([-2.0]), np.array([4.0]))
    assert a[0] == -np.inf and b[0] >= -0.5 and c[0] <= 0.25 and d[0] == np.inf
    lo, hi = iv.inv(np.array([0.0]), np.array([0.0]))
    assert iv.is_empty(lo, hi)[0]


@settings(max_examples=40, deadline=None)
@given(seeds, scales)
def test_sqr_sqrt_pow_enclose_exact(seed, s):
    lo, hi, rng = rand_intervals(seed, s)
    x = points_in(lo, hi, rng)
    slo, shi = iv.sqr(lo, hi)
    assert_encloses(slo, shi, [[F(v) ** 2 for v in x[:, i]] for i in range(N)], "sqr")
    clo, chi = iv.pow_int(lo, hi, 3)
    assert_encloses(clo, chi, [[F(v) ** 3 for v in x[:, i]] for i in range(N)], "pow3")
    plo, phi, rng = rand_intervals(seed, s, positive=True)
    xp = points_in(plo, phi, rng)
    rlo, rhi = iv.sqrt(plo, phi)
    for i in range(N):
        for v in xp[:, i]:
            # lo ≤ √v ≤ hi  ⟺  lo² ≤ v ≤ hi² (lo, hi ≥ 0), checked exactly
            assert rlo[i] >= 0.0 and F(rlo[i]) ** 2 <= F(v) and hi_ok(rhi[i], F(v) if rhi[i] == np.inf else 0)
            assert rhi[i] == np.inf or F(v) <= F(rhi[i]) ** 2


def test_sqrt_of_negative_part():
    lo, hi = iv.sqrt(np.array([-4.0, -4.0]), np.array([-1.0, 9.0]))
    assert iv.is_empty(lo, hi)[0] and lo[1] == 0.0 and hi[1] >= 3.0


def _mp_check(lo, hi, x, fn, what):
    for i in range(lo.size):
        for v in x[:, i]:
            true = fn(mpmath.mpf(float(v)))
            assert mpmath.mpf(float(lo[i])) <= true <= mpmath.mpf(float(hi[i])), (what, v, lo[i], hi[i])


@settings(max_examples=30, deadline=None)
@given(seeds, st.sampled_from([1e-8, 1e-2, 0.5, 1.5, 3.2, 7.0, 100.0, 1e5]))
def test_sin_cos_enclose_true_values(seed, s):
    lo, hi, rng = rand_intervals(seed, s)
    x = points_in(lo, hi, rng, k=6)
    _mp_check(*iv.sin(lo, hi), x, mpmath.sin, "sin")
    _mp_check(*iv.cos(lo, hi), x, mpmath.cos, "cos")


def test_sin_cos_extrema_and_tightness():
    lo, hi = iv.cos(np.array([-0.1, 3.0, 0.0]), np.array([0.1, 3.3, 7.0]))
    assert hi[0] == 1.0 and lo[1] == -1.0 and (lo[2], hi[2]) == (-1.0, 1.0)
    assert lo[0] > 0.99  # tight: cos(±0.1) ≈ 0.995
    lo, hi = iv.sin(np.array([1.5]), np.array([1.6]))
    assert hi[0] == 1.0 and lo[0] > 0.99
    lo, hi = iv.sin(np.array([0.1]), np.array([0.2]))
    assert np.sin(0.1) - 1e-15 < lo[0] <= np.sin(0.1) and np.sin(0.2) <= hi[0] < np.sin(0.2) + 1e-15


@settings(max_examples=30, deadline=None)
@given(seeds, st.sampled_from([1e-3, 1.0, 10.0, 300.0]))
def test_exp_log_enclose_true_values(seed, s):
    lo, hi, rng = rand_intervals(seed, s)
    x = points_in(lo, hi, rng)
    _mp_check(*iv.exp(lo, hi), x, mpmath.exp, "exp")
    plo, phi, rng = rand_intervals(seed, s, positive=True)
    plo = np.maximum(plo, 1e-300)
    phi = np.maximum(phi, plo)
    _mp_check(*iv.log(plo, phi), points_in(plo, phi, rng), mpmath.log, "log")


@settings(max_examples=40, deadline=None)
@given(seeds, st.sampled_from([1e-6, 0.1, 1.0, 100.0]))
def test_atan2_encloses_angle_modulo_2pi(seed, s):
    rng = np.random.default_rng(seed)
    xlo = rng.normal(0, s, N)
    ylo = rng.normal(0, s, N)
    xhi = xlo + np.abs(rng.normal(0, s, N)) * rng.choice([0.0, 0.01, 1.0], N)
    yhi = ylo + np.abs(rng.normal(0, s, N)) * rng.choice([0.0, 0.01, 1.0], N)
    lo, hi = iv.atan2(ylo, yhi, xlo, xhi)
    assert (hi - lo <= 2 * np.pi + 1e-9).all()
    assert (lo >= -np.pi - 1e-9).all() and (hi <= 2 * np.pi + 1e-9).all()
    xs, ys = points_in(xlo, xhi, rng, 5), points_in(ylo, yhi, rng, 5)
    two_pi = 2 * mpmath.pi
    for i in range(N):
        for xv, yv in zip(xs[:, i], ys[:, i], strict=True):
            if xv == 0.0 and yv == 0.0:
                continue
            a = mpmath.atan2(mpmath.mpf(float(yv)), mpmath.mpf(float(xv)))
            lo_m, hi_m = mpmath.mpf(float(lo[i])), mpmath.mpf(float(hi[i]))
            assert any(lo_m <= a + k * two_pi <= hi_m for k in (-1, 0, 1)), (xv, yv, lo[i], hi[i])


def test_atan2_branches():
    lo, hi = iv.atan2(np.array([-0.1]), np.array([0.1]), np.array([-2.0]), np.array([-1.0]))
    assert np.pi - 0.11 < lo[0] < np.pi < hi[0] < np.pi + 0.11  # crossing the cut: one short interval
    lo, hi = iv.atan2(np.array([-1.0]), np.array([1.0]), np.array([-1.0]), np.array([1.0]))
    assert lo[0] <= -np.pi and hi[0] >= np.pi  # origin inside
    lo, hi = iv.atan2(np.array([1.0]), np.array([2.0]), np.array([1.0]), np.array([2.0]))
    assert np.arctan2(1, 2) - 1e-12 < lo[0] < np.arctan2(1, 2) and np.arctan2(2, 1) < hi[0]


@settings(max_examples=60, deadline=None)
@given(st.floats(-20, 20), st.floats(0, 8), st.floats(-20, 20), st.floats(0, 6.2), st.integers(0, 2**32 - 1))
def test_angle_inter_keeps_every_common_angle(p0, pw, t0, tw, seed):
    rng = np.random.default_rng(seed)
    plo, phi = np.array([p0]), np.array([p0 + pw])
    tlo, thi = np.array([t0]), np.array([t0 + tw])
    lo, hi = iv.angle_inter(plo, phi, tlo, thi)
    # every ψ in [ψ] whose angle is in [θ] modulo 2π must survive
    psi = np.concatenate([rng.uniform(p0, p0 + pw, 400), [p0, p0 + pw]])
    theta_mod = np.mod(psi - t0, 2 * np.pi)
    common = psi[(theta_mod >= 1e-9) & (theta_mod <= tw - 1e-9)]  # clearly common (float mod is inexact)
    k = np.arange(-5, 6)
    mids = t0 + 0.5 * tw + 2 * np.pi * k
    common = np.concatenate([common, mids[(mids >= p0) & (mids <= p0 + pw)]])
    if common.size:
        assert lo[0] <= common.min() and common.max() <= hi[0]
    assert lo[0] >= p0 or iv.is_empty(lo, hi)[0]


def test_empty_propagates_and_set_operations():
    e_lo, e_hi = np.array([np.inf]), np.array([-np.inf])
    one = (np.array([1.0]), np.array([2.0]))
    for fn in (iv.add, iv.sub, iv.mul, iv.div):
        assert iv.is_empty(*fn(e_lo, e_hi, *one))[0], fn.__name__
    for fn in (iv.sqr, iv.sqrt, iv.exp, iv.log, iv.sin, iv.cos, iv.neg):
        assert iv.is_empty(*fn(e_lo, e_hi))[0], fn.__name__
    assert iv.is_empty(*iv.scale(-3.0, e_lo, e_hi))[0]
    lo, hi = iv.hull(e_lo, e_hi, *one)
    assert (lo[0], hi[0]) == (1.0, 2.0)
    assert iv.is_empty(*iv.inter(*one, np.array([3.0]), np.array([4.0])))[0]
    assert iv.subset(np.array([1.2]), np.array([1.5]), *one)[0]
    assert iv.width(e_lo, e_hi)[0] == 0.0


def test_boxes_bisect_volume_hull_inflate():
    boxes = np.array([[[0.0, 4.0], [0.0, 2.0]], [[1.0, 2.0], [5.0, 9.0]]])
    assert iv.box_volume(boxes).tolist() == [8.0, 4.0]
    left, right = iv.bisect(boxes, np.array([0, 1]), 0.5)
    assert left[0].tolist() == [[0.0, 2.0], [0.0, 2.0]] and right[1].tolist() == [[1.0, 2.0], [7.0, 9.0]]
    assert np.allclose(iv.box_volume(left) + iv.box_volume(right), iv.box_volume(boxes))
    assert iv.box_hull(boxes).tolist() == [[0.0, 4.0], [0.0, 9.0]]
    big = iv.inflate(boxes, 0.5)
    assert (big[..., 0] < boxes[..., 0] - 0.5 + 1e-12).all() and (
        big[..., 1] > boxes[..., 1] + 0.5 - 1e-12
    ).all()
    assert iv.box_contains(boxes, np.array([[1.0, 1.0], [3.0, 6.0]])).tolist() == [True, False]
    with pytest.raises(ValueError):
        iv.as_boxes(np.zeros((3, 3)))


@settings(max_examples=20, deadline=None)
@given(seeds, scales)
def test_results_are_reproducible_bit_for_bit(seed, s):
    alo, ahi, _ = rand_intervals(seed, s)
    blo, bhi, _ = rand_intervals(seed + 3, s)
    for fn in (iv.add, iv.mul, iv.div):
        a, b = fn(alo, ahi, blo, bhi), fn(alo.copy(), ahi.copy(), blo.copy(), bhi.copy())
        assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    for fn in (iv.sin, iv.cos, iv.sqr, iv.exp):
        a, b = fn(alo, ahi), fn(alo.copy(), ahi.copy())
        assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()


def test_rounding_is_outward_by_at_least_one_ulp():
    x = np.array([1.0, -3.5, 1e300, -1e-300, 0.0, 5e-324])
    assert (iv.down(x) <= np.nextafter(x, -np.inf)).all()
    assert (iv.up(x) >= np.nextafter(x, np.inf)).all()
    # and by little more than that
    assert (iv.up(x[:4]) <= np.nextafter(np.nextafter(x[:4], np.inf), np.inf)).all()


@pytest.mark.parametrize("k,n", [(25_000, 20_000), (101, 7), (50, 49)])
def test_merged_boxes_are_the_hulls_of_the_sorted_runs(k, n):
    """merge_boxes hulls consecutive runs at once (a round's union of 25,000 boxes merged to a
    message's 20,000 took 0.9 s, hull by hull): the same boxes as hull by hull, each input box inside
    its run's hull; empty boxes count for nothing."""
    rng = np.random.default_rng(k)
    lo = rng.uniform(0.0, 300.0, (k, 3))
    boxes = np.stack([lo, lo + rng.uniform(0.0, 5.0, (k, 3))], axis=-1)
    boxes[::97, 1] = (1.0, -1.0)  # a few empty boxes
    merged = iv.merge_boxes(boxes, n)
    c = 0.5 * (boxes[:, :2, 0] + boxes[:, :2, 1])
    order = np.argsort(c[:, int(np.argmax(np.ptp(c, axis=0)))], kind="stable")
    runs = np.array_split(order, n)
    one_by_one = np.stack([h for h in (iv.box_hull(boxes[g]) for g in runs) if h is not None])
    assert np.array_equal(merged, one_by_one)
    assert merged.shape[0] <= n
    kept = [g[~iv.box_empty(boxes[g])] for g in runs]  # a run of empty boxes leaves no hull
    for ok, hull in zip([g for g in kept if g.size], merged, strict=True):
        assert (hull[:, 0] <= boxes[ok][..., 0]).all() and (boxes[ok][..., 1] <= hull[:, 1]).all()
