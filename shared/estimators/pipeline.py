"""The set-membership horizon filter's wiring, one for the live stack and ``setloc eval`` (Fig. 15).

fix → robust round → predictor catch-up → integrity, with the live schedule:

- :class:`HorizonStage` is the horizon's schedule, called by the horizon service event by event and
  by :class:`SmhfPipeline` offline: odometry fed as it comes; the fixes that arrived since the last
  round offered to the position buffer in order; then one round (Alg. 5–6) at the time of the latest
  odometry sample, for the newest fix (older pending fixes get no round of their own: counted
  ``rounds_skipped``), at most one per ``RobustConfig.round_every_s`` (0: a round per fix; the fixes
  offered between spaced rounds are buffered, not counted as skipped).
- :class:`SmhfPipeline` drives a :class:`Run` (simulated or real) in data order on a simulated
  clock: a fix reaches the horizon its positioner latency after its epoch (or after the previous
  fix, the positioner solving one epoch at a time), a round's result reaches
  the predictor its round latency after the round started, and fixes that arrive meanwhile wait for
  the next round — as they do live. Latencies are the compute times measured here (as live) or
  stated (:class:`Latency`). The solver is the in-process one, or any :data:`Solver` (the worker
  pool over the bus).

The predictor's poses go back to the positioner as its prior, as the ``pose`` stream does live, and
each is judged by the integrity monitor's core (:class:`~shared.integrity.monitor.IntegrityMonitor`,
the one the integrity service runs).
Every message is yielded as ``(stream, message)``, the stream names of the key space.
"""

from __future__ import annotations

import heapq
import logging
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from shared.estimators.cpf import ConstrainedParticleFilter, CpfConfig
from shared.estimators.horizon import HorizonProblem, RobustConfig, RobustEstimator, Solver
from shared.estimators.positioner import Positioner, PositionerConfig
from shared.estimators.predictor import Predictor, PredictorConfig
from shared.gnss.error_model import ErrorModel, debiased_epoch
from shared.gnss.pseudorange import epoch_least_squares
from shared.integrity.monitor import IntegrityMonitor, MonitorConfig
from shared.intervals.interval import pose_contains
from shared.map.drivable import DrivableMap
from shared.protocol.counters import Counters
from shared.protocol.messages import (
    Fix,
    GnssEpoch,
    MapData,
    Message,
    Odometry,
    PoseDomain,
    ProtectionLevels,
    Truth,
)

Array = np.ndarray
Progress = Callable[[float], None]  # called with the data time reached
Event = tuple[float, str, Message]  # (data time, stream, message)


@runtime_checkable
class Run(Protocol):
    """What an evaluation reads: a simulated run (``sim_feeder.generate.SimRun``) or a replay of
    receiver files (``sim_feeder.receiver.ReceiverRun``)."""

    epochs: list[GnssEpoch]
    odometry: list[Odometry]
    truth: list[Truth]

    @property
    def duration_s(self) -> float: ...

    def drivable_map(self) -> DrivableMap | None: ...

    def odometry_bounds(self) -> dict[str, float]: ...

    def map_data(self) -> MapData: ...

    def events(self) -> Iterator[Event]:
        """(t, stream, message) in data order; at equal times odometry, truth, then the GNSS epoch."""
        ...


def off_map_reckoning(pose: PoseDomain) -> bool:
    """A pose the predictor dead-reckons without the map (the vehicle may be off it)."""
    return pose.off_map and pose.mode != "initializing"


