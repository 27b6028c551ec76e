"""Accuracy and integrity of a pose stream against ground truth (PAPER §VII-C, Table I, Figs. 18–24).

Per epoch (one pose message): the horizontal position error (HPE) of the point estimate; whether the
confidence domain holds the truth (the boxes for a set-membership domain, the k·σ ellipse for a
Gaussian one); the *confidence radius along the error vector* (§VII-C: for a domain, the distance
from the estimate to the edge of its bounding box along the error vector; for a Gaussian, the k·σ
ellipse's radius in that direction); the horizontal protection level. Over a run: Table I's
figures, consistency with its binomial confidence bound, availability.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.integrity.monitor import stanford_counts
from shared.integrity.risk import misses_allowed
from shared.intervals.interval import pose_contains
from shared.protocol.messages import PoseDomain

Array = np.ndarray


def radius_in_box(point: Array, hull: Array, u: Array) -> float:
    """Distance from ``point`` (e, n) to the edge of the box ``hull`` (2, 2) along the unit vector ``u``
    (the inscribed half-width when ``u`` is zero)."""
    lo, hi = hull[:, 0] - point, hull[:, 1] - point
    if not np.any(u):
        return float(max(min(np.min(-lo), np.min(hi)), 0.0))
    r = math.inf
    for a in range(2):
        if u[a] > 0:
            r = min(r, hi[a] / u[a])
        elif u[a] < 0:
            r = min(r, lo[a] / u[a])
    return float(max(r, 0.0))


def radius_in_ellipse(cov: Array, k: float, u: Array) -> float:
    """Radius along the unit vector ``u`` of the ellipse ``xᵀ cov⁻¹ x = k²`` (the major semi-axis when
    ``u`` is zero)."""
    if not np.any(u):
        return float(k * math.sqrt(max(np.linalg.eigvalsh(cov)[-1], 0.0)))
    lam, vec = np.linalg.eigh(cov)
    lam = np.maximum(lam, 1e-12)  # a cloud collapsed onto a line: a (very) thin ellipse, not none
    m = float(np.sum((vec.T @ u) ** 2 / lam))
    return float(k / math.sqrt(m))


@dataclass
class Series:
    """One estimator's epochs against the truth (arrays of the same length)."""

    name: str
    t: Array
    t_wall: Array
    available: Array  # a non-empty domain was output
    started: Array  # at or after the first available epoch
    hpe: Array  # m, NaN where unavailable
    err: Array  # (n, 2) point − truth, NaN where unavailable
    lo: Array  # (n, 2) lower bounds of the domain − truth
    hi: Array  # (n, 2) upper bounds − truth
    inside: Array  # the confidence domain holds the truth (False where unavailable)
    radius: Array  # confidence radius along the error vector, NaN where unavailable
    hpl: Array  # horizontal protection level, NaN where unavailable
    R: Array  # the stated risk per epoch

    def after_start(self) -> Series:
        keep = self.started
        return Series(self.name, *(getattr(self, f)[keep] for f in _ARRAYS))


_ARRAYS = ("t", "t_wall", "available", "started", "hpe", "err", "lo", "hi", "inside", "radius", "hpl", "R")


