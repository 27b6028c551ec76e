"""The constrained particle filter (CPF) of PAPER §II-C, Alg. 1: the Bayesian baseline.

Each particle is a pose (e, n, ψ) with more states: a horizontal GPS bias (β_e, β_n), the
first-order autoregressive shaping filter of correlated GPS errors (correlation time 60 s, drawn
afresh whenever the set of satellites in use changes), and a gyro bias and a speed scale factor
drawn once within the stated odometry bounds. Per odometry sample (Alg. 1):

1. every particle moves by the evolution model of Eq. (1) with noisy odometry (line 2);
2. with ≥ 3 satellites over the C/N0 mask, a least-squares GPS position — the map altitude entering
   as a measurement [21] — weighs particles by a Gaussian likelihood of ``x_GPS − (p + β)``
   (lines 3–6); the LS covariance is split into a white part and the shaping filter's stationary
   part;
3. the trapezoidal map likelihood — 1 on the drivable footprint, tapering linearly to 0 at 50 cm
   off it — weighs every particle, so that particles off the road die (line 7);
4. normalisation, systematic resampling when the effective sample size drops under a share of N
   (lines 9–10) with roughening (Gordon et al. 1993: a jitter of K·(spread)·N^(−1/3) per axis), so
   that resampled copies do not stay identical; mean, covariance and the ±k·σ confidence bounds
   (line 11, §VII-C: k = 3.29).

It is a baseline: nothing here is guaranteed. When every particle has died, the filter starts again
from the next GPS position and says ``initializing`` meanwhile; when the GPS positions stay far from
every particle (``restart_after`` fixes in a row beyond ``restart_mahalanobis``), it starts again
from the GPS position (a safeguard of common practice, not in Alg. 1).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.gnss.error_model import ErrorModel, debiased_epoch
from shared.gnss.pseudorange import least_squares
from shared.map.drivable import DrivableMap
from shared.map.raster import rasterize
from shared.protocol.messages import GnssEpoch, Odometry, PoseDomain, ProtectionLevels

Array = np.ndarray


class CpfConfig(BaseModel):
    """Settings of the constrained particle filter (defaults: PAPER §II-C and §VII-C)."""

    model_config = ConfigDict(extra="forbid")

    particles: int = Field(3000, ge=10, le=1_000_000)
    cn0_mask: float = 35.0  # dB-Hz, as for the positioner (§VII-A)
    min_sats: int = Field(3, ge=3)  # Alg. 1 line 3
    ar_tau_s: float = Field(60.0, gt=0.0)  # correlation time of the shaping filter
    ar_share: float = Field(0.5, ge=0.0, lt=1.0)  # share of the LS covariance that is correlated
    map_taper_m: float = Field(0.5, gt=0.0)  # the trapezoid: 1 on the road → 0 this far off it
    map_cell_m: float = Field(0.1, gt=0.0)  # resolution of the road distance grid
    altitude_sigma_m: float = Field(0.5, gt=0.0)  # the map altitude as a measurement
    resample_below: float = Field(0.5, gt=0.0, le=1.0)  # resample when ESS < this × N
    roughening: float = Field(1.0, ge=0.0)  # K of the post-resampling jitter (see the README: sensitive)
    k_sigma: float = Field(3.29, gt=0.0)  # ±k·σ bounds: 3.29σ ↔ a two-sided 10⁻³ risk per axis
    init_spread: float = Field(3.0, gt=0.0)  # initial particles: the LS fix ± this × its σ
    max_pdop: float = Field(30.0, gt=0.0)  # a worse geometry is not used
    restart_mahalanobis: float = Field(100.0, gt=0.0)  # a GPS fix this far from every particle …
    restart_after: int = Field(5, ge=1)  # … this many times in a row: start again from the GPS
    robust_mode_s: float = 1.0  # mode robust while the last GPS update is this recent
    degraded_after_s: float = 3.0
    seed: int = 0

    @property
    def risk(self) -> float:
        """Risk of the horizontal k·σ ellipse, the domain the CPF is scored on (χ² with 2 degrees of
        freedom: exp(−k²/2), 4.5·10⁻³ for k = 3.29; ±k·σ on one axis alone would be 10⁻³)."""
        return math.exp(-0.5 * self.k_sigma**2)


# ---------------------------------------------------------------------------------------------------
# the map: a distance grid for the trapezoidal likelihood, and the altitude for the GPS solver


@numba.njit(cache=True)
def _distance_grid(occ: Array, reach: int, cell: float) -> Array:  # pragma: no cover (compiled)
    """Distance (m) from each cell centre to the nearest occupied cell's square, up to ``reach``
    cells (inf beyond); 0 on occupied cells."""
    nx, ny = occ.shape
    d = np.full((nx, ny), np.inf, dtype=np.float32)
    for i in range(nx):
        for j in range(ny):
            if not occ[i, j]:
                continue
            d[i, j] = 0.0
            for di in range(-reach, reach + 1):
                ii = i + di
                if ii < 0 or ii >= nx:
                    continue
                for dj in range(-reach, reach + 1):
                    jj = j + dj
                    if jj < 0 or jj >= ny or occ[ii, jj]:
                        continue
                    gx = max(abs(di) - 0.5, 0.0) * cell
                    gy = max(abs(dj) - 0.5, 0.0) * cell
                    g = math.sqrt(gx * gx + gy * gy)
                    if g < d[ii, jj]:
                        d[ii, jj] = g
    return d


class RoadLikelihood:
    """The trapezoidal map likelihood of Alg. 1 line 7 on a grid of distances to the footprint (of
    ``cell`` m, or coarser where the map would need more than ``MAX_CELLS`` cells)."""

    MAX_CELLS = 20_000_000

    def __init__(self, drivable: DrivableMap, taper_m: float = 0.5, cell: float = 0.1) -> None:
        b = drivable.bounds[:2]
        pad = taper_m + 2 * cell
        self.x0, self.y0, self.cell, self.taper = b[0, 0] - pad, b[1, 0] - pad, cell, taper_m
        area = (b[0, 1] - b[0, 0] + 2 * pad) * (b[1, 1] - b[1, 0] + 2 * pad)
        cell = max(cell, math.sqrt(area / self.MAX_CELLS))  # a large map: a coarser grid
        self.cell = cell
        nx = math.ceil((b[0, 1] + pad - self.x0) / cell)
        ny = math.ceil((b[1, 1] + pad - self.y0) / cell)
        tri = np.ascontiguousarray(drivable.tri[:, :, :2])
        occ = rasterize(tri, self.x0, self.y0, cell, nx, ny, 0.0)
        self.dist = _distance_grid(occ, math.ceil(taper_m / cell) + 1, cell)

    def distance(self, e: Array, n: Array) -> Array:
        """Distance (m) of points to the drivable footprint (inf off the grid or far off)."""
        i = np.floor((e - self.x0) / self.cell)
        j = np.floor((n - self.y0) / self.cell)
        nx, ny = self.dist.shape
        ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        out = np.full(e.shape, np.inf)
        out[ok] = self.dist[i[ok].astype(np.int64), j[ok].astype(np.int64)]
        return out

    def __call__(self, e: Array, n: Array) -> Array:
        """1 on the road, linearly down to 0 at ``taper`` off it, 0 farther."""
        return np.clip(1.0 - self.distance(e, n) / self.taper, 0.0, 1.0)


class MapAltitude:
    """The drivable surface's height at a horizontal point: the facet under it, else the nearest."""

    def __init__(self, drivable: DrivableMap) -> None:
        self.map = drivable
        self.centroid = drivable.tri.mean(axis=1)

    def __call__(self, e: float, n: float) -> float:
        tri = self.map.tri
        box = np.array([[[e - 0.5, e + 0.5], [n - 0.5, n + 0.5]]])
        for f in self.map.extract_facets(box)[0]:
            a, b, c = tri[f]
            den = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
            if den == 0.0:
                continue
            wa = ((b[1] - c[1]) * (e - c[0]) + (c[0] - b[0]) * (n - c[1])) / den
            wb = ((c[1] - a[1]) * (e - c[0]) + (a[0] - c[0]) * (n - c[1])) / den
            wc = 1.0 - wa - wb
            if min(wa, wb, wc) >= -1e-9:
                return float(wa * a[2] + wb * b[2] + wc * c[2])
        k = int(np.argmin((self.centroid[:, 0] - e) ** 2 + (self.centroid[:, 1] - n) ** 2))
        return float(self.centroid[k, 2])