class HorizonStage:
    """The horizon's schedule around :class:`RobustEstimator` (§V, §VII-B), live and offline."""

    def __init__(
        self,
        bounds: dict[str, float],
        drivable: DrivableMap | None,
        config: RobustConfig,
        counters: Counters | None = None,
        log: logging.Logger | None = None,
    ) -> None:
        self.core = RobustEstimator(bounds, drivable, config)
        self.counters = counters or Counters()
        self.log = log or logging.getLogger("setloc.horizon")
        self.next_round_t = -math.inf
        self.offered_t = -math.inf  # the newest fix offered

    def warm_up(self) -> None:
        self.core.warm_up()

    def reset(self) -> None:
        """Start again from nothing: the data clock changed."""
        self.core.reset()
        self.next_round_t = -math.inf
        self.offered_t = -math.inf

    def on_odometry(self, odo: Odometry) -> bool:
        gaps = self.core.counts["odometry_gaps"]
        ok = self.core.on_odometry(odo)
        if not ok:
            self.counters.inc("odometry_out_of_order")
        if self.core.counts["odometry_gaps"] > gaps:
            self.counters.inc("odometry_gaps")
            self.log.warning(
                "odometry gap before t = %.3f s: the horizon's fixes end there (its prior: the "
                "predictor's domain carried across it)",
                odo.t,
            )
        return ok

    def on_pose(self, pose: PoseDomain) -> None:
        """A predictor's pose: one dead-reckoned off the map (flagged ``off_map``, with a domain) makes
        every buffered fix up to its time suspect (the positioner built them with the map): they are
        dropped, the rounds start again after it. The flagged poses without a claim (the predictor
        gave up, or a new estimate is on probation) need the rounds: their fixes stay. Any other is
        the prior of a horizon that has none (:meth:`adopt`)."""
        if off_map_reckoning(pose):
            self.off_map(pose.t)
        else:
            self.adopt(pose)

    def adopt(self, pose: PoseDomain) -> bool:
        """The predictor's pose as the prior while there is none (:meth:`RobustEstimator.adopt`)."""
        if self.core.adopt(pose):
            self.counters.inc("priors_adopted")
            self.log.info(
                "no last domain: the predictor's pose at t = %.3f s is the prior (lineage %s)",
                pose.t,
                pose.chain,
            )
            return True
        return False

    def off_map(self, t: float) -> None:
        """The vehicle was off the map at ``t``: forget the fixes up to it."""
        n = self.core.forget_fixes(t)
        if n:
            self.counters.inc("fixes_forgotten_off_map", n)

    def offer(self, fixes: Sequence[Fix]) -> bool:
        """Offer the fixes that arrived since the last round, in order; whether a round is due (also
        when none of them has a position: the horizon's fixes, carried to now by the odometry,
        contract more than the prediction; the pose's ``age_s`` then says how old they are)."""
        c, core = self.counters, self.core
        mismatches = core.risk_mismatches
        for fix in fixes:
            c.inc(f"fix_{core.on_fix(fix)}")
        if core.risk_mismatches > mismatches:
            c.inc("alarm_risk_mismatch", core.risk_mismatches - mismatches)
            self.log.warning(
                "fix risk %.3g differs from the configured position risk r = %.3g (R, o, q)",
                fixes[-1].risk,
                core.r,
            )
        if not fixes:
            return False
        self.offered_t = fixes[-1].t
        if fixes[-1].t < self.next_round_t:
            return False
        if len(fixes) > 1:
            c.inc("rounds_skipped", len(fixes) - 1)
        return True

    def round(self, solver: Solver | None = None) -> PoseDomain | None:
        """One round on the buffered history (None while it is too short), counted."""
        c = self.counters
        pose = self.core.estimate(solver=solver)
        if pose is None:
            c.inc("rounds_waiting_history")
            return None
        self.next_round_t = self.offered_t + self.core.config.round_every_s
        c.inc("out")
        c.timing("round", pose.compute_ms / 1e3)
        for name, n in (
            ("rounds_timed_out", int(pose.timed_out)),
            ("rounds_over_budget", int(pose.compute_ms > self.core.config.budget_s * 1e3)),
            ("rounds_empty", int(not pose.boxes.shape[0])),
            ("workers_lost", pose.workers_lost),
            ("outliers", len(pose.outlier_t)),
            ("fixes_dropped", len(pose.dropped_t)),
        ):
            if n:
                c.inc(name, n)
        return pose


