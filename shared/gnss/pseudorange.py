"""From raw code pseudoranges to the ``GnssEpoch`` the positioner reads (DESIGN §3): satellite
positions at emission time in a local ENU frame, pseudoranges corrected for the satellite clock (with
its relativistic term and group delay), the ionosphere (Klobuchar, IS-GPS-200 §20.3.3.5.2.5; scaled
to BeiDou B1I by the squared frequency ratio) and the troposphere (Saastamoinen with a standard
atmosphere, 1/sin(el) mapping), and a 1-σ per pseudorange from its elevation and C/N0.

What remains in a corrected pseudorange is the geometric range, the receiver clock bias and the
residual errors: multipath, reflections, the models' residuals. Also here: the plain weighted
least-squares single-point position (the baseline of the comparisons) on such epochs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.gnss.ephemeris import C, EphemerisError, satellite_motion, satellites_at_reception
from shared.gnss.geodesy import LocalFrame, ecef_to_geodetic, enu_rotation
from shared.gnss.rinex import Navigation, ObservationEpoch
from shared.protocol.messages import GnssEpoch, Satellite

Array = np.ndarray

F_L1, F_B1I = 1575.42e6, 1561.098e6


class PseudorangeConfig(BaseModel):
    """The correction and error models of the pseudoranges."""

    model_config = ConfigDict(extra="forbid")

    elevation_mask_deg: float = Field(10.0, ge=0.0, lt=90.0)
    sigma_a: float = Field(0.3, gt=0.0)  # m, elevation-independent part
    sigma_b: float = Field(0.3, ge=0.0)  # m, scaled by 1/sin(el)
    sigma_cn0: float = Field(1.6e4, ge=0.0)  # m²·Hz: the C/N0 term C·10^(−C/N0/10) (SIGMA-ε)
    iono_residual: float = Field(0.5, ge=0.0)  # share of the Klobuchar delay left (1-σ)
    tropo_sigma_zenith: float = Field(0.1, ge=0.0)  # m at the zenith, mapped
    default_cn0: float = 45.0  # dB-Hz reported when the file has none (RINEX 2 without S1)


def klobuchar(coef: Array, lat_deg: float, lon_deg: float, az: Array, el: Array, t_gps: float) -> Array:
    """Ionospheric L1 delay (m) of the broadcast model (IS-GPS-200 Fig. 20-4), per satellite."""
    alpha, beta = coef[:4], coef[4:]
    e = el / math.pi  # semicircles
    psi = 0.0137 / (e + 0.11) - 0.022
    phi_u, lam_u = lat_deg / 180.0, lon_deg / 180.0
    phi_i = np.clip(phi_u + psi * np.cos(az), -0.416, 0.416)
    lam_i = lam_u + psi * np.sin(az) / np.cos(phi_i * math.pi)
    phi_m = phi_i + 0.064 * np.cos((lam_i - 1.617) * math.pi)
    t = np.mod(4.32e4 * lam_i + t_gps, 86400.0)
    f = 1.0 + 16.0 * (0.53 - e) ** 3
    amp = np.maximum(sum(alpha[n] * phi_m**n for n in range(4)), 0.0)
    per = np.maximum(sum(beta[n] * phi_m**n for n in range(4)), 72000.0)
    x = 2 * math.pi * (t - 50400.0) / per
    delay = np.where(np.abs(x) < 1.57, f * (5e-9 + amp * (1 - x * x / 2 + x**4 / 24)), f * 5e-9)
    return C * delay


def saastamoinen(lat_deg: float, h_m: float, el: Array, humidity: float = 0.7) -> Array:
    """Tropospheric delay (m): Saastamoinen's zenith delay in a standard atmosphere at height ``h_m``,
    mapped by 1/sin(el) (as RTKLIB's ``tropmodel``)."""
    h = min(max(h_m, 0.0), 1e4)
    p = 1013.25 * (1 - 2.2557e-5 * h) ** 5.2568
    temp = 15.0 - 6.5e-3 * h + 273.16
    e = 6.108 * humidity * math.exp((17.15 * temp - 4684.0) / (temp - 38.45))
    z = math.pi / 2 - el
    trph = 0.0022768 * p / (1 - 0.00266 * math.cos(2 * math.radians(lat_deg)) - 0.00028 * h / 1e3) / np.cos(z)
    trpw = 0.002277 * (1255.0 / temp + 0.05) * e / np.cos(z)
    return trph + trpw


@dataclass
class CorrectedEpoch:
    """One epoch's satellites after the corrections (ECEF; arrays per satellite)."""

    t: float
    prns: list[str]
    sat_ecef: Array
    rho: Array  # corrected pseudorange (m): range + receiver clock + residual errors
    sigma: Array
    cn0: Array
    elevation: Array  # rad
    iono: Array
    tropo: Array
    #: the measured range rate (m/s) from the Doppler, the satellite's clock drift removed: −λ·D + c·ḋt_s
    #: (NaN where the file has no Doppler); and the satellites' velocities (ECEF, m/s); None without any
    rate: Array | None = None
    sat_vel: Array | None = None


def correct(
    ep: ObservationEpoch, nav: Navigation, rx_ecef: Array, config: PseudorangeConfig | None = None
) -> CorrectedEpoch:
    """Satellite positions and clocks, corrections and σ for the satellites above the mask, seen from
    ``rx_ecef`` (an approximate position: the Earth rotation, elevations and atmospheric delays depend
    on it only slowly). Satellites without usable ephemeris are left out."""
    cfg = config or PseudorangeConfig()
    lat, lon, h = (float(v) for v in ecef_to_geodetic(rx_ecef))
    rot = enu_rotation(lat, lon)
    prns, pos, rho, cn0, sysk, rate, vel = [], [], [], [], [], [], []
    with_doppler = ep.doppler is not None and bool(np.isfinite(ep.doppler).any())
    for system, eph in nav.ephemeris.items():
        idx = [i for i, p in enumerate(ep.prns) if p.startswith(system)]
        keep = []
        for i in idx:
            try:
                eph.select(ep.prns[i], ep.t)
                keep.append(i)
            except EphemerisError:
                continue
        if not keep:
            continue
        raw = ep.rho[keep]
        sat, dts, _ = satellites_at_reception(eph, [ep.prns[i] for i in keep], ep.t, raw, rx_ecef)
        prns += [ep.prns[i] for i in keep]
        pos.append(sat)
        rho.append(raw + C * dts)
        cn0.append(ep.cn0[keep])
        sysk += [system] * len(keep)
        if with_doppler:
            v, drift = satellite_motion(eph, [ep.prns[i] for i in keep], ep.t, raw, rx_ecef)
            wavelength = C / (F_B1I if system == "C" else F_L1)
            rate.append(-wavelength * ep.doppler[keep] + C * drift)  # type: ignore[index]
            vel.append(v)
    if not prns:
        return CorrectedEpoch(ep.t, [], np.zeros((0, 3)), *(np.zeros(0) for _ in range(6)))
    sat = np.vstack(pos)
    rho_c = np.concatenate(rho)
    cn = np.concatenate(cn0)
    d = (sat - rx_ecef) @ rot.T
    el = np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1))
    az = np.arctan2(d[:, 0], d[:, 1])
    iono = np.zeros(len(prns))
    if nav.klobuchar is not None:
        iono = klobuchar(nav.klobuchar, lat, lon, az, np.maximum(el, 0.0), ep.t % 604800.0)
        scale = np.array([(F_L1 / F_B1I) ** 2 if s == "C" else 1.0 for s in sysk])
        iono = iono * scale
    tropo = saastamoinen(lat, h, np.maximum(el, math.radians(1.0)))
    cn = np.where(np.isfinite(cn), cn, cfg.default_cn0)
    sin_el = np.maximum(np.sin(el), 0.05)
    var = (
        cfg.sigma_a**2
        + (cfg.sigma_b / sin_el) ** 2
        + cfg.sigma_cn0 * 10.0 ** (-cn / 10.0)
        + (cfg.iono_residual * iono) ** 2
        + (cfg.tropo_sigma_zenith / sin_el) ** 2
    )
    up = el >= math.radians(cfg.elevation_mask_deg)
    sel = np.flatnonzero(up)
    return CorrectedEpoch(
        ep.t,
        [prns[i] for i in sel],
        sat[sel],
        (rho_c - iono - tropo)[sel],
        np.sqrt(var)[sel],
        cn[sel],
        el[sel],
        iono[sel],
        tropo[sel],
        np.concatenate(rate)[sel] if with_doppler else None,
        np.vstack(vel)[sel] if with_doppler else None,
    )


