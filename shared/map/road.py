"""Road contractors (PAPER §IV-A, Fig. 4, Alg. 3): contract boxes to the drivable space of the map.

``facet_contract``: clip the triangle against the box (Sutherland–Hodgman, one half-space per box
face) and keep the bounding box of the clipped polygon. ``road_contract``: the hull of that over the
candidate facets (Alg. 3). The same runs in 2D on (e, n) boxes with the facets' footprints, for the
pose estimators.

**Vertex uncertainty.** A point ``p`` of a true facet whose vertices are within ``±δ`` of the stored
ones is ``p = p₀ + Σλᵢdᵢ`` with ``p₀`` on the stored facet and ``|Σλᵢdᵢ| ≤ δ`` per coordinate. So
``p ∈ [x]`` implies ``p₀ ∈ [x] ⊕ δ``, and every such ``p`` lies in ``bbox(T ∩ ([x] ⊕ δ)) ⊕ δ``:
the contractor clips the stored facet against the box inflated by ``δ`` and inflates the result by
``δ`` again. A further ``margin`` (2⁻⁴⁰ of the coordinates' magnitude) on both sides absorbs the
rounding of the clipping arithmetic, so that no point of any facet the true map can have is lost.
"""

from __future__ import annotations

import numba
import numpy as np

from shared.intervals import interval as iv
from shared.intervals.compiled import dn, up
from shared.map.drivable import DrivableMap

Array = np.ndarray
MARGIN_REL = 2.0**-40


def _margin(scale: float) -> float:
    return MARGIN_REL * (abs(scale) + 1.0)


def _clip(poly: list[Array], axis: int, c: float, keep_above: bool) -> list[Array]:
    """Sutherland–Hodgman: the part of a convex polygon with ``x[axis] ≥ c`` (or ``≤ c``)."""
    out: list[Array] = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        p_in = p[axis] >= c if keep_above else p[axis] <= c
        q_in = q[axis] >= c if keep_above else q[axis] <= c
        if p_in:
            out.append(p)
        if p_in != q_in:
            t = min(1.0, max(0.0, (c - p[axis]) / (q[axis] - p[axis])))
            x = p + t * (q - p)
            x[axis] = c
            out.append(x)
    return out


def facet_contract(box: Array, tri: Array, delta: Array) -> Array:
    """Contract one box ``(d, 2)`` with one facet ``(3, d)`` (reference implementation, d = 2 or 3).

    Returns the contracted box, or the canonical empty box when the facet cannot meet it.
    """
    d = box.shape[0]
    scale = float(max(np.abs(box[np.isfinite(box)]).max(initial=0.0), np.abs(tri).max()))
    m = _margin(scale)
    grow = np.asarray(delta, dtype=float) + m
    lo, hi = iv.down(box[:, 0] - grow), iv.up(box[:, 1] + grow)
    poly = [np.array(v, dtype=float) for v in tri]
    for a in range(d):
        poly = _clip(poly, a, lo[a], True)
        if poly:
            poly = _clip(poly, a, hi[a], False)
        if not poly:
            return np.stack([np.full(d, np.inf), np.full(d, -np.inf)], axis=-1)
    pts = np.array(poly)
    rlo, rhi = iv.down(pts.min(axis=0) - grow), iv.up(pts.max(axis=0) + grow)
    out = np.stack([np.maximum(box[:, 0], rlo), np.minimum(box[:, 1], rhi)], axis=-1)
    if (out[:, 0] > out[:, 1]).any():
        return np.stack([np.full(d, np.inf), np.full(d, -np.inf)], axis=-1)
    return out


def road_contract_reference(boxes: Array, tri: Array, delta: Array) -> Array:
    """Alg. 3 with :func:`facet_contract` over every facet, box by box (slow; the tests' reference)."""
    out = np.empty_like(boxes)
    for k, box in enumerate(boxes):
        acc_lo, acc_hi = np.full(box.shape[0], np.inf), np.full(box.shape[0], -np.inf)
        for f in range(tri.shape[0]):
            c = facet_contract(box, tri[f], delta)
            if c[0, 0] <= c[0, 1]:
                acc_lo, acc_hi = np.minimum(acc_lo, c[:, 0]), np.maximum(acc_hi, c[:, 1])
        out[k, :, 0], out[k, :, 1] = acc_lo, acc_hi
    return out