@dataclass
class Latency:
    """How long after its start a result reaches the next stage offline, in s: ``None`` takes the
    time it took to compute here (the fix's or the round's ``compute_ms``), as it would live."""

    fix_s: float | None = None
    round_s: float | None = None

    def of_fix(self, fix: Fix) -> float:
        return fix.compute_ms / 1e3 if self.fix_s is None else self.fix_s

    def of_round(self, pose: PoseDomain) -> float:
        return pose.compute_ms / 1e3 if self.round_s is None else self.round_s


class SmhfPipeline:
    """The set-membership horizon filter over a run, on the live schedule (see the module)."""

    def __init__(
        self,
        drivable: DrivableMap | None,
        bounds: dict[str, float],
        robust: RobustConfig,
        positioner: PositionerConfig | None = None,
        predictor: PredictorConfig | None = None,
        latency: Latency | None = None,
        solver: Solver | None = None,
        first_round_t: float = -math.inf,
        monitor: MonitorConfig | None = None,
        error_model: ErrorModel | None = None,
        pose_prior: bool = True,
    ) -> None:
        """``positioner``: solve each epoch (with the latest pose as prior, unless ``pose_prior`` is
        False); without it the fixes are given to :meth:`stream`. ``first_round_t``: no round before
        this data time (fixes are buffered). ``error_model``: the positioner's pseudorange bounds."""
        self.positioner = (
            Positioner(drivable, positioner, error_model=error_model) if positioner is not None else None
        )
        self.pose_prior = pose_prior
        self.horizon = HorizonStage(bounds, drivable, robust)
        self.predictor = Predictor(bounds, drivable, predictor)
        self.latency = latency or Latency()
        self.solver = solver
        self.first_round_t = first_round_t
        self.monitor = IntegrityMonitor(monitor)

    def warm_up(self) -> None:
        if self.positioner is not None:
            self.positioner.warm_up()
        self.horizon.warm_up()
        self.predictor.warm_up()

    def stream(
        self, events: Iterable[Event], fixes: Sequence[Fix] | None = None, progress: Progress | None = None
    ) -> Iterator[tuple[str, Message]]:
        """Every ``fix``, ``pose/robust``, ``pose`` and ``integrity`` of the run, in the order the stack
        publishes them.

        ``events``: (t, stream, message) in data order — ``odom``, ``gnss/epoch`` (solved by the
        positioner, or answered by ``fixes``, one per epoch in order) and ``fix`` (a fix that reaches
        the horizon at that moment: a recorded run's own fixes), ``truth`` (for the monitor)."""
        arriving: list[tuple[float, int, Fix]] = []  # fixes on their way to the horizon (a heap)
        waiting: list[Fix] = []  # arrived, not yet offered (a round is running)
        running: tuple[float, PoseDomain] | None = None  # the round in flight and when it is done
        given = iter(fixes) if fixes is not None else None
        seq = 0
        positioner_free = -math.inf  # when the positioner is done with the epoch before

        def advance(now: float, inclusive: bool = True) -> Iterator[tuple[str, Message]]:
            """Deliver what is due by ``now``: fixes to the horizon, round results to the predictor."""
            nonlocal running
            while True:
                t_fix = arriving[0][0] if arriving else math.inf
                t_done = running[0] if running is not None else math.inf
                t = min(t_fix, t_done)
                if t == math.inf or t > now or (t == now and not inclusive):
                    return
                if running is not None and t_done <= t_fix:
                    robust = running[1]
                    running = None
                    self.predictor.on_robust(robust)
                    self.monitor.on_robust(robust)
                    yield "pose/robust", robust
                else:  # every fix of this instant: live, they are drained into one round
                    while arriving and arriving[0][0] <= t:
                        waiting.append(heapq.heappop(arriving)[2])
                if running is None and waiting:
                    due = self.horizon.offer(waiting)
                    waiting.clear()
                    if due and t >= self.first_round_t:
                        pose = self.horizon.round(self.solver)
                        if pose is not None:
                            running = (t + self.latency.of_round(pose), pose)

        judged: list[PoseDomain] = []  # the last pose, judged once its time's truth has come (as live)

        def judge() -> Iterator[tuple[str, Message]]:
            while judged:
                yield "integrity", self.monitor.judge(judged.pop())

        for t, _name, msg in events:
            if isinstance(msg, Truth):
                self.monitor.on_truth(msg)
                yield from judge()
                continue
            yield from judge()
            if isinstance(msg, Odometry):
                self.monitor.on_odometry(msg)
                yield from advance(t, inclusive=False)
                self.horizon.on_odometry(msg)
                yield from advance(t)
                pose = self.predictor.on_odometry(msg)
                if pose is not None:
                    self.horizon.on_pose(pose)
                    if self.positioner is not None and self.pose_prior:
                        self.positioner.on_pose(pose)
                    yield "pose", pose
                    judged.append(pose)
                if progress is not None:
                    progress(t)
                continue
            if isinstance(msg, GnssEpoch):
                if self.positioner is not None:
                    fix = self.positioner.on_epoch(msg)
                elif given is not None:
                    fix = next(given, None)
                    if fix is None or abs(fix.t - msg.t) > 1e-6:
                        raise ValueError(f"no fix given for the epoch at t = {msg.t:.3f} s")
                else:
                    raise ValueError("an epoch, but neither a positioner nor fixes")
                yield "fix", fix
                arrival = max(t, positioner_free) + self.latency.of_fix(fix)
                positioner_free = arrival
            elif isinstance(msg, Fix):
                fix, arrival = msg, t
            else:
                continue
            self.monitor.on_fix(fix)
            heapq.heappush(arriving, (arrival, seq, fix))
            seq += 1
            yield from advance(t)
        yield from judge()
        yield from advance(math.inf)


