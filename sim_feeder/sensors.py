"""Sensor models: GNSS visibility by ray casting, C/N0, pseudorange errors, and odometry errors.

Pseudorange (m) = geometric range + receiver clock bias b(t) (initial offset, drift, random walk)
+ white Gaussian noise of σ(C/N0) + a first-order Gauss-Markov part (σ_gm, τ ≈ 60 s) + an NLOS bias.

A satellite above the elevation mask is in line of sight when the ray from the antenna towards it
meets no building (trimesh ray casting). A blocked signal is either lost or, with the scenario's
probability, received as a reflection: a large positive bias and a weaker C/N0. Whether a reflection
exists depends on the satellite and on where the antenna is (one draw per cell of the ground), as
multipath does. Signals weaker than the tracking threshold are not published; the positioner applies
the 35 dB-Hz mask of the paper's receiver.

Odometry: v_meas = v·(1 + s) + n_v, ω_meas = ω + b_g + n_ω with a constant scale error s, a constant
gyro bias b_g and uniform noises, all bounded, so the bounds stated by the scenario always hold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.protocol.messages import GnssEpoch, Odometry, Satellite, Truth
from sim_feeder.city import City
from sim_feeder.constellation import Constellation
from sim_feeder.route import TruthTrack
from sim_feeder.scenario import OdometryConfig, Scenario

CN0_MASK = 35.0  # dB-Hz, the paper's receiver mask


@dataclass
class GnssDiagnostics:
    """Per published signal (one row each): what the simulator did, for tests and plots."""

    epoch: np.ndarray  # index of the epoch
    sat: np.ndarray  # index of the satellite
    los: np.ndarray  # bool: line of sight
    nlos_bias: np.ndarray  # m (0 in line of sight)
    white: np.ndarray  # m, the Gaussian white noise drawn
    white_sigma: np.ndarray  # m, its σ
    gm: np.ndarray  # m, the Gauss-Markov part
    clock: np.ndarray  # m, receiver clock bias
    cn0: np.ndarray
    blocked_above_mask: int  # signals above the mask that ray casting found blocked (published or not)


def _cell_draws(seed: int, sat: np.ndarray, ce: np.ndarray, cn: np.ndarray) -> np.ndarray:
    """Three uniforms per (satellite, ground cell), the same every time the pair comes back."""
    out = np.empty((sat.size, 3))
    for i, key in enumerate(zip(sat.tolist(), ce.tolist(), cn.tolist(), strict=True)):
        out[i] = np.random.default_rng([seed, 7, key[0], key[1] + 1_000_000, key[2] + 1_000_000]).random(3)
    return out


def simulate_gnss(
    scn: Scenario, city: City, truth: TruthTrack, rng: np.random.Generator
) -> tuple[list[GnssEpoch], GnssDiagnostics]:
    g = scn.gnss
    const = Constellation(scn.constellation, scn.city.origin)
    step = round(scn.odometry.rate_hz / g.rate_hz)
    idx = np.arange(0, truth.t.size, step)
    n_sat = len(const.prns)
    t_ep = truth.t[idx]
    ant = np.column_stack([truth.e[idx], truth.n[idx], truth.u[idx]])
    sats = np.stack([const.enu(t) for t in t_ep])  # (epochs, sats, 3)
    rel = sats - ant[:, None]
    rng_geo = np.linalg.norm(rel, axis=2)
    el = np.arctan2(rel[..., 2], np.hypot(rel[..., 0], rel[..., 1]))
    above = el > np.radians(scn.constellation.elevation_mask_deg)
    # line of sight: one ray per (epoch, satellite above the mask)
    ei, si = np.nonzero(above)
    dirs = rel[ei, si] / rng_geo[ei, si, None]
    blocked = np.zeros(above.shape, dtype=bool)
    if ei.size:
        blocked[ei, si] = city.buildings.ray.intersects_any(ant[ei] + dirs * 0.05, dirs)
    # C/N0 in line of sight, with a bounded noise (±2σ)
    noise = np.clip(rng.normal(0.0, g.cn0_noise, above.shape), -2 * g.cn0_noise, 2 * g.cn0_noise)
    cn0 = g.cn0_horizon + (g.cn0_zenith - g.cn0_horizon) * np.sin(np.maximum(el, 0.0)) + noise
    # reflections: per satellite and ground cell
    bi, bs = np.nonzero(above & blocked)
    ce = np.floor(ant[bi, 0] / g.nlos_cell_m).astype(int)
    cn = np.floor(ant[bi, 1] / g.nlos_cell_m).astype(int)
    draws = _cell_draws(scn.seed, bs, ce, cn)
    nlos = np.zeros(above.shape, dtype=bool)
    nlos_bias = np.zeros(above.shape)
    present = draws[:, 0] < g.nlos_probability
    nlos[bi[present], bs[present]] = True
    nlos_bias[bi, bs] = np.where(
        present, g.nlos_bias_m[0] + draws[:, 1] * (g.nlos_bias_m[1] - g.nlos_bias_m[0]), 0.0
    )
    loss = g.nlos_cn0_loss[0] + draws[:, 2] * (g.nlos_cn0_loss[1] - g.nlos_cn0_loss[0])
    cn0[bi, bs] -= loss
    tracked = above & (~blocked | nlos) & (cn0 >= g.cn0_track)
    for a, b in g.outages:  # a tunnel: nothing tracked
        tracked[(t_ep >= a) & (t_ep < b)] = False
    # errors
    white_sigma = g.sigma_at_45 * 10.0 ** ((45.0 - cn0) / 20.0)
    white = rng.normal(0.0, 1.0, above.shape) * white_sigma
    dt = 1.0 / g.rate_hz
    a = np.exp(-dt / g.gm_tau_s)
    gm = np.zeros(above.shape)
    state = rng.normal(0.0, g.gm_sigma_m, n_sat)
    kick = rng.normal(0.0, 1.0, above.shape)
    was = np.zeros(n_sat, dtype=bool)
    for k in range(above.shape[0]):
        fresh = tracked[k] & ~was  # a satellite that (re)appears starts from the stationary law
        state = np.where(
            fresh, kick[k] * g.gm_sigma_m, a * state + np.sqrt(1 - a * a) * g.gm_sigma_m * kick[k]
        )
        gm[k] = state
        was = tracked[k]
    b0 = rng.uniform(*g.clock_bias_m)
    drift = rng.uniform(*g.clock_drift_mps)
    walk = np.cumsum(rng.normal(0.0, g.clock_walk_mps * np.sqrt(dt), t_ep.size))
    clock = b0 + drift * t_ep + walk
    rho = rng_geo + clock[:, None] + white + gm + nlos_bias
    sigma = np.sqrt(white_sigma**2 + g.gm_sigma_m**2)
    epochs = []
    for k in range(t_ep.size):
        js = np.flatnonzero(tracked[k])
        epochs.append(
            GnssEpoch(
                t=float(t_ep[k]),
                sats=[
                    Satellite(
                        prn=const.prns[j],
                        pos=[float(x) for x in sats[k, j]],
                        rho=float(rho[k, j]),
                        sigma=float(sigma[k, j]),
                        cn0=float(np.clip(cn0[k, j], 0.0, 100.0)),
                    )
                    for j in js
                ],
            )
        )
    te, ts_ = np.nonzero(tracked)
    diag = GnssDiagnostics(
        epoch=te,
        sat=ts_,
        los=~blocked[te, ts_],
        nlos_bias=nlos_bias[te, ts_],
        white=white[te, ts_],
        white_sigma=white_sigma[te, ts_],
        gm=gm[te, ts_],
        clock=clock[te],
        cn0=cn0[te, ts_],
        blocked_above_mask=int((above & blocked).sum()),
    )
    return epochs, diag


def simulate_odometry(scn: Scenario, truth: TruthTrack, rng: np.random.Generator) -> list[Odometry]:
    return odometry_along(scn.odometry, truth, rng)


def odometry_along(o: OdometryConfig, truth: TruthTrack, rng: np.random.Generator) -> list[Odometry]:
    """Odometry of a true track with the errors of ``o``: a constant speed scale factor and gyro
    bias, uniform noise, all within the bounds ``o.bounds()`` states."""
    scale = rng.uniform(-o.speed_scale_max, o.speed_scale_max)
    bias = rng.uniform(-o.gyro_bias_max, o.gyro_bias_max)
    nv = rng.uniform(-o.speed_noise_max, o.speed_noise_max, truth.t.size)
    nw = rng.uniform(-o.gyro_noise_max, o.gyro_noise_max, truth.t.size)
    speed = truth.v * (1.0 + scale) + nv
    yaw = truth.w + bias + nw
    return [
        Odometry(t=float(t), speed=float(s), yaw_rate=float(w))
        for t, s, w in zip(truth.t, speed, yaw, strict=True)
    ]


def truth_messages(truth: TruthTrack) -> list[Truth]:
    heading = (truth.psi + np.pi) % (2.0 * np.pi) - np.pi
    return [
        Truth(t=float(t), e=float(e), n=float(n), u=float(u), heading=float(h), speed=float(v))
        for t, e, n, u, h, v in zip(truth.t, truth.e, truth.n, truth.u, heading, truth.v, strict=True)
    ]


def sats_in_use(epochs: list[GnssEpoch], mask: float = CN0_MASK) -> np.ndarray:
    """Number of satellites at or above the C/N0 mask in each epoch."""
    return np.array([sum(s.cn0 >= mask for s in ep.sats) for ep in epochs])
