"""WGS-84 frames: ECEF ↔ geodetic (latitude, longitude, ellipsoidal height) ↔ local ENU at an origin.

Vectorized over a leading axis. The geodetic inverse is Bowring's closed form refined by two
fixed-point iterations (sub-millimetre anywhere near the Earth's surface).
"""

from __future__ import annotations

import math

import numpy as np

Array = np.ndarray

A = 6378137.0  # WGS-84 semi-major axis (m)
F = 1.0 / 298.257223563
E2 = F * (2.0 - F)  # first eccentricity squared
B = A * (1.0 - F)


def geodetic_to_ecef(lat_deg: Array | float, lon_deg: Array | float, h: Array | float) -> Array:
    """ECEF (…, 3) of geodetic coordinates (degrees, metres above the ellipsoid)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    h = np.asarray(h, dtype=float)
    n = A / np.sqrt(1.0 - E2 * np.sin(lat) ** 2)
    return np.stack(
        [
            (n + h) * np.cos(lat) * np.cos(lon),
            (n + h) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - E2) + h) * np.sin(lat),
        ],
        axis=-1,
    )


def ecef_to_geodetic(xyz: Array) -> tuple[Array, Array, Array]:
    """(latitude °, longitude °, height m) of ECEF points (…, 3)."""
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    ep2 = (A * A - B * B) / (B * B)
    theta = np.arctan2(z * A, p * B)
    lat = np.arctan2(z + ep2 * B * np.sin(theta) ** 3, p - E2 * A * np.cos(theta) ** 3)
    for _ in range(2):
        n = A / np.sqrt(1.0 - E2 * np.sin(lat) ** 2)
        h = p / np.maximum(np.cos(lat), 1e-12) - n
        lat = np.arctan2(z, p * (1.0 - E2 * n / (n + h)))
    n = A / np.sqrt(1.0 - E2 * np.sin(lat) ** 2)
    h = np.where(np.abs(np.cos(lat)) > 1e-9, p / np.maximum(np.cos(lat), 1e-12) - n, np.abs(z) - B)
    return np.degrees(lat), np.degrees(np.arctan2(y, x)), h


def enu_rotation(lat_deg: float, lon_deg: float) -> Array:
    """Rows: the east, north and up unit vectors at a geodetic point, in ECEF."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


class LocalFrame:
    """A local ENU frame at an origin (ECEF); ``to_enu``/``to_ecef`` convert points (…, 3)."""

    def __init__(self, origin_ecef: Array) -> None:
        self.origin = np.asarray(origin_ecef, dtype=float).reshape(3)
        lat, lon, h = ecef_to_geodetic(self.origin)
        self.lat, self.lon, self.h = float(lat), float(lon), float(h)
        self.rot = enu_rotation(self.lat, self.lon)

    @classmethod
    def at_geodetic(cls, lat_deg: float, lon_deg: float, h: float) -> LocalFrame:
        return cls(geodetic_to_ecef(lat_deg, lon_deg, h))

    def to_enu(self, xyz: Array) -> Array:
        return (np.asarray(xyz, dtype=float) - self.origin) @ self.rot.T

    def to_ecef(self, enu: Array) -> Array:
        return np.asarray(enu, dtype=float) @ self.rot + self.origin

    def azimuth_elevation(self, sat_ecef: Array, rx_ecef: Array) -> tuple[Array, Array]:
        """Azimuth and elevation (rad) of satellites seen from a receiver (both ECEF)."""
        lat, lon, _ = ecef_to_geodetic(rx_ecef)
        d = (np.asarray(sat_ecef, dtype=float) - rx_ecef) @ enu_rotation(float(lat), float(lon)).T
        rng = np.linalg.norm(d, axis=-1)
        return np.arctan2(d[..., 0], d[..., 1]), np.arcsin(d[..., 2] / rng)
