"""Robust pose estimation on the data horizon (PAPER §V, Alg. 5–6, §VI-B): the estimator core.

A small state machine: ``on_fix`` feeds the position buffer (spatial policy, §V-A), ``on_odometry``
the odometry buffer, and ``estimate(budget_s)`` runs one *round* at the time of the last odometry
sample: the q-relaxed set of Alg. 5 over Alg. 6 and the road, by heading slices
(:mod:`shared.estimators.heading_slices`, the default) or by the paper's SIVIA on (e, n, ψ) with the
horizon contractor then the planar road contractor, bisecting the heading first (``method="sivia"``).

The initial domain is each buffered fix grown by the farthest the odometry allows since its time,
then their q-relaxed intersection on each axis (Appendix A: every pose consistent with o − q fixes
lies in it, whichever q are wrong — the newest among them), with ψ ∈ [−π, π] (the heading is not
measured: the history makes it observable).

**Anytime soundness.** A round's budget may stop a solver early; its answer then holds every pending
box, so it is coarser, never wrong. Only a *finished* (converged) answer decides — keeps a prior,
proves a set empty — and every fix a round drops rejects every box of its answer. A round is made of
steps:

1. *The chain*: inside the prior — the last answer propagated to now box by box (Eq. 1), one box per
   heading slice — with the fixes that count for its lineage (below). Finished and non-empty: the
   answer. Proven empty at q: the same relaxed by one more fix, still inside the prior, is the answer
   when every fix that rejects it is newer than the prior (which was then built without them).
   Proven empty at q + 1: the fixes reject the prior.
2. *The restart*, from the independent fixes alone (a new lineage): at q, then — proven empty — at
   q + 1 (its rejecting fixes named and dropped), the oldest fix dropped while it is proven empty.
   It is the answer when the chain rejects its prior (or there is none). When the chain step was
   cut, it could not tell whether its prior held: the restart then *hedges* it, at q + 1 with what
   is left of the time, and the answer is the union of both (every answer a longer budget could
   give lies in it). A lineage is questioned only by independent fixes it has not used, those
   after its first round (before, they were that round's own); too few of them for a restart: the
   cut chain step hedged by its own relaxation inside the prior (q + 1), the answer a finished
   step could have given instead (a wrong fix of the lineage's own, solved inside its pose).
3. A round proven empty (the prior rejected and no restart possible, or the restart empty at q + 1)
   is returned with no boxes: nothing can be claimed from these fixes.

**Lineage.** A fix the positioner solved inside the pose prior (too few satellites without it) is
no evidence for or against that pose's domain: it counts only in rounds that descend from that
domain without a restart (``chain``, the data time of the lineage's first round). A restart uses
independent fixes only, and the fixes of other lineages leave the buffer when a new one starts. A
horizon without a last domain (started, or restarted, beside a running stack) takes the predictor's
pose of a lineage it has not ended itself as its prior (:meth:`RobustEstimator.adopt`): the positioner
solves its fixes inside that pose, and only that lineage may use them. Fixes
that reject every box of an answer are the outliers the relaxation identified; they leave the
buffer so that the next wrong fix finds the relaxation free.

The risk of the result is ``pose_risk(o, q, r)`` for the ``o`` fixes actually used (Eq. 12); the
configuration is by target ``R``, ``o`` and ``q``, from which the position risk ``r`` is derived and
compared with the ``r`` each fix carries.

A round is a :class:`HorizonProblem`: the data a SIVIA needs, so that a pool worker can rebuild it
from a :class:`~shared.protocol.messages.SiviaJob` and solve a chunk of the initial domain.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.estimators.heading_slices import heading_slices, solve_slices
from shared.estimators.history import OdometryBuffer, PositionBuffer
from shared.estimators.horizon_contractor import HorizonContractor, propagate, relaxed_bounds
from shared.estimators.point_estimate import MIN_POINTS, WINDOW_S, dead_reckon, fit_path, keep_in
from shared.gnss.range_rate import heading_mask, rate_constraints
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
    #: buffered fixes lie at least this far apart (m; the boxes compared at least this wide): errors
    #: of reflections are alike where the antenna is alike (the simulator draws them per 15 m cell)
    spacing_m: float = Field(15.0, ge=0.0)
    eps: tuple[float, float, float] = (0.5, 0.5, math.radians(2.0))
    #: ε grows with the fixes: at least this share of the buffered fixes' median width (e, n), the
    #: heading's by the same factor up to ``eps_heading_max`` (0: ε fixed, the default; ``setloc eval``
    #: with a learned error model uses 1/32). A finer ε than the fixes warrant only spends the budget
    #: on boxes the answer cannot use: over fixes hundreds of metres wide (a real street) no round
    #: finished at 0.5 m, and only a finished round decides; ε changes the answer's precision, never
    #: its soundness (Alg. 2 keeps every box it cannot reject)
    eps_share: float = Field(0.0, ge=0.0, le=1.0)
    #: ε also grows with the domain a step starts from: at least this share of its initial boxes'
    #: median (e, n) width (0: off, the default; 1/32 with a learned model). A round cut by its budget
    #: answers its pending boxes whole, the next round starts inside that wider prior and is cut again
    #: (on the Hong Kong drive 369 of 448 rounds); at an ε in proportion to the prior the round
    #: finishes, decides, and the next prior is narrower — until ε is the fixes' again
    eps_domain_share: float = Field(0.0, ge=0.0, le=1.0)
    #: ε follows the budget: a round cut by it coarsens the next rounds' ε (×2, at most ×64), a round
    #: that finishes in half its budget refines it (×0.8, back to the ε above). False: fixed, the
    #: default; True with a learned model. A finished round decides and a cut one answers its pending
    #: boxes whole, so on a slower or loaded host a coarser ε gives the narrower answer; ε changes the
    #: answer's precision only, never its soundness
    eps_follows_budget: bool = False
    eps_heading_max: float = Field(math.radians(10.0), gt=0.0)
    heading_first_below: float = Field(math.radians(5.0), gt=0.0)  # bisect ψ first while wider
    budget_s: float = Field(0.4, gt=0.0)
    max_boxes: int = Field(20000, ge=16, le=20000)
    macro: int = Field(10, ge=1, le=1000)  # odometry samples per rotated macro-step (1: per sample)
    #: how a round is solved: by heading slices (2D per slice, converges to ε; the default) or by the
    #: paper's 3D SIVIA on (e, n, ψ) (Alg. 2, the reference)
    method: Literal["slices", "sivia"] = "slices"
    raster_cell: float | None = Field(0.25, gt=0.0)  # road raster inside the passes (None: off)
    #: no round from the fixes alone with fewer buffered fixes (nor from ≤ q); a round inside a
    #: lineage's prior needs q + 1 of its fixes (the prior bounds it)
    min_fixes: int = Field(3, ge=1)
    prior: bool = True  # use the previous domain, propagated, as the prior
    #: the round schedule: a round at the first fix at least this long after the last round's fix
    #: (0: a round per fix, the live default; longer spacings make long offline evaluations cheaper)
    round_every_s: float = Field(0.0, ge=0.0)
    drop_outliers: bool = True
    #: the share of a round's time the step inside the prior may take when a hedge could follow it
    #: (a cut step is hedged by the restart, or its own relaxation, with the rest of the time)
    chain_share: float = Field(0.7, gt=0.0, le=1.0)
    #: a cut step inside the prior is hedged by a restart (its answer ∪ the restart's); False: the cut
    #: step is the answer (the prior, the last answer, is trusted; only a finished round rejects it)
    hedge: bool = True
    #: the domain's point estimate: its volume-weighted centre (the default), or the fixes'
    #: least-squares positions fitted to the odometry's path and kept in the domain
    #: (:mod:`shared.estimators.point_estimate`; with a learned model). The domain is the same
    point: Literal["centre", "fitted"] = "centre"
    #: the part of R spent on the heading from the range rates (the newest fix's rate constraints, at
    #: this risk: the positioner's ``velocity_risk``); 0: none used, the default. The fixes then get
    #: R − heading_risk (Eq. 12 inverted), and a domain misses the truth only if they fail or the
    #: velocity domain does: R by the union bound
    heading_risk: float = Field(0.0, ge=0.0, lt=1.0)
    #: the rate constraints are used while at most this old (s, data time)
    velocity_age_s: float = Field(10.0, gt=0.0)
    #: the vertical speed (m/s) a road vehicle stays within (the rates see it)
    v_up_max: float = Field(1.0, ge=0.0)
    #: the antenna at most this far (m) from the odometry's reference point: its velocity has a
    #: sideways part of at most |ω|·lever_m (the vehicle itself does not slip sideways)
    lever_m: float = Field(1.0, ge=0.0)

    @model_validator(mode="after")
    def _heading_risk_below_r(self) -> RobustConfig:
        if self.heading_risk >= self.R:
            raise ValueError(f"heading_risk {self.heading_risk:g} must be below R {self.R:g}")
        return self

    @property
    def r(self) -> float:
        return position_risk_for(self.R - self.heading_risk, self.o, self.q)

    def for_learned_model(self) -> RobustConfig:
        """These settings for fixes bounded by a learned error model (tens to hundreds of metres
        wide): each of :data:`LEARNED_MODEL` this configuration leaves at its default takes the
        model's value; one set explicitly stays."""
        unset = {k: v for k, v in LEARNED_MODEL.items() if k not in self.model_fields_set}
        return self.model_copy(update=unset)


