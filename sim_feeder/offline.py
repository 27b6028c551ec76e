"""Offline runs of the estimators on a simulated run, in data order and without the bus.

``positioner_fixes`` solves every GNSS epoch; ``robust_rounds`` feeds those fixes and the odometry
to the robust estimator and runs a round every ``every`` epochs, comparing each domain with the
truth; ``smhf_stream`` chains positioner fixes, robust rounds and the predictor as the live stack
does, and ``cpf_stream`` runs the particle filter: both yield the messages the services would
publish. The same code paths as the services, only without deadlines tied to real time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from shared.cpf import ConstrainedParticleFilter, CpfConfig
from shared.interval import pose_contains
from shared.messages import Fix, GnssEpoch, Message, Odometry, PoseDomain
from shared.positioner import Positioner, PositionerConfig
from shared.predictor import Predictor, PredictorConfig
from shared.raster import RoadRaster
from shared.road import RoadContractor
from shared.robust import HorizonProblem, RobustConfig, RobustEstimator, Solver
from sim_feeder.generate import SimRun

Array = np.ndarray


Progress = Callable[[float], None]  # called with the data time reached


def positioner_fixes(
    run: SimRun,
    config: PositionerConfig | None = None,
    budget_s: float = 5.0,
    progress: Progress | None = None,
) -> list[Fix]:
    """The positioner's fix for every epoch of the run, in order."""
    dmap = run.drivable_map()
    pos = Positioner(dmap, config)
    pos.warm_up()
    out = []
    for ep in run.epochs:
        out.append(pos.on_epoch(ep, budget_s=budget_s))
        if progress is not None:
            progress(ep.t)
    return out


def smhf_stream(
    run: SimRun,
    fixes: list[Fix] | PositionerConfig,
    config: RobustConfig | None = None,
    predictor: PredictorConfig | None = None,
    *,
    round_every_s: float = 2.0,
    budget_s: float | None = None,
    raster_cell: float | None = 0.25,
    progress: Progress | None = None,
) -> Iterator[tuple[str, Message]]:
    """The set-membership horizon filter as the stack runs it (Fig. 15): (stream, message) in data
    order — every ``fix``; a robust round (``pose/robust``) at the first fix at least
    ``round_every_s`` after the previous round, caught up by the predictor at once (no latency); a
    ``pose`` at every odometry sample. Every pose carries the configuration's ``q``.

    ``fixes``: one per epoch, solved beforehand; or a positioner configuration, and the positioner
    solves each epoch as it comes with the latest pose as its prior, as in the live stack."""
    cfg = config or RobustConfig()
    dmap = run.drivable_map()
    positioner = None
    if isinstance(fixes, PositionerConfig):
        positioner = Positioner(dmap, fixes)
        positioner.warm_up()
    bounds = run.odometry_bounds()
    est = RobustEstimator(bounds, dmap, cfg)
    est.warm_up()
    raster = RoadRaster.from_map(dmap, raster_cell) if raster_cell else None
    pred = Predictor(bounds, RoadContractor(dmap, dims=(0, 1), planar=True), raster, predictor)
    pred.warm_up()
    next_round, epoch = -math.inf, 0
    for _t, _name, msg in run.events():
        if isinstance(msg, Odometry):
            est.on_odometry(msg)
            pose = pred.on_odometry(msg)
            if pose is not None:
                pose.q, pose.o = cfg.q, pose.o if pose.o is not None else cfg.o
                if positioner is not None and pose.mode != "initializing":
                    positioner.on_pose(pose)
                yield "pose", pose
            if progress is not None:
                progress(msg.t)
        elif isinstance(msg, GnssEpoch):
            if positioner is not None:
                fix = positioner.on_epoch(msg)
            else:
                assert isinstance(fixes, list)
                fix = fixes[epoch]
            epoch += 1
            if abs(fix.t - msg.t) > 1e-6:
                raise ValueError(f"fix {epoch - 1} is for t = {fix.t:.3f} s, its epoch for t = {msg.t:.3f} s")
            yield "fix", fix
            est.on_fix(fix)
            if fix.t < next_round:
                continue
            robust = est.estimate(budget_s=budget_s)
            if robust is None:
                continue
            next_round = fix.t + round_every_s
            yield "pose/robust", robust
            pred.on_robust(robust)


def cpf_stream(
    run: SimRun, config: CpfConfig | None = None, progress: Progress | None = None
) -> Iterator[tuple[str, Message]]:
    """The constrained particle filter (Alg. 1) over the run: a ``cpf/pose`` per odometry sample."""
    dmap = run.drivable_map()
    cpf = ConstrainedParticleFilter(run.odometry_bounds(), dmap, config)
    for _t, _name, msg in run.events():
        if isinstance(msg, GnssEpoch):
            cpf.on_epoch(msg)
        elif isinstance(msg, Odometry):
            yield "cpf/pose", cpf.on_odometry(msg)
            if progress is not None:
                progress(msg.t)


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
    run: SimRun,
    fixes: list[Fix],
    config: RobustConfig | None = None,
    *,
    every: int = 1,
    budget_s: float | None = None,
    solver: Solver | None = None,
    fix_filter: Callable[[int, Fix], Fix] | None = None,
    start_t: float = -math.inf,
) -> Iterator[RoundRecord]:
    """Feed the run's odometry and ``fixes`` (one per epoch) in data order; a round every ``every``
    epochs from ``start_t`` on, yielded with the truth at its time. ``fix_filter(i, fix)`` may alter
    fixes (fault injection)."""
    dmap = run.drivable_map()
    est = RobustEstimator(run.odometry_bounds(), dmap, config)
    est.warm_up()
    step = round(run.scenario.odometry.rate_hz / run.scenario.gnss.rate_hz)
    tr = run.track
    oi = 0
    for i, fix in enumerate(fixes):
        k = i * step
        while oi <= k and oi < len(run.odometry):
            est.on_odometry(run.odometry[oi])
            oi += 1
        est.on_fix(fix_filter(i, fix) if fix_filter else fix)
        if i % every or fix.t < start_t:
            continue
        pose = est.estimate(budget_s=budget_s, solver=solver)
        if pose is None:
            continue
        j = min(k, len(tr.t) - 1)
        truth = np.array([tr.e[j], tr.n[j], tr.psi[j]])
        problem, x0 = est.last_round or (None, None)
        yield RoundRecord(pose, truth, pose_contains(pose.boxes, truth), problem, x0)
