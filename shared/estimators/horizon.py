"""Robust pose estimation on the data horizon (PAPER §V, Alg. 5–6, §VI-B): the estimator core.

A small state machine: ``on_fix`` feeds the position buffer (spatial policy, §V-A), ``on_odometry``
the odometry buffer, and ``estimate(budget_s)`` runs one *round* at the time of the last odometry
sample: the q-relaxed set of Alg. 5 over Alg. 6 and the road, by heading slices
(:mod:`shared.estimators.heading_slices`, the default) or by the paper's SIVIA on (e, n, ψ) with the
horizon contractor then the planar road contractor, bisecting the heading first (``method="sivia"``).

The initial domain is the newest fix box grown by the farthest the odometry allows since its time,
with ψ ∈ [−π, π] (the heading is not measured: the history makes it observable). Once a domain
exists, the previous domain propagated to now box by box (Eq. 1) is the prior, one box per heading
slice, each intersected with the former. When a round comes out empty the prior is dropped first; if it is
still empty more than q buffered fixes are wrong (the q-relaxed set is empty, §V-B): a round relaxed
by one or two more names the fixes that reject its whole domain (fault exclusion), or else the
oldest fix is dropped; the round is retried, and the pose says which fixes went. Fixes that reject the whole
domain (tested on its hull) are the outliers the relaxation identified; they leave the buffer so
that the next wrong fix finds the relaxation free.

The risk of the result is ``pose_risk(o, q, r)`` for the ``o`` fixes actually used (Eq. 12); the
configuration is by target ``R``, ``o`` and ``q``, from which the position risk ``r`` is derived and
compared with the ``r`` each fix carries.

A round is a :class:`HorizonProblem`: the data a SIVIA needs, so that a pool worker can rebuild it
from a :class:`~shared.protocol.messages.SiviaJob` and solve a chunk of the initial domain.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.estimators.heading_slices import heading_slices, solve_slices
from shared.estimators.history import OdometryBuffer, PositionBuffer
from shared.estimators.horizon_contractor import HorizonContractor, propagate
from shared.integrity.risk import pose_risk, position_risk_for
from shared.intervals import interval as iv
from shared.intervals.contractors import Chain, Contractor
from shared.intervals.sivia import DimensionFirst, LargestFirst, Subpaving, sivia
from shared.map.drivable import DrivableMap
from shared.map.pose_road import pose_road
from shared.map.raster import RoadRaster
from shared.map.road import RoadContractor
from shared.protocol.clock import SampleGaps
from shared.protocol.messages import Fix, Odometry, PoseDomain, SiviaJob

Array = np.ndarray


class RobustConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    R: float = Field(1e-3, gt=0.0, lt=1.0)  # target pose risk; r is derived from it (Eq. 12 inverted)
    o: int = Field(10, ge=1, le=64)
    q: int = Field(1, ge=0)
    density: float = Field(2.0, gt=0.0)
    eps: tuple[float, float, float] = (0.5, 0.5, math.radians(2.0))
    heading_first_below: float = Field(math.radians(5.0), gt=0.0)  # bisect ψ first while wider
    budget_s: float = Field(0.4, gt=0.0)
    max_boxes: int = Field(20000, ge=16, le=20000)
    macro: int = Field(10, ge=1, le=1000)  # odometry samples per rotated macro-step (1: per sample)
    #: how a round is solved: by heading slices (2D per slice, converges to ε; the default) or by the
    #: paper's 3D SIVIA on (e, n, ψ) (Alg. 2, the reference)
    method: Literal["slices", "sivia"] = "slices"
    raster_cell: float | None = Field(0.25, gt=0.0)  # road raster inside the passes (None: off)
    min_fixes: int = Field(3, ge=1)  # no domain from fewer buffered fixes (nor from ≤ q)
    prior: bool = True  # use the previous domain, propagated, as the prior
    #: the round schedule: a round at the first fix at least this long after the last round's fix
    #: (0: a round per fix, the live default; longer spacings make long offline evaluations cheaper)
    round_every_s: float = Field(0.0, ge=0.0)
    drop_outliers: bool = True

    @property
    def r(self) -> float:
        return position_risk_for(self.R, self.o, self.q)


@dataclass
class HorizonProblem:
    """The data of one robust round: odometry ``odom`` (N + 1, 3) up to ``t``, the buffered fixes
    (``fix_t``, ``fixes`` (o, 2, 2)), the odometry bounds and the SIVIA settings."""

    t: float
    odom: Array
    bounds: dict[str, float]
    fix_t: Array
    fixes: Array
    q: int
    eps: Array
    heading_first_below: float = math.radians(5.0)
    macro: int = 10
    raster_cell: float | None = None
    map_id: str | None = None
    method: str = "slices"

    @property
    def o(self) -> int:
        return int(self.fix_t.size)

    def horizon(self, raster: RoadRaster | None = None) -> HorizonContractor:
        return HorizonContractor(
            self.odom, self.bounds, self.fix_t, self.fixes, self.q, macro=self.macro, road=raster
        )

    def contractor(self, road: RoadContractor | None, raster: RoadRaster | None = None) -> Contractor:
        hc = self.horizon(raster if self.raster_cell is not None else None)
        return Chain([hc, road]) if road is not None else hc

    def solve(
        self,
        boxes: Array,
        road: RoadContractor | None,
        raster: RoadRaster | None = None,
        budget_s: float | None = None,
        max_boxes: int | None = None,
    ) -> Subpaving:
        """The round on boxes (k, 3, 2): by heading slices (:mod:`shared.estimators.heading_slices`), or
        SIVIA (Alg. 2) under C_relax and the road, heading first, largest first."""
        eps = np.asarray(self.eps, dtype=float)
        if self.method == "slices":
            return solve_slices(self, boxes, road, raster, budget_s, max_boxes)
        return sivia(
            boxes,
            self.contractor(road, raster),
            eps,
            bisector=DimensionFirst(2, self.heading_first_below, LargestFirst(eps)),
            time_budget_s=budget_s,
            max_boxes=max_boxes,
        )

    def split(self, x0: Array, n: int) -> list[Array]:
        """The initial domain (3, 2), or boxes (k, 3, 2) one per heading slice from a prior, as at most
        ``n`` chunks for the worker pool: its ε_ψ-wide heading slices in groups of consecutive ones."""
        boxes = iv.as_boxes(np.asarray(x0, dtype=float))
        if boxes.shape[0] == 1:
            sl = heading_slices(boxes[0, 2, 0], boxes[0, 2, 1], float(self.eps[2]))
            boxes = np.repeat(boxes, sl.shape[0], axis=0)
            boxes[:, 2] = sl
        return [g for g in np.array_split(boxes, min(n, boxes.shape[0]))]

    def job(self, job_id: str, vehicle: str, boxes: Array, budget_s: float, max_boxes: int) -> SiviaJob:
        return SiviaJob(
            t=self.t,
            job_id=job_id,
            vehicle=vehicle,
            budget_s=budget_s,
            eps=[float(x) for x in self.eps],
            max_boxes=max_boxes,
            q=self.q,
            boxes=boxes.reshape(-1, 6),
            fix_t=self.fix_t,
            fixes=self.fixes.reshape(-1, 4),
            odom=self.odom,
            bounds=self.bounds,
            map_id=self.map_id,
            macro=self.macro,
            heading_first_below=self.heading_first_below,
            raster_cell=self.raster_cell,
            method=self.method,
        )

    @classmethod
    def from_job(cls, job: SiviaJob) -> HorizonProblem:
        for k in ("dv_rel", "dv_abs", "dw"):
            if k not in job.bounds:
                raise ValueError(f"the job's odometry bounds lack {k!r}")
        if job.q >= job.fix_t.size:
            raise ValueError(f"q = {job.q} needs more than {job.fix_t.size} fixes")
        return cls(
            t=job.t,
            odom=np.asarray(job.odom, dtype=float),
            bounds=dict(job.bounds),
            fix_t=np.asarray(job.fix_t, dtype=float),
            fixes=np.asarray(job.fixes, dtype=float).reshape(-1, 2, 2),
            q=job.q,
            eps=np.asarray(job.eps, dtype=float),
            heading_first_below=job.heading_first_below,
            macro=job.macro,
            raster_cell=job.raster_cell,
            map_id=job.map_id,
            method=job.method,
        )


@dataclass
class RoundResult:
    """What a solver returns for one round: the boxes (solutions and pending), and how it went."""

    boxes: Array
    timed_out: bool
    n_processed: int = 0
    workers_used: int = 0
    workers_lost: int = 0


# solver(problem, x0 (3, 2), budget_s) -> RoundResult; the pool's solver has this signature too
Solver = Callable[[HorizonProblem, Array, float], RoundResult]


class LocalSolver:
    """Solve a round in this process (also the pool's fallback when no worker is alive)."""

    def __init__(
        self, road: RoadContractor | None, raster: RoadRaster | None = None, max_boxes: int = 20000
    ) -> None:
        self.road, self.raster, self.max_boxes = road, raster, max_boxes

    def __call__(self, problem: HorizonProblem, x0: Array, budget_s: float) -> RoundResult:
        sp = problem.solve(x0, self.road, self.raster, budget_s=budget_s, max_boxes=self.max_boxes)
        return RoundResult(sp.boxes, sp.timed_out, sp.n_processed)


def _heading_shift(box: Array) -> float:
    """The multiple of 2π that brings the midpoint of the box's heading interval into [−π, π)."""
    mid = 0.5 * (box[2, 0] + box[2, 1])
    return -math.floor((mid + math.pi) / (2 * math.pi)) * 2 * math.pi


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
        self.map_id = drivable.map_id if drivable is not None else None
        self.road, self.raster = pose_road(drivable, self.config.raster_cell) if drivable else (None, None)
        self.r = self.config.r  # position risk of the fixes, from R, o and q (Eq. 12 inverted)
        self.risk_mismatches = 0
        self.last: PoseDomain | None = None  # the last non-empty robust domain
        self.position_t = -math.inf  # the newest fix with a position (whether the buffer kept it)
        self.forget_t = -math.inf  # fixes of this time or older are refused (the vehicle was off the map)
        self.last_round: tuple[HorizonProblem, Array] | None = None
        self.counts = {
            "rounds": 0,
            "empty": 0,
            "prior_rejected": 0,
            "fixes_dropped": 0,
            "fixes_excluded": 0,
            "outliers": 0,
            "overruns": 0,
            "odometry_gaps": 0,
        }
        self.gaps = SampleGaps()
        #: Time kept back from each round's solvers for what follows them (the union, the outlier
        #: test, a loaded machine's scheduling): learnt from the rounds that overran (see estimate).
        self.reserve_s = 0.0

    def warm_up(self) -> None:
        """Compile the kernels before the first round (so that no round pays for a compilation)."""
        from shared.estimators.horizon_contractor import warm_up

        warm_up()
        if self.road is not None:
            self.road.warm_up()
        if self.raster is not None:
            self.raster.warm_up()

    def reset(self) -> None:
        """Forget the horizon (fixes, odometry, the last domain): the data clock changed."""
        self.positions = PositionBuffer(self.config.o, self.config.density)
        self.odometry = OdometryBuffer()
        self.last = None
        self.last_round = None
        self.position_t = -math.inf
        self.forget_t = -math.inf

    def forget_fixes(self, t: float) -> int:
        """Drop the buffered fixes of data time ≤ ``t`` (built with the map while the vehicle may have
        been off it), and refuse any that comes later for a time ≤ ``t``; how many were dropped. The
        last domain (the next round's prior) goes too when it is that old. The odometry stays: the
        next rounds start from the fixes after ``t``."""
        self.forget_t = max(self.forget_t, t)
        recs = self.positions.records
        keep = [r for r in recs if r.t > t]
        dropped = len(recs) - len(keep)
        self.positions.records = keep
        if self.last is not None and self.last.t <= t:
            self.last = None
        return dropped

    def local_solver(self) -> LocalSolver:
        return LocalSolver(self.road, self.raster, self.config.max_boxes)

    def on_fix(self, fix: Fix) -> str:
        """Offer a fix to the position buffer: ``ok`` fixes, and those the positioner's budget
        stopped (a coarser domain, as guaranteed), with a hull."""
        if fix.status not in ("ok", "timeout") or fix.hull is None:
            return "ignored"
        if fix.t <= self.forget_t:
            return "forgotten"  # of a time the vehicle may have been off the map
        if abs(fix.risk - self.r) > 1e-6 * self.r:
            self.risk_mismatches += 1  # the positioner works at another risk: an alarm, not a silent error
        self.position_t = max(self.position_t, fix.t)
        return self.positions.add(fix.t, fix.hull.reshape(3, 2)[:2])

    def on_odometry(self, odo: Odometry) -> bool:
        """Buffer a sample; after an odometry gap the horizon starts again from it (the fixes before
        the gap cannot be carried across it: the motion over it is unknown)."""
        newer = not self.odometry.samples or odo.t > self.odometry.samples[-1][0]
        if newer and self.gaps.observe(odo.t) is not None:
            self.counts["odometry_gaps"] += 1
            self.reset()
        return self.odometry.add(odo.t, odo.speed, odo.yaw_rate)

    # ------------------------------------------------------------------------------------------------

    def problem(self) -> HorizonProblem | None:
        """This round's data, or None while the history is too short (fewer than ``min_fixes`` or
        ≤ q fixes within the odometry, fewer than 2 samples)."""
        cfg = self.config
        odo = self.odometry.array()
        need = max(cfg.q + 1, cfg.min_fixes)
        if len(self.positions) < need or odo.shape[0] < 2:
            return None
        t_now = float(odo[-1, 0])
        recs = [r for r in self.positions.records if odo[0, 0] <= r.t <= t_now]
        if len(recs) < need:
            return None
        keep = recs[0].t
        if self.last is not None and self.last.t >= odo[0, 0]:
            keep = min(keep, self.last.t)  # the prior is propagated from the last domain's time
        self.odometry.prune(keep)
        return HorizonProblem(
            t=t_now,
            odom=self.odometry.array(),
            bounds=self.bounds,
            fix_t=np.array([r.t for r in recs]),
            fixes=np.array([r.box for r in recs]),
            q=cfg.q,
            eps=np.array(cfg.eps),
            heading_first_below=cfg.heading_first_below,
            macro=cfg.macro,
            raster_cell=cfg.raster_cell,
            map_id=self.map_id,
            method=cfg.method,
        )

    def _wide_x0(self, p: HorizonProblem, i: int = -1) -> Array:
        """Fix ``i`` (the newest by default) grown by the farthest the odometry allows since then,
        ψ ∈ [−π, π]."""
        odo = p.odom
        t_seg = odo[:, 0]
        start = np.maximum(t_seg[:-1], p.fix_t[i])
        dt = np.clip(t_seg[1:] - start, 0.0, None)  # time of each odometry interval after fix i
        speed = np.abs(odo[:-1, 1]) * (1.0 + self.bounds["dv_rel"]) + self.bounds["dv_abs"]
        reach = float(np.sum(dt * speed)) * (1.0 + 1e-12) + 0.1
        box = p.fixes[i]
        x0 = np.array(
            [
                [box[0, 0] - reach, box[0, 1] + reach],
                [box[1, 0] - reach, box[1, 1] + reach],
                [-math.pi, math.pi],
            ]
        )
        x0[:2, 0], x0[:2, 1] = iv.down(x0[:2, 0]), iv.up(x0[:2, 1])
        return x0

    def _prior(self, p: HorizonProblem, wide: Array) -> Array | None:
        """The last domain propagated to now (Eq. 1), box by box, as one initial box per heading
        slice: the (e, n) hull of the propagated boxes whose heading meets the slice, ∩ ``wide``
        (k, 3, 2; k = 0 when none meets it), in the heading branch of the propagated hull; None
        without a usable last domain.

        Per slice rather than one hull: the heading and the position of a domain are coupled (a path
        rotated one way ends on one side), and the hull would forget it."""
        last = self.last
        if not self.config.prior or last is None or last.hull is None:
            return None
        if not (p.odom[0, 0] <= last.t <= p.t):
            return None
        boxes = propagate(last.boxes.reshape(-1, 3, 2), p.odom, self.bounds, last.t, p.macro)
        hull = iv.box_hull(boxes)
        if hull[2, 1] - hull[2, 0] >= 2 * math.pi:
            return None
        shift = _heading_shift(hull)
        if shift:
            boxes[:, 2] += shift  # exact for these magnitudes; widened below
            boxes[:, 2, 0], boxes[:, 2, 1] = iv.down(boxes[:, 2, 0]), iv.up(boxes[:, 2, 1])
            hull = iv.box_hull(boxes)
        sl = heading_slices(hull[2, 0], hull[2, 1], float(p.eps[2]))
        meet = (boxes[:, 2, 0][:, None] <= sl[None, :, 1]) & (sl[None, :, 0] <= boxes[:, 2, 1][:, None])
        lo = np.where(meet[..., None], boxes[:, None, :2, 0], np.inf).min(axis=0)  # (m, 2)
        hi = np.where(meet[..., None], boxes[:, None, :2, 1], -np.inf).max(axis=0)
        roots = np.empty((sl.shape[0], 3, 2))
        roots[:, :2, 0] = np.maximum(lo, wide[:2, 0])
        roots[:, :2, 1] = np.minimum(hi, wide[:2, 1])
        roots[:, 2] = sl
        return roots[~iv.box_empty(roots)]  # none left: the prior disagrees with the history

    def estimate(self, budget_s: float | None = None, solver: Solver | None = None) -> PoseDomain | None:
        """One round: the robust pose domain at the last odometry time, or None while the history is
        too short. An empty domain (more than q wrong fixes) is returned with no boxes.

        The round ends within ``budget_s``: its solvers get the budget less :attr:`reserve_s`, which
        grows by 1.5 times the overrun (+ 2 ms) of a round that ended late and decays by 1 % a round
        otherwise (at most 30 % of the budget), so that a loaded host still gets its poses on time.
        """
        cfg = self.config
        t0 = time.perf_counter()
        full = cfg.budget_s if budget_s is None else budget_s
        budget = full - self.reserve_s
        solver = solver or self.local_solver()
        p = self.problem()
        if p is None:
            return None
        self.counts["rounds"] += 1
        wide = self._wide_x0(p)
        # (e, n) from both; the heading from the prior alone: the wide box's [−π, π] is the whole
        # circle, and cutting the prior at ±π would lose the poses in its other branch
        prior = self._prior(p, wide)
        if prior is not None and not prior.shape[0]:
            prior = None
            self.counts["prior_rejected"] += 1
        x0 = wide if prior is None else prior
        dropped: list[float] = []
        used = lost = 0
        escalated = False
        self.last_round = (p, x0)  # the round's data and initial domain, for benches and replays
        while True:
            left = budget - (time.perf_counter() - t0)
            res = solver(p, x0, max(left, 1e-3))
            used, lost = max(used, res.workers_used), lost + res.workers_lost
            if res.boxes.shape[0] or time.perf_counter() - t0 >= budget:
                break
            if prior is not None:  # the prior disagrees with the history: forget it
                x0, prior = wide, None
                self.counts["prior_rejected"] += 1
                continue
            if p.o <= max(cfg.q + 1, cfg.min_fixes):
                break
            if not escalated:
                # more than q wrong fixes: let a more relaxed round name them
                escalated = True
                named = self._exclude(p, solver, t0 + budget)
                if named:
                    dropped += named
                    for t in named:
                        self._remove_fix(t)
                    self.counts["fixes_excluded"] += len(named)
                    p = self.problem()
                    if p is None:
                        break
                    wide = x0 = self._wide_x0(p)
                    # a last domain older than every named fix was built without them: its prior holds
                    if self.last is not None and min(named) > self.last.t:
                        kept = self._prior(p, wide)
                        if kept is not None and kept.shape[0]:
                            x0 = prior = kept
                    continue
            # none named: drop the oldest and try again
            dropped.append(float(p.fix_t[0]))
            self._remove_fix(float(p.fix_t[0]))
            self.counts["fixes_dropped"] += 1
            p = self.problem()
            if p is None:
                break
            wide = x0 = self._wide_x0(p)
        boxes = res.boxes.reshape(-1, 3, 2)
        outliers: list[float] = []
        if boxes.shape[0] and p is not None and p.q > 0:
            # a fix rejecting the hull rejects every box in it (inclusion monotonicity): one call,
            # conservative (a fix that only rejects each box separately is not named)
            hc = p.horizon()
            hc(iv.box_hull(boxes)[None])
            rejected = hc.last_failed[0]
            if rejected.sum() > p.q:
                # only when the hull is itself empty for C_relax (a domain of unprocessed boxes cut
                # by the deadline): the kernel stopped early and the flags name nothing
                rejected[:] = False
            outliers = [float(t) for t in p.fix_t[rejected]]
            self.counts["outliers"] += len(outliers)
            if cfg.drop_outliers:
                for t in outliers:
                    self._remove_fix(t)
        if not boxes.shape[0]:
            self.counts["empty"] += 1
        o = p.o if p is not None else len(self.positions)
        pose = self._pose(p.t if p is not None else float(self.odometry.array()[-1, 0]), boxes, o, res)
        elapsed = time.perf_counter() - t0
        pose.compute_ms = elapsed * 1e3
        if elapsed > full:
            self.counts["overruns"] += 1
            self.reserve_s = min(0.3 * full, self.reserve_s + 1.5 * (elapsed - full) + 0.002)
        else:
            self.reserve_s *= 0.99
        pose.workers_used, pose.workers_lost = used, lost
        pose.outlier_t, pose.dropped_t = outliers, dropped
        pose.fix_t = [float(t) for t in p.fix_t] if p is not None else []
        # how old the newest fix with a position is at the round's time: rounds also run on fixes
        # without one (a tunnel), on the horizon's older fixes; the pose must not pass for fresh then
        pose.age_s = max(pose.t - self.position_t, 0.0) if math.isfinite(self.position_t) else 0.0
        if boxes.shape[0]:
            self.last = pose
        return pose

    def _exclude(self, p: HorizonProblem, solver: Solver, deadline: float) -> list[float]:
        """Fault exclusion when the q-relaxed set is empty: the fixes that a (q + k)-relaxed round
        (k = 1, 2), started from the hull of every fix grown by the odometry since its time (the
        newest fix may be the wrong one), names as rejecting its whole domain; [] when none does."""
        cfg = self.config
        span = np.stack([self._wide_x0(p, i) for i in range(p.o)])
        x0 = iv.box_hull(span)
        for k in (1, 2):
            qk = p.q + k
            if p.o - qk < cfg.min_fixes or time.perf_counter() >= deadline:
                break
            pk = dataclasses.replace(p, q=qk)
            res = solver(pk, x0, max(0.5 * (deadline - time.perf_counter()), 1e-3))
            boxes = res.boxes.reshape(-1, 3, 2)
            if not boxes.shape[0]:
                continue
            hc = pk.horizon()
            hc(iv.box_hull(boxes)[None])
            rejected = hc.last_failed[0]
            if 0 < rejected.sum() <= qk:
                return [float(t) for t in p.fix_t[rejected]]
        return []

    def _remove_fix(self, t: float) -> None:
        self.positions.records = [r for r in self.positions.records if r.t != t]

    def _pose(self, t: float, boxes: Array, o: int, res: RoundResult) -> PoseDomain:
        cfg = self.config
        hull = iv.box_hull(boxes) if boxes.shape[0] else None
        point = None
        if hull is not None:
            vol = np.maximum(iv.box_volume(boxes), 1e-300)
            centre = 0.5 * (boxes[..., 0] + boxes[..., 1])
            point = [float(x) for x in (vol[:, None] * centre).sum(axis=0) / vol.sum()]
        return PoseDomain(
            t=t,
            source="horizon",
            mode="robust",
            boxes=boxes.reshape(-1, 6),
            hull=None if hull is None else hull.reshape(-1),
            point=point,
            R=pose_risk(max(o, cfg.q + 1), cfg.q, self.r),
            timed_out=res.timed_out,
            o=o,
            q=cfg.q,
        )