#: the horizon's settings with a learned error model, for ``setloc eval`` and the live horizon alike:
#: the position buffer's spacing ratio (fixes hundreds of metres wide all meet at the paper's 2, and
#: the horizon would never hold three: on Berlin at 0.25 the first round came after 60 s, at 0.1 after
#: 8 s), ε as a share of the fixes' width (over 300 m fixes 8 of 8 rounds finish at 1/32 where none
#: did at 0.5 m: tests/test_robust.py) and of the prior's, and ε following the budget (on the Hong Kong
#: drive's first 300 s, rounds cut 209 → 14 of 264); and the point estimate fitted to the fixes'
#: least squares (the centre of a domain hundreds of metres wide is no estimate)
LEARNED_MODEL: dict[str, float | bool | str] = {
    "density": 0.1,
    "eps_share": 1.0 / 32.0,
    "eps_domain_share": 1.0 / 32.0,
    "eps_follows_budget": True,
    "point": "fitted",
}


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
        max_calls: int | None = None,
    ) -> Subpaving:
        """The round on boxes (k, 3, 2): by heading slices (:mod:`shared.estimators.heading_slices`), or
        SIVIA (Alg. 2) under C_relax and the road, heading first, largest first. ``max_calls``: a
        budget in kernel calls besides the one in time (the same cut on every machine)."""
        eps = np.asarray(self.eps, dtype=float)
        if self.method == "slices":
            return solve_slices(self, boxes, road, raster, budget_s, max_boxes, max_calls=max_calls)
        return sivia(
            boxes,
            self.contractor(road, raster),
            eps,
            bisector=DimensionFirst(2, self.heading_first_below, LargestFirst(eps)),
            time_budget_s=budget_s,
            max_boxes=max_boxes,
            max_steps=max_calls,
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
    #: every box narrower than ε or settled (or none left): the answer a longer budget would give too,
    #: so that it may decide (an empty converged result is a proof); a cut one only covers it
    converged: bool = False


# solver(problem, x0 (3, 2), budget_s) -> RoundResult; the pool's solver has this signature too
Solver = Callable[[HorizonProblem, Array, float], RoundResult]


class LocalSolver:
    """Solve a round in this process (also the pool's fallback when no worker is alive)."""

    def __init__(
        self,
        road: RoadContractor | None,
        raster: RoadRaster | None = None,
        max_boxes: int = 20000,
        max_calls: int | None = None,
    ) -> None:
        """``max_calls``: each solve also stops after that many kernel calls (a budget in work)."""
        self.road, self.raster, self.max_boxes, self.max_calls = road, raster, max_boxes, max_calls

    def __call__(self, problem: HorizonProblem, x0: Array, budget_s: float) -> RoundResult:
        sp = problem.solve(
            x0, self.road, self.raster, budget_s=budget_s, max_boxes=self.max_boxes, max_calls=self.max_calls
        )
        return RoundResult(sp.boxes, sp.timed_out, sp.n_processed, converged=sp.converged)


def _rows_between(odo: Array, a: float, b: float) -> Array | None:
    """The odometry rows (t, speed, yaw rate) that drive the motion from ``a`` to ``b`` (the first
    row the last sample at or before ``a``, its time set to ``a``); None if ``a`` is older than them."""
    i = int(np.searchsorted(odo[:, 0], a, side="right")) - 1
    if i < 0:
        return None
    rows = odo[i : int(np.searchsorted(odo[:, 0], b, side="right"))].copy()
    rows[0, 0] = a
    return rows


#: rate constraints of an epoch up to this long (s) after the last odometry sample are used, the turn
#: since bounded by the last yaw rate
_AHEAD_S = 0.2


def _arc_hull(slices: Array, allowed: Array) -> tuple[float, float]:
    """The shortest interval of headings holding every allowed slice of ``slices`` (n, 2), contiguous
    slices covering [−π, π]: the circle less its longest run of disallowed slices (the upper end
    beyond π where the allowed arc wraps)."""
    n = slices.shape[0]
    if allowed.all():
        return float(slices[0, 0]), float(slices[-1, 1])
    # the longest circular run of disallowed slices: start the walk just after an allowed one
    start = int(np.flatnonzero(allowed)[-1]) + 1
    order = (start + np.arange(n)) % n
    best_len, best_end, run = 0, 0, 0
    for k, i in enumerate(order):
        run = 0 if allowed[i] else run + 1
        if run > best_len:
            best_len, best_end = run, k
    first = order[(best_end + 1) % n]  # the first allowed slice after the gap
    last = order[(best_end - best_len) % n]  # the last allowed slice before it
    lo, hi = float(slices[first, 0]), float(slices[last, 1])
    if hi <= lo:
        hi = float(iv.up(hi + 2 * math.pi)) + 1e-12
    return lo, hi


def _heading_shift(box: Array) -> float:
    """The multiple of 2π that brings the midpoint of the box's heading interval into [−π, π)."""
    mid = 0.5 * (box[2, 0] + box[2, 1])
    return -math.floor((mid + math.pi) / (2 * math.pi)) * 2 * math.pi


#: per turn, more than what shifting a heading by float turns can miss 2π by: |2π − fl(2π)| (2.5e-16)
#: plus the rounding of n · fl(2π) (half an ulp: ≤ |n| · 7e-16); the subtraction is rounded outward
_TURN_ERR = 1e-15


def _slice_hulls(
    en: Array, slices: Array, spans: list[tuple[Array, Array]], full: Array | None = None
) -> tuple[Array, Array]:
    """The (e, n) hull, per heading slice, of the boxes whose headings meet it: ``en`` (k, 2, 2) the
    boxes' (e, n) intervals, ``slices`` (m, 2) sorted and contiguous, each box's headings the union
    of its intervals ``[lo, hi]`` in ``spans`` (each a pair of (k,) arrays; a box meets a slice when
    ``lo ≤ slice_hi`` and ``slice_lo ≤ hi``), or the whole circle where ``full``. Lower and upper
    ends (m, 2), ±inf where no box meets a slice. Each box visits only the slices it meets (a
    contiguous run of indices), so a prior of 20,000 boxes over 180 slices costs a few milliseconds,
    not the (k, m) tables' hundreds."""
    m = slices.shape[0]
    lo, hi = np.full((m, 2), np.inf), np.full((m, 2), -np.inf)
    whole = np.zeros(en.shape[0], bool) if full is None else np.asarray(full, bool).reshape(-1)
    if whole.any():
        lo[:] = en[whole, :, 0].min(axis=0)
        hi[:] = en[whole, :, 1].max(axis=0)
    for a, b in spans:
        j0 = np.searchsorted(slices[:, 1], a, side="left")  # the first slice whose upper end is ≥ a
        j1 = np.searchsorted(slices[:, 0], b, side="right") - 1  # the last whose lower end is ≤ b
        ok = (j0 <= j1) & ~whole
        if not ok.any():
            continue
        n = (j1 - j0 + 1)[ok]
        box = np.repeat(np.flatnonzero(ok), n)
        idx = np.repeat(j0[ok], n) + (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n))
        for d in range(2):
            np.minimum.at(lo[:, d], idx, en[box, d, 0])
            np.maximum.at(hi[:, d], idx, en[box, d, 1])
    return lo, hi


