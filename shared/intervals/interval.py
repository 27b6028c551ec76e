"""Batched interval arithmetic with outward rounding (PAPER §III-A).

An interval array is a pair ``(lo, hi)`` of float64 arrays of one shape (broadcasting like numpy);
a box array is one float64 array of shape ``(k, d, 2)`` whose last axis holds ``(lo, hi)``. One call
acts on every interval of the arrays: there is no Python loop per box.

**Outward rounding.** Every computed bound is widened outward by ``r ∓ (|r|·2⁻⁵² + 2⁻¹⁰⁷⁴)``, which
is at least one ulp and therefore always encloses ``nextafter`` of a correctly rounded result (IEEE
``+ − × ÷ sqrt``). Results of ``exp``, ``log``, ``sin``, ``cos`` and ``atan2``, which numpy documents
only to within a few ulps, are widened by :data:`TRANSCENDENTAL_ULPS` ulps.

**Empty intervals.** An interval is empty when ``not lo <= hi`` (this includes NaN bounds). The
canonical empty interval is ``[+inf, -inf]``. Operations on empty intervals give empty intervals.
"""

from __future__ import annotations

import math

import numpy as np

Array = np.ndarray

EPS_REL = 2.0**-52
TINY = 2.0**-1074
TRANSCENDENTAL_ULPS = 16
_TR = TRANSCENDENTAL_ULPS * EPS_REL
#: absolute widening of sin, cos and atan2 results, for implementations whose error is absolute near 0
TR_ABS = 2.0**-70
INF = np.inf
FLOAT_MAX = float(np.finfo(np.float64).max)

# π and 2π enclosed by adjacent floats (np.pi is the float just below π)
PI_LO = np.pi
PI_HI = np.nextafter(np.pi, 4.0)
TWO_PI_LO = 2.0 * np.pi
TWO_PI_HI = np.nextafter(2.0 * np.pi, 7.0)
HALF_PI_LO = np.pi / 2.0
HALF_PI_HI = np.nextafter(np.pi / 2.0, 2.0)


# --------------------------------------------------------------------------------------------------------
# rounding


def down(x: Array) -> Array:
    """Round a computed lower bound outward (towards −∞) by at least one ulp.

    A lower bound that overflowed to +∞ becomes the largest float (the true value is finite), and a
    NaN bound too (it only arises from empty intervals, which stay empty).
    """
    with np.errstate(invalid="ignore"):
        return np.fmin(x - (np.abs(x) * EPS_REL + TINY), FLOAT_MAX)


def up(x: Array) -> Array:
    """Round a computed upper bound outward (towards +∞) by at least one ulp (see :func:`down`)."""
    with np.errstate(invalid="ignore"):
        return np.fmax(x + (np.abs(x) * EPS_REL + TINY), -FLOAT_MAX)


def down_tr(x: Array, absolute: float = TINY) -> Array:
    """Widen a transcendental function's lower bound by :data:`TRANSCENDENTAL_ULPS` ulps."""
    with np.errstate(invalid="ignore"):
        return np.fmin(x - (np.abs(x) * _TR + absolute), FLOAT_MAX)


def up_tr(x: Array, absolute: float = TINY) -> Array:
    """Widen a transcendental function's upper bound by :data:`TRANSCENDENTAL_ULPS` ulps."""
    with np.errstate(invalid="ignore"):
        return np.fmax(x + (np.abs(x) * _TR + absolute), -FLOAT_MAX)


# --------------------------------------------------------------------------------------------------------
# construction and set operations


def empty_like(lo: Array) -> tuple[Array, Array]:
    return np.full_like(lo, INF, dtype=float), np.full_like(lo, -INF, dtype=float)


def is_empty(lo: Array, hi: Array) -> Array:
    """True where the interval is empty (``not lo <= hi``, NaN included)."""
    return ~(lo <= hi)


