"""Offline runs of the estimators on a simulated run, in data order and without the bus.

``positioner_fixes`` solves every GNSS epoch; ``robust_rounds`` feeds those fixes and the odometry
to the robust estimator and runs a round every ``every`` epochs, comparing each domain with the
truth. The same code paths as the services, only without deadlines tied to real time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from shared.drivable import DrivableMap
from shared.interval import pose_contains
from shared.messages import Fix, PoseDomain
from shared.positioner import Positioner, PositionerConfig
from shared.robust import HorizonProblem, RobustConfig, RobustEstimator, Solver
from sim_feeder.generate import SimRun

Array = np.ndarray


def positioner_fixes(run: SimRun, config: PositionerConfig | None = None, budget_s: float = 5.0) -> list[Fix]:
    """The positioner's fix for every epoch of the run, in order."""
    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    pos = Positioner(dmap, config)
    pos.warm_up()
    return [pos.on_epoch(ep, budget_s=budget_s) for ep in run.epochs]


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
    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    est = RobustEstimator(run.scenario.odometry.bounds(), dmap, config)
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
