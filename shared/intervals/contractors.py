"""Contractors on batched boxes (PAPER §III-B) and the combinators that compose them.

A contractor maps boxes of shape ``(k, d, 2)`` to boxes of the same shape, each one a subset of its
input that keeps every point satisfying the contractor's constraint (a contractor never removes a
solution). A box that is proven to hold no solution comes back empty (``lo > hi`` in some
component, see :mod:`shared.intervals.interval`). Road and map contractors of later stages implement the same
interface: ``__call__(boxes) -> boxes``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from shared.intervals import interval as iv

Array = np.ndarray


class Contractor(Protocol):
    """Anything that contracts a batch of boxes ``(k, d, 2)`` without losing a solution."""

    def __call__(self, boxes: Array) -> Array: ...


def _empty_rows(boxes: Array, empty: Array) -> Array:
    """Mark the boxes flagged in ``empty`` as the canonical empty box."""
    if empty.any():
        boxes = boxes.copy()
        boxes[empty, :, 0] = np.inf
        boxes[empty, :, 1] = -np.inf
    return boxes


class Chain:
    """Apply contractors one after the other (the intersection of their constraints)."""

    def __init__(self, contractors: Sequence[Contractor]) -> None:
        self.contractors = list(contractors)

    def __call__(self, boxes: Array) -> Array:
        for ctc in self.contractors:
            boxes = ctc(boxes)
        return boxes


class Fixpoint:
    """Apply a contractor until it stops contracting.

    A box stays active while some component shrank by more than ``ratio`` of its previous width in
    the last pass (and at most ``max_iter`` passes); only active boxes are contracted again.
    """

    def __init__(self, contractor: Contractor, ratio: float = 0.1, max_iter: int = 50) -> None:
        if not 0.0 <= ratio < 1.0:
            raise ValueError("ratio must be in [0, 1)")
        self.contractor, self.ratio, self.max_iter = contractor, ratio, max_iter

    def __call__(self, boxes: Array) -> Array:
        out = boxes.copy()
        active = np.flatnonzero(~iv.box_empty(out))
        for _ in range(self.max_iter):
            if active.size == 0:
                break
            before = out[active]
            after = self.contractor(before)
            out[active] = after
            empty = iv.box_empty(after)
            w0 = iv.box_width(before)
            w1 = np.where(empty[:, None], 0.0, iv.box_width(after))
            with np.errstate(invalid="ignore", divide="ignore"):
                shrink = np.where(w0 > 0.0, (w0 - w1) / w0, 0.0)
            keep = ~empty & (np.nan_to_num(shrink, nan=0.0).max(axis=1) > self.ratio)
            active = active[keep]
        return out


# --------------------------------------------------------------------------------------------------------
# pseudorange (Eq. 2, Fig. 5)


def _bwd_sqr(xlo: Array, xhi: Array, ylo: Array, yhi: Array) -> tuple[Array, Array]:
    """Contract ``[x]`` with ``x² ∈ [y]``: ``[x] ∩ (−√[y] ∪ √[y])``, as a hull."""
    rlo, rhi = iv.sqrt(ylo, yhi)
    plo, phi = iv.inter(xlo, xhi, rlo, rhi)
    nlo, nhi = iv.inter(xlo, xhi, -rhi, -rlo)
    return iv.hull(plo, phi, nlo, nhi)


class Pseudorange:
    """Forward-backward contractor of the pseudorange equations for ``m`` satellites at once.

    Eq. (2), with ``b = c·dt_u`` in metres: ``ρᵢ = √((e−eᵢ)² + (n−nᵢ)² + (u−uᵢ)²) + b``, with
    ``ρᵢ ∈ [rho_lo[i], rho_hi[i]]``, on boxes whose components ``dims`` are (e, n, u, b). Each
    satellite's constraint is propagated from the leaves to the root and back (Fig. 5), satellites one
    after the other; with no repeated variable in one equation, each pass is optimal for that
    equation. Wrap it in :class:`Fixpoint` to iterate.
    """

    def __init__(
        self,
        sats: Array,
        rho_lo: Array,
        rho_hi: Array,
        dims: tuple[int, int, int, int] = (0, 1, 2, 3),
    ) -> None:
        self.sats = np.asarray(sats, dtype=float).reshape(-1, 3)
        self.rho_lo = np.asarray(rho_lo, dtype=float).reshape(-1)
        self.rho_hi = np.asarray(rho_hi, dtype=float).reshape(-1)
        if not (self.sats.shape[0] == self.rho_lo.size == self.rho_hi.size):
            raise ValueError("one satellite position and one pseudorange interval per satellite")
        if (self.rho_lo > self.rho_hi).any():
            raise ValueError("a pseudorange interval has lo > hi")
        self.dims = dims

    def __call__(self, boxes: Array) -> Array:
        with np.errstate(invalid="ignore"):  # inf − inf on empty boxes stays empty
            return self._contract(boxes)

    def _contract(self, boxes: Array) -> Array:
        out = boxes.copy()
        de, dn, du, db = self.dims
        for i in range(self.sats.shape[0]):
            e = out[:, de, 0], out[:, de, 1]
            n = out[:, dn, 0], out[:, dn, 1]
            u = out[:, du, 0], out[:, du, 1]
            b = out[:, db, 0], out[:, db, 1]
            se, sn, su = self.sats[i]
            # forward
            a1 = iv.sub(*e, se, se)
            a2 = iv.sub(*n, sn, sn)
            a3 = iv.sub(*u, su, su)
            s1, s2, s3 = iv.sqr(*a1), iv.sqr(*a2), iv.sqr(*a3)
            s12 = iv.add(*s1, *s2)
            s = iv.add(*s12, *s3)
            r = iv.sqrt(*s)
            rho = iv.add(*r, *b)
            rho = iv.inter(*rho, self.rho_lo[i], self.rho_hi[i])
            # backward
            r = iv.inter(*r, *iv.sub(*rho, *b))
            b = iv.inter(*b, *iv.sub(*rho, *r))
            r = iv.inter(*r, 0.0, np.inf)
            s = iv.inter(*s, *iv.sqr(*r))
            s12 = iv.inter(*s12, *iv.sub(*s, *s3))
            s3 = iv.inter(*s3, *iv.sub(*s, *s12))
            s1 = iv.inter(*s1, *iv.sub(*s12, *s2))
            s2 = iv.inter(*s2, *iv.sub(*s12, *s1))
            a1 = _bwd_sqr(*a1, *s1)
            a2 = _bwd_sqr(*a2, *s2)
            a3 = _bwd_sqr(*a3, *s3)
            e = iv.inter(*e, *iv.add(*a1, se, se))
            n = iv.inter(*n, *iv.add(*a2, sn, sn))
            u = iv.inter(*u, *iv.add(*a3, su, su))
            for dim, (lo, hi) in ((de, e), (dn, n), (du, u), (db, b)):
                out[:, dim, 0] = lo
                out[:, dim, 1] = hi
        return _empty_rows(out, iv.box_empty(out))


class Linear:
    """Forward-backward contractor of one linear constraint ``Σⱼ a[j]·x[j] ∈ [c_lo, c_hi]``.

    E.g. a plane of the map: ``u − 0.01·e + 0.02·n ∈ [c − 0.05, c + 0.05]``.
    """

    def __init__(self, a: Array, c_lo: float, c_hi: float) -> None:
        self.a = np.asarray(a, dtype=float).reshape(-1)
        if c_lo > c_hi:
            raise ValueError("c_lo > c_hi")
        self.c_lo, self.c_hi = float(c_lo), float(c_hi)
        self.idx = np.flatnonzero(self.a != 0.0)

    def __call__(self, boxes: Array) -> Array:
        with np.errstate(invalid="ignore"):
            return self._contract(boxes)

    def _contract(self, boxes: Array) -> Array:
        out = boxes.copy()
        terms = [iv.scale(self.a[j], out[:, j, 0], out[:, j, 1]) for j in self.idx]
        total = terms[0]
        for t in terms[1:]:
            total = iv.add(*total, *t)
        total = iv.inter(*total, self.c_lo, self.c_hi)
        for pos, j in enumerate(self.idx):
            # the sum of the other terms, then a[j]·x[j] ∈ total − others
            others = (np.zeros_like(total[0]), np.zeros_like(total[0]))
            for q, t in enumerate(terms):
                if q != pos:
                    others = iv.add(*others, *t)
            t = iv.inter(*terms[pos], *iv.sub(*total, *others))
            terms[pos] = t
            inv_a = 1.0 / self.a[j]
            xlo, xhi = iv.scale(inv_a, *t)
            # 1/a is rounded: widen the quotient by the relative error of the reciprocal too
            xlo, xhi = iv.down(xlo - np.abs(xlo) * 2.0**-52), iv.up(xhi + np.abs(xhi) * 2.0**-52)
            lo, hi = iv.inter(out[:, j, 0], out[:, j, 1], xlo, xhi)
            out[:, j, 0], out[:, j, 1] = lo, hi
        return _empty_rows(out, iv.box_empty(out))


# --------------------------------------------------------------------------------------------------------
# evolution model (Eq. 1) and its inverse (§V-C), on (e, n, ψ) boxes


def evolve(boxes: Array, v: tuple[float, float], w: tuple[float, float], ts: float) -> Array:
    """Natural inclusion function of ``f`` (Eq. 1) for one odometry step of ``ts`` seconds.

    ``e⁺ = e + Ts·v·cos ψ``, ``n⁺ = n + Ts·v·sin ψ``, ``ψ⁺ = ψ + Ts·ω`` with ``v ∈ [v]``,
    ``ω ∈ [w]`` (intervals, already holding the sensor error bounds).
    """
    elo, ehi = boxes[:, 0, 0], boxes[:, 0, 1]
    nlo, nhi = boxes[:, 1, 0], boxes[:, 1, 1]
    plo, phi = boxes[:, 2, 0], boxes[:, 2, 1]
    d = iv.scale(ts, np.asarray(v[0], float), np.asarray(v[1], float))
    c, s = iv.cos(plo, phi), iv.sin(plo, phi)
    de, dn = iv.mul(*d, *c), iv.mul(*d, *s)
    dw = iv.scale(ts, np.asarray(w[0], float), np.asarray(w[1], float))
    out = np.empty_like(boxes)
    out[:, 0, 0], out[:, 0, 1] = iv.add(elo, ehi, *de)
    out[:, 1, 0], out[:, 1, 1] = iv.add(nlo, nhi, *dn)
    out[:, 2, 0], out[:, 2, 1] = iv.add(plo, phi, *dw)
    return _empty_rows(out, iv.box_empty(out))


def evolve_inv(boxes: Array, v: tuple[float, float], w: tuple[float, float], ts: float) -> Array:
    """Natural inclusion function of ``f_inv`` (§V-C): the pose one odometry step earlier.

    ``ψ = ψ⁺ − Ts·ω``, then ``e = e⁺ − Ts·v·cos ψ``, ``n = n⁺ − Ts·v·sin ψ``.
    """
    elo, ehi = boxes[:, 0, 0], boxes[:, 0, 1]
    nlo, nhi = boxes[:, 1, 0], boxes[:, 1, 1]
    plo, phi = boxes[:, 2, 0], boxes[:, 2, 1]
    dw = iv.scale(ts, np.asarray(w[0], float), np.asarray(w[1], float))
    p0 = iv.sub(plo, phi, *dw)
    d = iv.scale(ts, np.asarray(v[0], float), np.asarray(v[1], float))
    c, s = iv.cos(*p0), iv.sin(*p0)
    de, dn = iv.mul(*d, *c), iv.mul(*d, *s)
    out = np.empty_like(boxes)
    out[:, 0, 0], out[:, 0, 1] = iv.sub(elo, ehi, *de)
    out[:, 1, 0], out[:, 1, 1] = iv.sub(nlo, nhi, *dn)
    out[:, 2, 0], out[:, 2, 1] = p0
    return _empty_rows(out, iv.box_empty(out))


# --------------------------------------------------------------------------------------------------------
# q-relaxed intersection (Alg. 5, Appendix A)


def qinter_fast(boxes: Array, q: int) -> Array:
    """Axis-projection q-relaxed intersection (Appendix A), batched.

    ``boxes`` has shape ``(k, m, n, 2)``: for each of ``k`` problems, ``m`` boxes in ``n``
    dimensions. Returns ``(k, n, 2)``: on each axis, the interval from the first bound where at least
    ``m − q`` of the projections overlap to the last bound where that count falls below ``m − q``
    (an outer approximation of the hull of the q-relaxed intersection, O(n·m log m)). Empty input
    boxes count as wrong measurements; with fewer than ``m − q`` non-empty ones the result is empty.
    Convention: ``q`` is the number of tolerated wrong measurements.
    """
    k, m, n, _ = boxes.shape
    need = m - q
    if need <= 0:
        raise ValueError(f"q={q} tolerates every one of the {m} boxes: nothing constrains the result")
    empty = iv.box_empty(boxes.reshape(k * m, n, 2)).reshape(k, m)
    lo = np.where(empty[:, :, None], np.inf, boxes[..., 0])  # (k, m, n)
    hi = np.where(empty[:, :, None], np.inf, boxes[..., 1])
    w = np.where(empty, 0, 1)[:, :, None]
    coords = np.concatenate([lo, hi], axis=1).transpose(0, 2, 1)  # (k, n, 2m)
    labels = np.concatenate([np.broadcast_to(w, lo.shape), -np.broadcast_to(w, hi.shape)], axis=1)
    labels = labels.transpose(0, 2, 1)
    # closed intervals: at equal coordinates an opening counts before a closing
    order = np.lexsort((-labels, coords), axis=-1)
    c = np.take_along_axis(coords, order, axis=-1)
    lab = np.take_along_axis(labels, order, axis=-1)
    count = np.cumsum(lab, axis=-1)
    reach = count >= need
    any_reach = reach.any(axis=-1)
    first = np.argmax(reach, axis=-1)
    before = np.concatenate([np.zeros_like(count[..., :1]), count[..., :-1]], axis=-1)
    falls = (before >= need) & (count < need)
    last = c.shape[-1] - 1 - np.argmax(falls[..., ::-1], axis=-1)
    out = np.empty((k, n, 2))
    out[..., 0] = np.take_along_axis(c, first[..., None], axis=-1)[..., 0]
    out[..., 1] = np.take_along_axis(c, last[..., None], axis=-1)[..., 0]
    bad = ~any_reach.all(axis=-1)
    out[bad, :, 0] = np.inf
    out[bad, :, 1] = -np.inf
    return out


def qinter_exact(boxes: Array, q: int) -> Array | None:
    """Exact hull of the q-relaxed intersection of ``m`` boxes ``(m, n, 2)`` (brute force, tests only).

    The q-relaxed intersection is the union, over every subset of ``m − q`` boxes, of their
    intersection; its hull is the hull of those intersections. None when it is empty.
    """
    from itertools import combinations

    m = boxes.shape[0]
    best = None
    for subset in combinations(range(m), m - q):
        b = boxes[list(subset)]
        lo, hi = b[..., 0].max(axis=0), b[..., 1].min(axis=0)
        if (lo > hi).any() or iv.box_empty(b).any():
            continue
        cur = np.stack([lo, hi], axis=-1)
        best = (
            cur
            if best is None
            else np.stack([np.minimum(best[:, 0], cur[:, 0]), np.maximum(best[:, 1], cur[:, 1])], axis=-1)
        )
    return best


class QRelax:
    """q-relaxed contractor ``C_relax`` (Alg. 5): contract with each of ``m`` contractors apart,
    then keep the axis-projection q-relaxed intersection of the ``m`` results (Appendix A)."""

    def __init__(self, contractors: Sequence[Contractor], q: int) -> None:
        self.contractors = list(contractors)
        if not 0 <= q < len(self.contractors):
            raise ValueError(f"q must be in [0, {len(self.contractors) - 1}]")
        self.q = q

    def __call__(self, boxes: Array) -> Array:
        parts = np.stack([ctc(boxes) for ctc in self.contractors], axis=1)  # (k, m, d, 2)
        out = qinter_fast(parts, self.q)
        # the result stays inside the input box (the projections already are)
        return _empty_rows(iv.box_inter(out, boxes), iv.box_empty(out))
