"""Robust pose estimation on the data horizon (PAPER §V, Alg. 5–6, §VI-B): the estimator core.

A small state machine: ``on_fix`` feeds the position buffer (spatial policy, §V-A), ``on_odometry``
the odometry buffer, and ``estimate(budget_s)`` runs SIVIA on (e, n, ψ) at the time of the last
odometry sample with the q-relaxed horizon contractor (Alg. 5 over Alg. 6), then the planar road
contractor, bisecting the heading first. The initial box is the newest fix box grown by the largest
distance the odometry allows since its time, with ψ ∈ [−π, π] (the heading is not measured: the
history makes it observable). The risk of the result is ``pose_risk(o, q, r)`` for the ``o`` fixes
actually buffered (Eq. 12).
"""

from __future__ import annotations

import math
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared import interval as iv
from shared.contractors import Chain
from shared.drivable import DrivableMap
from shared.history import OdometryBuffer, PositionBuffer
from shared.horizon import HorizonContractor
from shared.messages import Fix, Odometry, PoseDomain
from shared.risk import pose_risk, position_risk_for
from shared.road import RoadContractor
from shared.sivia import DimensionFirst, LargestFirst, sivia

Array = np.ndarray


class RobustConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    R: float = Field(1e-3, gt=0.0, lt=1.0)  # target pose risk; r is derived from it (Eq. 12 inverted)
    o: int = Field(10, ge=1)
    q: int = Field(1, ge=0)
    density: float = Field(2.0, gt=0.0)
    eps: tuple[float, float, float] = (0.5, 0.5, math.radians(2.0))
    heading_first_below: float = math.radians(5.0)  # bisect ψ first while it is wider than this
    budget_s: float = Field(0.4, gt=0.0)
    max_boxes: int = Field(20000, ge=16, le=20000)

    @property
    def r(self) -> float:
        return position_risk_for(self.R, self.o, self.q)


class RobustEstimator:
    def __init__(
        self,
        bounds: dict[str, float],
        drivable: DrivableMap | None = None,
        config: RobustConfig | None = None,
    ) -> None:
        self.config = config or RobustConfig()
        self.bounds = bounds
        self.positions = PositionBuffer(self.config.o, self.config.density)
        self.odometry = OdometryBuffer()
        self.road = RoadContractor(drivable, dims=(0, 1), planar=True) if drivable is not None else None
        self.r = self.config.r  # position risk of the fixes, from R, o and q (Eq. 12 inverted)
        self.risk_mismatches = 0
        self.last: PoseDomain | None = None

    def warm_up(self) -> None:
        """Compile the kernels before the first round (so that no round pays for a compilation)."""
        from shared.horizon import warm_up

        warm_up()
        if self.road is not None:
            self.road.warm_up()

    def on_fix(self, fix: Fix) -> str:
        """Offer a fix to the position buffer; only ``ok`` fixes with a hull are used."""
        if fix.status != "ok" or fix.hull is None:
            return "ignored"
        if abs(fix.risk - self.r) > 1e-6 * self.r:
            self.risk_mismatches += 1  # the positioner works at another risk: an alarm, not a silent error
        return self.positions.add(fix.t, fix.hull.reshape(3, 2)[:2])

    def on_odometry(self, odo: Odometry) -> bool:
        return self.odometry.add(odo.t, odo.speed, odo.yaw_rate)

    def estimate(self, budget_s: float | None = None) -> PoseDomain | None:
        """The robust pose domain at the last odometry time, or None while the history is too short."""
        cfg = self.config
        t0 = time.perf_counter()
        recs = self.positions.records
        odo = self.odometry.array()
        if len(recs) <= cfg.q or odo.shape[0] < 2:
            return None
        t_now = float(odo[-1, 0])
        recs = [r for r in recs if odo[0, 0] <= r.t <= t_now]
        if len(recs) <= cfg.q:
            return None
        self.odometry.prune(recs[0].t)
        odo = self.odometry.array()
        fix_t = np.array([r.t for r in recs])
        fix_boxes = np.array([r.box for r in recs])
        hc = HorizonContractor(odo, self.bounds, fix_t, fix_boxes, cfg.q)
        ctc = Chain([hc, self.road]) if self.road is not None else hc
        # initial box: the newest fix grown by the farthest the odometry allows since then
        newest = recs[-1]
        t_seg = odo[:, 0]
        start = np.maximum(t_seg[:-1], newest.t)
        dt = np.clip(t_seg[1:] - start, 0.0, None)  # time of each odometry interval after the newest fix
        speed = np.abs(odo[:-1, 1]) * (1.0 + self.bounds["dv_rel"]) + self.bounds["dv_abs"]
        reach = float(np.sum(dt * speed)) * (1.0 + 1e-12) + 0.1
        x0 = np.array(
            [
                [newest.box[0, 0] - reach, newest.box[0, 1] + reach],
                [newest.box[1, 0] - reach, newest.box[1, 1] + reach],
                [-math.pi, math.pi],
            ]
        )
        x0[:2, 0], x0[:2, 1] = iv.down(x0[:2, 0]), iv.up(x0[:2, 1])
        eps = np.array(cfg.eps)
        sp = sivia(
            x0,
            ctc,
            eps,
            bisector=DimensionFirst(2, cfg.heading_first_below, LargestFirst(eps)),
            time_budget_s=cfg.budget_s if budget_s is None else budget_s,
            max_boxes=cfg.max_boxes,
        )
        r = self.r
        risk = pose_risk(len(recs), cfg.q, r)
        boxes = sp.boxes.reshape(-1, 6)
        hull = sp.hull
        point = None
        if hull is not None:
            vol = np.maximum(iv.box_volume(sp.boxes), 1e-300)
            centre = 0.5 * (sp.boxes[..., 0] + sp.boxes[..., 1])
            point = [float(x) for x in (vol[:, None] * centre).sum(axis=0) / vol.sum()]
        pose = PoseDomain(
            t=t_now,
            source="horizon",
            mode="robust",
            boxes=boxes,
            hull=None if hull is None else hull.reshape(-1),
            point=point,
            R=risk,
            compute_ms=(time.perf_counter() - t0) * 1e3,
            timed_out=sp.timed_out,
            o=len(recs),
            q=cfg.q,
        )
        self.last = pose
        return pose
