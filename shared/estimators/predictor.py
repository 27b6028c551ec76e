"""The low-latency pose predictor (PAPER §VII-B, Fig. 15): a box-particle predictor constrained by
the map, between two (late) robust estimates.

At every odometry sample the boxes are propagated with the inclusion function of Eq. (1) over the
elapsed time (the previous sample drives it), contracted by the planar road contractor (the raster;
the exact facet contractor too with ``exact_road``) and emptied ones dropped; their number is kept at most
``max_boxes`` by replacing neighbours by their hull (a cover of the same set, never a smaller one).
A robust estimate for a past time is re-propagated ("caught up") through the buffered odometry from
its data time to now and becomes the state. Ages count from the newest fix with a position (a
round in a tunnel runs on the horizon's older fixes: its ``age_s`` says how old they are).
Modes: ``initializing`` until the first robust estimate, ``robust`` while the age of its newest
fix (now minus the fix's time, however late the round came) is under ``robust_mode_s``,
``predicting`` after that, ``degraded`` once it is over ``degraded_after_s``: a round that comes
late (a loaded host, stopped workers) never makes an old domain pass for robust.

**Off the map.** When propagation and the road leave nothing (the domain empties), the map and the
motion disagree: the vehicle drives where the map has no road (a street missing from it), or a robust
estimate was wrong. Every estimate built with the map since the vehicle left it is then suspect. The
state becomes the dead reckoning *without the map* of the newest state (kept every 0.5 s) at least
``off_map_lookback_s`` older than the detection (sound if the vehicle left the map at most that long
before the domain emptied: the detection delay, measured by the off-map scenario's test), flagged
``off_map`` (mode ``degraded``); robust estimates are refused meanwhile. It ends when the domain lies
on the map again (:meth:`RoadRaster.covers`): the road contracts it again, and a robust estimate is
taken only if all its fixes are younger than that moment. After ``off_map_max_s`` of it (or when no
state is old enough to start from) the predictor gives up: ``initializing`` flagged ``off_map``, and
the next robust estimate (of fixes after that) is on probation for ``off_map_lookback_s``: its poses
are drawn but claim nothing (``initializing``, R = 1, ``off_map``), so that one built while the
vehicle is still off the map and emptying within that time never claims its risk. One that lasts
(a wrong one can, where streets repeat) is taken: an unmapped stretch longer than ``off_map_max_s``
is beyond what this shows.

**Across an odometry gap** the motion is unknown: the state is carried by the vehicle's dynamics
alone (:meth:`Predictor._carry`: any heading, any position within the reach that the stated top
speed and acceleration allow), cut by the road, and keeps its claim — wider, never less sound while
the vehicle keeps within them. Estimates for times before the gap are refused (the odometry cannot
catch them up across it). Each prediction
is a :class:`PoseDomain` with its protection levels (§VII-C): horizontal, the largest distance
from the point estimate to the domain; along- and cross-track, the same projected on the heading
of the point estimate and across it; heading, the largest heading distance.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.estimators.horizon_contractor import macro_segments, propagate_boxes
from shared.estimators.point_estimate import dead_reckon, keep_in
from shared.intervals import interval as iv
from shared.intervals.compiled import dn, kernel_array, up
from shared.map.drivable import DrivableMap
from shared.map.pose_road import pose_road
from shared.protocol.clock import SampleGaps
from shared.protocol.messages import Odometry, PoseDomain, PoseMode, ProtectionLevels

Array = np.ndarray
HISTORY_STEP_S = 0.5  # data seconds between two states kept for an off-map start


class PredictorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    max_boxes: int = Field(64, ge=1, le=4096)
    degraded_after_s: float = Field(3.0, gt=0.0)  # robust estimate older than this: degraded mode
    robust_mode_s: float = Field(1.0, ge=0.0)  # "robust" while the robust estimate is this young
    odometry_buffer_s: float = Field(30.0, gt=0.0)  # how far back a robust estimate can be caught up
    road: bool = True  # contract with the road after every step
    raster_cell: float | None = Field(0.25, gt=0.0)  # the road raster's cell (m); None: exact road only
    exact_road: bool = False  # also with the exact facet contractor after the raster (slower, tighter)
    off_map_lookback_s: float = Field(10.0, gt=0.0)  # the vehicle left the map at most this before it emptied
    off_map_max_s: float = Field(30.0, gt=0.0)  # dead reckoning without the map for at most this long
    #: across an odometry gap the state is carried by the vehicle's dynamics alone (see
    #: :meth:`Predictor._carry`): its top speed (m/s) and its largest forward acceleration (m/s²),
    #: stated, never measured (the top speed the positioner's prior assumes too), across a gap at most
    #: ``gap_carry_max_s`` long (0: nothing is carried, the state starts again after a gap)
    speed_max: float = Field(20.0, gt=0.0)
    accel_max: float = Field(8.0, gt=0.0)
    gap_carry_max_s: float = Field(30.0, ge=0.0)
    gap_cells: int = Field(48, ge=1, le=256)  # the carried domain's grid, per axis

    @model_validator(mode="after")
    def _lookback_in_buffer(self) -> PredictorConfig:
        if self.off_map_lookback_s >= self.odometry_buffer_s:
            raise ValueError("off_map_lookback_s must be shorter than odometry_buffer_s (its start is in it)")
        return self


def protection_levels(boxes: Array, point: Array) -> ProtectionLevels:
    """Protection levels of a domain about a point estimate (e, n, ψ): the farthest corner of any box
    from the point, overall, along the point's heading and across it; the largest heading gap.

    Per box the extremes of a linear function are at corners: max |a·x + b·y| over the box is
    max(f_max, −f_min) with f_max = max(a·x_lo, a·x_hi) + max(b·y_lo, b·y_hi) (and f_min alike)."""
    x = boxes[:, 0] - point[0]  # (k, 2): lo, hi
    y = boxes[:, 1] - point[1]
    ax, ay = np.abs(x).max(axis=1), np.abs(y).max(axis=1)
    c, s = math.cos(point[2]), math.sin(point[2])

    def reach(a: float, b: float) -> float:
        fx, fy = a * x, b * y
        fmax = fx.max(axis=1) + fy.max(axis=1)
        fmin = fx.min(axis=1) + fy.min(axis=1)
        return float(np.maximum(fmax, -fmin).max())

    dpsi = np.abs(boxes[:, 2] - point[2]).max()
    return ProtectionLevels(
        horizontal=float(np.sqrt(ax * ax + ay * ay).max()),
        along=reach(c, s),
        cross=reach(-s, c),
        heading=float(dpsi),
    )


@numba.njit(cache=True)
def _sample_segments(
    odo: Array, dv_rel: float, dv_abs: float, dw: float
) -> tuple[Array, Array]:  # pragma: no cover
    """:func:`~shared.estimators.horizon_contractor.macro_segments` over each interval of ``odo``
    (n, 3), the speed and yaw rate widened by their bounds and rounded outward (as
    ``HorizonContractor`` does)."""
    n = odo.shape[0] - 1
    vlo, vhi, wlo, whi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        v, w = odo[i, 1], odo[i, 2]
        dv = dv_rel * abs(v) + dv_abs
        vlo[i], vhi[i] = dn(v - dv), up(v + dv)
        wlo[i], whi[i] = dn(w - dw), up(w + dw)
    t = odo[:, 0].copy()
    return macro_segments(t, vlo, vhi, wlo, whi, t)


@numba.njit(cache=True)
def summary(boxes: Array) -> tuple[Array, Array, Array]:  # pragma: no cover (compiled)
    """Point estimate (volume-weighted centre), hull and protection levels (horizontal, along, cross,
    heading) of boxes (k, 3, 2) in one compiled pass: :func:`protection_levels` is the reference."""
    k = boxes.shape[0]
    point = np.zeros(3)
    hull = np.empty((3, 2))
    hull[:, 0], hull[:, 1] = np.inf, -np.inf
    total = 0.0
    for b in range(k):
        vol = max(
            (boxes[b, 0, 1] - boxes[b, 0, 0])
            * (boxes[b, 1, 1] - boxes[b, 1, 0])
            * (boxes[b, 2, 1] - boxes[b, 2, 0]),
            1e-300,
        )
        total += vol
        for a in range(3):
            point[a] += vol * 0.5 * (boxes[b, a, 0] + boxes[b, a, 1])
            hull[a, 0] = min(hull[a, 0], boxes[b, a, 0])
            hull[a, 1] = max(hull[a, 1], boxes[b, a, 1])
    point /= total
    c, s = math.cos(point[2]), math.sin(point[2])
    pl = np.zeros(4)
    for b in range(k):
        x0, x1 = boxes[b, 0, 0] - point[0], boxes[b, 0, 1] - point[0]
        y0, y1 = boxes[b, 1, 0] - point[1], boxes[b, 1, 1] - point[1]
        ax, ay = max(abs(x0), abs(x1)), max(abs(y0), abs(y1))
        pl[0] = max(pl[0], math.sqrt(ax * ax + ay * ay))
        for j in range(2):
            a, bb = (c, s) if j == 0 else (-s, c)
            fmax = max(a * x0, a * x1) + max(bb * y0, bb * y1)
            fmin = min(a * x0, a * x1) + min(bb * y0, bb * y1)
            pl[1 + j] = max(pl[1 + j], max(fmax, -fmin))
        pl[3] = max(pl[3], max(abs(boxes[b, 2, 0] - point[2]), abs(boxes[b, 2, 1] - point[2])))
    return point, hull, pl


@dataclass
class _Odo:
    t: list[float] = field(default_factory=list)
    rows: list[tuple[float, float, float]] = field(default_factory=list)


class Predictor:
    """The predictor's state machine: ``on_odometry`` → a pose per sample; ``on_robust`` → catch-up."""

    def __init__(
        self,
        bounds: dict[str, float],
        drivable: DrivableMap | None = None,
        config: PredictorConfig | None = None,
    ) -> None:
        self.config = config or PredictorConfig()
        self.bounds = dict(bounds)
        road, raster = pose_road(drivable, self.config.raster_cell) if drivable else (None, None)
        on = self.config.road
        self.raster = raster if on else None
        # the exact contractor runs when asked, or when there is no raster to stand in for it
        self.road = road if on and (self.config.exact_road or raster is None) else None
        self.odo = _Odo()
        self.boxes: Array | None = None  # the state, at self.t
        self.t: float | None = None
        self.robust: PoseDomain | None = None  # the robust estimate the state derives from
        # the point estimate (e, n, ψ) at self.t, when the robust estimate brought one of its own
        # (``anchored``): carried by the odometry, kept in the domain; None: the domain's centre
        self.anchor: Array | None = None
        self.gaps = SampleGaps()
        self.valid_from = -math.inf  # the first sample after the last odometry gap: nothing before counts
        # the state every HISTORY_STEP_S of data time (an off-map start is among them)
        self.history: deque[tuple[float, Array, PoseDomain]] = deque()
        self.off_map_since: float | None = None  # when the domain emptied (dead reckoning without map)
        self.back_t = -math.inf  # when the domain was last back on the map: older fixes do not count
        # the vehicle may still be off the map (the fallback gave up or could not start, or odometry
        # stopped meanwhile): the next robust estimate taken is on probation until this data time
        self.suspect = False
        self.probation_until = -math.inf
        self.counts = {
            "off_map": 0,
            "back_on_map": 0,
            "off_map_refused": 0,
            "probations": 0,
            "odometry": 0,
            "out_of_order": 0,
            "catch_ups": 0,
            "stale_robust": 0,
            "robust_empty": 0,
            "emptied": 0,
            "odometry_gaps": 0,
            "gaps_carried": 0,
        }

    def reset(self) -> None:
        """Forget the state and the odometry buffer (the data clock changed, or odometry had a gap)."""
        self.odo = _Odo()
        self.boxes, self.t, self.robust, self.anchor = None, None, None, None
        self.valid_from = -math.inf
        self.history.clear()
        self.off_map_since, self.back_t = None, -math.inf
        self.suspect, self.probation_until = False, -math.inf

    def warm_up(self) -> None:
        b = np.array([[[0.0, 1.0], [0.0, 1.0], [0.0, 0.1]]])
        gam, disp = self._segments(np.array([[0.0, 1.0, 0.0], [0.05, 1.0, 0.0]]))
        propagate_boxes(b, gam, disp)
        summary(b)
        if self.raster is not None:
            self.raster.warm_up()
        if self.road is not None:
            self.road.warm_up()

    def _segments(self, odo: Array) -> tuple[Array, Array]:
        """One macro-step per odometry interval of ``odo`` (n, 3), with the stated bounds."""
        b = self.bounds
        return _sample_segments(kernel_array(odo), b["dv_rel"], b["dv_abs"], b["dw"])

    def _step(self, boxes: Array, odo: Array, road: bool = True) -> Array:
        """Propagate through the odometry rows ``odo`` (first row at the boxes' time), contract (unless
        ``road`` is False), drop."""
        gam, disp = self._segments(odo)
        out = propagate_boxes(kernel_array(boxes), gam, disp)
        if road and self.raster is not None:
            out = self.raster(out)
        if road and self.road is not None:
            out = self.road(out)
        out = out[~iv.box_empty(out)]
        return iv.merge_boxes(out, self.config.max_boxes)

    def gap_reach(self, dt: float) -> float:
        """The farthest (m) the vehicle may go in ``dt`` s without odometry: at most its top speed,
        and at most the last sample's speed (the upper end of its bound) plus ``accel_max``, so
        min(v_max·dt, v₀·dt + a_max·dt²/2), rounded up."""
        cfg = self.config
        reach = cfg.speed_max * dt
        if self.odo.rows:
            v = abs(self.odo.rows[-1][1])
            v0 = v * (1.0 + self.bounds["dv_rel"]) + self.bounds["dv_abs"]
            reach = min(reach, v0 * dt + 0.5 * cfg.accel_max * dt * dt)
        return float(iv.up(reach * (1.0 + 1e-12) + 1e-6))

    def _carry(self, t: float) -> Array | None:
        """The state carried across an odometry gap to ``t``, by the dynamics alone: any heading, and
        every position within :meth:`gap_reach` of one the state holds (the grid's cells of the
        grown hull that come that near one of its boxes), then the road. None when there is no
        state, or the gap is longer than ``gap_carry_max_s``. Sound whenever the
        state held the truth and the vehicle kept within the stated speed and acceleration: the gap
        adds no risk, only width."""
        cfg = self.config
        if self.boxes is None or self.t is None or not self.boxes.shape[0]:
            return None
        dt = t - self.t
        if not 0.0 < dt <= cfg.gap_carry_max_s:
            return None
        reach = self.gap_reach(dt)
        boxes = self.boxes
        hull = iv.box_hull(boxes)
        n = cfg.gap_cells
        lo_e, hi_e = iv.down(hull[0, 0] - reach), iv.up(hull[0, 1] + reach)
        lo_n, hi_n = iv.down(hull[1, 0] - reach), iv.up(hull[1, 1] + reach)
        ge, gn = np.linspace(lo_e, hi_e, n + 1), np.linspace(lo_n, hi_n, n + 1)
        ge[0], ge[-1], gn[0], gn[-1] = lo_e, hi_e, lo_n, hi_n
        cells = np.empty((n * n, 3, 2))
        cells[:, 0, 0], cells[:, 0, 1] = np.repeat(ge[:-1], n), np.repeat(ge[1:], n)
        cells[:, 1, 0], cells[:, 1, 1] = np.tile(gn[:-1], n), np.tile(gn[1:], n)
        cells[:, 2] = (iv.down(-math.pi), iv.up(math.pi))
        # a cell is kept when some box comes within the reach of it (the gap between intervals: 0
        # where they meet); the comparison is given a margin so that rounding keeps a cell, never drops one
        c, b = cells[:, None, :2], boxes[None, :, :2]
        gap = np.maximum(np.maximum(c[..., 0] - b[..., 1], b[..., 0] - c[..., 1]), 0.0)  # (cells, k, 2)
        near = (np.hypot(gap[..., 0], gap[..., 1]) <= reach * (1.0 + 1e-9) + 1e-6).any(axis=1)
        out = cells[near]
        if self.raster is not None:
            out = self.raster(out)
        if self.road is not None:
            out = self.road(out)
        out = out[~iv.box_empty(out)]
        return iv.merge_boxes(out, self.config.max_boxes) if out.shape[0] else None

    def _odometry_since(self, t: float) -> Array | None:
        """Buffered odometry rows from the last sample at or before ``t`` to now; None if ``t`` is
        older than the buffer."""
        ts = self.odo.t
        i = bisect.bisect_right(ts, t) - 1
        if i < 0:
            return None
        rows = np.array(self.odo.rows[i:], dtype=float)
        rows[0, 0] = t  # the robust time may fall between two samples: the sample before drives it
        return rows

    def on_robust(self, pose: PoseDomain) -> bool:
        """Take a robust estimate (for a past time) as the state, caught up to now. False when it
        cannot be used: empty, older than the state's own robust estimate, or than the odometry buffer."""
        boxes = pose.boxes.reshape(-1, 3, 2)
        if (self.robust is not None and pose.t <= self.robust.t) or pose.t < self.valid_from:
            self.counts["stale_robust"] += 1  # older than the state's, or from before an odometry gap
            return False
        if not boxes.shape[0]:
            # a round proven empty: no pose satisfies the fixes its horizon tolerates (the state's
            # lineage among them): nothing is claimed until the next robust estimate
            self.counts["robust_empty"] += 1
            if self.boxes is not None and self.off_map_since is None:
                self.boxes, self.t, self.robust, self.anchor = None, None, None, None
                self.history.clear()
            return False
        if self.off_map_since is not None or min(pose.fix_t, default=pose.t) <= self.back_t:
            self.counts["off_map_refused"] += 1  # built with the map while the vehicle may have been off it
            return False
        boxes = iv.merge_boxes(np.array(boxes, dtype=float), self.config.max_boxes)
        anchor = np.array(pose.point, dtype=float) if pose.anchored and pose.point is not None else None
        if self.t is None or pose.t >= self.t:
            self.boxes, self.t, self.robust, self.anchor = boxes, pose.t, pose, anchor
            self._start_probation()
            return True
        rows = self._odometry_since(pose.t)
        if rows is None:
            self.counts["stale_robust"] += 1
            return False
        caught = self._step(boxes, rows) if rows.shape[0] >= 2 else boxes
        if not caught.shape[0]:
            self.counts["emptied"] += 1
            return False
        self.boxes, self.t, self.robust = caught, float(rows[-1, 0]), pose
        self.anchor = dead_reckon(anchor, rows) if anchor is not None and rows.shape[0] >= 2 else anchor
        self.counts["catch_ups"] += 1
        self._start_probation()
        return True

    def _start_probation(self) -> None:
        """A robust estimate taken while the vehicle may still be off the map: no claim from it until
        it has lasted ``off_map_lookback_s`` against the road (a wrong one empties, as at the start)."""
        if self.suspect and self.t is not None:
            self.suspect = False
            self.probation_until = self.t + self.config.off_map_lookback_s
            self.counts["probations"] += 1

    def on_odometry(self, odo: Odometry) -> PoseDomain | None:
        """Buffer the sample and predict to its time; None until a robust estimate exists."""
        if self.odo.t and odo.t <= self.odo.t[-1]:
            self.counts["out_of_order"] += 1
            return None
        self.counts["odometry"] += 1
        if self.gaps.observe(odo.t) is not None:
            # no odometry over the gap: the motion over it is bounded by the dynamics alone
            self.counts["odometry_gaps"] += 1
            off = self.off_map_since is not None or self.suspect or self._in_probation()
            carried = None if off else self._carry(odo.t)
            robust = self.robust
            self.reset()
            self.valid_from = odo.t
            if off:  # it may still be off the map: the estimates after the gap go on probation
                self.suspect, self.back_t = True, odo.t
            if carried is not None and robust is not None:
                self.boxes, self.t, self.robust = carried, odo.t, robust
                self.counts["gaps_carried"] += 1
        self.odo.t.append(odo.t)
        self.odo.rows.append((odo.t, odo.speed, odo.yaw_rate))
        cut = bisect.bisect_left(self.odo.t, odo.t - self.config.odometry_buffer_s)
        if cut > 1:
            del self.odo.t[: cut - 1], self.odo.rows[: cut - 1]
        if self.boxes is None or self.t is None:
            return self.initializing(odo.t, off_map=self.suspect)
        if odo.t > self.t:
            rows = self._odometry_since(self.t)
            if rows is not None and rows.shape[0] >= 2:
                off = self.off_map_since is not None
                if self.anchor is not None:
                    self.anchor = dead_reckon(self.anchor, rows)
                nxt = self._step(self.boxes, rows, road=not off)
                if off:
                    return self._off_map_step(nxt, odo.t)
                if not nxt.shape[0]:  # the road and odometry leave nothing: off the map, or a wrong estimate
                    self.counts["emptied"] += 1
                    if self._leave_map(odo.t):
                        return self.pose()
                    return self._give_up(odo.t)
                self.boxes, self.t = nxt, odo.t
                self._remember()
        return self.pose()

    def _remember(self) -> None:
        """Keep the state every ``HISTORY_STEP_S`` over the last ``odometry_buffer_s``: built with the
        map and the odometry, its heading is tighter than a robust estimate's (the road cut the boxes
        whose heading led off it)."""
        assert self.t is not None and self.boxes is not None and self.robust is not None
        if self._in_probation() or (self.history and self.t - self.history[-1][0] < HISTORY_STEP_S):
            return
        self.history.append((self.t, self.boxes, self.robust))
        while self.history and self.history[0][0] < self.t - self.config.odometry_buffer_s:
            self.history.popleft()

    def _leave_map(self, t: float) -> bool:
        """The domain emptied at ``t``: dead-reckon, without the map, the newest state at least
        ``off_map_lookback_s`` older. False when there is none (or it cannot be carried to now)."""
        start = [h for h in self.history if h[0] <= t - self.config.off_map_lookback_s]
        if not start:
            return False
        t0, boxes, pose = start[-1]
        rows = self._odometry_since(t0)
        if rows is None or rows.shape[0] < 2:
            return False
        free = self._step(boxes, rows, road=False)
        if not free.shape[0]:
            return False
        while self.history and self.history[-1][0] > t0:  # built with the map since: suspect
            self.history.pop()
        self.boxes, self.t, self.robust = free, t, pose
        self.off_map_since = t
        self.counts["off_map"] += 1
        return True

    def _give_up(self, t: float) -> PoseDomain:
        """No sound domain is left (the fallback could not start, or ran ``off_map_max_s``): no claim,
        and the robust estimates to come need fixes after ``t`` and a probation."""
        self.boxes, self.t, self.robust, self.off_map_since, self.anchor = None, None, None, None, None
        self.history.clear()
        self.back_t, self.suspect = t, True
        return self.initializing(t, off_map=True)

    def _off_map_step(self, free: Array, t: float) -> PoseDomain:
        """One step of the dead reckoning without the map; back to normal once it lies on the map."""
        self.boxes, self.t = free, t
        assert self.off_map_since is not None
        if self.raster is not None and self.raster.covers(free):
            self.off_map_since, self.back_t = None, t
            self.counts["back_on_map"] += 1
        elif t - self.off_map_since > self.config.off_map_max_s:
            return self._give_up(t)
        return self.pose()

    def _in_probation(self) -> bool:
        return self.t is not None and self.t < self.probation_until

    def initializing(self, t: float, off_map: bool = False) -> PoseDomain:
        return PoseDomain(
            t=t, source="predictor", mode="initializing", boxes=np.zeros((0, 6)), R=1.0, off_map=off_map
        )

    def pose(self) -> PoseDomain:
        assert self.boxes is not None and self.t is not None and self.robust is not None
        boxes = self.boxes
        point, hull, pl = summary(kernel_array(boxes))
        if self.anchor is not None:  # the estimate of its own, kept in the domain, and the levels about it
            point = self.anchor = keep_in(self.anchor, hull)
            levels = protection_levels(boxes, point)
            pl = np.array([levels.horizontal, levels.along, levels.cross, levels.heading])
        # the age of the newest fix with a position: the robust estimate's own, plus since then
        age = max(self.t - self.robust.t, 0.0) + self.robust.age_s
        mode: PoseMode = "robust" if age <= self.config.robust_mode_s else "predicting"
        if age > self.config.degraded_after_s or self.off_map_since is not None:
            mode = "degraded"
        probation = self._in_probation()
        if probation:  # a domain to look at, no claim: it may have been built off the map
            mode = "initializing"
        # built from values this code just made (finite, ordered): validated on receipt, not here, where
        # it would cost a tenth of a millisecond per sample
        return PoseDomain.model_construct(
            t=self.t,
            source="predictor",
            mode=mode,
            boxes=boxes.reshape(-1, 6),
            hull=hull.reshape(-1),
            point=[float(x) for x in point],
            pl=ProtectionLevels.model_construct(
                horizontal=float(pl[0]), along=float(pl[1]), cross=float(pl[2]), heading=float(pl[3])
            ),
            R=1.0 if probation else self.robust.R,
            age_s=age,
            off_map=self.off_map_since is not None or probation,
            o=self.robust.o,
            q=self.robust.q,
            chain=self.robust.chain,
            anchored=self.anchor is not None,
        )
