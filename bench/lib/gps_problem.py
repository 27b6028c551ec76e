"""The benchmark problem of bench/sivia_gps.py: 4 satellites at 2.2e7 m and a plane through the truth."""

from __future__ import annotations

import numpy as np

AZ_EL_DEG = [(0.0, 60.0), (120.0, 30.0), (240.0, 45.0), (300.0, 15.0)]
TRUTH = np.array([12.3, -40.1, 1.5])
CLOCK_BIAS_M = 300.0
RHO_HALF_WIDTH = 4.0
PLANE_A = np.array([-0.01, 0.02, 1.0, 0.0])  # u − 0.01·e + 0.02·n ∈ c ± 0.05
PLANE_HALF_WIDTH = 0.05
X0 = np.array([[-100.0, 100.0], [-100.0, 100.0], [-10.0, 10.0], [-1e4, 1e4]])


def satellites(radius: float = 2.2e7) -> np.ndarray:
    az, el = np.radians(np.array(AZ_EL_DEG)).T
    return radius * np.column_stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])


def measurements() -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(sats, rho_lo, rho_hi, plane_lo, plane_hi) with the truth feasible."""
    sats = satellites()
    rho = np.linalg.norm(sats - TRUTH, axis=1) + CLOCK_BIAS_M
    c = float(PLANE_A[:3] @ TRUTH)
    return sats, rho - RHO_HALF_WIDTH, rho + RHO_HALF_WIDTH, c - PLANE_HALF_WIDTH, c + PLANE_HALF_WIDTH


def feasible_points(n: int, seed: int = 0) -> np.ndarray:
    """Points (e, n, u, b) that satisfy every constraint, by rejection around the solution set."""
    sats, rlo, rhi, plo, phi = measurements()
    rng = np.random.default_rng(seed)
    out = []
    while sum(len(o) for o in out) < n:
        k = 20000
        e = rng.uniform(0.0, 25.0, k)
        nn = rng.uniform(-55.0, -25.0, k)
        u = 0.01 * e - 0.02 * nn + rng.uniform(plo, phi, k)
        d = np.linalg.norm(sats[None] - np.column_stack([e, nn, u])[:, None], axis=2)
        b = rng.uniform(rlo[0], rhi[0], k) - d[:, 0]
        rho = d + b[:, None]
        # a small margin keeps float rounding of this check from calling an infeasible point feasible
        ok = ((rho >= rlo + 1e-6) & (rho <= rhi - 1e-6)).all(axis=1)
        ok &= (u - 0.01 * e + 0.02 * nn >= plo + 1e-9) & (u - 0.01 * e + 0.02 * nn <= phi - 1e-9)
        out.append(np.column_stack([e, nn, u, b])[ok])
    return np.concatenate(out)[:n]