def to_message(ce: CorrectedEpoch, frame: LocalFrame, t: float | None = None) -> GnssEpoch:
    """The epoch as the bus carries it: satellite positions in the local ENU frame."""
    enu = frame.to_enu(ce.sat_ecef) if ce.prns else np.zeros((0, 3))
    vel = ce.sat_vel @ frame.rot.T if ce.sat_vel is not None and ce.prns else None
    sats = []
    for i, p in enumerate(ce.prns):
        has_rate = vel is not None and ce.rate is not None and bool(np.isfinite(ce.rate[i]))
        sats.append(
            Satellite(
                prn=p,
                pos=[float(x) for x in enu[i]],
                rho=float(ce.rho[i]),
                sigma=float(ce.sigma[i]),
                cn0=float(min(max(ce.cn0[i], 0.0), 100.0)),
                rate=float(ce.rate[i]) if has_rate else None,  # type: ignore[index]
                vel=[float(x) for x in vel[i]] if has_rate else None,  # type: ignore[index]
            )
        )
    return GnssEpoch(t=ce.t if t is None else t, sats=sats)


def least_squares(
    sats: Array,
    rho: Array,
    sigma: Array,
    x0: Array,
    clock_of: Array | None = None,
    altitude: Callable[[float, float], float] | None = None,
    sigma_alt: float = 1.0,
    iters: int = 10,
    tol: float = 1e-4,
) -> tuple[Array, Array] | None:
    """Weighted least squares on (x, y, z, b₀, b₁, …) from pseudoranges ``rho`` of satellites at
    ``sats`` (m, 3) in one Cartesian frame (ECEF or local ENU), one receiver clock per value of
    ``clock_of`` (default: one for all), and optionally the height ``altitude(x, y)`` of a map as one
    more measurement of the third coordinate (ENU). (x, covariance), or None when the geometry is
    singular or the iteration does not settle; the clocks start from the median residuals at ``x0``."""
    m = sats.shape[0]
    clock_of = np.zeros(m, dtype=int) if clock_of is None else np.asarray(clock_of, dtype=int)
    k = int(clock_of.max()) + 1 if m else 1
    r0 = np.linalg.norm(sats - np.asarray(x0[:3], dtype=float), axis=1)
    clocks = [float(np.median((rho - r0)[clock_of == c])) if (clock_of == c).any() else 0.0 for c in range(k)]
    x = np.concatenate([np.asarray(x0[:3], dtype=float), clocks])
    rows = m + (altitude is not None)
    w = 1.0 / sigma**2 if altitude is None else np.concatenate([1.0 / sigma**2, [1.0 / sigma_alt**2]])
    for _ in range(iters):
        d = sats - x[:3]
        r = np.linalg.norm(d, axis=1)
        h = np.zeros((rows, 3 + k))
        h[:m, :3] = -d / r[:, None]
        h[np.arange(m), 3 + clock_of] = 1.0
        res = rho - (r + x[3 + clock_of])
        if altitude is not None:
            h[-1, 2] = 1.0
            res = np.concatenate([res, [altitude(x[0], x[1]) - x[2]]])
        hw = h.T * w
        try:
            cov = np.linalg.inv(hw @ h)
        except np.linalg.LinAlgError:
            return None
        dx = cov @ (hw @ res)
        x += dx
        if not np.isfinite(x).all():
            return None
        if np.linalg.norm(dx) < tol:
            return x, cov
    return None