@dataclass
class _Step:
    """One step's answer in a round: boxes (k, 3, 2), its problem, whether it finished (converged:
    it may decide), the lineage it belongs to, the fixes it used, and the fixes it names wrong."""

    boxes: Array
    problem: HorizonProblem
    finished: bool
    lineage: float | None
    fix_t: list[float]
    excluded: list[float] = dataclasses.field(default_factory=list)


log = logging.getLogger("setloc.horizon")


class _Round:
    """A round's solver calls under one deadline, and what they used and lost."""

    def __init__(self, solver: Solver, t0: float, deadline: float, cpu0: float = 0.0) -> None:
        self.solver, self.t0, self.deadline, self.cpu0 = solver, t0, deadline, cpu0
        self.used = self.lost = 0
        self.dropped: list[float] = []
        self.x0: Array | None = None
        self.calls: list[tuple[float, float, float]] = []  # (start, given, took) of each solve, s

    def timeline(self, end: float) -> str:
        """Where the round's time went (ms): before each solve, each solve's given/took, after."""
        at, parts = self.t0, []
        for start, given, took in self.calls:
            parts.append(f"{(start - at) * 1e3:.0f} · solve {took * 1e3:.0f}/{given * 1e3:.0f}")
            at = start + took
        parts.append(f"{(end - at) * 1e3:.0f}")
        return " · ".join(parts)

    def left(self) -> float:
        return self.deadline - time.perf_counter()

    def solve(self, p: HorizonProblem, x0: Array, share: float) -> RoundResult:
        """Solve on ``share`` of the time left (at least 1 ms: a round out of time still returns its
        initial domain, whole). An empty initial domain is a proof already: no solver call."""
        self.x0 = x0
        boxes = iv.as_boxes(x0)
        if not (~iv.box_empty(boxes)).any():
            return RoundResult(np.empty((0, 3, 2)), False, converged=True)
        start, given = time.perf_counter(), max(share * self.left(), 1e-3)
        res = self.solver(p, x0, given)
        self.calls.append((start, given, time.perf_counter() - start))
        self.used, self.lost = max(self.used, res.workers_used), self.lost + res.workers_lost
        return res


