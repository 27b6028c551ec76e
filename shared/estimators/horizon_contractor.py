"""The horizon contractor C_pk (PAPER Alg. 6) and the q-relaxed C_relax over the buffered positions
(Alg. 5, Eq. 4), compiled with numba, batched over the boxes of a SIVIA frontier.

For a pose box [x](tₙ) in (e, n, ψ) and odometry samples uᵢ = (tᵢ, [vᵢ], [ωᵢ]) up to tₙ:

- one backward pass with the inverse model f_inv (§V-C) from tₙ down to the oldest buffered fix,
  shared by every fix (the chain [x](tᵢ) is the same for all of them);
- for each fix k at t_k (t_{j−1} < t_k ≤ t_j): a partial backward step to t_k, intersection of
  (e, n) with the fix box, then the forward pass with f (Eq. 1) back to tₙ, intersected at every
  step with the backward chain (Alg. 6, line 10);
- the o results are combined by the axis-projection q-relaxed intersection (Appendix A), and
  intersected with the input box; a box rejected by more than q fixes stops early (it is empty).

Steps are *rotated macro-steps* (:func:`macro_segments`): ``macro`` odometry samples composed into
one heading change and one body-frame displacement computed once per round from odometry alone,
rotated by each box's heading interval; nodes sit every ``macro`` samples and at every fix time.
``macro = 1`` is the per-sample model of the paper.

Every bound is rounded outward (as in :mod:`shared.intervals.interval`); sin and cos are enclosed with the
same extremum test and 16-ulp widening. The heading is intersected directly: every result derives
from the one input heading interval through additive steps, so all of them lie in the same
(unwrapped) branch and no (cos ψ, sin ψ) round trip is needed inside a box. The road contraction
inside the passes (Alg. 6, lines 4 and 11) uses the road raster (:mod:`shared.map.raster`) when one
is given; the exact facet contractor is applied to the result by the estimator.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.intervals import interval as iv
from shared.intervals.compiled import dn, kernel_array, up
from shared.map.raster import RoadRaster, raster_contract

Array = np.ndarray

_TR = 16.0 * 2.0**-52
_TR_ABS = 2.0**-70
_TWO_PI = 2.0 * math.pi


@numba.njit(cache=True, inline="always")
def _grid_in(lo: float, hi: float, offset: float) -> bool:
    margin = 1e-9 * max(1.0, max(abs(lo), abs(hi)))
    k = math.ceil((lo - margin - offset) / _TWO_PI)
    return offset + k * _TWO_PI <= hi + margin


@numba.njit(cache=True)
def _trig(lo: float, hi: float, sine: bool) -> tuple[float, float]:  # pragma: no cover (compiled)
    """Enclosure of cos or sin over [lo, hi], as ``shared.intervals.interval.cos`` / ``sin`` compute it."""
    if not (hi - lo < _TWO_PI):
        return -1.0, 1.0
    a, b = (math.sin(lo), math.sin(hi)) if sine else (math.cos(lo), math.cos(hi))
    rlo = min(a, b)
    rhi = max(a, b)
    rlo = rlo - (abs(rlo) * _TR + _TR_ABS)
    rhi = rhi + (abs(rhi) * _TR + _TR_ABS)
    if _grid_in(lo, hi, 0.5 * math.pi if sine else 0.0):
        rhi = 1.0
    if _grid_in(lo, hi, -0.5 * math.pi if sine else math.pi):
        rlo = -1.0
    return max(rlo, -1.0), min(rhi, 1.0)


@numba.njit(cache=True, inline="always")
def _mul(alo: float, ahi: float, blo: float, bhi: float) -> tuple[float, float]:
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return dn(min(min(p1, p2), min(p3, p4))), up(max(max(p1, p2), max(p3, p4)))


@numba.njit(cache=True)
def macro_segments(
    t: Array, vlo: Array, vhi: Array, wlo: Array, whi: Array, node_t: Array
) -> tuple[Array, Array]:  # pragma: no cover (compiled)
    """Rotated macro-steps: for each segment between consecutive ``node_t``, the heading change
    [Γ] = Σ[Tᵢ][ωᵢ] and the body-frame displacement [D] = Σ[Tᵢ][vᵢ](cos[γᵢ], sin[γᵢ]), γᵢ the heading
    change before sample piece i. Eq. (1) composed over the pieces is exactly
    e(b) = e(a) + R(ψ(a))·D, ψ(b) = ψ(a) + Γ, so rotating [D] by a box's heading interval encloses
    every odometry-consistent path of that box (a guaranteed outer bound, not in the paper).

    ``t`` (N+1,) sample times, sample i driving [tᵢ, tᵢ₊₁]; returns Γ (S, 2) and D (S, 2, 2).
    """
    n = t.shape[0] - 1
    n_seg = node_t.shape[0] - 1
    gam = np.zeros((n_seg, 2))
    disp = np.zeros((n_seg, 2, 2))
    i = max(np.searchsorted(t, node_t[0], side="right") - 1, 0)
    for sg in range(n_seg):
        a, b = node_t[sg], node_t[sg + 1]
        glo, ghi = 0.0, 0.0
        xlo, xhi, ylo, yhi = 0.0, 0.0, 0.0, 0.0
        while i < n and t[i] < b:
            p0, p1 = max(a, t[i]), min(b, t[i + 1])
            if p1 > p0:
                tlo, thi = max(dn(p1 - p0), 0.0), up(p1 - p0)
                dlo, dhi = _mul(tlo, thi, vlo[i], vhi[i])
                clo, chi = _trig(glo, ghi, False)
                slo, shi = _trig(glo, ghi, True)
                elo, ehi = _mul(dlo, dhi, clo, chi)
                flo, fhi = _mul(dlo, dhi, slo, shi)
                xlo, xhi = dn(xlo + elo), up(xhi + ehi)
                ylo, yhi = dn(ylo + flo), up(yhi + fhi)
                wl, wh = _mul(tlo, thi, wlo[i], whi[i])
                glo, ghi = dn(glo + wl), up(ghi + wh)
            if t[i + 1] <= b:
                i += 1
            else:
                break
        gam[sg, 0], gam[sg, 1] = glo, ghi
        disp[sg, 0, 0], disp[sg, 0, 1] = xlo, xhi
        disp[sg, 1, 0], disp[sg, 1, 1] = ylo, yhi
    return gam, disp


@numba.njit(cache=True, inline="always")
def _segment(x: Array, g: Array, d: Array, inverse: bool) -> None:
    """One macro-step forward (e, n += R(ψ)·D, ψ += Γ) or backward (ψ −= Γ, e, n −= R(ψ)·D), in place."""
    if inverse:
        x[2, 0], x[2, 1] = dn(x[2, 0] - g[1]), up(x[2, 1] - g[0])
    clo, chi = _trig(x[2, 0], x[2, 1], False)
    slo, shi = _trig(x[2, 0], x[2, 1], True)
    a_lo, a_hi = _mul(clo, chi, d[0, 0], d[0, 1])
    b_lo, b_hi = _mul(slo, shi, d[1, 0], d[1, 1])
    c_lo, c_hi = _mul(slo, shi, d[0, 0], d[0, 1])
    e_lo, e_hi = _mul(clo, chi, d[1, 0], d[1, 1])
    de_lo, de_hi = dn(a_lo - b_hi), up(a_hi - b_lo)  # cos ψ·Dx − sin ψ·Dy
    dn_lo, dn_hi = dn(c_lo + e_lo), up(c_hi + e_hi)  # sin ψ·Dx + cos ψ·Dy
    if inverse:
        x[0, 0], x[0, 1] = dn(x[0, 0] - de_hi), up(x[0, 1] - de_lo)
        x[1, 0], x[1, 1] = dn(x[1, 0] - dn_hi), up(x[1, 1] - dn_lo)
    else:
        x[0, 0], x[0, 1] = dn(x[0, 0] + de_lo), up(x[0, 1] + de_hi)
        x[1, 0], x[1, 1] = dn(x[1, 0] + dn_lo), up(x[1, 1] + dn_hi)
        x[2, 0], x[2, 1] = dn(x[2, 0] + g[0]), up(x[2, 1] + g[1])


@numba.njit(cache=True, inline="always")
def _inter(x: Array, y: Array) -> bool:
    """x ← x ∩ y (3, 2); False when empty."""
    ok = True
    for a in range(3):
        x[a, 0] = max(x[a, 0], y[a, 0])
        x[a, 1] = min(x[a, 1], y[a, 1])
        if not (x[a, 0] <= x[a, 1]):
            ok = False
    return ok


@numba.njit(cache=True, inline="always")
def _road(x: Array, use: bool, s: Array, x0: float, y0: float, cell: float) -> bool:
    return raster_contract(s, x0, y0, cell, x) if use else True


@numba.njit(cache=True)
def relaxed_bounds(lo: Array, hi: Array, need: int) -> tuple[float, float]:  # pragma: no cover (compiled)
    """The q-relaxed intersection of intervals [loᵢ, hiᵢ] on one axis (Appendix A): the hull of the
    points inside at least ``need`` of them, (inf, −inf) when none is."""
    los, his = np.sort(lo), np.sort(hi)
    # sweep: the count of intervals containing x; lower bound where it first reaches `need`
    lo_v, hi_v = np.inf, -np.inf
    ia, ib, count = 0, 0, 0
    m = los.shape[0]
    while ia < m or ib < m:
        if ia < m and (ib >= m or los[ia] <= his[ib]):
            count += 1
            if count >= need and lo_v == np.inf:
                lo_v = los[ia]
            ia += 1
        else:
            if count >= need:
                hi_v = his[ib]  # the count falls below `need` here (the last time wins)
            count -= 1
            ib += 1
    return lo_v, hi_v


@numba.njit(cache=True, parallel=True)
def horizon_kernel(
    boxes: Array,
    gam: Array,
    disp: Array,
    fix_node: Array,
    fix_box: Array,
    q: int,
    use_road: bool,
    s: Array,
    x0: float,
    y0: float,
    cell: float,
) -> tuple[Array, Array]:  # pragma: no cover (compiled)
    """C_relax over the o fixes for each box (k, 3, 2); returns (contracted boxes, per-fix emptiness (k, o)).

    Segments ``gam``/``disp`` (from :func:`macro_segments`) join S + 1 nodes, the last one at the
    time of the boxes; fix f sits on node ``fix_node[f]``. With ``use_road`` every propagated box is
    contracted by the road raster ``s`` (Alg. 6, lines 4 and 11).
    """
    k = boxes.shape[0]
    n_seg = gam.shape[0]
    o = fix_node.shape[0]
    out = boxes.copy()
    failed = np.zeros((k, o), dtype=np.bool_)
    j_min = n_seg
    for f in range(o):
        j_min = min(j_min, fix_node[f])
    need = o - q
    for b in numba.prange(k):
        if not (
            boxes[b, 0, 0] <= boxes[b, 0, 1]
            and boxes[b, 1, 0] <= boxes[b, 1, 1]
            and boxes[b, 2, 0] <= boxes[b, 2, 1]
        ):
            continue
        # the backward pass, shared by every fix (Alg. 6, lines 2-5)
        chain = np.empty((n_seg + 1, 3, 2))
        chain[n_seg] = boxes[b]
        live = n_seg  # chain[live:] is non-empty
        for i in range(n_seg - 1, j_min - 1, -1):
            chain[i] = chain[i + 1]
            _segment(chain[i], gam[i], disp[i], True)
            if not _road(chain[i], use_road, s, x0, y0, cell):
                break
            live = i
        res = np.empty((o, 3, 2))
        n_failed = 0
        f_stop = o
        for f in range(o):
            j = fix_node[f]
            ok = j >= live
            if ok:
                y = chain[j].copy()
                for a in range(2):  # ∩ the fix (Alg. 6, line 7)
                    y[a, 0] = max(y[a, 0], fix_box[f, a, 0])
                    y[a, 1] = min(y[a, 1], fix_box[f, a, 1])
                    if not (y[a, 0] <= y[a, 1]):
                        ok = False
                i = j
                while ok and i < n_seg:  # the forward pass (Alg. 6, lines 8-12)
                    _segment(y, gam[i], disp[i], False)
                    ok = _inter(y, chain[i + 1]) and _road(y, use_road, s, x0, y0, cell)
                    i += 1
            if ok:
                res[f] = y
            else:
                failed[b, f] = True
                n_failed += 1
                for a in range(3):
                    res[f, a, 0], res[f, a, 1] = np.inf, -np.inf
                if n_failed > q:
                    f_stop = f
                    break  # more than q fixes reject this box: it is empty, whatever the others say
        if n_failed > q:
            for f in range(f_stop + 1, o):
                failed[b, f] = True  # not evaluated: reported as failing
            for a in range(3):
                out[b, a, 0], out[b, a, 1] = np.inf, -np.inf
            continue
        # q-relaxed intersection, axis by axis (Appendix A)
        empty = False
        for a in range(3):
            lo_v, hi_v = relaxed_bounds(
                np.array([res[f, a, 0] for f in range(o) if not failed[b, f]]),
                np.array([res[f, a, 1] for f in range(o) if not failed[b, f]]),
                need,
            )
            lo_v, hi_v = max(lo_v, boxes[b, a, 0]), min(hi_v, boxes[b, a, 1])
            if not (lo_v <= hi_v):
                empty = True
            out[b, a, 0], out[b, a, 1] = lo_v, hi_v
        if empty:
            for a in range(3):
                out[b, a, 0], out[b, a, 1] = np.inf, -np.inf
    return out, failed


def node_times(t: Array, fix_t: Array, macro: int) -> tuple[Array, Array]:
    """Nodes of the macro-steps: every ``macro``-th sample time counted back from now, down to the
    oldest fix, plus every fix time; returns (node times, the node of each fix)."""
    n = t.shape[0] - 1
    samples = t[np.arange(n, -1, -macro)]
    nodes = np.unique(np.concatenate([samples[samples >= fix_t.min()], fix_t, t[-1:]]))
    return nodes, np.searchsorted(nodes, fix_t).astype(np.int64)


class HorizonContractor:
    """C_relax (Alg. 5) of the C_pk (Alg. 6) of the buffered fixes, as a contractor on (e, n, ψ) boxes.

    ``odometry`` is (N + 1, 3): t, speed, yaw rate, the last sample at the time of the boxes;
    ``bounds``: ``dv_rel``, ``dv_abs`` (|v − v_meas| ≤ dv_rel·|v_meas| + dv_abs) and ``dw``.
    ``macro`` samples are composed into one rotated macro-step (1 = the per-sample model of the
    paper); ``road`` is an optional :class:`~shared.map.raster.RoadRaster` applied after every step.
    ``last_failed`` (k, o) says, after a call, which fixes rejected each box (a box rejected by more
    than q fixes reports every fix after the first as failing: they were not evaluated).
    """

    def __init__(
        self,
        odometry: Array,
        bounds: dict[str, float],
        fix_t: Array,
        fix_boxes: Array,
        q: int,
        macro: int = 10,
        road: RoadRaster | None = None,
    ) -> None:
        odo = np.asarray(odometry, dtype=float)
        if odo.ndim != 2 or odo.shape[0] < 2 or odo.shape[1] != 3:
            raise ValueError("odometry must be (N + 1 >= 2, 3): t, speed, yaw rate")
        if not (np.diff(odo[:, 0]) > 0).all():
            raise ValueError("odometry times must increase")
        if macro < 1:
            raise ValueError("macro must be >= 1")
        self.t = np.ascontiguousarray(odo[:, 0])
        v, w = odo[:-1, 1], odo[:-1, 2]
        dv = bounds["dv_rel"] * np.abs(v) + bounds["dv_abs"]
        # v ± dv is itself rounded: widen outward
        vlo, vhi = iv.down(v - dv), iv.up(v + dv)
        wlo, whi = iv.down(w - bounds["dw"]), iv.up(w + bounds["dw"])
        self.fix_t = kernel_array(fix_t)
        self.fix_boxes = kernel_array(np.asarray(fix_boxes, dtype=float).reshape(-1, 2, 2))
        if self.fix_t.size == 0 or not (self.t[0] <= self.fix_t.min() and self.fix_t.max() <= self.t[-1]):
            raise ValueError("every fix time must lie within the odometry span")
        if not 0 <= q < self.fix_t.size:
            raise ValueError("need 0 <= q < o")
        self.q, self.macro, self.road, self.bounds = q, macro, road, dict(bounds)
        self.node_t, self.fix_node = node_times(self.t, self.fix_t, macro)
        self.gam, self.disp = macro_segments(
            self.t, *(np.ascontiguousarray(a) for a in (vlo, vhi, wlo, whi)), self.node_t
        )
        self.last_failed: Array | None = None

    @property
    def steps(self) -> int:
        """Macro-steps from the oldest fix to now (the length of the backward pass)."""
        return int(self.gam.shape[0] - self.fix_node.min())

    def __call__(self, boxes: Array) -> Array:
        r = self.road
        s, x0, y0, cell = (r.s, r.x0, r.y0, r.cell) if r is not None else (_NO_RASTER, 0.0, 0.0, 1.0)
        out, failed = horizon_kernel(
            kernel_array(boxes),
            self.gam,
            self.disp,
            self.fix_node,
            self.fix_boxes,
            self.q,
            r is not None,
            s,
            x0,
            y0,
            cell,
        )
        self.last_failed = failed
        return out


_NO_RASTER = np.zeros((2, 2), dtype=np.int64)


def warm_up() -> None:
    """Compile (or load from the cache) the horizon kernel on a tiny round: the first compile takes
    seconds, which must not be charged to a round's time budget."""
    odo = np.column_stack([np.arange(3) * 0.05, np.ones(3), np.zeros(3)])
    hc = HorizonContractor(
        odo,
        {"dv_rel": 0.01, "dv_abs": 0.03, "dw": 0.004},
        np.array([0.0, 0.1]),
        np.array([[[-1.0, 1.0], [-1.0, 1.0]], [[-1.0, 1.0], [-1.0, 1.0]]]),
        q=1,
    )
    hc(np.array([[[-2.0, 2.0], [-2.0, 2.0], [-3.2, 3.2]]]))
    from shared.estimators.heading_slices import warm_up as warm_up_slices

    warm_up_slices(hc)
    propagate(
        np.array([[-1.0, 1.0], [-1.0, 1.0], [-0.1, 0.1]]),
        odo,
        {"dv_rel": 0.01, "dv_abs": 0.03, "dw": 0.004},
        0.0,
    )


@numba.njit(cache=True)
def propagate_boxes(boxes: Array, gam: Array, disp: Array) -> Array:  # pragma: no cover (compiled)
    """Every box (k, 3, 2) forward through the rotated macro-steps ``gam``/``disp`` (Eq. 1)."""
    out = boxes.copy()
    for b in range(out.shape[0]):  # serial: a parallel launch costs more than a few boxes
        for i in range(gam.shape[0]):
            _segment(out[b], gam[i], disp[i], False)
    return out


def propagate(box: Array, odometry: Array, bounds: dict[str, float], t_from: float, macro: int = 10) -> Array:
    """Enclosure at the last odometry time of every pose reachable from ``box`` (3, 2) — or from each
    of boxes (k, 3, 2) — at ``t_from`` (Eq. 1 forward over rotated macro-steps); ``t_from`` must lie
    within the odometry span."""
    hc = HorizonContractor(odometry, bounds, np.array([t_from]), np.zeros((1, 2, 2)), q=0, macro=macro)
    j = int(hc.fix_node[0])
    boxes = kernel_array(np.asarray(box, dtype=float).reshape(-1, 3, 2))
    out = propagate_boxes(boxes, hc.gam[j:], hc.disp[j:])
    return out.reshape(np.shape(box))
