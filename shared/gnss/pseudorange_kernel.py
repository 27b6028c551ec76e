"""The compiled (numba) pseudorange contractor (Eq. 2, Fig. 5) with linear constraints (the map's
planes) in one pass; the numpy ``Pseudorange`` of :mod:`shared.intervals.contractors` is the reference
it is tested against. Call :func:`warm_up` before a service announces itself alive.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np

from shared.intervals.compiled import EPS, dn, kernel_array, up

Array = np.ndarray


@numba.njit(cache=True, inline="always")
def _sqr(lo: float, hi: float) -> tuple[float, float]:
    a = lo * lo
    b = hi * hi
    rlo = 0.0 if lo <= 0.0 <= hi else max(dn(min(a, b)), 0.0)
    return rlo, up(max(a, b))


@numba.njit(cache=True, inline="always")
def _bwd_sqr(xlo: float, xhi: float, ylo: float, yhi: float) -> tuple[float, float]:
    """``[x] ∩ (−√[y] ∪ √[y])`` as a hull; empty as (inf, -inf)."""
    if yhi < 0.0 or not (ylo <= yhi):
        return np.inf, -np.inf
    rlo = max(dn(np.sqrt(max(ylo, 0.0))), 0.0)
    rhi = up(np.sqrt(yhi))
    plo, phi = max(xlo, rlo), min(xhi, rhi)
    nlo, nhi = max(xlo, -rhi), min(xhi, -rlo)
    p_ok = plo <= phi
    n_ok = nlo <= nhi
    if p_ok and n_ok:
        return min(plo, nlo), max(phi, nhi)
    if p_ok:
        return plo, phi
    if n_ok:
        return nlo, nhi
    return np.inf, -np.inf


@numba.njit(cache=True, parallel=True)
def pseudorange_linear_kernel(
    boxes: Array,
    sats: Array,
    rho_lo: Array,
    rho_hi: Array,
    lin_a: Array,
    lin_lo: Array,
    lin_hi: Array,
    dims: Array,
) -> Array:  # pragma: no cover (compiled)
    """One forward-backward pass over every pseudorange (Eq. 2) then every linear constraint."""
    out = boxes.copy()
    k = boxes.shape[0]
    m = sats.shape[0]
    nl = lin_a.shape[0]
    d = boxes.shape[1]
    de, dn_, du, db = dims[0], dims[1], dims[2], dims[3]
    for j in numba.prange(k):
        x = out[j]
        ok = True
        for i in range(d):
            if not (x[i, 0] <= x[i, 1]):
                ok = False
        for i in range(m):
            if not ok:
                break
            se, sn, su = sats[i, 0], sats[i, 1], sats[i, 2]
            a1l, a1h = dn(x[de, 0] - se), up(x[de, 1] - se)
            a2l, a2h = dn(x[dn_, 0] - sn), up(x[dn_, 1] - sn)
            a3l, a3h = dn(x[du, 0] - su), up(x[du, 1] - su)
            s1l, s1h = _sqr(a1l, a1h)
            s2l, s2h = _sqr(a2l, a2h)
            s3l, s3h = _sqr(a3l, a3h)
            s12l, s12h = dn(s1l + s2l), up(s1h + s2h)
            sl, sh = dn(s12l + s3l), up(s12h + s3h)
            rl = max(dn(np.sqrt(max(sl, 0.0))), 0.0)
            rh = up(np.sqrt(sh))
            bl, bh = x[db, 0], x[db, 1]
            pl = max(dn(rl + bl), rho_lo[i])
            ph = min(up(rh + bh), rho_hi[i])
            if not (pl <= ph):
                ok = False
                break
            # backward
            rl, rh = max(rl, dn(pl - bh)), min(rh, up(ph - bl))
            bl, bh = max(bl, dn(pl - rh)), min(bh, up(ph - rl))
            rl = max(rl, 0.0)
            if not (rl <= rh and bl <= bh):
                ok = False
                break
            ql, qh = _sqr(rl, rh)
            sl, sh = max(sl, ql), min(sh, qh)
            s12l, s12h = max(s12l, dn(sl - s3h)), min(s12h, up(sh - s3l))
            s3l, s3h = max(s3l, dn(sl - s12h)), min(s3h, up(sh - s12l))
            s1l, s1h = max(s1l, dn(s12l - s2h)), min(s1h, up(s12h - s2l))
            s2l, s2h = max(s2l, dn(s12l - s1h)), min(s2h, up(s12h - s1l))
            if not (sl <= sh and s12l <= s12h and s1l <= s1h and s2l <= s2h and s3l <= s3h):
                ok = False
                break
            a1l, a1h = _bwd_sqr(a1l, a1h, s1l, s1h)
            a2l, a2h = _bwd_sqr(a2l, a2h, s2l, s2h)
            a3l, a3h = _bwd_sqr(a3l, a3h, s3l, s3h)
            x[de, 0], x[de, 1] = max(x[de, 0], dn(a1l + se)), min(x[de, 1], up(a1h + se))
            x[dn_, 0], x[dn_, 1] = max(x[dn_, 0], dn(a2l + sn)), min(x[dn_, 1], up(a2h + sn))
            x[du, 0], x[du, 1] = max(x[du, 0], dn(a3l + su)), min(x[du, 1], up(a3h + su))
            x[db, 0], x[db, 1] = bl, bh
            for c in (de, dn_, du):
                if not (x[c, 0] <= x[c, 1]):
                    ok = False
        for c in range(nl):
            if not ok:
                break
            # forward: t_i = a_i·x_i, total = Σ t_i
            tl = np.empty(d)
            th = np.empty(d)
            totl, toth = 0.0, 0.0
            for i in range(d):
                ai = lin_a[c, i]
                if ai == 0.0:
                    tl[i], th[i] = 0.0, 0.0
                    continue
                p, q = ai * x[i, 0], ai * x[i, 1]
                tl[i], th[i] = dn(min(p, q)), up(max(p, q))
                totl, toth = dn(totl + tl[i]), up(toth + th[i])
            totl, toth = max(totl, lin_lo[c]), min(toth, lin_hi[c])
            if not (totl <= toth):
                ok = False
                break
            for i in range(d):
                ai = lin_a[c, i]
                if ai == 0.0:
                    continue
                ol, oh = 0.0, 0.0
                for r in range(d):
                    if r != i and lin_a[c, r] != 0.0:
                        ol, oh = dn(ol + tl[r]), up(oh + th[r])
                tl[i], th[i] = max(tl[i], dn(totl - oh)), min(th[i], up(toth - ol))
                if not (tl[i] <= th[i]):
                    ok = False
                    break
                inv = 1.0 / ai
                p, q = tl[i] * inv, th[i] * inv
                xl, xh = min(p, q), max(p, q)
                xl, xh = dn(xl - abs(xl) * EPS), up(xh + abs(xh) * EPS)
                x[i, 0], x[i, 1] = max(x[i, 0], xl), min(x[i, 1], xh)
                if not (x[i, 0] <= x[i, 1]):
                    ok = False
                    break
        if not ok:
            for i in range(d):
                x[i, 0], x[i, 1] = np.inf, -np.inf
    return out


class PseudorangeKernel:
    """Compiled contractor: pseudoranges (Eq. 2) then linear constraints (e.g. map planes), one pass.

    Same constraints as ``Chain([Pseudorange(...), Linear(...), ...])`` of
    :mod:`shared.intervals.contractors`.
    """

    def __init__(
        self,
        sats: Array,
        rho_lo: Array,
        rho_hi: Array,
        linear: Sequence[tuple[Array, float, float]] = (),
        dims: tuple[int, int, int, int] = (0, 1, 2, 3),
        d: int = 4,
    ) -> None:
        self.sats = kernel_array(np.asarray(sats, dtype=float).reshape(-1, 3))
        self.rho_lo = kernel_array(np.asarray(rho_lo, dtype=float).reshape(-1))
        self.rho_hi = kernel_array(np.asarray(rho_hi, dtype=float).reshape(-1))
        if not (self.sats.shape[0] == self.rho_lo.size == self.rho_hi.size):
            raise ValueError("one satellite position and one pseudorange interval per satellite")
        self.lin_a = np.zeros((len(linear), d))
        self.lin_lo = np.zeros(len(linear))
        self.lin_hi = np.zeros(len(linear))
        for c, (a, lo, hi) in enumerate(linear):
            self.lin_a[c, : len(a)] = a
            self.lin_lo[c], self.lin_hi[c] = lo, hi
        self.dims = np.asarray(dims, dtype=np.int64)

    def __call__(self, boxes: Array) -> Array:
        return pseudorange_linear_kernel(
            kernel_array(boxes),
            self.sats,
            self.rho_lo,
            self.rho_hi,
            self.lin_a,
            self.lin_lo,
            self.lin_hi,
            self.dims,
        )


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of this module on a tiny problem."""
    box = np.array([[[-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]])
    QRelaxedClockTest(np.array([[0.0, 0.0, 2.0e7]]), [2.0e7 - 5.0], [2.0e7 + 5.0], [0], 0)(box)
    PseudorangeKernel(np.array([[0.0, 0.0, 2.0e7]]), [2.0e7 - 5.0], [2.0e7 + 5.0], [([0, 0, 1.0], -1, 1)])(
        box
    )


@numba.njit(cache=True, parallel=True)
def qrelaxed_clock_kernel(
    boxes: Array, sats: Array, rho_lo: Array, rho_hi: Array, clock_of: Array, n_clocks: int, q: int
) -> Array:  # pragma: no cover (compiled)
    """The q-relaxed pseudorange test with the clocks eliminated. Over a box [x], satellite i allows
    its clock ``b ∈ [ρᵢ] − |[x] − sᵢ|`` (Eq. 2, outward rounded), within the box's clock interval;
    for each clock, the fewest of its satellites one b must leave out is m_c minus the deepest
    overlap of those intervals (reached at one of their lower ends). A box whose total over the
    clocks exceeds q holds no solution and comes back empty; any other comes back unchanged."""
    out = boxes.copy()
    k = boxes.shape[0]
    m = sats.shape[0]
    for j in numba.prange(k):
        x = out[j]
        lo_b = np.empty(m)
        hi_b = np.empty(m)
        for i in range(m):
            dmin2, dmax2 = 0.0, 0.0
            for c in range(3):
                sl, sh = _sqr(dn(x[c, 0] - sats[i, c]), up(x[c, 1] - sats[i, c]))
                dmin2, dmax2 = dn(dmin2 + sl), up(dmax2 + sh)
            dmin, dmax = max(dn(np.sqrt(max(dmin2, 0.0))), 0.0), up(np.sqrt(dmax2))
            c = clock_of[i]
            lo_b[i] = max(dn(rho_lo[i] - dmax), x[3 + c, 0])
            hi_b[i] = min(up(rho_hi[i] - dmin), x[3 + c, 1])
        left_out = 0
        for c in range(n_clocks):
            mc, best = 0, 0
            for a in range(m):
                if clock_of[a] != c:
                    continue
                mc += 1
                if not lo_b[a] <= hi_b[a]:
                    continue
                depth = 0
                for b in range(m):
                    if clock_of[b] == c and lo_b[b] <= hi_b[b] and lo_b[b] <= lo_b[a] <= hi_b[b]:
                        depth += 1
                best = max(best, depth)
            left_out += mc - best
        if left_out > q:
            for i in range(x.shape[0]):
                x[i, 0], x[i, 1] = np.inf, -np.inf
    return out


class QRelaxedClockTest:
    """Contractor (a test) of the q-relaxed pseudorange constraints with a clock per system: a box
    none of whose points has a clock per system putting all but q pseudoranges in their intervals is
    emptied (exactly, up to the interval evaluation of the distances over the box); the others are
    kept whole. Bisection in (e, n, u) does the rest; the clocks need no bisection."""

    def __init__(self, sats: Array, rho_lo: Array, rho_hi: Array, clock_of: Array, q: int) -> None:
        self.sats = kernel_array(np.asarray(sats, dtype=float).reshape(-1, 3))
        self.rho_lo = kernel_array(np.asarray(rho_lo, dtype=float).reshape(-1))
        self.rho_hi = kernel_array(np.asarray(rho_hi, dtype=float).reshape(-1))
        self.clock_of = kernel_array(np.asarray(clock_of).reshape(-1), dtype=np.int64)
        if not (self.sats.shape[0] == self.rho_lo.size == self.rho_hi.size == self.clock_of.size):
            raise ValueError("one satellite position, pseudorange interval and clock per satellite")
        self.n_clocks = int(self.clock_of.max()) + 1 if self.clock_of.size else 1
        self.q = int(q)

    def __call__(self, boxes: Array) -> Array:
        return qrelaxed_clock_kernel(
            kernel_array(boxes), self.sats, self.rho_lo, self.rho_hi, self.clock_of, self.n_clocks, self.q
        )