class RobustEstimator:
    def __init__(
        self,
        bounds: dict[str, float],
        drivable: DrivableMap | None = None,
        config: RobustConfig | None = None,
    ) -> None:
        self.config = config or RobustConfig()
        self.bounds = bounds
        self.positions = PositionBuffer(self.config.o, self.config.density, self.config.spacing_m)
        self.odometry = OdometryBuffer()
        self.map_id = drivable.map_id if drivable is not None else None
        self.road, self.raster = pose_road(drivable, self.config.raster_cell) if drivable else (None, None)
        self.r = self.config.r  # position risk of the fixes, from R, o and q (Eq. 12 inverted)
        self.risk_mismatches = 0
        self.last: PoseDomain | None = None  # the last non-empty robust domain
        # the lineages this horizon ended (rejected, or left for another), never adopted again: the
        # newest ones (a pose of an ended lineage is in flight for a round at most, until the
        # predictor takes what ended it)
        self.ended: deque[float] = deque(maxlen=64)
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
            "priors_adopted": 0,
            "heading_cut": 0,
            "velocity_inconsistent": 0,
            "relaxed_hedges": 0,
        }
        self.gaps = SampleGaps()
        #: Time kept back from each round's solvers for what follows them (the union, the outlier
        #: test, a loaded machine's scheduling): learnt from the rounds that overran (see estimate).
        self.reserve_s = 0.0
        #: the factor on every step's ε, learnt from the rounds cut by their budget (see RobustConfig)
        self.eps_scale = 1.0
        #: the fixes' least-squares positions (t, e, n), newest last, for the point estimate
        self.ls_points: deque[tuple[float, float, float]] = deque(maxlen=256)
        #: the newest fix's range rates (t, (m, 9) rows of Fix.rates, q) when ``heading_risk`` is spent
        #: on them, and the heights the antenna may be at (the map's)
        self.velocity: tuple[float, Array, int] | None = None
        self.heights = drivable.bounds[2].copy() if drivable is not None else np.array([-1e3, 1e4])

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
        self.positions = PositionBuffer(self.config.o, self.config.density, self.config.spacing_m)
        self.odometry = OdometryBuffer()
        self.last = None
        self.last_round = None
        self.position_t = -math.inf
        self.forget_t = -math.inf
        self.eps_scale = 1.0
        self.ls_points.clear()
        self.velocity = None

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

    def adopt(self, pose: PoseDomain) -> bool:
        """Take a predictor's pose as the prior of the next round while there is no last domain (this
        horizon started, or restarted, beside a running stack): the positioner solves its fixes inside
        the predictor's poses, and they count only for that pose's lineage, so a horizon that waited
        for independent fixes would wait as long as the lineage lives. The pose is that lineage's own
        claim carried by the odometry: a round inside it continues the lineage as the horizon that
        began it would. Not taken: a pose without a lineage or a domain (``initializing``), one
        dead-reckoned off the map, one from before the fixes forgotten, one of a lineage this horizon
        ended, or one outside the odometry buffer. Whether it was taken."""
        odo = self.odometry.samples
        if (
            self.last is not None
            or not self.config.prior
            or pose.chain is None
            or pose.chain in self.ended
            or pose.hull is None
            or not pose.boxes.shape[0]
            or pose.mode == "initializing"
            or pose.off_map
            or pose.t <= self.forget_t
            or not odo
            or not odo[0][0] <= pose.t <= odo[-1][0]
        ):
            return False
        self.last = pose
        self.counts["priors_adopted"] += 1
        return True

    def local_solver(self, max_calls: int | None = None) -> LocalSolver:
        return LocalSolver(self.road, self.raster, self.config.max_boxes, max_calls=max_calls)

    def on_fix(self, fix: Fix) -> str:
        """Offer a fix to the position buffer: ``ok`` fixes, and those the positioner's budget
        stopped (a coarser domain, as guaranteed), with a hull. Its least-squares position, if any,
        is kept for the point estimate whatever its status, in data-time order (a late one in its
        place; the oldest leaves when the store is full)."""
        if fix.point is not None:
            self._keep_ls_point(fix.t, fix.point)
        newer = self.velocity is None or fix.t > self.velocity[0]
        if self.config.heading_risk > 0.0 and fix.rates is not None and fix.t > self.forget_t and newer:
            self.velocity = (fix.t, np.asarray(fix.rates, dtype=float), fix.rates_q)
        if fix.status not in ("ok", "timeout") or fix.hull is None:
            return "ignored"
        if fix.t <= self.forget_t:
            return "forgotten"  # of a time the vehicle may have been off the map
        if abs(fix.risk - self.r) > 1e-6 * self.r:
            self.risk_mismatches += 1  # the positioner works at another risk: an alarm, not a silent error
        self.position_t = max(self.position_t, fix.t)
        return self.positions.add(fix.t, fix.hull.reshape(3, 2)[:2], fix.prior, fix.chain)

    def _keep_ls_point(self, t: float, point: list[float]) -> None:
        i = bisect.bisect_right(self.ls_points, t, key=lambda p: p[0])
        if i and self.ls_points[i - 1][0] == t:
            return  # that epoch's position is there already
        if len(self.ls_points) == self.ls_points.maxlen:
            if i == 0:
                return  # older than everything a full store keeps: it would leave first
            self.ls_points.popleft()
            i -= 1
        self.ls_points.insert(i, (t, *point))

    def on_odometry(self, odo: Odometry) -> bool:
        """Buffer a sample; after an odometry gap the horizon starts again from it (the fixes before
        the gap cannot be carried across it: the motion over it is unknown)."""
        newer = not self.odometry.samples or odo.t > self.odometry.samples[-1][0]
        if newer and self.gaps.observe(odo.t) is not None:
            self.counts["odometry_gaps"] += 1
            self.reset()
        return self.odometry.add(odo.t, odo.speed, odo.yaw_rate)

    # ------------------------------------------------------------------------------------------------

    def _prune(self) -> None:
        """Drop the odometry no buffered fix (nor the last domain, the prior's start) needs."""
        odo = self.odometry.array()
        if odo.shape[0] < 2:
            return
        times = [r.t for r in self.positions.records if r.t >= odo[0, 0]]
        if self.last is not None and self.last.t >= odo[0, 0]:
            times.append(self.last.t)  # the prior is propagated from the last domain's time
        if times:
            self.odometry.prune(min(times))

    def problem(
        self, chain: float | None = None, q: int | None = None, since: float = -math.inf
    ) -> HorizonProblem | None:
        """The data of a round of lineage ``chain`` that tolerates ``q`` wrong fixes (the configured
        q by default): the buffered fixes that are evidence for it (the independent ones, and those
        solved inside the poses of that lineage; ``chain`` None: a restart, from the independent
        fixes alone, those after ``since``); None while they are too few (≤ q within the odometry,
        or, from the fixes alone, fewer than ``min_fixes``; fewer than 2 samples)."""
        cfg = self.config
        q = cfg.q if q is None else q
        odo = self.odometry.array()
        # a round inside a lineage's prior needs only q + 1 of its fixes (the prior bounds it: one
        # fix that agrees narrows it); one from the fixes alone needs ``min_fixes``
        need = q + 1 if chain is not None else max(q + 1, cfg.min_fixes)
        if len(self.positions) < need or odo.shape[0] < 2:
            return None
        t_now = float(odo[-1, 0])
        lo = max(float(odo[0, 0]), math.nextafter(since, math.inf)) if math.isfinite(since) else odo[0, 0]
        recs = [r for r in self.positions.records if lo <= r.t <= t_now and r.counts_for(chain)]
        if len(recs) < need:
            return None
        fixes = np.array([r.box for r in recs])
        return HorizonProblem(
            t=t_now,
            odom=odo,
            bounds=self.bounds,
            fix_t=np.array([r.t for r in recs]),
            fixes=fixes,
            q=q,
            eps=self._eps(fixes),
            heading_first_below=cfg.heading_first_below,
            macro=cfg.macro,
            raster_cell=cfg.raster_cell,
            map_id=self.map_id,
            method=cfg.method,
        )

    def _eps(self, fixes: Array) -> Array:
        """The round's ε (e, n, ψ): the configured one, scaled up so that the position's is at least
        ``eps_share`` of the fixes' median width (o, 2, 2), the heading's by the same factor (at most
        ``eps_heading_max``, never below the configured one)."""
        cfg = self.config
        eps = np.array(cfg.eps, dtype=float)
        if cfg.eps_share <= 0.0 or not fixes.shape[0]:
            return eps
        width = float(np.median(fixes[:, :, 1] - fixes[:, :, 0]))
        scale = max(1.0, cfg.eps_share * width / float(eps[:2].max())) if np.isfinite(width) else 1.0
        eps[:2] *= scale
        eps[2] = max(eps[2], min(eps[2] * scale, cfg.eps_heading_max))
        return eps

    def _for_domain(self, p: HorizonProblem, x0: Array) -> HorizonProblem:
        """``p`` with its ε grown, where ``eps_domain_share`` asks for it, to that share of the median
        (e, n) width of the initial boxes ``x0`` ((3, 2) or (k, 3, 2)), then by :attr:`eps_scale`; the
        heading's by the same factor up to ``eps_heading_max`` (never below ``p``'s)."""
        share = self.config.eps_domain_share
        boxes = iv.as_boxes(x0)
        boxes = boxes[~iv.box_empty(boxes)]
        eps = np.array(p.eps, dtype=float)
        scale = 1.0
        if share > 0.0 and boxes.shape[0]:
            width = float(np.median(boxes[:, :2, 1] - boxes[:, :2, 0]))
            scale = max(1.0, share * width / float(eps[:2].max())) if np.isfinite(width) else 1.0
        scale *= self.eps_scale
        if scale <= 1.0:
            return p
        eps[:2] *= scale
        eps[2] = max(eps[2], min(eps[2] * scale, self.config.eps_heading_max))
        return dataclasses.replace(p, eps=eps)

    def _reach(self, p: HorizonProblem) -> Array:
        """The farthest (m) the odometry allows the vehicle to go from each fix's time to now (o,)."""
        odo = p.odom
        t_seg = odo[:, 0]
        start = np.maximum(t_seg[None, :-1], p.fix_t[:, None])
        dt = np.clip(t_seg[None, 1:] - start, 0.0, None)  # time of each odometry interval after each fix
        speed = np.abs(odo[:-1, 1]) * (1.0 + self.bounds["dv_rel"]) + self.bounds["dv_abs"]
        return (dt * speed[None, :]).sum(axis=1) * (1.0 + 1e-12) + 0.1

    def _wide_x0(self, p: HorizonProblem, q: int | None = None) -> Array:
        """The initial domain of a round that tolerates ``q`` wrong fixes (the problem's by default):
        each fix grown by the farthest the odometry allows since its time, then their q-relaxed
        intersection on each axis (Appendix A; every pose consistent with o − q fixes lies in it,
        whichever q are wrong — the newest fix among them), ψ ∈ [−π, π]."""
        q = p.q if q is None else q
        reach = self._reach(p)
        lo = iv.down(p.fixes[:, :, 0] - reach[:, None])  # (o, 2)
        hi = iv.up(p.fixes[:, :, 1] + reach[:, None])
        need = max(p.o - q, 1)
        x0 = np.empty((3, 2))
        for d in range(2):
            x0[d] = relaxed_bounds(lo[:, d].copy(), hi[:, d].copy(), need)
        x0[2] = (-math.pi, math.pi)
        if not np.isfinite(x0).all():  # no point lies in o − q of them: proven empty
            x0[:2] = (1.0, -1.0)
        sl = heading_slices(iv.down(-math.pi), iv.up(math.pi), float(p.eps[2]))
        allowed = self._heading_allowed(p, sl, x0[:2])
        if allowed is not None:
            x0[2] = _arc_hull(sl, allowed)
        return x0

    def _heading_allowed(self, p: HorizonProblem, slices: Array, en_now: Array) -> Array | None:
        """Which heading slices now (n, 2) the newest fix's range rates allow (:func:`heading_mask`):
        the heading then is the heading now less the odometry's turn since (each yaw rate within
        ± dw), the speed then the odometry's within its bounds, the antenna then within ``en_now``
        (2, 2: the round's initial box, which holds the truth whenever the fixes do: no risk is
        added by it) grown by the farthest the odometry reaches since, at the map's heights; None
        when there are no rate constraints of the last ``velocity_age_s``, or when they allow no
        heading at all (more rates wrong than their q, or the odometry wrong: no evidence then,
        and counted)."""
        cfg = self.config
        if cfg.heading_risk <= 0.0 or self.velocity is None or not (en_now[:, 0] <= en_now[:, 1]).all():
            return None
        t_v, sats, q_v = self.velocity
        dw = self.bounds["dw"]
        if p.t - cfg.velocity_age_s <= t_v <= p.t:
            rows = _rows_between(p.odom, t_v, p.t)
            if rows is None:
                return None
            dt = np.diff(np.r_[rows[:, 0], p.t])
            turn_lo = iv.down(float(((rows[:, 2] - dw) * dt).sum()) - 1e-9)
            turn_hi = iv.up(float(((rows[:, 2] + dw) * dt).sum()) + 1e-9)
            v, w = float(rows[0, 1]), float(rows[0, 2])
            speed = np.abs(rows[:, 1]) * (1.0 + self.bounds["dv_rel"]) + self.bounds["dv_abs"]
            moved = float((speed * dt).sum())
        elif p.t < t_v <= p.t + _AHEAD_S:  # an epoch a little after the last odometry sample
            v, w = float(p.odom[-1, 1]), float(p.odom[-1, 2])
            reach = iv.up((abs(w) + dw) * (t_v - p.t) + 1e-9)
            turn_lo, turn_hi = -reach, reach
            moved = (abs(v) * (1.0 + self.bounds["dv_rel"]) + self.bounds["dv_abs"]) * (t_v - p.t)
        else:
            return None
        box = np.empty((3, 2))
        box[:2, 0], box[:2, 1] = iv.down(en_now[:, 0] - moved - 0.1), iv.up(en_now[:, 1] + moved + 0.1)
        box[2] = self.heights
        constraints = rate_constraints(sats[:, 0:3], sats[:, 3:6], sats[:, 6], sats[:, 7], sats[:, 8], box)
        dv = abs(v) * self.bounds["dv_rel"] + self.bounds["dv_abs"]
        lateral = (abs(w) + dw) * cfg.lever_m
        then = np.c_[iv.down(slices[:, 0] - turn_hi), iv.up(slices[:, 1] - turn_lo)]
        allowed = heading_mask(constraints, q_v, then, v - dv, v + dv, lateral, cfg.v_up_max)
        if not allowed.any():
            self.counts["velocity_inconsistent"] += 1
            return None
        self.counts["heading_cut"] += 1
        return allowed

    def _prior(self, p: HorizonProblem, wide: Array) -> Array | None:
        """The last domain propagated to now (Eq. 1), box by box, as one initial box per heading
        slice: the (e, n) hull of the propagated boxes whose heading meets the slice, ∩ ``wide``
        (k, 3, 2; k = 0 when none meets it), in the heading branch of the propagated hull; None
        without a usable last domain.

        Per slice rather than one hull: the heading and the position of a domain are coupled (a path
        rotated one way ends on one side), and the hull would forget it. A domain whose headings span
        the whole circle (fixes hundreds of metres wide do not make it observable yet) is still a
        prior on the position: its slices cover [−π, π], each box meeting them modulo 2π (the heading
        enters the horizon only through its rotation), and the lineage goes on — dropping it would
        start every round again from the independent fixes alone, the fixes solved inside its poses
        never counting."""
        last = self.last
        if not self.config.prior or last is None or last.hull is None:
            return None
        if not (p.odom[0, 0] <= last.t <= p.t):
            return None
        boxes = propagate(last.boxes.reshape(-1, 3, 2), p.odom, self.bounds, last.t, p.macro)
        hull = iv.box_hull(boxes)
        if hull[2, 1] - hull[2, 0] >= 2 * math.pi:
            # the circle outward (float π is below π); each box's headings brought by n whole turns
            # to start in [−π, π), and its wrapped part one turn further: a float turn is within
            # _TURN_ERR of 2π, so each end moves by the rounding and (|n| + 1)·_TURN_ERR outward
            sl = heading_slices(iv.down(-math.pi), iv.up(math.pi), float(p.eps[2]))
            n = np.floor((boxes[:, 2, 0] + math.pi) / (2 * math.pi))
            err = (np.abs(n) + 1.0) * _TURN_ERR
            lo_h = iv.down(boxes[:, 2, 0] - n * (2 * math.pi)) - err
            hi_h = iv.up(boxes[:, 2, 1] - n * (2 * math.pi)) + err
            back_lo, back_hi = iv.down(lo_h - 2 * math.pi) - err, iv.up(hi_h - 2 * math.pi) + err
            full = hi_h - lo_h >= 2 * math.pi
            lo, hi = _slice_hulls(boxes[:, :2], sl, [(lo_h, hi_h), (back_lo, back_hi)], full)
        else:
            shift = _heading_shift(hull)
            if shift:
                boxes[:, 2] += shift  # exact for these magnitudes; widened below
                boxes[:, 2, 0], boxes[:, 2, 1] = iv.down(boxes[:, 2, 0]), iv.up(boxes[:, 2, 1])
                hull = iv.box_hull(boxes)
            sl = heading_slices(hull[2, 0], hull[2, 1], float(p.eps[2]))
            lo, hi = _slice_hulls(boxes[:, :2], sl, [(boxes[:, 2, 0], boxes[:, 2, 1])])
        roots = np.empty((sl.shape[0], 3, 2))
        roots[:, :2, 0] = np.maximum(lo, wide[:2, 0])
        roots[:, :2, 1] = np.minimum(hi, wide[:2, 1])
        roots[:, 2] = sl
        allowed = self._heading_allowed(p, sl, wide[:2])
        if allowed is not None:
            roots = roots[allowed]
        return roots[~iv.box_empty(roots)]  # none left: the prior disagrees with the history

    def estimate(self, budget_s: float | None = None, solver: Solver | None = None) -> PoseDomain | None:
        """One round (see the module): the robust pose domain at the last odometry time, or None while
        the history is too short. A proven-empty round (no answer the fixes allow: nothing can be
        claimed) is returned with no boxes.

        The round ends within ``budget_s``: its solvers get the budget less :attr:`reserve_s`, which
        grows by 1.5 times the overrun (+ 2 ms) of a round that ended late and decays by 1 % a round
        otherwise (at most 30 % of the budget), so that a loaded host still gets its poses on time.
        """
        cfg = self.config
        t0, cpu0 = time.perf_counter(), time.process_time()
        full = cfg.budget_s if budget_s is None else budget_s
        rnd = _Round(solver or self.local_solver(), t0, t0 + full - self.reserve_s, cpu0)
        self._prune()
        last = self.last if cfg.prior else None
        pa = self.problem(last.chain) if last is not None else None
        prior = self._prior(pa, self._wide_x0(pa)) if pa is not None else None
        # a lineage can only be questioned by independent evidence it has not already used: the
        # independent fixes after its first round (those before were that round's own)
        since = last.chain if prior is not None and last is not None and last.chain is not None else -math.inf
        pc = self.problem(None, since=since)
        if prior is None and pc is None:
            return None
        self.counts["rounds"] += 1
        chain = None
        if prior is not None:
            assert pa is not None and last is not None
            # a hedge may follow a cut step: the restart, or (none possible) the step's relaxation
            hedged = pc is not None or self._relaxable(pa)
            chain = self._chain_step(rnd, pa, prior, last, share=cfg.chain_share if hedged else 1.0)
            if chain is None:
                self.counts["prior_rejected"] += 1  # proven: no pose of the prior satisfies the fixes
        if chain is not None and chain.finished:
            return self._finish(rnd, t0, full, chain, pa, chain.lineage)
        # a restart from the independent fixes: the answer when the chain's prior is rejected (or
        # there is none), the hedge when the chain step was cut (it cannot tell the prior held)
        if chain is not None and not cfg.hedge:
            return self._finish(rnd, t0, full, chain, pa, chain.lineage)
        restart = self._restart(rnd, pc, chain is not None, since) if pc is not None else None
        if chain is None:
            return self._finish(rnd, t0, full, restart, pc, None if restart is None else restart.lineage)
        if restart is None:  # no restart possible: the cut chain step, hedged by its own relaxation
            return self._finish(rnd, t0, full, self._relaxed_hedge(rnd, pa, chain), pa, chain.lineage)
        if not restart.boxes.shape[0]:  # proven empty at q + 1: so is the chain step (a subset)
            return self._finish(rnd, t0, full, restart, pc, None)
        both = _Step(
            np.concatenate([chain.boxes, restart.boxes]),
            restart.problem,
            finished=False,
            lineage=restart.lineage,
            fix_t=sorted(set(chain.fix_t) | set(restart.fix_t)),
        )
        return self._finish(rnd, t0, full, both, pc, both.lineage)

    def _chain_step(
        self, rnd: _Round, p: HorizonProblem, prior: Array, last: PoseDomain, share: float
    ) -> _Step | None:
        """The round inside the prior (the lineage goes on): its answer, finished or cut; None when it
        is proven empty (the fixes reject the prior). Proven empty at q, a round relaxed by one more
        fix, still inside the prior, may name the fixes that reject it: it is the answer when every
        one of them is newer than the prior (which was then built without them)."""
        if prior.shape[0]:  # (none left: the fixes' reach already rejects every pose of the prior)
            res = rnd.solve(self._for_domain(p, prior), prior, share)
            if res.boxes.shape[0] or not res.converged:
                return _Step(res.boxes, p, res.converged, last.chain, list(p.fix_t))
        if not self._relaxable(p):
            return None
        p1 = dataclasses.replace(p, q=p.q + 1)
        prior1 = self._prior(p1, self._wide_x0(p1))
        if prior1 is None or not prior1.shape[0]:
            return None
        res = rnd.solve(self._for_domain(p1, prior1), prior1, share)
        if not res.converged:
            return _Step(res.boxes, p1, False, last.chain, list(p.fix_t))
        if not res.boxes.shape[0]:
            return None
        named = self._rejecting(p1, res.boxes)
        if not named or min(named) <= last.t:
            return None
        return _Step(res.boxes, p1, True, last.chain, list(p.fix_t), excluded=named)

    def _relaxable(self, p: HorizonProblem) -> bool:
        """Whether ``p`` relaxed by one more fix still asks ``min_fixes`` of them to agree (a relaxed
        step inside the prior is an answer only then)."""
        return p.o - (p.q + 1) >= self.config.min_fixes

    def _relaxed_hedge(self, rnd: _Round, p: HorizonProblem, chain: _Step) -> _Step:
        """A chain step cut at q, with no restart to hedge it, hedged by its relaxation inside the
        prior (q + 1, the rest of the time): finished, the q-step could have been proven empty and the
        relaxed one been the answer (its fixes that reject it newer than the prior, see
        :meth:`_chain_step`), which the cut q-step need not hold — a wrong fix solved inside the pose
        prior, the lineage's own, is seen only so. The answer is the union of both."""
        if chain.problem.q != p.q or not self._relaxable(p):
            return chain  # relaxed already, or no relaxation a finished round could answer with
        p1 = dataclasses.replace(p, q=p.q + 1)
        prior1 = self._prior(p1, self._wide_x0(p1))
        if prior1 is None or not prior1.shape[0]:
            return chain
        self.counts["relaxed_hedges"] += 1
        res = rnd.solve(self._for_domain(p1, prior1), prior1, 1.0)
        boxes = np.concatenate([chain.boxes.reshape(-1, 3, 2), res.boxes.reshape(-1, 3, 2)])
        return _Step(boxes, p1, False, chain.lineage, chain.fix_t)

    def _restart(self, rnd: _Round, p: HorizonProblem, hedge: bool, since: float) -> _Step | None:
        """The round from the independent fixes alone (those after ``since``; a new lineage): at q,
        then — proven empty, or as a ``hedge`` for a cut chain step — at q + 1. An empty step (no
        boxes) is a proof that no pose satisfies q + 1 of them; None: too few fixes for q + 1."""
        cfg = self.config
        cut: _Step | None = None
        if not hedge:
            alone = self.problem(None, p.q + 1, since) is None  # no q + 1 round to follow: all the time
            x0 = self._wide_x0(p)
            res = rnd.solve(self._for_domain(p, x0), x0, 1.0 if alone else cfg.chain_share)
            step = _Step(res.boxes, p, res.converged, p.t, list(p.fix_t))
            if res.boxes.shape[0] and res.converged:
                return step
            cut = step if res.boxes.shape[0] else None
        p1 = self.problem(None, p.q + 1, since)
        if p1 is None:
            return cut  # the cut q-round, or (proven empty) nothing to claim from
        while True:
            x0 = self._wide_x0(p1)
            res = rnd.solve(self._for_domain(p1, x0), x0, 1.0)
            if res.boxes.shape[0] or not res.converged:
                return _Step(res.boxes, p1, res.converged, p.t, list(p.fix_t))
            # proven empty at q + 1: the oldest fix may be the culprit (the odometry's reach), once
            rnd.dropped.append(float(p1.fix_t[0]))
            self._remove_fix(float(p1.fix_t[0]))
            self.counts["fixes_dropped"] += 1
            nxt = self.problem(None, p1.q, since)
            if nxt is None or rnd.left() <= 0.0:
                return _Step(np.empty((0, 3, 2)), p1, True, p.t, list(p1.fix_t))
            p1 = nxt

    def _rejecting(self, p: HorizonProblem, boxes: Array) -> list[float]:
        """The buffered fixes of ``p`` that reject every box of a finished answer (tested on its hull:
        inclusion monotonicity), at most q of them; [] when the test names more (the hull itself is
        then empty for C_relax and the flags name nothing)."""
        if not boxes.shape[0] or p.q == 0:
            return []
        hc = p.horizon()
        hc(iv.box_hull(boxes)[None])
        rejected = hc.last_failed[0]
        if rejected.sum() > p.q:
            return []
        return [float(t) for t in p.fix_t[rejected]]

    def _finish(
        self,
        rnd: _Round,
        t0: float,
        full: float,
        step: _Step | None,
        p: HorizonProblem | None,
        lineage: float | None,
    ) -> PoseDomain:
        """The round's pose; a finished answer's decisions (the fixes it names leave the buffer)."""
        cfg = self.config
        boxes = step.boxes.reshape(-1, 3, 2) if step is not None else np.empty((0, 3, 2))
        # a union of two steps' answers (a hedge) may hold up to twice max_boxes: their cover by at
        # most max_boxes hulls (a message holds at most MAX_BOXES)
        boxes = iv.merge_boxes(boxes, cfg.max_boxes)
        outliers: list[float] = []
        # a cut answer names its rejecting fixes only while the round has time left: the test costs a
        # horizon contraction of the answer's hull (~15 ms on a wide one), and naming none only keeps
        # a fix in the buffer (later rounds relax for it), never loses a pose
        name = step is not None and (step.finished or bool(step.excluded) or rnd.left() > 0.0)
        if step is not None and boxes.shape[0] and name:
            # the fixes that reject every box of the answer (cut or not: its boxes hold every pose the
            # round allows, so this is a proof over them) are wrong if the answer holds the truth:
            # outliers of a q-round, exclusions of a more relaxed one; they leave the buffer
            named = step.excluded or self._rejecting(step.problem, boxes)
            if step.excluded or step.problem.q > cfg.q:
                rnd.dropped += named
                self.counts["fixes_excluded"] += len(named)
                for t in named:
                    self._remove_fix(t)
            else:
                outliers = named
                self.counts["outliers"] += len(outliers)
                if cfg.drop_outliers:
                    for t in outliers:
                        self._remove_fix(t)
        if not boxes.shape[0]:
            self.counts["empty"] += 1
        q_p = step.problem if step is not None else p
        o = q_p.o if q_p is not None else len(self.positions)
        t = q_p.t if q_p is not None else float(self.odometry.array()[-1, 0])
        pose = self._pose(t, boxes, o, not (step is not None and step.finished))
        self.last_round = (q_p, rnd.x0) if q_p is not None and rnd.x0 is not None else self.last_round
        elapsed = time.perf_counter() - t0
        pose.compute_ms = elapsed * 1e3
        if cfg.eps_follows_budget and step is not None:
            if not step.finished:
                self.eps_scale = min(2.0 * self.eps_scale, 64.0)
            elif elapsed < 0.5 * full:
                self.eps_scale = max(0.8 * self.eps_scale, 1.0)
        if elapsed > full:
            self.counts["overruns"] += 1
            # the process's CPU time over the round tells a starved process (CPU ≪ wall: the host gave
            # it no core) from one that computed all along (CPU ≈ wall, or above on both cores)
            log.warning(
                "round at t = %.2f s: %.0f ms of its %.0f, %.0f ms of CPU (reserve %.0f ms; workers "
                "used %d, lost %d): %s",
                t,
                elapsed * 1e3,
                full * 1e3,
                (time.process_time() - rnd.cpu0) * 1e3,
                self.reserve_s * 1e3,
                rnd.used,
                rnd.lost,
                rnd.timeline(t0 + elapsed),
            )
            self.reserve_s = min(0.3 * full, self.reserve_s + 1.5 * (elapsed - full) + 0.002)
        else:
            self.reserve_s *= 0.99
        pose.workers_used, pose.workers_lost = rnd.used, rnd.lost
        pose.outlier_t, pose.dropped_t = outliers, rnd.dropped
        used_t = step.fix_t if step is not None else (list(p.fix_t) if p is not None else [])
        pose.fix_t = [float(x) for x in used_t]
        pose.chain = lineage if boxes.shape[0] else None
        # how old the newest fix with a position is at the round's time: rounds also run on fixes
        # without one (a tunnel), on the horizon's older fixes; the pose must not pass for fresh then
        pose.age_s = max(pose.t - self.position_t, 0.0) if math.isfinite(self.position_t) else 0.0
        if step is not None and step.finished and not boxes.shape[0]:
            self.counts["rounds_no_claim"] = self.counts.get("rounds_no_claim", 0) + 1
        if (
            self.last is not None
            and self.last.chain is not None
            and (not boxes.shape[0] or self.last.chain != lineage)
        ):
            self.ended.append(self.last.chain)  # rejected, or left for a new lineage: not adopted again
        if boxes.shape[0] and (self.last is None or self.last.chain != lineage):
            # a new lineage: the fixes solved inside the poses of any other never count again
            self.positions.records = [r for r in self.positions.records if not r.prior or r.chain == lineage]
        self.last = pose if boxes.shape[0] else None
        return pose

    def _remove_fix(self, t: float) -> None:
        self.positions.records = [r for r in self.positions.records if r.t != t]

    def _pose(self, t: float, boxes: Array, o: int, timed_out: bool) -> PoseDomain:
        cfg = self.config
        hull = iv.box_hull(boxes) if boxes.shape[0] else None
        point = None
        if hull is not None:
            vol = np.maximum(iv.box_volume(boxes), 1e-300)
            centre = 0.5 * (boxes[..., 0] + boxes[..., 1])
            point = [float(x) for x in (vol[:, None] * centre).sum(axis=0) / vol.sum()]
        fitted = self._fitted_point(t, hull, point[2]) if hull is not None and cfg.point == "fitted" else None
        if fitted is not None:
            point = [float(x) for x in fitted]
        return PoseDomain(
            t=t,
            source="horizon",
            mode="robust",
            boxes=boxes.reshape(-1, 6),
            hull=None if hull is None else hull.reshape(-1),
            point=point,
            R=pose_risk(max(o, cfg.q + 1), cfg.q, self.r) + cfg.heading_risk,
            timed_out=timed_out,
            o=o,
            q=cfg.q,
            anchored=fitted is not None,
        )

    def _fitted_point(self, t: float, hull: Array, heading: float) -> Array | None:
        """The point estimate at ``t``, kept in ``hull``: :func:`~shared.estimators.point_estimate.fit_path`
        over the last :data:`~shared.estimators.point_estimate.WINDOW_S` of odometry, or back to the
        last :data:`~shared.estimators.point_estimate.MIN_POINTS` least-squares positions where it
        holds fewer (within the odometry kept); without any, the last round's estimate carried by the
        odometry; None when there is neither."""
        odo = self.odometry.array()
        if odo.shape[0] < 2:
            return None
        pts = np.array(self.ls_points).reshape(-1, 3)
        pts = pts[(pts[:, 0] >= odo[0, 0]) & (pts[:, 0] <= t)]
        start = t - WINDOW_S
        if pts.shape[0]:
            start = max(min(start, float(pts[-MIN_POINTS:, 0].min())), float(odo[0, 0]))
            rows = _rows_between(odo, start, t)
            fit = fit_path(rows, pts[:, 0], pts[:, 1:], heading) if rows is not None else None
            if fit is not None:
                return keep_in(fit, hull)
        last = self.last
        if last is None or not last.anchored or last.point is None or last.t > t:
            return None
        rows = _rows_between(odo, last.t, t)
        if rows is None:
            return None
        return keep_in(dead_reckon(np.array(last.point, dtype=float), rows), hull)