def positioner_fixes(
    run: Run,
    config: PositionerConfig | None = None,
    budget_s: float = 5.0,
    progress: Progress | None = None,
) -> list[Fix]:
    """The positioner's fix for every epoch of the run, in order (no pose prior)."""
    pos = Positioner(run.drivable_map(), config)
    pos.warm_up()
    out = []
    for ep in run.epochs:
        out.append(pos.on_epoch(ep, budget_s=budget_s))
        if progress is not None:
            progress(ep.t)
    return out


def cpf_stream(
    run: Run,
    config: CpfConfig | None = None,
    progress: Progress | None = None,
    error_model: ErrorModel | None = None,
) -> Iterator[tuple[str, Message]]:
    """The constrained particle filter (Alg. 1) over the run: a ``cpf/pose`` per odometry sample."""
    cpf = ConstrainedParticleFilter(run.odometry_bounds(), run.drivable_map(), config, error_model)
    for _t, _name, msg in run.events():
        if isinstance(msg, GnssEpoch):
            cpf.on_epoch(msg)
        elif isinstance(msg, Odometry):
            yield "cpf/pose", cpf.on_odometry(msg)
            if progress is not None:
                progress(msg.t)


def wls_stream(
    run: Run,
    cn0_mask: float = 35.0,
    k_sigma: float = 3.29,
    progress: Progress | None = None,
    error_model: ErrorModel | None = None,
) -> Iterator[tuple[str, Message]]:
    """Weighted least squares per epoch (the baseline of §VI), one clock per system, no map: a
    ``wls/pose`` per epoch, its point and the boxes ±``k_sigma``·σ of its covariance (any heading).
    With ``error_model``, the pseudoranges are debiased and weighted by its bounds."""
    x = np.zeros(3)
    for ep in run.epochs:
        if progress is not None:
            progress(ep.t)
        epoch = debiased_epoch(ep, error_model) if error_model is not None else ep
        sol = epoch_least_squares(epoch, cn0_mask, x)
        if sol is None:
            continue
        est, cov = sol
        x = est[:3]
        sd = np.sqrt(np.maximum(np.diag(cov)[:2], 0.0))
        box = np.array(
            [
                [x[0] - k_sigma * sd[0], x[0] + k_sigma * sd[0]],
                [x[1] - k_sigma * sd[1], x[1] + k_sigma * sd[1]],
                [-math.pi, math.pi],
            ]
        )
        lam = np.linalg.eigvalsh(cov[:2, :2])
        c2 = np.zeros((3, 3))
        c2[:2, :2] = cov[:2, :2]
        c2[2, 2] = (math.pi / k_sigma) ** 2
        yield (
            "wls/pose",
            PoseDomain(
                t=ep.t,
                source="wls",
                mode="robust",
                boxes=box.reshape(1, 6),
                hull=box.reshape(-1),
                point=[float(x[0]), float(x[1]), 0.0],
                pl=ProtectionLevels(
                    horizontal=k_sigma * math.sqrt(max(float(lam[-1]), 0.0)),
                    along=0.0,
                    cross=0.0,
                    heading=math.pi,
                ),
                R=CpfConfig(k_sigma=k_sigma).risk,  # the ±k·σ ellipse's risk, judged as the CPF's
                cov=c2.reshape(-1),
            ),
        )