def canon(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Replace every empty interval by the canonical ``[+inf, -inf]``."""
    e = is_empty(lo, hi)
    if e.any():
        lo = np.where(e, INF, lo)
        hi = np.where(e, -INF, hi)
    return lo, hi


def width(lo: Array, hi: Array) -> Array:
    """Width ``hi − lo``, rounded up; 0 for empty intervals."""
    w = up(hi - lo)
    return np.where(is_empty(lo, hi), 0.0, w)


def mid(lo: Array, hi: Array) -> Array:
    """A point inside each non-empty interval (the midpoint, computed without overflow)."""
    m = 0.5 * lo + 0.5 * hi
    return np.clip(m, lo, hi)


def inter(alo: Array, ahi: Array, blo: Array, bhi: Array) -> tuple[Array, Array]:
    """Intersection (exact: no rounding needed)."""
    return canon(np.maximum(alo, blo), np.minimum(ahi, bhi))


def hull(alo: Array, ahi: Array, blo: Array, bhi: Array) -> tuple[Array, Array]:
    """Interval hull of the union (``⊔``); an empty operand is ignored."""
    ea, eb = is_empty(alo, ahi), is_empty(blo, bhi)
    lo = np.where(ea, blo, np.where(eb, alo, np.minimum(alo, blo)))
    hi = np.where(ea, bhi, np.where(eb, ahi, np.maximum(ahi, bhi)))
    return canon(lo, hi)


def contains(lo: Array, hi: Array, x: Array) -> Array:
    """True where the point ``x`` lies in the interval."""
    return (lo <= x) & (x <= hi)


def subset(alo: Array, ahi: Array, blo: Array, bhi: Array) -> Array:
    """True where ``[a] ⊆ [b]`` (an empty ``[a]`` is a subset of anything)."""
    return is_empty(alo, ahi) | ((blo <= alo) & (ahi <= bhi))


# --------------------------------------------------------------------------------------------------------
# arithmetic


def add(alo: Array, ahi: Array, blo: Array, bhi: Array) -> tuple[Array, Array]:
    with np.errstate(invalid="ignore", over="ignore"):
        return down(alo + blo), up(ahi + bhi)


def sub(alo: Array, ahi: Array, blo: Array, bhi: Array) -> tuple[Array, Array]:
    with np.errstate(invalid="ignore", over="ignore"):
        return down(alo - bhi), up(ahi - blo)


def neg(lo: Array, hi: Array) -> tuple[Array, Array]:
    return -hi, -lo


def mul(alo: Array, ahi: Array, blo: Array, bhi: Array) -> tuple[Array, Array]:
    """Product: min and max of the four endpoint products (0·∞ is taken as 0)."""
    with np.errstate(invalid="ignore", over="ignore"):
        p = np.stack(np.broadcast_arrays(alo * blo, alo * bhi, ahi * blo, ahi * bhi))
    p = np.where(np.isnan(p), 0.0, p)
    lo, hi = down(p.min(axis=0)), up(p.max(axis=0))
    empty = is_empty(alo, ahi) | is_empty(blo, bhi)
    return np.where(empty, INF, lo), np.where(empty, -INF, hi)


def scale(c: float | Array, lo: Array, hi: Array) -> tuple[Array, Array]:
    """Product by an exact real ``c`` (a float, or an array of floats); empty stays empty."""
    with np.errstate(invalid="ignore"):
        a, b = c * lo, c * hi
        rlo, rhi = down(np.minimum(a, b)), up(np.maximum(a, b))
    empty = is_empty(lo, hi)
    return np.where(empty, INF, rlo), np.where(empty, -INF, rhi)


def inv(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Reciprocal ``1/[x]``. When 0 is inside ``[x]`` the result is the hull ``[−∞, +∞]``, or a
    half-line when 0 is an endpoint; use :func:`inv_split` to keep the two branches apart."""
    with np.errstate(divide="ignore"):
        rlo, rhi = down(1.0 / hi), up(1.0 / lo)
    zero_in = (lo < 0.0) & (hi > 0.0)
    rlo = np.where(zero_in | (hi == 0.0), -INF, rlo)
    rhi = np.where(zero_in | (lo == 0.0), INF, rhi)
    both_zero = (lo == 0.0) & (hi == 0.0)
    empty = is_empty(lo, hi) | both_zero
    return np.where(empty, INF, rlo), np.where(empty, -INF, rhi)


def inv_split(lo: Array, hi: Array) -> tuple[tuple[Array, Array], tuple[Array, Array]]:
    """Reciprocal as two intervals whose union encloses ``{1/x : x ∈ [x], x ≠ 0}``.

    For ``[x]`` strictly containing 0 the parts are ``[−∞, 1/lo]`` and ``[1/hi, +∞]``; otherwise the
    first part is :func:`inv` and the second is empty.
    """
    zero_in = (lo < 0.0) & (hi > 0.0)
    alo, ahi = inv(lo, hi)
    with np.errstate(divide="ignore"):
        neg_hi, pos_lo = up(1.0 / lo), down(1.0 / hi)
    p1 = (np.where(zero_in, -INF, alo), np.where(zero_in, neg_hi, ahi))
    p2 = (np.where(zero_in, pos_lo, INF), np.where(zero_in, INF, -INF))
    return p1, p2


def div(alo: Array, ahi: Array, blo: Array, bhi: Array) -> tuple[Array, Array]:
    """Quotient ``[a]/[b]`` as one interval (the hull when 0 is inside ``[b]``)."""
    ilo, ihi = inv(blo, bhi)
    return mul(alo, ahi, ilo, ihi)


def sqr(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Square (tight: ``[0, …]`` when 0 is inside)."""
    with np.errstate(over="ignore", invalid="ignore"):
        a, b = lo * lo, hi * hi
    rlo = np.where((lo <= 0.0) & (hi >= 0.0), 0.0, down(np.minimum(a, b)))
    rlo = np.maximum(rlo, 0.0)
    rhi = up(np.maximum(a, b))
    empty = is_empty(lo, hi)
    return np.where(empty, INF, rlo), np.where(empty, -INF, rhi)


def sqrt(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Square root of ``[x] ∩ [0, +∞)`` (empty when ``[x]`` is negative)."""
    clo = np.maximum(lo, 0.0)
    with np.errstate(invalid="ignore"):
        rlo = np.maximum(down(np.sqrt(clo)), 0.0)
        rhi = up(np.sqrt(hi))
    return canon(rlo, rhi)


def exp(lo: Array, hi: Array) -> tuple[Array, Array]:
    with np.errstate(over="ignore"):
        return canon(np.maximum(down_tr(np.exp(lo)), 0.0), up_tr(np.exp(hi)))


def log(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Natural logarithm of ``[x] ∩ (0, +∞)``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        rlo = np.where(lo <= 0.0, -INF, down_tr(np.log(np.maximum(lo, TINY))))
        rhi = up_tr(np.log(hi))
    return canon(rlo, rhi)


def _contains_grid(lo: Array, hi: Array, offset: float, period: float) -> Array:
    """True where ``[lo, hi]`` may contain a point ``offset + k·period`` (k integer).

    Conservative: a grid point within a small margin outside the interval counts as inside, which
    can only widen a result (by a second-order amount near an extremum), never lose a point.
    """
    margin = 1e-9 * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
    k = np.ceil((lo - margin - offset) / period)
    return offset + k * period <= hi + margin


def cos(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Cosine: endpoint values, and ±1 where a maximum (2kπ) or minimum ((2k+1)π) is inside."""
    return _periodic(np.cos, lo, hi, 0.0, np.pi)


def sin(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Sine: endpoint values, and ±1 where a maximum (π/2 + 2kπ) or minimum (−π/2 + 2kπ) is inside."""
    return _periodic(np.sin, lo, hi, 0.5 * np.pi, -0.5 * np.pi)


def _periodic(fn, lo: Array, hi: Array, at_max: float, at_min: float) -> tuple[Array, Array]:
    """Range of a 2π-periodic function with values in [−1, 1], maxima at ``at_max + 2kπ`` and minima
    at ``at_min + 2kπ``: the hull of the endpoint values, widened, and ±1 where an extremum is inside."""
    with np.errstate(invalid="ignore"):  # empty intervals (±inf bounds) stay empty
        full = ~(hi - lo < TWO_PI_LO)
        fa, fb = fn(lo), fn(hi)
        rlo = down_tr(np.minimum(fa, fb), TR_ABS)
        rhi = up_tr(np.maximum(fa, fb), TR_ABS)
        rhi = np.where(full | _contains_grid(lo, hi, at_max, 2.0 * np.pi), 1.0, rhi)
        rlo = np.where(full | _contains_grid(lo, hi, at_min, 2.0 * np.pi), -1.0, rlo)
    empty = is_empty(lo, hi)
    return np.where(empty, INF, np.maximum(rlo, -1.0)), np.where(empty, -INF, np.minimum(rhi, 1.0))


def atan2(ylo: Array, yhi: Array, xlo: Array, xhi: Array) -> tuple[Array, Array]:
    """Angles of the points of the box ``[x] × [y]``, as one interval of width ≤ 2π.

    The result lies in ``[−π, π]`` unless the box crosses the negative x axis, where it is given in
    ``[0, 2π]`` instead so that it stays one interval (e.g. ``[3.0, 3.3]``). A box that contains
    the origin, or crosses both half-axes, gives ``[−π, π]``.
    """
    ylo, yhi, xlo, xhi = np.broadcast_arrays(ylo, yhi, xlo, xhi)
    cuts_neg = (ylo <= 0.0) & (yhi >= 0.0) & (xlo < 0.0)
    cuts_pos = (ylo <= 0.0) & (yhi >= 0.0) & (xhi > 0.0)
    full = (cuts_neg & cuts_pos) | ((ylo <= 0.0) & (yhi >= 0.0) & (xlo <= 0.0) & (xhi >= 0.0))
    corners = np.stack(
        [np.arctan2(ylo, xlo), np.arctan2(ylo, xhi), np.arctan2(yhi, xlo), np.arctan2(yhi, xhi)]
    )
    shifted = np.where(corners < 0.0, corners + 2.0 * np.pi, corners)
    corners = np.where(cuts_neg & ~full, shifted, corners)
    rlo = down_tr(corners.min(axis=0), TR_ABS)
    rhi = up_tr(corners.max(axis=0), TR_ABS)
    rlo = np.where(full, -PI_HI, rlo)
    rhi = np.where(full, PI_HI, rhi)
    empty = is_empty(ylo, yhi) | is_empty(xlo, xhi)
    return np.where(empty, INF, rlo), np.where(empty, -INF, rhi)


def angle_inter(plo: Array, phi: Array, tlo: Array, thi: Array) -> tuple[Array, Array]:
    """Hull of ``[ψ] ∩ ⋃ₖ ([θ] + 2kπ)``: intersect an angle interval with an angle set given modulo 2π.

    Used to turn a contracted (cos ψ, sin ψ) box back into a heading interval (``[θ]`` from
    :func:`atan2`) without leaving the branch of ``[ψ]``.
    """
    plo, phi, tlo, thi = np.broadcast_arrays(plo, phi, tlo, thi)
    full = ~(thi - tlo < TWO_PI_LO)
    # [ψ] of width 4π or more is returned as it is (never contracted here)
    with np.errstate(invalid="ignore"):
        k0 = np.floor((plo - thi) / (2.0 * np.pi)) - 1.0
    k0 = np.where(np.isfinite(k0), k0, 0.0)
    out_lo, out_hi = empty_like(plo)
    for j in range(6):  # the k that can meet [ψ] are among k0+1 … k0+4 when |ψ| < 4π
        k = k0 + j
        s = k * (2.0 * np.pi)
        s_err = np.abs(k) * (2.0 * np.pi) * 2.0**-51  # error of the float 2π times k, and of the product
        slo, shi = down(tlo + s - s_err), up(thi + s + s_err)
        ilo, ihi = inter(plo, phi, slo, shi)
        out_lo, out_hi = hull(out_lo, out_hi, ilo, ihi)
    wide = ~(phi - plo < 2.0 * TWO_PI_LO)
    keep = full | wide
    return np.where(keep, plo, out_lo), np.where(keep, phi, out_hi)


def pow_int(lo: Array, hi: Array, n: int) -> tuple[Array, Array]:
    """Integer power ``[x]ⁿ`` for ``n ≥ 0`` (square-and-multiply on intervals)."""
    if n < 0:
        raise ValueError("pow_int needs n >= 0")
    if n == 0:
        return np.ones_like(lo), np.ones_like(hi)
    if n == 2:
        return sqr(lo, hi)
    rlo, rhi = lo, hi
    for _ in range(n - 1):
        rlo, rhi = mul(rlo, rhi, lo, hi)
    if n % 2 == 0:
        rlo = np.maximum(rlo, 0.0)
    return rlo, rhi


# --------------------------------------------------------------------------------------------------------
# boxes (k, d, 2)


def box_empty(boxes: Array) -> Array:
    """True for each box (of shape (k, d, 2)) that has an empty component."""
    return is_empty(boxes[..., 0], boxes[..., 1]).any(axis=-1)


def box_width(boxes: Array) -> Array:
    """Widths per component, shape (k, d)."""
    return boxes[..., 1] - boxes[..., 0]


def box_max_width(boxes: Array) -> Array:
    """Width of each box: its largest component width."""
    return box_width(boxes).max(axis=-1)


def box_volume(boxes: Array) -> Array:
    """Volume of each box (0 for empty boxes)."""
    w = np.where(box_empty(boxes)[:, None], 0.0, box_width(boxes))
    return w.prod(axis=-1)


def box_hull(boxes: Array) -> Array | None:
    """Hull of the non-empty boxes, shape (d, 2); None when there is none."""
    ok = ~box_empty(boxes)
    if not ok.any():
        return None
    b = boxes[ok]
    return np.stack([b[..., 0].min(axis=0), b[..., 1].max(axis=0)], axis=-1)


def box_inter(a: Array, b: Array) -> Array:
    lo, hi = inter(a[..., 0], a[..., 1], b[..., 0], b[..., 1])
    return np.stack([lo, hi], axis=-1)


def box_contains(boxes: Array, points: Array) -> Array:
    """True where ``points[i]`` (shape (k, d)) lies in ``boxes[i]``."""
    return ((boxes[..., 0] <= points) & (points <= boxes[..., 1])).all(axis=-1)


def inflate(boxes: Array, r: float | Array) -> Array:
    """Each box widened by ``r`` (scalar or per dimension) on every side, rounded outward."""
    lo, hi = boxes[..., 0] - r, boxes[..., 1] + r
    return np.stack([down(lo), up(hi)], axis=-1)


def bisect(boxes: Array, dims: Array, ratio: float = 0.5) -> tuple[Array, Array]:
    """Split each box ``boxes[i]`` along dimension ``dims[i]`` at ``lo + ratio·width``.

    The two halves share the cut point, so that their union is exactly the box.
    """
    k = boxes.shape[0]
    idx = np.arange(k)
    lo = boxes[idx, dims, 0]
    hi = boxes[idx, dims, 1]
    cut = lo + ratio * (hi - lo)
    cut = np.clip(cut, lo, hi)
    left = boxes.copy()
    right = boxes.copy()
    left[idx, dims, 1] = cut
    right[idx, dims, 0] = cut
    return left, right


def as_boxes(x: Array) -> Array:
    """Boxes of shape (k, d, 2) from one box (d, 2) or already batched boxes."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[-1] != 2:
        raise ValueError(f"boxes must have shape (k, d, 2) or (d, 2), got {a.shape}")
    return a


def pose_contains(boxes: Array, pose: Array) -> bool:
    """Whether one of the (e, n, ψ) boxes (k, 3, 2) holds the pose, its heading taken modulo 2π."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 3, 2)
    if not boxes.shape[0]:
        return False
    lo, hi = boxes[:, 2, 0].min(), boxes[:, 2, 1].max()
    k0 = math.floor((lo - pose[2]) / (2 * math.pi))
    k1 = math.ceil((hi - pose[2]) / (2 * math.pi))
    for k in range(k0, k1 + 1):
        p = np.array([pose[0], pose[1], pose[2] + 2 * math.pi * k])
        if box_contains(boxes, np.broadcast_to(p, (boxes.shape[0], 3))).any():
            return True
    return False


def merge_boxes(boxes: Array, n: int) -> Array:
    """At most ``n`` boxes covering ``boxes``: sorted along the domain's longest (e, n) axis, and
    consecutive runs replaced by their hulls."""
    k = boxes.shape[0]
    if k <= n:
        return boxes
    c = 0.5 * (boxes[:, :2, 0] + boxes[:, :2, 1])
    axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
    s = boxes[np.argsort(c[:, axis], kind="stable")]
    # the runs of np.array_split(order, n), hulled at once (a hull per run in Python took ~0.9 s for
    # 20,000 runs: a round's whole budget); an empty box counts for nothing, a run of them is dropped
    empty = box_empty(s)
    lo, hi = s[..., 0].copy(), s[..., 1].copy()
    lo[empty], hi[empty] = np.inf, -np.inf
    sizes = np.full(n, k // n)
    sizes[: k % n] += 1
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    glo, ghi = np.minimum.reduceat(lo, starts, axis=0), np.maximum.reduceat(hi, starts, axis=0)
    out = np.stack([glo, ghi], axis=-1)
    return out[~box_empty(out)]
