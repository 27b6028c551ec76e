"""A raster road contractor: the drivable footprint on a grid, contracted through an integral image.

The exact planar road contractor (:mod:`shared.map.road`, Alg. 3) clips every candidate facet against the
box; inside the horizon contractor (Alg. 6, lines 4 and 11) it would run after every propagation
step, for every box, which is most of a round's cost. This one answers in a few integral-image
look-ups instead, and it is still guaranteed:

- a cell is *occupied* when its closed square, grown by the map's horizontal vertex uncertainty δ,
  meets the footprint of some facet (a separating-axis test with a small slack, so that rounding
  can only add cells); the occupancy is then dilated by one cell (the outer margin);
- a box is contracted to the bounding box of the occupied cells it meets, searched over one more
  cell on every side than its bounds select (so an index rounded the wrong way loses nothing), the
  result rounded outward and intersected with the box.

It is coarser than the exact contractor by about two cells (the margin and the cell snapping): the
bench reports what that costs.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.intervals import interval as iv
from shared.intervals.compiled import dn, kernel_array, up
from shared.map.drivable import DrivableMap

Array = np.ndarray


@numba.njit(cache=True)
def rasterize(
    tri: Array, x0: float, y0: float, cell: float, nx: int, ny: int, grow: float
) -> Array:  # pragma: no cover
    """Occupancy (nx, ny): cells whose square grown by ``grow`` meets a triangle (F, 3, 2)."""
    occ = np.zeros((nx, ny), dtype=np.bool_)
    slack = 1e-9 * (abs(x0) + abs(y0) + cell * (nx + ny) + 1.0)
    for f in range(tri.shape[0]):
        ax, ay = tri[f, 0, 0], tri[f, 0, 1]
        bx, by = tri[f, 1, 0], tri[f, 1, 1]
        cx, cy = tri[f, 2, 0], tri[f, 2, 1]
        i0 = max(int(np.floor((min(ax, min(bx, cx)) - grow - x0) / cell)) - 1, 0)
        i1 = min(int(np.floor((max(ax, max(bx, cx)) + grow - x0) / cell)) + 1, nx - 1)
        j0 = max(int(np.floor((min(ay, min(by, cy)) - grow - y0) / cell)) - 1, 0)
        j1 = min(int(np.floor((max(ay, max(by, cy)) + grow - y0) / cell)) + 1, ny - 1)
        for i in range(i0, i1 + 1):
            lx, hx = x0 + i * cell - grow, x0 + (i + 1) * cell + grow
            for j in range(j0, j1 + 1):
                if occ[i, j]:
                    continue
                ly, hy = y0 + j * cell - grow, y0 + (j + 1) * cell + grow
                # separating axes: x, y (the triangle's bounding box), then the three edge normals
                if max(ax, max(bx, cx)) < lx - slack or min(ax, min(bx, cx)) > hx + slack:
                    continue
                if max(ay, max(by, cy)) < ly - slack or min(ay, min(by, cy)) > hy + slack:
                    continue
                sep = False
                for e in range(3):
                    px, py = tri[f, e, 0], tri[f, e, 1]
                    qx, qy = tri[f, (e + 1) % 3, 0], tri[f, (e + 1) % 3, 1]
                    rx, ry = tri[f, (e + 2) % 3, 0], tri[f, (e + 2) % 3, 1]
                    nxv, nyv = py - qy, qx - px  # a normal of edge p→q
                    side = nxv * (rx - px) + nyv * (ry - py)  # the third vertex's side
                    if side == 0.0:
                        continue  # a degenerate footprint: no separation claimed along this edge
                    if side < 0.0:
                        nxv, nyv = -nxv, -nyv
                    # even the square's corner farthest along the inward normal is outside → separated
                    best = max(nxv * (lx - px), nxv * (hx - px)) + max(nyv * (ly - py), nyv * (hy - py))
                    if best < -slack * (abs(nxv) + abs(nyv) + 1.0):
                        sep = True
                        break
                if not sep:
                    occ[i, j] = True
    return occ


@numba.njit(cache=True, inline="always")
def _rect(s: Array, i0: int, i1: int, j0: int, j1: int) -> int:
    """Occupied cells in columns i0..i1 and rows j0..j1 (inclusive) from the integral image ``s``."""
    return s[i1 + 1, j1 + 1] - s[i0, j1 + 1] - s[i1 + 1, j0] + s[i0, j0]


@numba.njit(cache=True, inline="always")
def _slab(s: Array, axis: int, a: int, b: int, c0: int, c1: int) -> int:
    """Occupied cells with index a..b along ``axis`` and c0..c1 across it."""
    return _rect(s, a, b, c0, c1) if axis == 0 else _rect(s, c0, c1, a, b)


@numba.njit(cache=True)
def _first(s: Array, axis: int, lo: int, hi: int, c0: int, c1: int) -> int:  # pragma: no cover
    """The lowest index in lo..hi along ``axis`` whose slice is occupied (some is)."""
    start = lo
    while lo < hi:
        mid = (lo + hi) // 2
        if _slab(s, axis, start, mid, c0, c1) > 0:
            hi = mid
        else:
            lo = mid + 1
    return lo


@numba.njit(cache=True)
def _last(s: Array, axis: int, lo: int, hi: int, c0: int, c1: int) -> int:  # pragma: no cover
    """The highest index in lo..hi along ``axis`` whose slice is occupied (some is)."""
    end = hi
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if _slab(s, axis, mid, end, c0, c1) > 0:
            lo = mid
        else:
            hi = mid - 1
    return lo


@numba.njit(cache=True)
def raster_contract(s: Array, x0: float, y0: float, cell: float, b: Array) -> bool:  # pragma: no cover
    """Contract the (e, n) rows of one box ``b`` (≥ 2, 2) in place; False when it leaves the road."""
    nx, ny = s.shape[0] - 1, s.shape[1] - 1
    if not (b[0, 0] <= b[0, 1] and b[1, 0] <= b[1, 1]):
        return False
    fi0 = math.floor((b[0, 0] - x0) / cell) - 1.0
    fi1 = math.floor((b[0, 1] - x0) / cell) + 1.0
    fj0 = math.floor((b[1, 0] - y0) / cell) - 1.0
    fj1 = math.floor((b[1, 1] - y0) / cell) + 1.0
    if fi1 < 0.0 or fj1 < 0.0 or fi0 > nx - 1.0 or fj0 > ny - 1.0:
        return False  # off the raster, which covers the whole map with a margin
    i0, i1 = int(max(fi0, 0.0)), int(min(fi1, nx - 1.0))
    j0, j1 = int(max(fj0, 0.0)), int(min(fj1, ny - 1.0))
    if _rect(s, i0, i1, j0, j1) == 0:
        return False
    # first and last occupied column, then row within them: binary searches on the integral image
    a0 = _first(s, 0, i0, i1, j0, j1)
    a1 = _last(s, 0, a0, i1, j0, j1)
    c0 = _first(s, 1, j0, j1, a0, a1)
    c1 = _last(s, 1, c0, j1, a0, a1)
    elo, ehi = dn(x0 + a0 * cell), up(x0 + (a1 + 1) * cell)
    nlo, nhi = dn(y0 + c0 * cell), up(y0 + (c1 + 1) * cell)
    b[0, 0], b[0, 1] = max(b[0, 0], elo), min(b[0, 1], ehi)
    b[1, 0], b[1, 1] = max(b[1, 0], nlo), min(b[1, 1], nhi)
    return b[0, 0] <= b[0, 1] and b[1, 0] <= b[1, 1]


@numba.njit(cache=True, parallel=True)
def _contract_all(s: Array, x0: float, y0: float, cell: float, boxes: Array) -> Array:  # pragma: no cover
    out = boxes.copy()
    for k in numba.prange(out.shape[0]):
        if not raster_contract(s, x0, y0, cell, out[k]):
            for a in range(out.shape[1]):
                out[k, a, 0], out[k, a, 1] = np.inf, -np.inf
    return out


@numba.njit(cache=True)
def _contract_few(s: Array, x0: float, y0: float, cell: float, boxes: Array) -> Array:  # pragma: no cover
    """:func:`_contract_all` without the parallel launch, which costs more than a few boxes do."""
    out = boxes.copy()
    for k in range(out.shape[0]):
        if not raster_contract(s, x0, y0, cell, out[k]):
            for a in range(out.shape[1]):
                out[k, a, 0], out[k, a, 1] = np.inf, -np.inf
    return out


class RoadRaster:
    """The planar drivable footprint of a map as an integral image; a contractor on (e, n, …) boxes.

    ``s`` is the integral image (nx + 1, ny + 1) of the occupancy, cell (i, j) covering
    [x0 + i·cell, x0 + (i + 1)·cell] × [y0 + j·cell, y0 + (j + 1)·cell].
    """

    def __init__(self, s: Array, x0: float, y0: float, cell: float) -> None:
        self.s = np.ascontiguousarray(s, dtype=np.int64)
        self.x0, self.y0, self.cell = float(x0), float(y0), float(cell)

    @classmethod
    def from_map(cls, drivable: DrivableMap, cell: float = 0.25) -> RoadRaster:
        if not (cell > 0.0 and math.isfinite(cell)):
            raise ValueError("the raster cell must be a positive length")
        b = drivable.bounds[:2]
        x0, y0 = float(b[0, 0]) - 3 * cell, float(b[1, 0]) - 3 * cell
        nx = math.ceil((b[0, 1] - x0) / cell) + 3
        ny = math.ceil((b[1, 1] - y0) / cell) + 3
        if nx * ny > 400_000_000:
            raise ValueError(f"a {cell} m raster of this map needs {nx}×{ny} cells: use a larger cell")
        tri = np.ascontiguousarray(drivable.tri[:, :, :2])
        occ = rasterize(tri, x0, y0, cell, nx, ny, float(drivable.sigma_h))
        # the one-cell outer margin
        pad = np.pad(occ, 1)
        dil = np.zeros_like(occ)
        for di in range(3):
            for dj in range(3):
                dil |= pad[di : di + nx, dj : dj + ny]
        s = np.zeros((nx + 1, ny + 1), dtype=np.int64)
        s[1:, 1:] = dil.cumsum(axis=0).cumsum(axis=1)
        return cls(s, x0, y0, cell)

    @property
    def occupancy(self) -> Array:
        s = self.s
        return (s[1:, 1:] - s[:-1, 1:] - s[1:, :-1] + s[:-1, :-1]) > 0

    def covers(self, boxes: Array) -> bool:
        """Whether every cell that the (e, n) part of every box (k, d ≥ 2, 2) meets is occupied: the
        boxes lie on the drivable footprint, up to the occupancy's margin (two cells)."""
        b = np.asarray(boxes, dtype=float)[:, :2]
        if not b.shape[0]:
            return False
        i0 = np.floor((b[:, 0, 0] - self.x0) / self.cell)
        i1 = np.floor((b[:, 0, 1] - self.x0) / self.cell)
        j0 = np.floor((b[:, 1, 0] - self.y0) / self.cell)
        j1 = np.floor((b[:, 1, 1] - self.y0) / self.cell)
        nx, ny = self.s.shape[0] - 1, self.s.shape[1] - 1
        if i0.min() < 0 or j0.min() < 0 or i1.max() > nx - 1 or j1.max() > ny - 1:
            return False
        i0, i1, j0, j1 = (a.astype(np.int64) for a in (i0, i1, j0, j1))
        s = self.s
        count = s[i1 + 1, j1 + 1] - s[i0, j1 + 1] - s[i1 + 1, j0] + s[i0, j0]
        return bool((count == (i1 - i0 + 1) * (j1 - j0 + 1)).all())

    def __call__(self, boxes: Array) -> Array:
        """Contract the (e, n) components of boxes (k, d ≥ 2, 2); empty rows where they leave the road."""
        fn = _contract_few if boxes.shape[0] < 512 else _contract_all
        out = fn(self.s, self.x0, self.y0, self.cell, kernel_array(boxes))
        empty = iv.box_empty(out)
        out[empty, :, 0], out[empty, :, 1] = np.inf, -np.inf
        return out

    def warm_up(self) -> None:
        """Compile both paths (few boxes: serial; many: parallel)."""
        box = np.array([[[self.x0, self.x0 + 1.0], [self.y0, self.y0 + 1.0], [0.0, 1.0]]])
        self(box)
        self(np.repeat(box, 512, axis=0))
