"""Satellite positions and clocks from broadcast ephemeris: GPS (IS-GPS-200, Table 20-IV and
§20.3.3.3.3) and BeiDou (BDS-SIS-ICD-B1I 3.0, §5.2.4, including the GEO satellites' frame).

Times are absolute GPS time in seconds since 1980-01-06 00:00 (BDT = GPST − 14 s). Everything is
vectorized over satellites. :func:`satellites_at_reception` gives what a pseudorange needs: each
satellite's position at its signal's emission time, expressed in the ECEF frame of the reception
time (the Earth turned during the transit), and its clock offset (relativistic term included, group
delay removed for the single-frequency user).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Array = np.ndarray

C = 299_792_458.0
WEEK = 604_800.0
GPS_EPOCH = np.datetime64("1980-01-06T00:00:00", "ns")
BDT_WEEK0 = 1356  # BDT week 0 starts 2006-01-01 00:00:00 BDT = GPS week 1356 + 14 s
BDT_OFFSET = 14.0  # GPST − BDT (s)

SYSTEMS = {
    # GM (m³/s²), Earth rotation (rad/s), relativistic F (s/√m)
    "G": (3.986005e14, 7.2921151467e-5, -4.442807633e-10),
    "C": (3.986004418e14, 7.2921150e-5, -4.442807309e-10),
}


def is_beidou_geo(prn: str) -> bool:
    """BeiDou GEO satellites (C01–C05 and, BDS-3, C59–C63): their own orbit frame (ICD §5.2.4.12)."""
    if not prn.startswith("C"):
        return False
    k = int(prn[1:])
    return k <= 5 or 59 <= k <= 63


def gps_seconds(t: np.datetime64 | Array) -> Array:
    """Seconds since the GPS epoch of datetime64 values given in GPS time."""
    return (np.asarray(t, dtype="datetime64[ns]") - GPS_EPOCH).astype(np.int64) / 1e9


class EphemerisError(ValueError):
    """No usable ephemeris (unknown satellite, none within its fit interval, unhealthy)."""


@dataclass
class Ephemeris:
    """Broadcast records of one constellation, one row each (arrays of the same length)."""

    system: str
    prn: Array  # (n,) str
    toc: Array  # clock reference time, GPST s
    toe: Array  # ephemeris reference time, GPST s
    af0: Array
    af1: Array
    af2: Array
    tgd: Array  # group delay of the single-frequency signal (s): TGD (GPS L1), TGD1 (BeiDou B1I)
    sqrt_a: Array
    e: Array
    i0: Array
    omega0: Array
    omega: Array
    m0: Array
    delta_n: Array
    omega_dot: Array
    idot: Array
    cuc: Array
    cus: Array
    crc: Array
    crs: Array
    cic: Array
    cis: Array
    health: Array
    fit_s: float  # half of the fit interval: a record is used within ± this of its toe

    def select(self, prn: str, t: float) -> int:
        """Index of the healthy record of ``prn`` with the nearest toe, within its fit interval."""
        idx = np.flatnonzero((self.prn == prn) & (self.health == 0))
        if not idx.size:
            raise EphemerisError(f"no healthy ephemeris for {prn}")
        k = idx[np.argmin(np.abs(self.toe[idx] - t))]
        if abs(self.toe[k] - t) > self.fit_s:
            raise EphemerisError(f"no ephemeris for {prn} within {self.fit_s / 3600:g} h of t")
        return int(k)

    def clock(self, k: Array, t: Array) -> Array:
        """Satellite clock offset (s) at GPST ``t`` for records ``k``, without relativity or TGD."""
        dt = t - self.toc[k]
        return self.af0[k] + self.af1[k] * dt + self.af2[k] * dt * dt

    def orbit(self, k: Array, t: Array) -> tuple[Array, Array]:
        """ECEF position (…, 3) at GPST ``t`` (the ECEF frame of ``t``) and the eccentric anomaly."""
        gm, we, _ = SYSTEMS[self.system]
        a = self.sqrt_a[k] ** 2
        tk = t - self.toe[k]
        n = math.sqrt(gm) / (a * np.sqrt(a)) + self.delta_n[k]
        m = self.m0[k] + n * tk
        e = self.e[k]
        ea = m.copy()
        for _ in range(30):  # Kepler's equation
            nxt = m + e * np.sin(ea)
            if np.all(np.abs(nxt - ea) < 1e-14):
                ea = nxt
                break
            ea = nxt
        nu = np.arctan2(np.sqrt(1.0 - e * e) * np.sin(ea), np.cos(ea) - e)
        phi = nu + self.omega[k]
        s2, c2 = np.sin(2 * phi), np.cos(2 * phi)
        u = phi + self.cus[k] * s2 + self.cuc[k] * c2
        r = a * (1.0 - e * np.cos(ea)) + self.crs[k] * s2 + self.crc[k] * c2
        inc = self.i0[k] + self.idot[k] * tk + self.cis[k] * s2 + self.cic[k] * c2
        xp, yp = r * np.cos(u), r * np.sin(u)
        geo = np.array([self.system == "C" and is_beidou_geo(p) for p in np.atleast_1d(self.prn[k])])
        geo = geo.reshape(np.shape(tk))
        # MEO/IGSO (and GPS): the ascending node in the rotating frame
        om = self.omega0[k] + (self.omega_dot[k] - we) * tk - we * self.toe_sow(k)
        # GEO: the node in an inertial frame at toe, then rotated (−5° about x, Earth rotation about z)
        om_g = self.omega0[k] + self.omega_dot[k] * tk - we * self.toe_sow(k)
        om = np.where(geo, om_g, om)
        x = xp * np.cos(om) - yp * np.cos(inc) * np.sin(om)
        y = xp * np.sin(om) + yp * np.cos(inc) * np.cos(om)
        z = yp * np.sin(inc)
        pos = np.stack([x, y, z], axis=-1)
        if geo.any():
            f = math.radians(-5.0)
            zr = we * tk
            xg, yg, zg = x, y, z
            y1 = yg * math.cos(f) + zg * math.sin(f)
            z1 = -yg * math.sin(f) + zg * math.cos(f)
            x2 = xg * np.cos(zr) + y1 * np.sin(zr)
            y2 = -xg * np.sin(zr) + y1 * np.cos(zr)
            pos = np.where(geo[..., None], np.stack([x2, y2, z1], axis=-1), pos)
        return pos, ea

    def toe_sow(self, k: Array) -> Array:
        """toe in seconds of its own week (the node longitude's reference, in the system's time)."""
        t = self.toe[k] - (BDT_OFFSET if self.system == "C" else 0.0)
        return np.mod(t, WEEK)


def satellites_at_reception(
    eph: Ephemeris, prns: list[str], t_rx: float, rho: Array, rx_ecef: Array | None = None
) -> tuple[Array, Array, Array]:
    """For satellites ``prns`` seen at receiver time ``t_rx`` (GPST s) with pseudoranges ``rho``:
    (positions (m, 3) at emission time in the ECEF frame of reception, clock offsets (s) including the
    relativistic term and minus the group delay, record indices). ``rx_ecef``: an approximate receiver
    position for the transit time of the Earth-rotation correction (the pseudorange's otherwise)."""
    _, we, frel = SYSTEMS[eph.system]
    k = np.array([eph.select(p, t_rx) for p in prns], dtype=np.int64)
    t_tx = t_rx - rho / C  # emission time by the satellite's clock
    for _ in range(2):  # the clock offset moves the emission time by up to a millisecond
        t_tx = t_rx - rho / C - eph.clock(k, t_tx)
    pos, ea = eph.orbit(k, t_tx)
    dt_rel = frel * eph.e[k] * eph.sqrt_a[k] * np.sin(ea)
    dts = eph.clock(k, t_tx) + dt_rel - eph.tgd[k]
    if rx_ecef is None:
        tau = rho / C
    else:
        tau = np.linalg.norm(pos - rx_ecef, axis=1) / C
        for _ in range(2):
            rot = rotate_z(pos, we * tau)
            tau = np.linalg.norm(rot - rx_ecef, axis=1) / C
    return rotate_z(pos, we * tau), dts, k


def satellite_motion(
    eph: Ephemeris, prns: list[str], t_rx: float, rho: Array, rx_ecef: Array, h: float = 0.05
) -> tuple[Array, Array]:
    """Velocities (m/s, (m, 3)) and clock drifts (s/s) of satellites ``prns`` at their emission time,
    in the ECEF frame of reception as :func:`satellites_at_reception` gives their positions: central
    differences of the broadcast orbit and clock over ± ``h`` s (the truncation error is below
    10⁻³ m/s at h = 0.05 s: a GNSS orbit's acceleration is under 1 m/s²)."""
    _, we, _ = SYSTEMS[eph.system]
    k = np.array([eph.select(p, t_rx) for p in prns], dtype=np.int64)
    t_tx = t_rx - rho / C
    for _ in range(2):
        t_tx = t_rx - rho / C - eph.clock(k, t_tx)
    (p1, _), (p0, _) = eph.orbit(k, t_tx + h), eph.orbit(k, t_tx - h)
    pos, _ = eph.orbit(k, t_tx)
    tau = np.linalg.norm(pos - rx_ecef, axis=1) / C
    vel = rotate_z((p1 - p0) / (2 * h), we * tau)
    drift = (eph.clock(k, t_tx + h) - eph.clock(k, t_tx - h)) / (2 * h)
    return vel, drift


def rotate_z(pos: Array, angle: Array) -> Array:
    """Positions in the ECEF frame of ``angle / ω_E`` later (the Earth has turned east by ``angle``)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * pos[:, 0] + s * pos[:, 1], -s * pos[:, 0] + c * pos[:, 1], pos[:, 2]], axis=-1)


def ephemeris_from_georinex(nav) -> dict[str, Ephemeris]:
    """The GPS and BeiDou records of a navigation file read by ``georinex.load``."""
    out: dict[str, Ephemeris] = {}
    svs = np.asarray(nav.sv.values).astype(str)
    times = np.asarray(nav.time.values)
    for system in ("G", "C"):
        cols = [j for j, s in enumerate(svs) if s.startswith(system)]
        if not cols:
            continue
        sub = nav.isel(sv=cols)

        def field(name: str, sub=sub) -> Array:
            return np.asarray(sub[name].values, dtype=float)

        sqrt_a = field("sqrtA")
        ok = np.isfinite(sqrt_a)
        ti, si = np.nonzero(ok)
        prn = np.array([p.split("_")[0] for p in np.asarray(svs[cols])[si]])  # georinex: C01_1 is C01
        toc = gps_seconds(times[ti]) + (BDT_OFFSET if system == "C" else 0.0)
        if system == "G":
            week, tgd = field("GPSWeek")[ok], field("TGD")[ok]
            toe = week * WEEK + field("Toe")[ok]
            fit = 2 * 3600.0
        else:
            week, tgd = field("BDTWeek")[ok], field("TGD1")[ok]
            toe = (week + BDT_WEEK0) * WEEK + field("Toe")[ok] + BDT_OFFSET
            fit = 3600.0
        # a week number that is the transmission's, not the toe's: toe within half a week of toc
        toe = toe + WEEK * np.round((toc - toe) / WEEK)
        health = field("health")[ok] if system == "G" else field("SatH1")[ok]
        out[system] = Ephemeris(
            system=system,
            prn=prn,
            toc=toc,
            toe=toe,
            af0=field("SVclockBias")[ok],
            af1=field("SVclockDrift")[ok],
            af2=field("SVclockDriftRate")[ok],
            tgd=np.nan_to_num(tgd),
            sqrt_a=sqrt_a[ok],
            e=field("Eccentricity")[ok],
            i0=field("Io")[ok],
            omega0=field("Omega0")[ok],
            omega=field("omega")[ok],
            m0=field("M0")[ok],
            delta_n=field("DeltaN")[ok],
            omega_dot=field("OmegaDot")[ok],
            idot=field("IDOT")[ok],
            cuc=field("Cuc")[ok],
            cus=field("Cus")[ok],
            crc=field("Crc")[ok],
            crs=field("Crs")[ok],
            cic=field("Cic")[ok],
            cis=field("Cis")[ok],
            health=np.nan_to_num(health),
            fit_s=fit,
        )
    return out