def _clip_pairs(poly: Array, count: Array, axis: int, c: Array, above: bool) -> tuple[Array, Array]:
    """Sutherland–Hodgman against one plane for P polygons at once (poly (P, N, d), count (P,))."""
    n_p, n_v, _ = poly.shape
    out = np.empty_like(poly)
    w = np.zeros(n_p, dtype=np.int64)
    rows = np.arange(n_p)
    for i in range(n_v):
        active = i < count
        if not active.any():
            break
        j = np.where(i + 1 < count, i + 1, 0)
        p, q = poly[:, i], poly[rows, j]
        p_in = p[:, axis] >= c if above else p[:, axis] <= c
        q_in = q[:, axis] >= c if above else q[:, axis] <= c
        emit = active & p_in
        out[rows[emit], w[emit]] = p[emit]
        w += emit
        cross = active & (p_in != q_in)
        if cross.any():
            pc, qc = p[cross], q[cross]
            t = np.clip((c[cross] - pc[:, axis]) / (qc[:, axis] - pc[:, axis]), 0.0, 1.0)
            x = pc + t[:, None] * (qc - pc)
            x[:, axis] = c[cross]
            out[rows[cross], w[cross]] = x
            w += cross
    return out, w


def road_contract_numpy(boxes: Array, tri: Array, fbox: Array, delta: Array, chunk: int = 256) -> Array:
    """Alg. 3 vectorized over (box, facet) pairs with numpy: the same computation as the kernel."""
    k, d, _ = boxes.shape
    out = boxes.copy()
    with np.errstate(invalid="ignore"):
        finite = np.where(np.isfinite(boxes), np.abs(boxes), 0.0)
        scale = finite.reshape(k, -1).max(axis=1)
        grow = delta[None, :] + MARGIN_REL * (scale[:, None] + 1.0)
        lo, hi = iv.down(boxes[..., 0] - grow), iv.up(boxes[..., 1] + grow)
    empty_in = iv.box_empty(boxes)
    acc_lo = np.full((k, d), np.inf)
    acc_hi = np.full((k, d), -np.inf)
    for s0 in range(0, k, chunk):
        sl = slice(s0, min(k, s0 + chunk))
        meet = np.ones((sl.stop - sl.start, tri.shape[0]), dtype=bool)
        for a in range(d):
            meet &= (fbox[None, :, a, 1] >= lo[sl, None, a]) & (fbox[None, :, a, 0] <= hi[sl, None, a])
        meet &= ~empty_in[sl, None]
        bi, fi = np.nonzero(meet)
        if bi.size == 0:
            continue
        bi += s0
        poly = np.zeros((bi.size, 3 + 2 * d, d))
        poly[:, :3] = tri[fi]
        count = np.full(bi.size, 3)
        for a in range(d):
            poly, count = _clip_pairs(poly, count, a, lo[bi, a], True)
            poly, count = _clip_pairs(poly, count, a, hi[bi, a], False)
        valid = np.arange(poly.shape[1])[None, :] < count[:, None]
        pmin = np.where(valid[..., None], poly, np.inf).min(axis=1)
        pmax = np.where(valid[..., None], poly, -np.inf).max(axis=1)
        np.minimum.at(acc_lo, bi, pmin)
        np.maximum.at(acc_hi, bi, pmax)
    with np.errstate(invalid="ignore"):
        rlo = np.maximum(boxes[..., 0], iv.down(acc_lo - grow))
        rhi = np.minimum(boxes[..., 1], iv.up(acc_hi + grow))
    out[..., 0], out[..., 1] = rlo, rhi
    empty = iv.box_empty(out) | empty_in
    out[empty, :, 0], out[empty, :, 1] = np.inf, -np.inf
    return out


# --------------------------------------------------------------------------------------------------------
# compiled kernel


@numba.njit(cache=True)
def _clip_k(src: Array, n: int, dst: Array, axis: int, c: float, above: bool) -> int:  # pragma: no cover
    m = 0
    for i in range(n):
        j = i + 1 if i + 1 < n else 0
        pa, qa = src[i, axis], src[j, axis]
        p_in = pa >= c if above else pa <= c
        q_in = qa >= c if above else qa <= c
        if p_in:
            for a in range(src.shape[1]):
                dst[m, a] = src[i, a]
            m += 1
        if p_in != q_in:
            t = (c - pa) / (qa - pa)
            t = min(1.0, max(0.0, t))
            for a in range(src.shape[1]):
                dst[m, a] = src[i, a] + t * (src[j, a] - src[i, a])
            dst[m, axis] = c
            m += 1
    return m


