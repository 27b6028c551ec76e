"""The horizon contractor C_pk (PAPER Alg. 6) and the q-relaxed C_relax over the buffered positions
(Alg. 5, Eq. 4), compiled with numba, batched over the boxes of a SIVIA frontier.

For a pose box [x](tₙ) in (e, n, ψ) and odometry samples uᵢ = (tᵢ, [vᵢ], [ωᵢ]) up to tₙ:

- one backward pass with the inverse model f_inv (§V-C) from tₙ down to the oldest buffered fix,
  shared by every fix (the chain [x](tᵢ) is the same for all of them);
- for each fix k at t_k (t_{j−1} < t_k ≤ t_j): a partial backward step to t_k, intersection of
  (e, n) with the fix box, then the forward pass with f (Eq. 1) back to tₙ, intersected at every
  step with the backward chain (Alg. 6, line 10);
- the o results are combined by the axis-projection q-relaxed intersection (Appendix A), and
  intersected with the input box.

Every bound is rounded outward (as in :mod:`shared.interval`); sin and cos are enclosed with the
same extremum test and 16-ulp widening. The heading is intersected directly: every result derives
from the one input heading interval through additive steps, so all of them lie in the same
(unwrapped) branch and no (cos ψ, sin ψ) round trip is needed inside a box. The road contraction
inside the passes (Alg. 6, lines 4 and 11) is left to a separate road contractor applied to the
result (a tightening, not needed for the guarantee).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.kernels import dn, up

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
    """Enclosure of cos or sin over [lo, hi], as ``shared.interval.cos`` / ``sin`` compute it."""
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
def _step(x: Array, dt: float, vlo: float, vhi: float, wlo: float, whi: float, inverse: bool) -> None:
    """One step of f (Eq. 1) or of f_inv (§V-C), in place on x (3, 2); dt ≥ 0."""
    dlo, dhi = dn(dt * vlo), up(dt * vhi)
    glo, ghi = dn(dt * wlo), up(dt * whi)
    if inverse:
        x[2, 0], x[2, 1] = dn(x[2, 0] - ghi), up(x[2, 1] - glo)
        clo, chi = _trig(x[2, 0], x[2, 1], False)
        slo, shi = _trig(x[2, 0], x[2, 1], True)
        elo, ehi = _mul(dlo, dhi, clo, chi)
        nlo, nhi = _mul(dlo, dhi, slo, shi)
        x[0, 0], x[0, 1] = dn(x[0, 0] - ehi), up(x[0, 1] - elo)
        x[1, 0], x[1, 1] = dn(x[1, 0] - nhi), up(x[1, 1] - nlo)
    else:
        clo, chi = _trig(x[2, 0], x[2, 1], False)
        slo, shi = _trig(x[2, 0], x[2, 1], True)
        elo, ehi = _mul(dlo, dhi, clo, chi)
        nlo, nhi = _mul(dlo, dhi, slo, shi)
        x[0, 0], x[0, 1] = dn(x[0, 0] + elo), up(x[0, 1] + ehi)
        x[1, 0], x[1, 1] = dn(x[1, 0] + nlo), up(x[1, 1] + nhi)
        x[2, 0], x[2, 1] = dn(x[2, 0] + glo), up(x[2, 1] + ghi)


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


@numba.njit(cache=True, parallel=True)
def horizon_kernel(
    boxes: Array,
    t: Array,
    vlo: Array,
    vhi: Array,
    wlo: Array,
    whi: Array,
    fix_t: Array,
    fix_box: Array,
    q: int,
) -> tuple[Array, Array]:  # pragma: no cover (compiled)
    """C_relax over the o fixes for each box (k, 3, 2); returns (contracted boxes, per-fix emptiness (k, o)).

    ``t`` (N+1,) are the odometry sample times, the last one being the time of the boxes; sample i
    (vlo..whi[i]) drives tᵢ → tᵢ₊₁. Fix times must lie in [t[0], t[N]].
    """
    k = boxes.shape[0]
    n_steps = t.shape[0] - 1
    o = fix_t.shape[0]
    out = boxes.copy()
    failed = np.zeros((k, o), dtype=np.bool_)
    # the first sample index j with t[j] >= fix_t (t_{j-1} < t_k <= t_j)
    jfix = np.searchsorted(t, fix_t)
    j_min = n_steps
    for f in range(o):
        j_min = min(j_min, max(jfix[f], 1))
    need = o - q
    for b in numba.prange(k):
        if not (
            boxes[b, 0, 0] <= boxes[b, 0, 1]
            and boxes[b, 1, 0] <= boxes[b, 1, 1]
            and boxes[b, 2, 0] <= boxes[b, 2, 1]
        ):
            continue
        chain = np.empty((n_steps + 1, 3, 2))
        chain[n_steps] = boxes[b]
        for i in range(n_steps - 1, j_min - 1, -1):
            chain[i] = chain[i + 1]
            _step(chain[i], t[i + 1] - t[i], vlo[i], vhi[i], wlo[i], whi[i], True)
        res = np.empty((o, 3, 2))
        for f in range(o):
            j = max(jfix[f], 1)
            y = chain[j].copy()
            # partial step from t_j back to the fix time, with sample j-1
            _step(y, t[j] - fix_t[f], vlo[j - 1], vhi[j - 1], wlo[j - 1], whi[j - 1], True)
            ok = True
            for a in range(2):
                y[a, 0] = max(y[a, 0], fix_box[f, a, 0])
                y[a, 1] = min(y[a, 1], fix_box[f, a, 1])
                if not (y[a, 0] <= y[a, 1]):
                    ok = False
            if ok:
                _step(y, t[j] - fix_t[f], vlo[j - 1], vhi[j - 1], wlo[j - 1], whi[j - 1], False)
                ok = _inter(y, chain[j])
                i = j
                while ok and i < n_steps:
                    _step(y, t[i + 1] - t[i], vlo[i], vhi[i], wlo[i], whi[i], False)
                    ok = _inter(y, chain[i + 1])
                    i += 1
            if ok:
                res[f] = y
            else:
                failed[b, f] = True
                for a in range(3):
                    res[f, a, 0], res[f, a, 1] = np.inf, -np.inf
        # q-relaxed intersection, axis by axis (Appendix A)
        n_ok = 0
        for f in range(o):
            if not failed[b, f]:
                n_ok += 1
        if n_ok < need:
            for a in range(3):
                out[b, a, 0], out[b, a, 1] = np.inf, -np.inf
            continue
        empty = False
        for a in range(3):
            los = np.sort(np.array([res[f, a, 0] for f in range(o) if not failed[b, f]]))
            his = np.sort(np.array([res[f, a, 1] for f in range(o) if not failed[b, f]]))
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
            lo_v, hi_v = max(lo_v, boxes[b, a, 0]), min(hi_v, boxes[b, a, 1])
            if not (lo_v <= hi_v):
                empty = True
            out[b, a, 0], out[b, a, 1] = lo_v, hi_v
        if empty:
            for a in range(3):
                out[b, a, 0], out[b, a, 1] = np.inf, -np.inf
    return out, failed


class HorizonContractor:
    """C_relax (Alg. 5) of the C_pk (Alg. 6) of the buffered fixes, as a contractor on (e, n, ψ) boxes.

    ``odometry`` is (N + 1, 3): t, speed, yaw rate, the last sample at the time of the boxes;
    ``bounds``: ``dv_rel``, ``dv_abs`` (|v − v_meas| ≤ dv_rel·|v_meas| + dv_abs) and ``dw``.
    """

    def __init__(
        self, odometry: Array, bounds: dict[str, float], fix_t: Array, fix_boxes: Array, q: int
    ) -> None:
        odo = np.asarray(odometry, dtype=float)
        self.t = np.ascontiguousarray(odo[:, 0])
        v, w = odo[:-1, 1], odo[:-1, 2]
        dv = bounds["dv_rel"] * np.abs(v) + bounds["dv_abs"]
        self.vlo, self.vhi = np.ascontiguousarray(v - dv), np.ascontiguousarray(v + dv)
        self.wlo, self.whi = np.ascontiguousarray(w - bounds["dw"]), np.ascontiguousarray(w + bounds["dw"])
        # v ± dv is itself rounded: widen by one ulp
        self.vlo, self.vhi = (
            self.vlo - np.abs(self.vlo) * 2**-52 - 2**-1074,
            self.vhi + np.abs(self.vhi) * 2**-52 + 2**-1074,
        )
        self.wlo, self.whi = (
            self.wlo - np.abs(self.wlo) * 2**-52 - 2**-1074,
            self.whi + np.abs(self.whi) * 2**-52 + 2**-1074,
        )
        self.fix_t = np.ascontiguousarray(fix_t, dtype=float)
        self.fix_boxes = np.ascontiguousarray(fix_boxes, dtype=float).reshape(-1, 2, 2)
        if not (self.t[0] <= self.fix_t.min() and self.fix_t.max() <= self.t[-1]):
            raise ValueError("every fix time must lie within the odometry span")
        if not 0 <= q < self.fix_t.size:
            raise ValueError("need 0 <= q < o")
        self.q = q
        self.last_failed: Array | None = None

    def __call__(self, boxes: Array) -> Array:
        out, failed = horizon_kernel(
            np.ascontiguousarray(boxes, dtype=float),
            self.t,
            self.vlo,
            self.vhi,
            self.wlo,
            self.whi,
            self.fix_t,
            self.fix_boxes,
            self.q,
        )
        self.last_failed = failed
        return out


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