def single_point(
    ce: CorrectedEpoch, x0: Array, systems: list[str] | None = None, iters: int = 10
) -> tuple[Array, Array, Array] | None:
    """Weighted least squares (:func:`least_squares`) on the corrected pseudoranges, one clock per
    constellation: (position ECEF, clock biases (m), residuals), or None (too few satellites, no
    convergence)."""
    systems = systems or sorted({p[0] for p in ce.prns})
    col = np.array([systems.index(p[0]) for p in ce.prns])
    if len(ce.prns) < 3 + len(systems):
        return None
    sol = least_squares(ce.sat_ecef, ce.rho, ce.sigma, np.asarray(x0, dtype=float), col, iters=iters)
    if sol is None:
        return None
    x = sol[0]
    res = ce.rho - (np.linalg.norm(ce.sat_ecef - x[:3], axis=1) + x[3 + col])
    return x[:3], x[3:], res


def epoch_least_squares(epoch: GnssEpoch, cn0_mask: float, x0: Array) -> tuple[Array, Array] | None:
    """Weighted least squares of one local-frame epoch (the point baseline of §VI): its satellites at
    or above ``cn0_mask`` (dB-Hz), one clock per constellation, no map. (e, n, u, clocks…), covariance;
    or None: too few satellites, a singular geometry, no convergence, or a solution 100 km or more
    from ``x0`` (a diverged iteration)."""
    sats = [s for s in epoch.sats if s.cn0 >= cn0_mask]
    systems = sorted({s.prn[0] for s in sats})
    if len(sats) < 3 + len(systems):
        return None
    clock_of = np.array([systems.index(s.prn[0]) for s in sats])
    sol = least_squares(
        np.array([s.pos for s in sats]),
        np.array([s.rho for s in sats]),
        np.array([s.sigma for s in sats]),
        np.asarray(x0, dtype=float),
        clock_of,
    )
    if sol is None or not np.linalg.norm(sol[0][:3] - np.asarray(x0[:3], dtype=float)) < 1e5:
        return None
    return sol
