"""A horizon round by heading slices: the q-relaxed set of Alg. 5–6 computed in 2D per heading.

The structure the 3D SIVIA of Alg. 2 does not use: for a heading interval [ψ] at tₙ, the backward
pass of Alg. 6 moves the position by an *offset* that does not depend on the position. Going back
one rotated macro-step, ψ ← ψ − Γ and (e, n) ← (e, n) − R(ψ)·D, so the position at node j is
p(tⱼ) ∈ p(tₙ) + [aⱼ], with [aⱼ] = −Σ R([ψᵢ])·[Dᵢ] computed once per slice from odometry alone. Hence,
for every pose with ψ ∈ [ψ]:

- fix k (at node jₖ, box [fₖ]) is consistent only if p(tₙ) ∈ [fₖ] − [a_jₖ] — its *region*, a box;
- the road holds at node j only if the box p(tₙ) + [aⱼ] meets the drivable footprint (the road
  raster's occupied cells, Alg. 6 lines 4 and 11); a node where it fails rejects every fix older
  than it, as the shared backward chain of Alg. 6 does;
- at least o − q fixes must be consistent (Eq. 4).

Per slice, the root's backward chain is contracted by the road at every node (Alg. 6, lines 2–5:
a narrow street at one node narrows every older one) and cuts the regions; a quadtree over the
(e, n) of the root keeps the cells that pass the tests (outer tests: a cell is dropped only when no
pose in it can pass), stops refining a cell that is *settled* (≥ o − q regions contain it and the
road test holds for every sub-cell — bisecting would remove nothing) and bisects the others down to
ε; each kept cell then runs its own chain, contracted by the road at every node where its box is
narrower than ``WIDE_CHAIN_M`` (tested against it elsewhere), and must meet o − q fixes on the way.
The slices are ε_ψ wide. The union of the
cells × slices is an outer approximation of the same q-relaxed set as the 3D SIVIA's, reached
without bisecting the heading below ε_ψ nor the position where nothing changes — a *converged*
round: every box either narrower than ε or settled.

Every bound is rounded outward as in the horizon kernel (its `_segment` is the step used here);
cells and slices share their computed boundaries, so their union covers the initial domain.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numba
import numpy as np

from shared.estimators.horizon_contractor import _NO_RASTER, HorizonContractor, _segment, relaxed_bounds
from shared.intervals import interval as iv
from shared.intervals.compiled import dn, kernel_array, up
from shared.intervals.sivia import Subpaving
from shared.map.raster import RoadRaster, raster_contract
from shared.map.road import RoadContractor

if TYPE_CHECKING:  # the problem imports this module
    from shared.estimators.horizon import HorizonProblem

Array = np.ndarray

#: a chain box wider than this (m) is only tested against the road, not contracted: the streets
#: fill such a box, and contracting it costs most of a round
WIDE_CHAIN_M = 15.0

#: cells a slice's quadtree may hold (kept and pending); beyond it, the rest of its stack is kept
#: whole (a coarser domain, never a wrong one)
SLICE_CAP = 4096


@numba.njit(cache=True, inline="always")
def _meets(a: Array, b: Array) -> bool:
    """Whether the (e, n) boxes ``a`` and ``b`` (2, 2) meet."""
    return a[0, 0] <= b[0, 1] and b[0, 0] <= a[0, 1] and a[1, 0] <= b[1, 1] and b[1, 0] <= a[1, 1]


@numba.njit(cache=True, inline="always")
def _inside(a: Array, b: Array) -> bool:
    """Whether the (e, n) box ``a`` lies in ``b``."""
    return b[0, 0] <= a[0, 0] and a[0, 1] <= b[0, 1] and b[1, 0] <= a[1, 0] and a[1, 1] <= b[1, 1]


@numba.njit(cache=True, inline="always")
def _road_any(
    s: Array, x0: float, y0: float, cell: float, lo0: float, hi0: float, lo1: float, hi1: float
) -> bool:
    """Whether the box meets an occupied raster cell (searched one cell wider, as ``raster_contract``)."""
    nx, ny = s.shape[0] - 1, s.shape[1] - 1
    fi0 = math.floor((lo0 - x0) / cell) - 1.0
    fi1 = math.floor((hi0 - x0) / cell) + 1.0
    fj0 = math.floor((lo1 - y0) / cell) - 1.0
    fj1 = math.floor((hi1 - y0) / cell) + 1.0
    if fi1 < 0.0 or fj1 < 0.0 or fi0 > nx - 1.0 or fj0 > ny - 1.0:
        return False
    i0, i1 = int(max(fi0, 0.0)), int(min(fi1, nx - 1.0))
    j0, j1 = int(max(fj0, 0.0)), int(min(fj1, ny - 1.0))
    return s[i1 + 1, j1 + 1] - s[i0, j1 + 1] - s[i1 + 1, j0] + s[i0, j0] > 0


@numba.njit(cache=True, inline="always")
def _road_settled(s: Array, x0: float, y0: float, cell: float, c: Array, a: Array, ch: Array) -> bool:
    """Whether every sub-cell of ``c`` passes the road test at the node of offset [a] and root
    chain box ``ch``: the translated cell lies in ``ch`` and every raster cell it meets is occupied,
    or an occupied cell lies in ch ∩ (∩_{p ∈ c} (p + [a])). Only a refinement stopper: soundness
    never depends on it."""
    nx, ny = s.shape[0] - 1, s.shape[1] - 1
    lo0, hi0 = c[0, 0] + a[0, 0], c[0, 1] + a[0, 1]
    lo1, hi1 = c[1, 0] + a[1, 0], c[1, 1] + a[1, 1]
    if ch[0, 0] <= lo0 and hi0 <= ch[0, 1] and ch[1, 0] <= lo1 and hi1 <= ch[1, 1]:
        i0, i1 = math.floor((lo0 - x0) / cell), math.floor((hi0 - x0) / cell)
        j0, j1 = math.floor((lo1 - y0) / cell), math.floor((hi1 - y0) / cell)
        if i0 >= 0 and i1 <= nx - 1 and j0 >= 0 and j1 <= ny - 1:
            n = (i1 - i0 + 1) * (j1 - j0 + 1)
            if s[i1 + 1, j1 + 1] - s[i0, j1 + 1] - s[i1 + 1, j0] + s[i0, j0] == n:
                return True
    # the box every sub-cell's translate contains: [c.hi + a.lo, c.lo + a.hi], within the chain
    k_lo0, k_hi0 = max(c[0, 1] + a[0, 0], ch[0, 0]), min(c[0, 0] + a[0, 1], ch[0, 1])
    k_lo1, k_hi1 = max(c[1, 1] + a[1, 0], ch[1, 0]), min(c[1, 0] + a[1, 1], ch[1, 1])
    i0, i1 = math.ceil((k_lo0 - x0) / cell) + 1, math.floor((k_hi0 - x0) / cell) - 2
    j0, j1 = math.ceil((k_lo1 - y0) / cell) + 1, math.floor((k_hi1 - y0) / cell) - 2
    i0, j0 = max(i0, 0), max(j0, 0)
    i1, j1 = min(i1, nx - 1), min(j1, ny - 1)
    if i0 > i1 or j0 > j1:
        return False
    return s[i1 + 1, j1 + 1] - s[i0, j1 + 1] - s[i1 + 1, j0] + s[i0, j0] > 0


@numba.njit(cache=True)
def slice_offsets(
    lo: float, hi: float, gam: Array, disp: Array, j_min: int
) -> tuple[Array, Array]:  # pragma: no cover
    """The backward pass of Alg. 6 for ψ(tₙ) ∈ [lo, hi], from the position alone: per macro-step j
    (rows ``j_min`` … S − 1) the offset [δⱼ] (S, 2, 2) of the position at node j from the one at
    node j + 1, and their outward sums [aⱼ] (S + 1, 2, 2), the offset from the position now."""
    n_seg = gam.shape[0]
    inc = np.zeros((n_seg, 2, 2))
    acc = np.zeros((n_seg + 1, 2, 2))
    y = np.zeros((3, 2))
    y[2, 0], y[2, 1] = lo, hi
    for i in range(n_seg - 1, j_min - 1, -1):
        y[:2] = 0.0
        _segment(y, gam[i], disp[i], True)  # the heading steps back; the position moves from {0}
        inc[i] = y[:2]
        for d in range(2):
            acc[i, d, 0] = dn(acc[i + 1, d, 0] + inc[i, d, 0])
            acc[i, d, 1] = up(acc[i + 1, d, 1] + inc[i, d, 1])
    return inc, acc


@numba.njit(cache=True)
def _chain_holds(
    c: Array,
    inc: Array,
    fix_node: Array,
    fix_box: Array,
    q: int,
    s: Array,
    x0: float,
    y0: float,
    cell: float,
    j_min: int,
) -> bool:  # pragma: no cover
    """The backward chain of Alg. 6 from cell ``c``, contracted by the road raster at every node (so
    that a narrow street at node j narrows every older node), met by at least o − q fixes: the
    coupling that the per-node tests of :func:`_judge` leave out. False: no pose of the cell can hold."""
    n_seg = inc.shape[0]
    o = fix_node.shape[0]
    ch = c.copy()
    if not raster_contract(s, x0, y0, cell, ch):
        return False
    fails = 0
    k = o - 1  # fixes in time order: the newest sits on the highest node
    j = n_seg
    while True:
        while k >= 0 and fix_node[k] == j:
            fails += 0 if _meets(fix_box[k], ch) else 1
            k -= 1
        if fails > q:
            return False
        if (o - 1 - k) - fails >= o - q or j <= j_min or k < 0:
            return True  # o − q fixes met: the older ones cannot undo it
        j -= 1
        for d in range(2):
            ch[d, 0] = dn(ch[d, 0] + inc[j, d, 0])
            ch[d, 1] = up(ch[d, 1] + inc[j, d, 1])
        if max(ch[0, 1] - ch[0, 0], ch[1, 1] - ch[1, 0]) > WIDE_CHAIN_M:
            ok = _road_any(s, x0, y0, cell, ch[0, 0], ch[0, 1], ch[1, 0], ch[1, 1])
        else:
            ok = raster_contract(s, x0, y0, cell, ch)
        if not ok:
            return fails + k + 1 <= q  # every fix at or before this node fails


@numba.njit(cache=True)
def _judge(
    c: Array,
    reg: Array,
    fix_node: Array,
    acc: Array,
    ch: Array,
    j_dead: int,
    need: int,
    use_road: bool,
    s: Array,
    x0: float,
    y0: float,
    cell: float,
    j_min: int,
) -> int:  # pragma: no cover
    """-1: no pose of cell ``c`` (with the slice's heading) can be consistent; 1: settled; 0: undecided.

    ``ch`` is the root's backward chain contracted by the road (every cell's chain lies in it) and
    ``j_dead`` the newest node where it left the road (−1: never); ``reg`` the fixes' regions,
    already cut to it."""
    n_seg = acc.shape[0] - 1
    o = fix_node.shape[0]
    j_out, j_in = j_dead, j_dead  # the newest node where the road test fails (outer, settled)
    if use_road:
        for j in range(n_seg, max(j_min, j_dead + 1) - 1, -1):
            a = acc[j]
            lo0, hi0 = max(dn(c[0, 0] + a[0, 0]), ch[j, 0, 0]), min(up(c[0, 1] + a[0, 1]), ch[j, 0, 1])
            lo1, hi1 = max(dn(c[1, 0] + a[1, 0]), ch[j, 1, 0]), min(up(c[1, 1] + a[1, 1]), ch[j, 1, 1])
            if not (lo0 <= hi0 and lo1 <= hi1 and _road_any(s, x0, y0, cell, lo0, hi0, lo1, hi1)):
                j_out = j
                break
        if j_out == n_seg:
            return -1
        for j in range(n_seg, j_min - 1, -1):
            if j <= j_out:
                j_in = j
                break
            if not _road_settled(s, x0, y0, cell, c, acc[j], ch[j]):
                j_in = j
                break
    n_out, n_in = 0, 0
    for k in range(o):
        if fix_node[k] <= j_out:
            continue
        if _meets(reg[k], c):
            n_out += 1
            if fix_node[k] > j_in and _inside(c, reg[k]):
                n_in += 1
    if n_out < need:
        return -1
    return 1 if n_in >= need else 0


@numba.njit(cache=True)
def _one_slice(
    root: Array,
    lo: float,
    hi: float,
    gam: Array,
    disp: Array,
    fix_node: Array,
    fix_box: Array,
    q: int,
    eps0: float,
    eps1: float,
    use_road: bool,
    s: Array,
    x0: float,
    y0: float,
    cell: float,
    out: Array,
    root_only: bool,
    max_judged: int,
) -> tuple[int, int, int]:  # pragma: no cover
    """The quadtree of one slice into ``out`` (cap, 2, 2): returns (cells kept, of which pending,
    cells judged). ``root_only``: only the root, cut to the regions' q-relaxed intersection and the
    road along its chain, and judged once: kept whole (pending) or dropped. ``max_judged`` > 0 stops
    the quadtree after that many cells judged (a budget in work: the cells not judged yet stay
    pending, whole), as a full ``out`` does."""
    o = fix_node.shape[0]
    need = o - q
    j_min = fix_node.min()
    inc, acc = slice_offsets(lo, hi, gam, disp, j_min)
    reg = np.empty((o, 2, 2))
    for k in range(o):
        a = acc[fix_node[k]]
        for d in range(2):
            reg[k, d, 0] = dn(fix_box[k, d, 0] - a[d, 1])
            reg[k, d, 1] = up(fix_box[k, d, 1] - a[d, 0])
    # the root cut to the axis-projection q-relaxed intersection of the regions (Appendix A)
    r = root.copy()
    for d in range(2):
        rlo, rhi = relaxed_bounds(reg[:, d, 0], reg[:, d, 1], need)
        r[d, 0], r[d, 1] = max(r[d, 0], rlo), min(r[d, 1], rhi)
        if not (r[d, 0] <= r[d, 1]):
            return 0, 0, 0
    # the root's backward chain, contracted by the road at every node (Alg. 6, lines 2-5): every
    # cell's chain lies in it, so a narrow street at one node narrows every older node for all
    n_seg = gam.shape[0]
    ch = np.zeros((n_seg + 1, 2, 2))
    ch[n_seg] = r
    j_dead = -1
    if use_road:
        if not raster_contract(s, x0, y0, cell, ch[n_seg]):
            return 0, 0, 0
        for j in range(n_seg - 1, j_min - 1, -1):
            for d in range(2):
                ch[j, d, 0] = dn(ch[j + 1, d, 0] + inc[j, d, 0])
                ch[j, d, 1] = up(ch[j + 1, d, 1] + inc[j, d, 1])
            if not raster_contract(s, x0, y0, cell, ch[j]):
                j_dead = j
                break
        r[0], r[1] = ch[n_seg, 0], ch[n_seg, 1]
        # each fix's region cut to the chain at its node: (fix ∩ chain) − offset
        for k in range(o):
            j = fix_node[k]
            if j <= j_dead:
                continue
            a = acc[j]
            for d in range(2):
                flo, fhi = max(fix_box[k, d, 0], ch[j, d, 0]), min(fix_box[k, d, 1], ch[j, d, 1])
                reg[k, d, 0] = dn(flo - a[d, 1])
                reg[k, d, 1] = up(fhi - a[d, 0])
    if root_only:
        if _judge(r, reg, fix_node, acc, ch, j_dead, need, use_road, s, x0, y0, cell, j_min) < 0:
            return 0, 0, 1
        out[0] = r
        return 1, 1, 1
    cap = out.shape[0]
    stack = np.empty((cap, 2, 2))
    stack[0] = r
    n_stack, n_out, judged = 1, 0, 0
    while n_stack:
        if n_out + n_stack + 2 > cap or 0 < max_judged <= judged:  # full, or out of work: keep
            # every pending cell whole
            for i in range(n_stack):
                out[n_out] = stack[i]
                n_out += 1
            return n_out, n_stack, judged
        n_stack -= 1
        c = stack[n_stack]  # a view: the children are written below, the second first
        judged += 1
        v = _judge(c, reg, fix_node, acc, ch, j_dead, need, use_road, s, x0, y0, cell, j_min)
        if v < 0:
            continue
        w0, w1 = c[0, 1] - c[0, 0], c[1, 1] - c[1, 0]
        if v > 0 or (w0 < eps0 and w1 < eps1):
            out[n_out] = c
            n_out += 1
            continue
        d = 0 if w0 / eps0 >= w1 / eps1 else 1
        mid = c[d, 0] + 0.5 * (c[d, 1] - c[d, 0])
        stack[n_stack + 1] = c
        stack[n_stack + 1, d, 0] = mid
        stack[n_stack, d, 1] = mid  # c itself becomes the first child
        n_stack += 2
    if use_road:  # each kept cell's own chain
        m = 0
        for i in range(n_out):
            if _chain_holds(out[i], inc, fix_node, fix_box, q, s, x0, y0, cell, j_min):
                out[m] = out[i]
                m += 1
        n_out = m
    return n_out, 0, judged


@numba.njit(cache=True, parallel=True)
def slices_kernel(
    roots: Array,
    psi: Array,
    gam: Array,
    disp: Array,
    fix_node: Array,
    fix_box: Array,
    q: int,
    eps0: float,
    eps1: float,
    use_road: bool,
    s: Array,
    x0: float,
    y0: float,
    cell: float,
    cap: int,
    root_only: bool = False,
    max_judged: int = 0,
) -> tuple[Array, Array, Array, Array]:  # pragma: no cover
    """Every slice ``psi`` (m, 2) of its root (m, 2, 2) in parallel: cells (m, cap, 2, 2), their
    counts, the pending among them and the cells judged, per slice (``root_only``: each root cut and
    judged once; ``max_judged``: at most that many cells judged a slice; see :func:`_one_slice`)."""
    m = psi.shape[0]
    out = np.empty((m, cap, 2, 2))
    count = np.zeros(m, dtype=np.int64)
    pending = np.zeros(m, dtype=np.int64)
    judged = np.zeros(m, dtype=np.int64)
    for i in numba.prange(m):
        n, p, j = _one_slice(
            roots[i],
            psi[i, 0],
            psi[i, 1],
            gam,
            disp,
            fix_node,
            fix_box,
            q,
            eps0,
            eps1,
            use_road,
            s,
            x0,
            y0,
            cell,
            out[i],
            root_only,
            max_judged,
        )
        count[i], pending[i], judged[i] = n, p, j
    return out, count, pending, judged


def warm_up(hc: HorizonContractor) -> None:
    """Compile (or load) the slices kernel on the tiny round of a :class:`HorizonContractor` ``hc``."""
    slices_kernel(
        np.array([[[-2.0, 2.0], [-2.0, 2.0]]]),
        np.array([[-0.1, 0.1]]),
        hc.gam,
        hc.disp,
        hc.fix_node,
        hc.fix_boxes,
        hc.q,
        0.5,
        0.5,
        False,
        _NO_RASTER,
        0.0,
        0.0,
        1.0,
        16,
        False,
        0,  # every argument given, as solve_slices gives them: numba compiles per signature
    )


def heading_slices(lo: float, hi: float, width: float) -> Array:
    """[lo, hi] cut into slices (m, 2) at most ``width`` wide; neighbours share their computed bound."""
    m = max(1, math.ceil((hi - lo) / width * (1.0 - 1e-12)))
    edges = lo + (hi - lo) * (np.arange(m + 1) / m)
    edges[0], edges[-1] = lo, hi
    return np.column_stack([edges[:-1], edges[1:]])


def merge_slices(boxes: Array) -> Array:
    """Boxes (k, 3, 2) with the same (e, n) cell merged into one with the hull of their headings."""
    if boxes.shape[0] < 2:
        return boxes
    keys = boxes[:, :2, :].reshape(-1, 4)
    _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    out = boxes[first].copy()
    lo = np.full(first.size, np.inf)
    hi = np.full(first.size, -np.inf)
    np.minimum.at(lo, inv, boxes[:, 2, 0])
    np.maximum.at(hi, inv, boxes[:, 2, 1])
    out[:, 2, 0], out[:, 2, 1] = lo, hi
    return out


class WorkRate:
    """Work done per second in this process, as last measured (cells a kernel thread judges, boxes
    the road contractor takes): what may be given to do in the time left. It follows a slower host
    at once, a faster one slowly (a loaded host is what the deadline must survive)."""

    def __init__(self) -> None:
        self.per_s = 0.0  # 0: not measured yet

    def observe(self, judged: int, took_s: float) -> None:
        if judged < 256 or took_s <= 0.0:
            return  # too little work to time
        seen = judged / took_s
        self.per_s = seen if not self.per_s or seen < self.per_s else 0.8 * self.per_s + 0.2 * seen


_JUDGE_RATE = WorkRate()
#: boxes the exact road contractor takes a second, as last measured
_ROAD_RATE = WorkRate()
#: before the first measurement, the rate assumed for either (a third of the cells an unloaded core
#: of a 2-core VM judges a second on paris-short; the road contractor took 68,000 boxes a second on
#: the loaded fleet stack)
UNMEASURED_PER_S = 50_000.0
#: a quadtree call is sized to this share of the time left divided among the calls left (at most
#: ALLOT_SPREAD of them): the rest is margin for a host slower than last measured and for the
#: result's road contraction and merging
ALLOT_SHARE = 0.7
ALLOT_SPREAD = 4


def _allotment(budget_s: float | None, elapsed_s: float, calls_left: int) -> int:
    """The cells each slice of the next call may judge (0: no limit): a share of the time left, at
    the measured rate (Anytime soundness: a quadtree stopped by it keeps its unjudged cells whole, so
    the round's deadline holds on a slower host, at the cost of width; the calls after it get what
    it did not use)."""
    if budget_s is None:
        return 0
    share = ALLOT_SHARE * max(budget_s - elapsed_s, 0.0) / min(max(calls_left, 1), ALLOT_SPREAD)
    return max(64, int((_JUDGE_RATE.per_s or UNMEASURED_PER_S) * share))


def _road_fits(n_boxes: int, budget_s: float | None, elapsed_s: float) -> bool:
    """Whether the exact road contraction of ``n_boxes`` fits in the time left, at its measured rate."""
    if budget_s is None:
        return True
    return n_boxes / (_ROAD_RATE.per_s or UNMEASURED_PER_S) <= budget_s - elapsed_s


def solve_slices(
    problem: HorizonProblem,
    x0: Array,
    road: RoadContractor | None,
    raster: RoadRaster | None,
    budget_s: float | None = None,
    max_boxes: int | None = None,
    chunk: int | None = None,
    root_chunk: int = 8,
    max_calls: int | None = None,
) -> Subpaving:
    """The round of ``problem`` (a :class:`~shared.estimators.horizon.HorizonProblem`) on the initial
    domain ``x0`` (3, 2) or boxes (k, 3, 2), by heading slices of width ε_ψ, as a :class:`Subpaving`.

    First every slice's root is cut to the regions' q-relaxed intersection and the road along its
    chain, and judged once (``root_chunk`` slices at a time): the slices no pose can hold go, and a
    round cut short keeps these cut roots rather than the initial domain. Then the surviving slices'
    quadtrees, ``chunk`` at a time (in parallel; one per kernel thread by default, so that the budget
    is checked often), each call judging at most what the time left allows (:func:`_allotment`); a
    budget that runs out leaves the unsolved slices pending (their cut roots, or their roots when not
    even cut). The road raster serves the tests along the path; the exact road contractor then
    contracts the result (when it fits in the time left, at its measured rate; it only narrows).
    Cells of one (e, n) cell in several slices are merged (their headings hulled). With ``max_boxes``, a
    result holding more is merged further (coarser). ``max_calls`` stops it after that many kernel
    calls (a budget in work, not time: the same cut on every machine, for tests).
    """
    t0 = time.perf_counter()
    eps = np.asarray(problem.eps, dtype=float)
    hc = problem.horizon(None)
    use_road = raster is not None
    s, rx0, ry0, rcell = (
        (raster.s, raster.x0, raster.y0, raster.cell) if use_road else (_NO_RASTER, 0.0, 0.0, 1.0)
    )
    roots = iv.as_boxes(x0)
    roots = roots[~iv.box_empty(roots)]
    work = [(r[:2], sl) for r in roots for sl in heading_slices(r[2, 0], r[2, 1], eps[2])]
    kept: list[Array] = []
    pending: list[Array] = []
    judged = 0
    stopped = "done"

    def run(
        part: list[tuple[Array, Array]], cap: int, root_only: bool, max_judged: int = 0
    ) -> tuple[Array, ...]:
        out, count, pend, jd = slices_kernel(
            kernel_array(np.stack([r for r, _ in part])),
            kernel_array(np.array([sl for _, sl in part])),
            hc.gam,
            hc.disp,
            hc.fix_node,
            hc.fix_boxes,
            problem.q,
            float(eps[0]),
            float(eps[1]),
            use_road,
            s,
            rx0,
            ry0,
            rcell,
            cap,
            root_only,
            max_judged,
        )
        return out, count, pend, jd

    calls = 0

    def over(slowest: float) -> bool:
        nonlocal calls
        if max_calls is not None and calls >= max_calls:
            return True
        calls += 1
        return budget_s is not None and time.perf_counter() - t0 + slowest >= budget_s

    # a slice's quadtree per kernel thread a call (2 in a process on both cores, 1 on a pool worker):
    # the budget is checked between calls, and a call runs only if the slowest so far still fits
    chunk = chunk or max(1, numba.get_num_threads())
    cut: list[tuple[Array, Array]] = []  # the slices that survive their root test, cut
    i, slowest = 0, 0.0
    while i < len(work):
        if over(slowest):
            stopped = "time"
            break
        tc = time.perf_counter()
        part = work[i : i + root_chunk]
        i += len(part)
        out, count, _, jd = run(part, 1, True)
        judged += int(jd.sum())
        cut += [(out[k, 0].copy(), part[k][1]) for k in range(len(part)) if count[k]]
        slowest = max(slowest, time.perf_counter() - tc)
    unsolved = cut + work[i:]  # cut, or not even cut (their roots): whole
    if stopped == "done":
        i = 0
        while i < len(cut):
            if over(0.0):
                stopped = "time"
                break
            tc = time.perf_counter()
            part = cut[i : i + chunk]
            allot = _allotment(budget_s, tc - t0, math.ceil((len(cut) - i) / chunk))
            i += len(part)
            out, count, pend, jd = run(part, SLICE_CAP, False, allot)
            _JUDGE_RATE.observe(int(jd.max()), time.perf_counter() - tc)
            judged += int(jd.sum())
            for k in range(len(part)):
                n, p = int(count[k]), int(pend[k])
                if not n:
                    continue
                b = np.empty((n, 3, 2))
                b[:, :2] = out[k, :n]
                b[:, 2] = part[k][1]
                kept.append(b[: n - p])
                if p:
                    pending.append(b[n - p :])
            if allot and ((pend > 0) & (jd >= allot)).any() and stopped == "done":
                stopped = "time"  # a quadtree stopped by its share of the time
        unsolved = cut[i:]
    for r, sl in unsolved:
        b = np.empty((1, 3, 2))
        b[0, :2], b[0, 2] = r, sl
        pending.append(b)
    sol = np.concatenate(kept) if kept else np.empty((0, 3, 2))
    pen = np.concatenate(pending) if pending else np.empty((0, 3, 2))
    if stopped == "done" and pen.shape[0]:
        stopped = "boxes"
    if road is not None and sol.shape[0] and _road_fits(sol.shape[0], budget_s, time.perf_counter() - t0):
        tr, n = time.perf_counter(), sol.shape[0]
        sol = road(sol)
        _ROAD_RATE.observe(n, time.perf_counter() - tr)
        sol = sol[~iv.box_empty(sol)]
    # (else the time is out: the raster's tests along the paths stand; the exact contraction only
    # narrows, so the answer without it holds every pose the one with it holds)
    sol = merge_slices(sol)
    boxes = np.concatenate([sol, pen]) if pen.shape[0] else sol
    n_sol = sol.shape[0]
    if max_boxes is not None and boxes.shape[0] > max_boxes:
        boxes = iv.merge_boxes(boxes, max_boxes)
        n_sol = boxes.shape[0] if not pen.shape[0] else 0
        stopped = "boxes" if stopped == "done" else stopped
    return Subpaving(
        boxes=boxes,
        n_solution=n_sol,
        n_pending=boxes.shape[0] - n_sol,
        n_processed=judged,
        stopped_by=stopped,  # type: ignore[arg-type]
        elapsed_s=time.perf_counter() - t0,
        eps=eps,
    )
