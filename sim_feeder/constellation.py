"""GPS satellites on Walker-like circular orbits, expressed in the local ENU frame of the city.

Walker T/P/F: P planes of T/P satellites, right ascensions 360°/P apart, in-plane spacing 360°·P/T,
phase offset F·360°/T between adjacent planes; inclination 55°, radius 26,560 km. Orbits are
propagated in an inertial frame and rotated into ECEF by the Earth's rotation, then into ENU at the
scenario's origin (WGS-84 geodetic → ECEF).
"""

from __future__ import annotations

import numpy as np

from sim_feeder.scenario import ConstellationConfig

OMEGA_EARTH = 7.2921151467e-5  # rad/s
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563


def geodetic_to_ecef(lat_deg: float, lon_deg: float, h: float) -> np.ndarray:
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    e2 = WGS84_F * (2.0 - WGS84_F)
    n = WGS84_A / np.sqrt(1.0 - e2 * np.sin(lat) ** 2)
    return np.array(
        [
            (n + h) * np.cos(lat) * np.cos(lon),
            (n + h) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - e2) + h) * np.sin(lat),
        ]
    )


def ecef_to_enu_matrix(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Rotation taking ECEF vectors to (east, north, up) at the given place."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


class Constellation:
    """Satellite positions in ENU (m) at any time (s since the scenario's start)."""

    def __init__(self, cfg: ConstellationConfig, origin: list[float]) -> None:
        self.cfg = cfg
        t = cfg.planes * cfg.per_plane
        raan = np.repeat(np.arange(cfg.planes) * 2.0 * np.pi / cfg.planes, cfg.per_plane)
        slot = np.tile(np.arange(cfg.per_plane), cfg.planes)
        plane = np.repeat(np.arange(cfg.planes), cfg.per_plane)
        self.raan = raan
        self.u0 = slot * 2.0 * np.pi / cfg.per_plane + plane * cfg.phasing * 2.0 * np.pi / t
        self.prns = [f"G{i + 1:02d}" for i in range(t)]
        self.origin_ecef = geodetic_to_ecef(*origin)
        self.rot = ecef_to_enu_matrix(origin[0], origin[1])

    def enu(self, t: float) -> np.ndarray:
        """(n_sats, 3) positions in the local ENU frame at time ``t``."""
        c = self.cfg
        tt = c.t0_s + t
        u = self.u0 + 2.0 * np.pi * tt / c.period_s
        inc = np.radians(c.inclination_deg)
        x_orb, y_orb = c.radius_m * np.cos(u), c.radius_m * np.sin(u)
        # inertial: rotate the orbit plane by the inclination, then by the right ascension
        xi = x_orb * np.cos(self.raan) - y_orb * np.cos(inc) * np.sin(self.raan)
        yi = x_orb * np.sin(self.raan) + y_orb * np.cos(inc) * np.cos(self.raan)
        zi = y_orb * np.sin(inc)
        th = OMEGA_EARTH * tt
        xe = xi * np.cos(th) + yi * np.sin(th)
        ye = -xi * np.sin(th) + yi * np.cos(th)
        ecef = np.column_stack([xe, ye, zi])
        return (ecef - self.origin_ecef) @ self.rot.T

    @staticmethod
    def elevation_azimuth(enu: np.ndarray, at: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Elevation and azimuth (rad, azimuth from north, clockwise) of satellites seen from ``at``."""
        d = enu - (0.0 if at is None else at)
        el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
        az = np.arctan2(d[:, 0], d[:, 1])
        return el, az