@dataclass
class RoundRecord:
    """One robust round compared with the truth at its data time."""

    pose: PoseDomain
    truth: Array  # (e, n, ψ)
    inside: bool
    problem: HorizonProblem | None = None  # the round's data (as a worker would get it)
    x0: Array | None = None  # and its initial domain

    @property
    def empty(self) -> bool:
        return self.pose.boxes.shape[0] == 0

    @property
    def widths(self) -> Array:
        """Hull widths (e, n, ψ), NaN when empty."""
        if self.pose.hull is None:
            return np.full(3, np.nan)
        h = self.pose.hull.reshape(3, 2)
        return h[:, 1] - h[:, 0]


def robust_rounds(
    run: Run,
    fixes: list[Fix],
    config: RobustConfig | None = None,
    *,
    every: int = 1,
    budget_s: float | None = None,
    solver: Solver | None = None,
    fix_filter: Callable[[int, Fix], Fix] | None = None,
    start_t: float = -math.inf,
    max_calls: int | None = None,
) -> Iterator[RoundRecord]:
    """The robust rounds of the pipeline on ``fixes`` (one per epoch) with no latency: a round every
    ``every`` epochs from ``start_t`` on, each with the truth at its time and its data.
    ``fix_filter(i, fix)`` may alter fixes (fault injection). ``max_calls`` (without ``solver``):
    each solve also stops after that many kernel calls, a budget in work that no load changes."""
    cfg = config or RobustConfig()
    period = float(np.median(np.diff([f.t for f in fixes]))) if len(fixes) > 1 else 0.0
    updates: dict[str, float] = {"round_every_s": (every - 0.5) * period if every > 1 else 0.0}
    if budget_s is not None:
        updates["budget_s"] = budget_s
    cfg = cfg.model_copy(update=updates)
    if fix_filter is not None:
        fixes = [fix_filter(i, f) for i, f in enumerate(fixes)]
    pipe = SmhfPipeline(
        run.drivable_map(),
        run.odometry_bounds(),
        cfg,
        latency=Latency(0.0, 0.0),
        solver=solver,
        first_round_t=start_t,
    )
    if max_calls is not None and solver is None:
        pipe.solver = pipe.horizon.core.local_solver(max_calls)
    pipe.horizon.warm_up()
    truth = {round(m.t, 6): m for m in run.truth}
    for name, msg in pipe.stream(run.events(), fixes):
        if name != "pose/robust":
            continue
        assert isinstance(msg, PoseDomain)
        tr = truth[round(msg.t, 6)]
        at = np.array([tr.e, tr.n, tr.heading])
        problem, x0 = pipe.horizon.core.last_round or (None, None)
        yield RoundRecord(msg, at, pose_contains(msg.boxes, at), problem, x0)
