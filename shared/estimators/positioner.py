"""Tightly coupled GPS – 3D map positioning (PAPER §IV, Alg. 4, §VI-A): one position domain per epoch.

The estimator is a small state machine with explicit inputs, driven by the positioner service, by
``setloc eval`` offline and by tests alike:

- ``on_pose(pose)``: remembers the latest pose domain, the prior of the next epochs;
- ``on_epoch(epoch, budget_s)``: returns a :class:`shared.protocol.messages.Fix`.

For each epoch: satellites under the C/N0 mask are dropped; each pseudorange interval is
``ρ ± α·σ`` with α from Eq. (6) for the position risk ``r`` and the epoch's satellite count ``m``;
SIVIA on (e, n, u, b) contracts with C_road_gps — every pseudorange (Eq. 2, forward-backward) then
the road (Alg. 3) — iterated to a fixpoint, within a time budget.

Prior box: (e, n) from the latest pose domain inflated by ``speed_max`` × its age, else the map's
bounds; u from the map. The receiver clock bias b is propagated from the last fix with a bounded
drift (``clock_drift_max_mps`` × elapsed time, plus a margin): cheap and tight, and it lets two
satellites fix the position on a known road. When that prior yields no solution (a wrong previous
fix, a clock jump), the epoch is solved again with b bounded from the pseudoranges alone (each
``ρᵢ − |x − sᵢ|`` over the prior box), so a bad clock prior can cost time but never a wrong
``inconsistent``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.gnss.pseudorange_kernel import PseudorangeKernel
from shared.integrity.risk import position_risk_for, pseudorange_alpha
from shared.intervals import interval as iv
from shared.intervals.contractors import Chain, Contractor, Fixpoint, QRelax
from shared.intervals.sivia import sivia
from shared.map.drivable import DrivableMap
from shared.map.road import RoadContractor
from shared.protocol.messages import Fix, GnssEpoch, PoseDomain

Array = np.ndarray


class PositionerConfig(BaseModel):
    """Settings of the tightly coupled positioner."""

    model_config = ConfigDict(extra="forbid")

    risk: float = Field(default_factory=lambda: position_risk_for(1e-3, 10, 1), gt=0.0, lt=1.0)
    cn0_mask: float = 35.0
    eps: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 2.0)  # e, n, u, b (m)
    budget_s: float = Field(0.3, gt=0.0)
    max_boxes: int = Field(4000, ge=16, le=20000)
    min_sats_without_prior: int = 3
    min_sats_with_prior: int = 2
    min_sats_without_map: int = 4  # (e, n, u, b): four unknowns and no surface to stand on
    q: int = Field(0, ge=0)  # pseudoranges that may be wrong (q-relaxed intersection, Alg. 5 over Eq. 2)
    speed_max: float = 20.0  # m/s, to inflate a pose prior for its age
    pose_prior_max_age_s: float = 5.0
    clock_drift_max_mps: float = 3.0
    clock_margin_m: float = 5.0
    fixpoint_ratio: float = 0.05


@dataclass
class _Clock:
    t: float
    lo: float
    hi: float


class Positioner:
    """The positioning core (see the module docstring)."""

    def __init__(
        self,
        drivable: DrivableMap | None,
        config: PositionerConfig | None = None,
        region: Array | None = None,
    ) -> None:
        """``drivable``: the map; or None, then ``region`` (3, 2), a box in (e, n, u) known to hold
        the antenna (a static station: its approximate position with a margin), is the prior and
        the problem is the 4D one of (e, n, u, b) with at least ``min_sats_without_map``."""
        if drivable is None and region is None:
            raise ValueError("without a map the positioner needs a region (e, n, u) that holds the antenna")
        self.map = drivable
        self.config = config or PositionerConfig()
        self.region = (
            np.asarray(region, dtype=float).reshape(3, 2) if region is not None else drivable.bounds  # type: ignore[union-attr]
        )
        self.road = RoadContractor(drivable, dims=(0, 1, 2)) if drivable is not None else None
        self.pose: PoseDomain | None = None
        self.clock: _Clock | None = None

    def warm_up(self) -> None:
        """Compile the kernels (numba caches them on disk) before the first real epoch."""
        if self.road is not None:
            self.road.warm_up()
        from shared.gnss.pseudorange_kernel import warm_up

        warm_up()

    # -- inputs -----------------------------------------------------------------------------------------
    def on_pose(self, pose: PoseDomain) -> None:
        if pose.hull is not None and (self.pose is None or pose.t >= self.pose.t):
            self.pose = pose

    def _prior_en(self, t: float) -> tuple[Array, bool]:
        """(e, n) prior (2, 2) and whether it comes from a pose domain."""
        bounds = self.region
        p = self.pose
        if p is not None and p.hull is not None and 0.0 <= t - p.t <= self.config.pose_prior_max_age_s:
            grow = self.config.speed_max * (t - p.t) + 1.0
            h = p.hull.reshape(3, 2)[:2]
            en = np.stack([iv.down(h[:, 0] - grow), iv.up(h[:, 1] + grow)], axis=-1)
            lo, hi = np.maximum(en[:, 0], bounds[:2, 0]), np.minimum(en[:, 1], bounds[:2, 1])
            if (lo <= hi).all():
                return np.stack([lo, hi], axis=-1), True
        return bounds[:2].copy(), False

    @staticmethod
    def _clock_from_ranges(
        box: Array, sats: Array, rho_lo: Array, rho_hi: Array, q: int = 0
    ) -> tuple[float, float]:
        """Hull of b over the box: b ∈ ∩ᵢ ([ρᵢ] − |[x] − sᵢ|) (interval evaluation of Eq. 2); with
        q, the hull of the b in all but q of them: [(m − q)-th smallest lower bound, (q + 1)-th
        smallest upper bound]."""
        los, his = [], []
        for i in range(sats.shape[0]):
            d2 = (0.0, 0.0)
            for j in range(3):
                s = iv.sqr(*iv.sub(np.array(box[j, 0]), np.array(box[j, 1]), sats[i, j], sats[i, j]))
                d2 = iv.add(*d2, *s)
            dlo, dhi = iv.sqrt(*d2)
            blo, bhi = iv.sub(np.array(rho_lo[i]), np.array(rho_hi[i]), dlo, dhi)
            los.append(float(blo))
            his.append(float(bhi))
        m = len(los)
        return sorted(los)[m - q - 1], sorted(his)[q]

    def on_epoch(self, epoch: GnssEpoch, budget_s: float | None = None) -> Fix:
        """The position domain of one epoch (never raises on a valid epoch)."""
        t0 = time.perf_counter()
        cfg = self.config
        budget = cfg.budget_s if budget_s is None else budget_s
        used = [s for s in epoch.sats if s.cn0 >= cfg.cn0_mask]
        m = len(used)
        en, from_pose = self._prior_en(epoch.t)
        need = cfg.min_sats_with_prior if from_pose else cfg.min_sats_without_prior
        if self.road is None:
            need = max(need, cfg.min_sats_without_map)
        prns = [s.prn for s in used]

        def fix(status: str, hull: Array | None = None, boxes: Array | None = None) -> Fix:
            return Fix(
                t=epoch.t,
                status=status,
                n_sats=m,
                prns=prns,
                risk=cfg.risk,
                hull=None if hull is None else hull.reshape(-1),
                boxes=np.empty((0, 4)) if boxes is None else boxes,
                compute_ms=(time.perf_counter() - t0) * 1e3,
            )

        if m < cfg.q + max(need, 1):  # q of them may be wrong: the others must still suffice
            return fix("insufficient")
        sats = np.array([s.pos for s in used])
        alpha = pseudorange_alpha(cfg.risk, m)
        rho = np.array([s.rho for s in used])
        half = alpha * np.array([s.sigma for s in used])
        rho_lo, rho_hi = iv.down(rho - half), iv.up(rho + half)
        box = np.concatenate([en, self.region[2:3], [[-np.inf, np.inf]]])
        wide_b = self._clock_from_ranges(box, sats, rho_lo, rho_hi, cfg.q)
        if not wide_b[0] <= wide_b[1]:
            self.clock = None
            return fix("inconsistent")
        priors = []
        if self.clock is not None and epoch.t >= self.clock.t:
            g = cfg.clock_drift_max_mps * (epoch.t - self.clock.t) + cfg.clock_margin_m
            lo, hi = max(self.clock.lo - g, wide_b[0]), min(self.clock.hi + g, wide_b[1])
            if lo <= hi:
                priors.append((lo, hi))
        priors.append(wide_b)
        if cfg.q:
            ranges: Contractor = QRelax(
                [PseudorangeKernel(sats[i : i + 1], rho_lo[i : i + 1], rho_hi[i : i + 1]) for i in range(m)],
                cfg.q,
            )
        else:
            ranges = PseudorangeKernel(sats, rho_lo, rho_hi)
        parts = [ranges] + ([self.road] if self.road is not None else [])
        ctc = Fixpoint(Chain(parts), ratio=cfg.fixpoint_ratio)
        sp = None
        for blo, bhi in priors:
            x0 = box.copy()
            x0[3] = [blo, bhi]
            left = budget - (time.perf_counter() - t0)
            sp = sivia(x0, ctc, np.array(cfg.eps), time_budget_s=max(left, 1e-3), max_boxes=cfg.max_boxes)
            if not sp.empty:
                break
        assert sp is not None
        if sp.empty:
            self.clock = None
            return fix("inconsistent")
        hull = sp.hull
        self.clock = _Clock(epoch.t, float(hull[3, 0]), float(hull[3, 1]))
        en_boxes = _merge_en(sp.boxes[:, :2])
        return fix("timeout" if sp.timed_out else "ok", hull[:3], en_boxes.reshape(-1, 4))


def _merge_en(boxes: Array) -> Array:
    """The (e, n) projections of the solution boxes, duplicates removed (many boxes differ only in u, b)."""
    flat = np.ascontiguousarray(boxes.reshape(boxes.shape[0], -1))
    return np.unique(flat, axis=0).reshape(-1, 2, 2)