def series(
    name: str, poses: list[tuple[float, PoseDomain]], truth: Array, gaussian_k: float | None = None
) -> Series:
    """Epoch figures of ``poses`` ((t_wall, pose) in order) against ``truth`` (n, 3) at their times.
    ``gaussian_k``: the poses are Gaussian (``cov`` set), their domain the ``k``·σ ellipse."""
    n = len(poses)
    nan2 = np.full((n, 2), np.nan)
    out = Series(
        name,
        np.array([p.t for _, p in poses]),
        np.array([tw for tw, _ in poses]),
        np.zeros(n, bool),
        np.zeros(n, bool),
        np.full(n, np.nan),
        nan2.copy(),
        nan2.copy(),
        nan2.copy(),
        np.zeros(n, bool),
        np.full(n, np.nan),
        np.full(n, np.nan),
        np.array([p.R for _, p in poses]),
    )
    for i, (_, p) in enumerate(poses):
        if p.mode == "initializing" or not p.boxes.shape[0] or p.point is None or p.hull is None:
            continue
        tru = truth[i]
        pt = np.asarray(p.point[:2], dtype=float)
        hull = np.asarray(p.hull, dtype=float).reshape(3, 2)[:2]
        d = pt - tru[:2]
        h = float(np.hypot(*d))
        u = -d / h if h > 0 else np.zeros(2)  # from the estimate towards the truth
        out.available[i] = True
        out.hpe[i], out.err[i] = h, d
        out.lo[i], out.hi[i] = hull[:, 0] - tru[:2], hull[:, 1] - tru[:2]
        if gaussian_k is not None and p.cov is not None:
            cov = np.asarray(p.cov, dtype=float).reshape(3, 3)[:2, :2]
            out.radius[i] = radius_in_ellipse(cov, gaussian_k, u)
            out.inside[i] = h <= out.radius[i]
        else:
            out.radius[i] = radius_in_box(pt, hull, u)
            out.inside[i] = pose_contains(p.boxes.reshape(-1, 3, 2), tru)
        out.hpl[i] = p.pl.horizontal if p.pl is not None else np.nan
    if out.available.any():
        out.started[int(np.argmax(out.available)) :] = True
    return out


def wilson_upper(misses: int, n: int, z: float = 2.326) -> float:
    """One-sided upper confidence bound (99 % for z = 2.326) of a miss rate (Wilson score)."""
    if n == 0:
        return 1.0
    p = misses / n
    den = 1.0 + z * z / n
    centre = p + z * z / (2 * n)
    return float(min((centre + z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / den, 1.0))


def table_one(s: Series, alert_limit: float) -> dict[str, float | int | None]:
    """Table I and the integrity figures of one estimator, over its epochs after initialization."""
    a = s.after_start()
    n = int(a.t.size)
    ok = a.available
    hpe = a.hpe[ok]
    misses = int(np.sum(ok & ~a.inside))
    unavailable = int(np.sum(~ok))
    risk = float(np.max(a.R[ok])) if ok.any() else 1.0
    q = lambda x, p: float(np.percentile(x, p)) if x.size else None  # noqa: E731
    inconsistent = misses + unavailable  # an epoch without a domain holds nothing
    regions = stanford_counts(hpe, a.hpl[ok], alert_limit)  # the live monitor's rules
    return {
        "epochs": n,
        "epochs_before_start": int(s.t.size - n),
        "hpe_mean_m": float(hpe.mean()) if hpe.size else None,
        "hpe_median_m": q(hpe, 50),
        "hpe_p95_m": q(hpe, 95),
        "hpe_max_m": float(hpe.max()) if hpe.size else None,
        "consistency": float(np.sum(ok & a.inside) / n) if n else None,
        "consistency_when_available": float(np.mean(a.inside[ok])) if ok.any() else None,
        "misses": misses,
        "miss_rate_upper99": wilson_upper(inconsistent, n),
        "stated_risk": risk,
        "misses_allowed_at_risk": misses_allowed(int(ok.sum()), min(risk, 1.0)) if ok.any() else 0,
        "availability": float(ok.mean()) if n else 0.0,
        "availability_alert_limit": float(np.mean(ok & (a.hpl <= alert_limit))) if n else 0.0,
        "conf_radius_mean_m": float(np.mean(a.radius[ok])) if ok.any() else None,
        "conf_radius_p95_m": q(a.radius[ok], 95),
        "hpl_median_m": q(a.hpl[ok], 50),
        "misleading_epochs": regions["misleading_information"],
        "hazardous_epochs": regions["hazardously_misleading"],
        "stanford": regions,
    }