@numba.njit(cache=True, parallel=True)
def road_kernel(
    boxes: Array,
    tri: Array,
    fbox: Array,
    delta: Array,
    origin: Array,
    cell: float,
    shape0: int,
    shape1: int,
    start: Array,
    ids: Array,
) -> Array:  # pragma: no cover (compiled)
    """Alg. 3 for every box (k, d, 2) against the facets (F, 3, d) met by its (e, n) cells."""
    k, d = boxes.shape[0], boxes.shape[1]
    n_f = tri.shape[0]
    out = boxes.copy()
    for b in numba.prange(k):
        box = boxes[b]
        ok = True
        scale = 0.0
        for a in range(d):
            if not (box[a, 0] <= box[a, 1]):
                ok = False
            for s in range(2):
                v = abs(box[a, s])
                if v < np.inf and v > scale:
                    scale = v
        if not ok:
            continue
        lo = np.empty(d)
        hi = np.empty(d)
        grow = np.empty(d)
        for a in range(d):
            grow[a] = delta[a] + 2.0**-40 * (scale + 1.0)
            lo[a] = dn(box[a, 0] - grow[a])
            hi[a] = up(box[a, 1] + grow[a])
        acc_lo = np.full(d, np.inf)
        acc_hi = np.full(d, -np.inf)
        bufa = np.empty((3 + 2 * d, d))
        bufb = np.empty((3 + 2 * d, d))
        # candidate facets: the grid cells under the box, or all facets when it covers too many cells
        i0 = int(min(max(np.floor((lo[0] - origin[0]) / cell), 0.0), shape0 - 1.0))
        i1 = int(min(max(np.floor((hi[0] - origin[0]) / cell), 0.0), shape0 - 1.0))
        j0 = int(min(max(np.floor((lo[1] - origin[1]) / cell), 0.0), shape1 - 1.0))
        j1 = int(min(max(np.floor((hi[1] - origin[1]) / cell), 0.0), shape1 - 1.0))
        n_cells = (i1 - i0 + 1) * (j1 - j0 + 1)
        use_all = n_cells * 8 > n_f
        total = n_f if use_all else 0
        if not use_all:
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    c = i * shape1 + j
                    total += start[c + 1] - start[c]
        ci, cj, pos = i0, j0, 0
        for it in range(total):
            if use_all:
                f = it
            else:
                c = ci * shape1 + cj
                while start[c] + pos >= start[c + 1]:
                    pos = 0
                    cj += 1
                    if cj > j1:
                        cj = j0
                        ci += 1
                    c = ci * shape1 + cj
                f = ids[start[c] + pos]
                pos += 1
            meets = True
            for a in range(d):
                if fbox[f, a, 1] < lo[a] or fbox[f, a, 0] > hi[a]:
                    meets = False
            if not meets:
                continue
            for v in range(3):
                for a in range(d):
                    bufa[v, a] = tri[f, v, a]
            n = 3
            for a in range(d):
                n = _clip_k(bufa, n, bufb, a, lo[a], True)
                if n == 0:
                    break
                n = _clip_k(bufb, n, bufa, a, hi[a], False)
                if n == 0:
                    break
            for v in range(n):
                for a in range(d):
                    x = bufa[v, a]
                    if x < acc_lo[a]:
                        acc_lo[a] = x
                    if x > acc_hi[a]:
                        acc_hi[a] = x
        empty = False
        for a in range(d):
            rl = max(box[a, 0], dn(acc_lo[a] - grow[a]))
            rh = min(box[a, 1], up(acc_hi[a] + grow[a]))
            if not (rl <= rh):
                empty = True
            out[b, a, 0], out[b, a, 1] = rl, rh
        if empty:
            for a in range(d):
                out[b, a, 0], out[b, a, 1] = np.inf, -np.inf
    return out


class RoadContractor:
    """Contract the map dimensions ``dims`` of boxes to the drivable space (Alg. 3), compiled.

    ``dims = (e, n, u)`` component indices for 3D (the positioner's (e, n, u, b) boxes: ``(0, 1, 2)``);
    ``planar=True`` with ``dims = (e, n)`` uses the facets' footprints, for (e, n, ψ) pose boxes.
    """

    def __init__(
        self, drivable: DrivableMap, dims: tuple[int, ...] = (0, 1, 2), planar: bool = False
    ) -> None:
        self.map = drivable
        self.dims = list(dims)
        d = 2 if planar else 3
        if len(self.dims) != d:
            raise ValueError(f"{'planar' if planar else '3D'} road contraction needs {d} dims")
        self.tri = np.ascontiguousarray(drivable.tri[:, :, :d])
        self.fbox = np.ascontiguousarray(drivable.fbox[:, :d])
        self.delta = np.ascontiguousarray(drivable.delta[:d])

    def __call__(self, boxes: Array) -> Array:
        idx = self.map.index
        sub = np.ascontiguousarray(boxes[:, self.dims])
        res = road_kernel(
            sub,
            self.tri,
            self.fbox,
            self.delta,
            idx.origin,
            idx.cell,
            idx.shape[0],
            idx.shape[1],
            idx.start,
            idx.ids,
        )
        out = boxes.copy()
        out[:, self.dims] = res
        empty = iv.box_empty(res)
        out[empty, :, 0], out[empty, :, 1] = np.inf, -np.inf
        return out

    def warm_up(self) -> None:
        """Compile (or load) the kernel on one box covering the map."""
        box = np.zeros((1, max(self.dims) + 1, 2))
        box[0, self.dims] = self.map.bounds[: len(self.dims)]
        self(box)