# ---------------------------------------------------------------------------------------------------
# the filter


class ConstrainedParticleFilter:
    """Alg. 1: ``on_odometry`` moves and weighs the particles and returns a pose; ``on_epoch`` brings
    the GPS likelihood of the next sample (or starts the filter)."""

    def __init__(
        self,
        bounds: dict[str, float],
        drivable: DrivableMap,
        config: CpfConfig | None = None,
        error_model: ErrorModel | None = None,
    ) -> None:
        """``error_model``: pseudoranges debiased and weighted by its bounds (else their stated σ)."""
        self.config = cfg = config or CpfConfig()
        self.error_model = error_model
        self.bounds = dict(bounds)
        self.road = RoadLikelihood(drivable, cfg.map_taper_m, cfg.map_cell_m)
        self.altitude = MapAltitude(drivable)
        self.centre = drivable.bounds.mean(axis=1)
        self.rng = np.random.default_rng(cfg.seed)
        self.x: Array | None = None  # (N, 7): e, n, ψ, β_e, β_n, gyro bias, speed scale
        self.w: Array | None = None
        self.t: float | None = None  # time of the particles
        self.last_odo: Odometry | None = None
        self.last_gps_t: float | None = None
        self.prns: frozenset[str] = frozenset()
        self.gps_x = self.centre.copy()  # the solver's next initial guess (its clocks start afresh)
        self.counts = {
            "gps_updates": 0,
            "gps_skipped": 0,
            "resampled": 0,
            "lost": 0,
            "starts": 0,
            "restarts": 0,
        }
        self.far = 0  # consecutive GPS fixes far from every particle

    def reset(self) -> None:
        """Start again from the next GPS fix: the data clock changed."""
        self.x = self.w = None
        self.t = self.last_odo = self.last_gps_t = None
        self.far = 0

    # -- GPS ------------------------------------------------------------------------------------------
    def gps_fix(self, epoch: GnssEpoch) -> tuple[Array, Array, frozenset[str]] | None:
        """The GPS solver of Alg. 1 line 4: (e, n), its 2×2 covariance and the PRNs used, or None
        (< min_sats, bad geometry); weighted least squares with the map altitude as a measurement."""
        cfg = self.config
        if self.error_model is not None:
            epoch = debiased_epoch(epoch, self.error_model)
        sats = [s for s in epoch.sats if s.cn0 >= cfg.cn0_mask]
        if len(sats) < cfg.min_sats:
            return None
        pos = np.array([s.pos for s in sats], dtype=float)
        rho = np.array([s.rho for s in sats])
        sig = np.array([s.sigma for s in sats])
        systems = sorted({s.prn[0] for s in sats})
        clock_of = np.array([systems.index(s.prn[0]) for s in sats])
        if len(sats) < cfg.min_sats + len(systems) - 1:  # a clock per system: one more unknown each
            return None
        sol = least_squares(
            pos, rho, sig, self.gps_x, clock_of, self.altitude, cfg.altitude_sigma_m, tol=1e-3
        )
        if sol is None:
            return None
        x, cov = sol
        if math.sqrt(max(np.trace(cov[:3, :3]), 0.0)) / float(np.mean(sig)) > cfg.max_pdop:
            return None
        self.gps_x = x[:3]
        return x[:2], cov[:2, :2], frozenset(s.prn for s in sats)

    def on_epoch(self, epoch: GnssEpoch) -> bool:
        """Weigh (or start) the particles with this epoch's GPS position; False when it gives none."""
        fix = self.gps_fix(epoch)
        if fix is None:
            self.counts["gps_skipped"] += 1
            return False
        z, cov, prns = fix
        if self.x is None:
            return self._start(epoch.t, z, cov, prns)
        cfg = self.config
        assert self.w is not None
        x = self.x
        chol_c = np.linalg.cholesky(cfg.ar_share * cov + 1e-9 * np.eye(2))
        n = x.shape[0]
        if prns != self.prns:  # a new satellite set: the correlated error starts afresh
            x[:, 3:5] = self.rng.standard_normal((n, 2)) @ chol_c.T
        else:
            last = epoch.t if self.last_gps_t is None else self.last_gps_t
            a = math.exp(-(epoch.t - last) / cfg.ar_tau_s)
            x[:, 3:5] = a * x[:, 3:5] + math.sqrt(1.0 - a * a) * (self.rng.standard_normal((n, 2)) @ chol_c.T)
        white = (1.0 - cfg.ar_share) * cov
        d = z - (x[:, :2] + x[:, 3:5])
        m = np.einsum("ki,ij,kj->k", d, np.linalg.inv(white), d)
        self.far = self.far + 1 if m.min() > cfg.restart_mahalanobis else 0
        if self.far >= cfg.restart_after:  # the cloud lost the GPS for good: not in Alg. 1, a safeguard
            self.counts["restarts"] += 1
            self.x = None
            return self._start(epoch.t, z, cov, prns)
        self.w = self.w * np.exp(-0.5 * (m - m.min()))  # a common factor: normalised below
        self.prns, self.last_gps_t = prns, epoch.t
        self.counts["gps_updates"] += 1
        self._normalise()
        return True

    def _start(self, t: float, z: Array, cov: Array, prns: frozenset[str]) -> bool:
        """Particles around the GPS position, on the road, any heading (Alg. 1 initialisation)."""
        cfg = self.config
        n = cfg.particles
        spread = np.linalg.cholesky(cfg.init_spread**2 * cov + 4.0 * np.eye(2))
        kept = np.empty((0, 2))
        for _ in range(20):  # draw until N particles lie on the road
            cand = z + self.rng.standard_normal((4 * n, 2)) @ spread.T
            kept = np.vstack([kept, cand[self.road(cand[:, 0], cand[:, 1]) > 0.0]])
            if kept.shape[0] >= n:
                break
        if kept.shape[0] < n:
            self.counts["gps_skipped"] += 1
            return False
        x = np.zeros((n, 7))
        x[:, :2] = kept[:n]
        x[:, 2] = self.rng.uniform(-math.pi, math.pi, n)
        chol_c = np.linalg.cholesky(cfg.ar_share * cov + 1e-9 * np.eye(2))
        x[:, 3:5] = self.rng.standard_normal((n, 2)) @ chol_c.T
        x[:, 5] = self.rng.uniform(-self.bounds["dw"], self.bounds["dw"], n)
        x[:, 6] = self.rng.uniform(-self.bounds["dv_rel"], self.bounds["dv_rel"], n)
        self.x, self.w = x, np.full(n, 1.0 / n)
        self.t, self.prns, self.last_gps_t = t, prns, t
        self.far = 0
        self.counts["starts"] += 1
        return True

    # -- odometry -------------------------------------------------------------------------------------
    def on_odometry(self, odo: Odometry) -> PoseDomain:
        """Move every particle to ``odo.t`` (Eq. 1, noisy odometry), weigh it by the map, resample."""
        prev, self.last_odo = self.last_odo, odo
        if self.x is None or self.t is None:
            return self.pose(odo.t)
        if prev is not None and odo.t > self.t:
            self._move(odo.t - self.t, prev.speed, prev.yaw_rate)
            self.t = odo.t
        assert self.w is not None
        self.w = self.w * self.road(self.x[:, 0], self.x[:, 1])
        self._normalise()  # when every particle died, the pose says initializing
        return self.pose(odo.t)

    def _move(self, dt: float, v: float, omega: float) -> None:
        """Eq. (1) with the measured speed and yaw rate plus noise within the stated bounds."""
        b = self.bounds
        x = self.x
        assert x is not None
        n = x.shape[0]
        vi = v * (1.0 + x[:, 6]) + 0.5 * b["dv_abs"] * self.rng.standard_normal(n)  # the bound as 2σ
        wi = omega - x[:, 5] + 0.25 * b["dw"] * self.rng.standard_normal(n)
        x[:, 0] += vi * dt * np.cos(x[:, 2])  # Eq. (1): along ψ_k, then ψ turns by ω·dt
        x[:, 1] += vi * dt * np.sin(x[:, 2])
        x[:, 2] = np.remainder(x[:, 2] + wi * dt + math.pi, 2 * math.pi) - math.pi

    def _normalise(self) -> bool:
        """Normalise; resample when the ESS is low. False (and the filter restarts) when all died."""
        assert self.w is not None and self.x is not None
        total = float(self.w.sum())
        if not (total > 0.0 and math.isfinite(total)):
            self.counts["lost"] += 1
            self.x, self.w, self.t = None, None, None
            return False
        self.w /= total
        n = self.w.shape[0]
        if 1.0 / float(np.sum(self.w**2)) < self.config.resample_below * n:
            u = (self.rng.random() + np.arange(n)) / n
            idx = np.minimum(np.searchsorted(np.cumsum(self.w), u), n - 1)
            x = self.x[idx]
            k = self.config.roughening * n ** (-1.0 / 3.0)
            if k > 0.0:
                # the heading's spread around its circular mean (a cloud across ±π is not 2π wide)
                c = math.atan2(float(np.mean(np.sin(x[:, 2]))), float(np.mean(np.cos(x[:, 2]))))
                dpsi = np.remainder(x[:, 2] - c + math.pi, 2 * math.pi) - math.pi
                spread = np.array([np.ptp(x[:, 0]), np.ptp(x[:, 1]), np.ptp(dpsi)])
                x[:, :3] += self.rng.standard_normal((n, 3)) * (k * spread)
                x[:, 2] = np.remainder(x[:, 2] + math.pi, 2 * math.pi) - math.pi
            self.x = x
            self.w = np.full(n, 1.0 / n)
            self.counts["resampled"] += 1
        return True

    # -- output ---------------------------------------------------------------------------------------
    def estimate(self) -> tuple[Array, Array]:
        """Weighted mean (e, n, ψ — circular) and covariance (3×3) of the particles (Alg. 1 line 11)."""
        assert self.x is not None and self.w is not None
        x, w = self.x, self.w
        psi = math.atan2(float(w @ np.sin(x[:, 2])), float(w @ np.cos(x[:, 2])))
        mean = np.array([w @ x[:, 0], w @ x[:, 1], psi])
        d = x[:, :3] - mean
        d[:, 2] = np.remainder(d[:, 2] + math.pi, 2 * math.pi) - math.pi
        cov = (d.T * w) @ d
        return mean, cov

    def pose(self, t: float) -> PoseDomain:
        """The filter's ``cpf/pose``: the mean, the ±k·σ box, its covariance and protection levels."""
        cfg = self.config
        if self.x is None:
            return PoseDomain(t=t, source="cpf", mode="initializing", boxes=np.zeros((0, 6)), R=1.0)
        mean, cov = self.estimate()
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        box = np.stack([mean - cfg.k_sigma * sd, mean + cfg.k_sigma * sd], axis=-1)
        lam = np.linalg.eigvalsh(cov[:2, :2])
        c, s = math.cos(mean[2]), math.sin(mean[2])
        along = math.sqrt(max(c * c * cov[0, 0] + 2 * c * s * cov[0, 1] + s * s * cov[1, 1], 0.0))
        cross = math.sqrt(max(s * s * cov[0, 0] - 2 * c * s * cov[0, 1] + c * c * cov[1, 1], 0.0))
        age = t - (self.last_gps_t if self.last_gps_t is not None else t)
        mode = "robust" if age <= cfg.robust_mode_s else "predicting"
        if age > cfg.degraded_after_s:
            mode = "degraded"
        return PoseDomain(
            t=t,
            source="cpf",
            mode=mode,
            boxes=box.reshape(1, 6),
            hull=box.reshape(-1),
            point=[float(v) for v in mean],
            pl=ProtectionLevels(
                horizontal=cfg.k_sigma * math.sqrt(max(float(lam[-1]), 0.0)),
                along=cfg.k_sigma * along,
                cross=cfg.k_sigma * cross,
                heading=cfg.k_sigma * float(sd[2]),
            ),
            R=cfg.risk,
            age_s=max(age, 0.0),
            cov=cov.reshape(-1),
        )
