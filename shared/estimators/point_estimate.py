"""The point estimate inside a confidence domain: the fixes' least-squares positions fitted to the
odometry's path, carried by the odometry, and kept in the domain.

The domain (§V–VI) is the guarantee; its volume-weighted centre is a poor point when the domain is
hundreds of metres wide (fixes bounded by a learned error model). The point here is the one a
least-squares receiver gives, made better by the odometry:

1. the nominal path of the odometry (speed and yaw rate as measured) over the last
   :data:`WINDOW_S` (back to the last :data:`MIN_POINTS` positions where it holds fewer), from an
   arbitrary start;
2. the rotation and translation that best fit it to the epochs' least-squares positions
   (:attr:`shared.protocol.messages.Fix.point`) in the least-squares sense (the 2D Procrustes
   problem, closed form): the errors of several epochs average out and the heading comes with it;
3. the point is the fitted path's end (without a position in the odometry kept, the last round's
   point carried by the odometry), moved on by the odometry between rounds (the predictor) and kept
   in the domain's hull at every step.

The hull's (e, n) is convex and holds the true position whenever the domain does; the nearest point
of a convex set to any point is no farther from every point of the set than that point is
(projection onto a convex set is non-expansive): keeping the estimate in the hull never moves its
position away from the truth (the heading, on a circle, gets no such promise). None of this touches
the domain or its risk.
"""

from __future__ import annotations

import math

import numpy as np

Array = np.ndarray

#: the fit's window (s): long enough for several epochs and some of the path's shape, short enough
#: that the odometry's drift stays far below the least-squares errors
WINDOW_S = 10.0
#: where the window holds fewer least-squares positions, it reaches back to this many
MIN_POINTS = 5
#: below this spread of the path (m, RMS about its mean) the fit cannot tell the heading
MIN_SPREAD_M = 5.0


def nominal_path(odo: Array) -> Array:
    """The odometry rows ``odo`` (n, 3: t, speed, yaw rate; each row's values drive the interval
    after it) integrated from (0, 0, 0): (n, 3) of e, n, ψ at the rows' times (midpoint heading)."""
    out = np.zeros((odo.shape[0], 3))
    if odo.shape[0] < 2:
        return out
    dt = np.diff(odo[:, 0])
    turn = odo[:-1, 2] * dt
    psi = np.concatenate([[0.0], np.cumsum(turn)])
    mid = psi[:-1] + 0.5 * turn
    step = odo[:-1, 1] * dt
    out[1:, 0] = np.cumsum(step * np.cos(mid))
    out[1:, 1] = np.cumsum(step * np.sin(mid))
    out[:, 2] = psi
    return out


def dead_reckon(point: Array, odo: Array) -> Array:
    """The pose estimate ``point`` (e, n, ψ) at ``odo``'s first time, carried through its rows: at
    its last time."""
    p = nominal_path(odo)[-1]
    c, s = math.cos(point[2]), math.sin(point[2])
    return np.array([point[0] + c * p[0] - s * p[1], point[1] + s * p[0] + c * p[1], point[2] + p[2]])


def fit_path(odo: Array, fix_t: Array, fix_en: Array, heading: float) -> Array | None:
    """The pose (e, n, ψ) at ``odo``'s last time from the path of ``odo`` fitted to the positions
    ``fix_en`` (k, 2) at times ``fix_t`` (k,) inside it (the rotation and translation of least
    squares). A path too short to tell its heading (spread below :data:`MIN_SPREAD_M`, or one fix)
    keeps ``heading`` for its start. None without a fix inside the odometry."""
    inside = (fix_t >= odo[0, 0]) & (fix_t <= odo[-1, 0])
    if odo.shape[0] < 2 or not inside.any():
        return None
    fix_t, fix_en = fix_t[inside], fix_en[inside]
    path = nominal_path(odo)
    at = np.stack([np.interp(fix_t, odo[:, 0], path[:, k]) for k in (0, 1)], axis=-1)
    pc, xc = at.mean(axis=0), fix_en.mean(axis=0)
    a, b = at - pc, fix_en - xc
    spread = math.sqrt(float((a**2).sum(axis=1).mean()))
    if spread >= MIN_SPREAD_M:
        theta = math.atan2(float((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()), float((a * b).sum()))
    else:  # the heading at the path's end is the one given: its start's is that less the turn
        theta = heading - float(path[-1, 2])
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    end = rot @ (path[-1, :2] - pc) + xc
    return np.array([end[0], end[1], theta + path[-1, 2]])


def keep_in(point: Array, hull: Array) -> Array:
    """``point`` (e, n, ψ) moved to the nearest point of the hull (3, 2): (e, n) clipped; ψ turned by
    whole turns to within half a turn of the hull's middle, and clipped where the hull spans less
    than a turn."""
    out = np.array(point, dtype=float)
    out[:2] = np.clip(out[:2], hull[:2, 0], hull[:2, 1])
    lo, hi = float(hull[2, 0]), float(hull[2, 1])
    mid = 0.5 * (lo + hi)
    out[2] = mid + math.remainder(out[2] - mid, 2.0 * math.pi)
    if hi - lo < 2.0 * math.pi:
        out[2] = min(max(out[2], lo), hi)
    return out
