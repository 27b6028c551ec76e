"""Range rates (Doppler): what a receiver measures of each satellite's motion relative to it.

A receiver's Doppler measures each satellite's range rate; with the satellite's velocity ``v_s`` (from
its broadcast orbit, :func:`shared.gnss.ephemeris.satellite_motion`) and the unit vector ``u`` from the
antenna to it,

    rate_i = (v_s,i − v)·u_i + ḃ + e_i,

``v`` the antenna's velocity (ENU) and ``ḃ`` the receiver clock's drift (m/s; one oscillator for
every system), ``e_i ∈ [lo_i, hi_i]`` at per-measurement risk p.

- :func:`rate_constraints`: each rate as ``ḃ ∈ [K_i] + v·[u_i]``, ``u`` enclosed over the whole
  position box the antenna is known to be in; a velocity is consistent with the epoch when one
  drift ḃ meets the intervals of m − q satellites (their deepest overlap, as for a clock:
  :func:`shared.gnss.error_model.outliers_at_best_clock`; the q-relaxed intersection of Appendix A),
  the vertical speed within ± ``v_up_max``. Its risk is a fix's: ``Pr(Binomial(m, p) > q)`` (Eq. 12).
- :func:`heading_mask`: the headings a vehicle may have, its antenna moving along its heading (no
  side-slip; a lever arm adds at most |ω|·ℓ sideways) at the odometry's speed ``s``: the slices ψ
  for which ``s·(cos ψ, sin ψ)`` is consistent. With the speed known, only the heading and the
  drift are left: far better conditioned than :func:`velocity_domain`, the 2D set of (ve, vn) by
  SIVIA (Alg. 2), which also needs the speed's direction *and* size from the rates.
- :func:`rate_residuals`: the calibration residuals ``e_i`` against a truth whose velocity is the
  central difference of its positions over ± :data:`TRUTH_VELOCITY_HALF_S` (a static point: zero),
  the drift per epoch the median of its strong satellites (the rule of
  :func:`shared.gnss.error_model.epoch_clocks`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from shared.gnss.error_model import Residuals, TruthTable, epoch_clocks
from shared.intervals import interval as iv
from shared.protocol.messages import GnssEpoch, Truth

Array = np.ndarray

#: seconds either side of an epoch over which a moving truth's velocity is differenced
TRUTH_VELOCITY_HALF_S = 0.5


def epoch_rates(epoch: GnssEpoch) -> tuple[Array, Array, Array, Array, Array]:
    """The satellites of ``epoch`` with a range rate: indices into ``epoch.sats``, positions (m, 3),
    velocities (m, 3), rates (m,), C/N0 (m,)."""
    idx = [i for i, s in enumerate(epoch.sats) if s.rate is not None]
    if not idx:
        z = np.zeros((0, 3))
        return np.zeros(0, int), z, z.copy(), np.zeros(0), np.zeros(0)
    sats = [epoch.sats[i] for i in idx]
    pos = np.array([s.pos for s in sats], dtype=float)
    vel = np.array([s.vel for s in sats], dtype=float)
    rate = np.array([s.rate for s in sats], dtype=float)
    return np.array(idx), pos, vel, rate, np.array([s.cn0 for s in sats], dtype=float)


def los_enclosure(sat_pos: Array, x_box: Array) -> tuple[Array, Array]:
    """Interval unit vectors (m, 3) from every antenna position in ``x_box`` (3, 2) to each satellite,
    ``(s − x)/|s − x|``, rounded outward (a box hundreds of metres wide moves ``u`` by ~10⁻⁵)."""
    dlo = iv.down(sat_pos - x_box[None, :, 1])
    dhi = iv.up(sat_pos - x_box[None, :, 0])
    sq_lo, sq_hi = iv.sqr(dlo, dhi)
    n_lo, n_hi = iv.add(*iv.add(sq_lo[:, 0], sq_hi[:, 0], sq_lo[:, 1], sq_hi[:, 1]), sq_lo[:, 2], sq_hi[:, 2])
    n_lo, n_hi = iv.sqrt(n_lo, n_hi)
    return iv.div(dlo, dhi, n_lo[:, None], n_hi[:, None])


def _deepest_overlap(a: Array, b: Array) -> Array:
    """Per row of intervals ``[a, b]`` (k, m): the most of them that share a point (reached at some
    interval's left end)."""
    return ((a[:, None, :] <= a[:, :, None]) & (a[:, :, None] <= b[:, None, :])).sum(axis=2).max(axis=1)


def rate_constraints(
    sat_pos: Array, sat_vel: Array, rate: Array, lower: Array, upper: Array, x_box: Array
) -> Array:
    """The range rates as constraints on the velocity: (m, 4, 2) intervals ``[u_e], [u_n], [u_u], [K]``
    per satellite such that the drift is ``ḃ ∈ [K] + v·[u]`` for the antenna's velocity v (ENU):
    ``K = rate − v_s·u − [lower, upper]``, ``u`` enclosed over every antenna position in ``x_box``."""
    ulo, uhi = los_enclosure(sat_pos, x_box)
    k_lo, k_hi = rate.astype(float), rate.astype(float)
    for d in range(3):
        k_lo, k_hi = iv.sub(k_lo, k_hi, *iv.mul(sat_vel[:, d], sat_vel[:, d], ulo[:, d], uhi[:, d]))
    k_lo, k_hi = iv.sub(k_lo, k_hi, lower, upper)
    out = np.empty((rate.size, 4, 2))
    out[:, :3, 0], out[:, :3, 1] = ulo, uhi
    out[:, 3, 0], out[:, 3, 1] = k_lo, k_hi
    return out


def _consistent(constraints: Array, q: int, v: tuple[Array, ...]) -> Array:
    """For velocity boxes ``v`` = (ve_lo, ve_hi, vn_lo, vn_hi, vu_lo, vu_hi) (each (k,)): does a drift
    meet the intervals of at least m − q satellites?"""
    lo, hi = constraints[None, :, 3, 0], constraints[None, :, 3, 1]
    for d in range(3):
        plo, phi = iv.mul(
            v[2 * d][:, None], v[2 * d + 1][:, None], constraints[None, :, d, 0], constraints[None, :, d, 1]
        )
        lo, hi = iv.add(lo, hi, plo, phi)
    return _deepest_overlap(lo, hi) >= constraints.shape[0] - q


def velocity_domain(
    constraints: Array,
    q: int,
    v_up_max: float = 1.0,
    v_max: float = 50.0,
    eps: float = 0.25,
    max_boxes: int = 2048,
) -> Array:
    """The horizontal velocities (ve, vn) consistent with at least m − q of the rate ``constraints``
    (:func:`rate_constraints`; see the module): boxes (k, 2, 2), none when no velocity is (more than
    q errors outside their bounds); |ve|, |vn| ≤ ``v_max``, |vu| ≤ ``v_up_max``. Bisected down to
    ``eps`` (m/s); past ``max_boxes`` the undecided boxes are kept whole (coarser, never wrong)."""
    boxes = np.array([[[-v_max, v_max], [-v_max, v_max]]], dtype=float)
    if constraints.shape[0] - q < 1:
        return boxes
    done, kept = [], 0
    while boxes.shape[0]:
        up = np.full(boxes.shape[0], v_up_max)
        v = (boxes[:, 0, 0], boxes[:, 0, 1], boxes[:, 1, 0], boxes[:, 1, 1], -up, up)
        boxes = boxes[_consistent(constraints, q, v)]
        wide = (boxes[:, :, 1] - boxes[:, :, 0]).max(axis=1) > eps
        done.append(boxes[~wide])
        kept += int((~wide).sum())
        boxes = boxes[wide]
        if kept + 2 * boxes.shape[0] > max_boxes:
            done.append(boxes)
            break
        rows = np.arange(boxes.shape[0])
        dim = np.argmax(boxes[:, :, 1] - boxes[:, :, 0], axis=1)
        mid = 0.5 * (boxes[rows, dim, 0] + boxes[rows, dim, 1])
        left, right = boxes.copy(), boxes.copy()
        left[rows, dim, 1] = mid
        right[rows, dim, 0] = mid
        boxes = np.concatenate([left, right])
    return np.concatenate(done) if done else np.zeros((0, 2, 2))


def heading_mask(
    constraints: Array,
    q: int,
    slices: Array,
    speed_lo: float,
    speed_hi: float,
    lateral: float = 0.0,
    v_up_max: float = 1.0,
) -> Array:
    """For heading slices (n, 2): may the heading lie in the slice? True where the velocity
    ``[s]·(cos ψ, sin ψ)``, grown by ``lateral`` (m/s: a lever arm's |ω|·ℓ), s in [``speed_lo``,
    ``speed_hi``] (the odometry's speed; negative when reversing), |vu| ≤ ``v_up_max``, meets at
    least m − q of the rate ``constraints`` for one drift."""
    c_lo, c_hi = iv.cos(slices[:, 0], slices[:, 1])
    s_lo, s_hi = iv.sin(slices[:, 0], slices[:, 1])
    sp_lo, sp_hi = np.full(slices.shape[0], float(speed_lo)), np.full(slices.shape[0], float(speed_hi))
    e_lo, e_hi = iv.mul(sp_lo, sp_hi, c_lo, c_hi)
    n_lo, n_hi = iv.mul(sp_lo, sp_hi, s_lo, s_hi)
    up = np.full(slices.shape[0], v_up_max)
    v = (
        iv.down(e_lo - lateral),
        iv.up(e_hi + lateral),
        iv.down(n_lo - lateral),
        iv.up(n_hi + lateral),
        -up,
        up,
    )
    return _consistent(constraints, q, v)


def truth_velocity(table: TruthTable, t: float) -> Array | None:
    """The true velocity (ENU, m/s) at ``t``: the central difference of the truth's positions over
    ± TRUTH_VELOCITY_HALF_S (zero at a static point); None outside the truth."""
    if table.static:
        return np.zeros(3) if table.at(t) is not None else None
    a, b = table.at(t - TRUTH_VELOCITY_HALF_S), table.at(t + TRUTH_VELOCITY_HALF_S)
    if a is None or b is None:
        return None
    return (b - a) / (2 * TRUTH_VELOCITY_HALF_S)


def rate_residuals(epochs: Sequence[GnssEpoch], truth: Sequence[Truth]) -> Residuals:
    """The range-rate residuals (m/s) of every epoch with a true position and velocity (see the
    module), with each one's system, C/N0, elevation and time."""
    table = TruthTable(truth)
    parts = []
    for ep in epochs:
        idx, pos, vel, rate, cn0 = epoch_rates(ep)
        if idx.size < 3:
            continue
        x, v = table.at(ep.t), truth_velocity(table, ep.t)
        if x is None or v is None:
            continue
        d = pos - x
        r = np.linalg.norm(d, axis=1)
        u = d / r[:, None]
        raw = rate - ((vel - v[None, :]) * u).sum(axis=1)
        el = np.degrees(np.arcsin(d[:, 2] / r))
        system = np.array([ep.sats[i].prn[0] for i in idx])
        drift = epoch_clocks(raw, el, cn0, np.full(idx.size, "*")).get("*")
        if drift is None:
            continue
        parts.append(Residuals(list(system), cn0, el, raw - drift, np.full(idx.size, ep.t)))
    return Residuals.concat(parts)
