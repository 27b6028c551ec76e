"""The integrity monitor's rules (PAPER §VII-C), one definition for the live monitor and the report.

Each epoch is judged by its horizontal position error HPE (the point estimate against the truth),
its horizontal protection level HPL and the alert limit AL, in the regions of the Stanford diagram:

| region | condition |
|---|---|
| ``nominal`` | HPE ≤ HPL ≤ AL |
| ``misleading`` | HPL < HPE ≤ AL |
| ``hazardously_misleading`` | HPL ≤ AL < HPE |
| ``unavailable`` | HPL > AL, HPE ≤ HPL |
| ``unavailable_misleading`` | AL < HPL < HPE |

*Misleading information* is any epoch whose error exceeds its protection level (HPE > HPL), whether
or not the protection level was within the alert limit: the last four rows but ``unavailable``.
"""

from __future__ import annotations

import bisect
import collections
import itertools
import math
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.intervals.interval import pose_contains
from shared.protocol.clock import SampleGaps
from shared.protocol.messages import Fix, Integrity, Odometry, PoseDomain, Truth

Array = np.ndarray

REGIONS = ("nominal", "misleading", "hazardously_misleading", "unavailable", "unavailable_misleading")


def stanford_region(hpe: float, hpl: float, al: float) -> str:
    """The Stanford-diagram region of one epoch (see the module's table)."""
    if hpl > al:
        return "unavailable_misleading" if hpe > hpl else "unavailable"
    if hpe <= hpl:
        return "nominal"
    return "misleading" if hpe <= al else "hazardously_misleading"


def stanford_counts(hpe: Array, hpl: Array, al: float) -> dict[str, int]:
    """Epochs per region, and ``misleading_information`` (HPE > HPL), over arrays of epochs."""
    hpe, hpl = np.asarray(hpe, dtype=float), np.asarray(hpl, dtype=float)
    regions = collections.Counter(stanford_region(e, p, al) for e, p in zip(hpe, hpl, strict=True))
    out = {r: regions[r] for r in REGIONS}
    out["misleading_information"] = int(np.sum(hpe > hpl))
    return out


def horizontal_pl(pose: PoseDomain) -> float:
    """The pose's horizontal protection level (∞ without one)."""
    return pose.pl.horizontal if pose.pl is not None else math.inf


def available(pose: PoseDomain, al: float) -> bool:
    """A pose serves the alert limit: past initialization, with a domain and HPL ≤ AL."""
    return pose.mode != "initializing" and pose.hull is not None and horizontal_pl(pose) <= al


class MonitorConfig(BaseModel):
    """The integrity monitor's settings (the service's, and an evaluation's)."""

    model_config = ConfigDict(extra="forbid")

    alert_limit_m: float = Field(10.0, gt=0.0)
    robust_stale_s: float = Field(3.0, gt=0.0)
    fix_window: int = Field(40, ge=1)
    inconsistent_rate: float = Field(0.25, ge=0.0, le=1.0)
    no_fix_after: int = Field(4, ge=1)  # this many fixes in a row without a solution: ``no_fix``
    odometry_gap_alarm_s: float = Field(10.0, gt=0.0)  # data seconds ``odometry_gap`` stays raised
    off_map_alarm_s: float = Field(10.0, gt=0.0)  # data seconds ``off_map`` stays raised after it ends


class IntegrityMonitor:
    """The monitor's state machine: ``on_fix``, ``on_robust``, ``on_truth``, then ``judge`` each pose
    into an :class:`Integrity` with its alarms and the run's counters. The integrity service adds
    what only a live process knows (staleness by the wall clock, liveliness); ``setloc eval`` runs it
    as it is.

    Alarms: ``robust_stale`` (the pose's robust estimate older than ``robust_stale_s``),
    ``deadline_miss`` (the last robust round was cut by its deadline), ``workers_lost``,
    ``positioner_inconsistent`` (share of inconsistent fixes over the last ``fix_window`` above
    ``inconsistent_rate``), ``no_fix`` (the last ``no_fix_after`` epochs gave no position: too few
    satellites, a tunnel), ``odometry_gap`` (for ``odometry_gap_alarm_s`` after odometry resumed from
    a gap: the state was dropped, nothing is carried across it), ``off_map`` (the pose domain emptied
    against the map: the vehicle drives where the map has no road, or an estimate was wrong; raised
    while the predictor flags its poses so — dead reckoning without the map, no domain after giving
    up, a new estimate on probation — and for ``off_map_alarm_s`` after). With a truth at the pose's time:
    the true horizontal error, whether the truth is in the domain, the Stanford regions and
    misleading information."""

    TRUTH_KEPT_S = 30.0

    def __init__(self, config: MonitorConfig | None = None) -> None:
        self.config = config or MonitorConfig()
        self.counts: dict[str, int] = {r: 0 for r in REGIONS}
        self.counts.update(
            poses=0,
            truth_inside=0,
            truth_outside=0,
            misleading_information=0,
            stale_pose=0,
            deadline_misses=0,
            workers_lost=0,
            robust_rounds=0,
        )
        self.fixes: collections.deque[str] = collections.deque(maxlen=self.config.fix_window)
        self.truth_t: collections.deque[float] = collections.deque()
        self.truth: collections.deque[Truth] = collections.deque()
        self.last_robust: PoseDomain | None = None
        self.gaps = SampleGaps()
        self.gap_end_t: float | None = None  # the first odometry sample after the last gap
        self.off_map_t: float | None = None  # the last pose flagged off the map

    def reset(self) -> None:
        """Forget the truth and the last robust estimate (the counts stay): the data clock changed."""
        self.truth_t.clear()
        self.truth.clear()
        self.last_robust = None
        self.off_map_t = None

    def on_fix(self, fix: Fix) -> None:
        self.fixes.append(fix.status)

    def on_odometry(self, odo: Odometry) -> None:
        if self.gaps.observe(odo.t) is not None:
            self.gap_end_t = odo.t

    def on_robust(self, pose: PoseDomain) -> None:
        self.last_robust = pose
        self.counts["robust_rounds"] += 1
        self.counts["deadline_misses"] += int(pose.timed_out)
        self.counts["workers_lost"] += pose.workers_lost

    def on_truth(self, tr: Truth) -> None:
        self.truth.append(tr)
        self.truth_t.append(tr.t)
        while self.truth_t and self.truth_t[0] < tr.t - self.TRUTH_KEPT_S:
            self.truth.popleft()
            self.truth_t.popleft()

    def truth_at(self, t: float) -> Truth | None:
        i = bisect.bisect_left(self.truth_t, t - 1e-6)
        if i < len(self.truth_t) and abs(self.truth_t[i] - t) < 1e-6:
            return self.truth[i]
        return None

    def alarms(self, pose: PoseDomain | None) -> list[str]:
        cfg = self.config
        out = []
        if pose is not None and pose.mode != "initializing" and pose.age_s > cfg.robust_stale_s:
            out.append("robust_stale")
        rob = self.last_robust
        if rob is not None and rob.timed_out:
            out.append("deadline_miss")
        if rob is not None and rob.workers_lost:
            out.append("workers_lost")
        if self.fixes and self.fixes.count("inconsistent") / len(self.fixes) > cfg.inconsistent_rate:
            out.append("positioner_inconsistent")
        n = cfg.no_fix_after
        if len(self.fixes) >= n and all(
            s == "insufficient" for s in itertools.islice(reversed(self.fixes), n)
        ):
            out.append("no_fix")
        if (
            pose is not None
            and self.gap_end_t is not None
            and 0.0 <= pose.t - self.gap_end_t <= cfg.odometry_gap_alarm_s
        ):
            out.append("odometry_gap")
        if pose is not None and self._off_map(pose):
            out.append("off_map")
        return out

    def _off_map(self, pose: PoseDomain) -> bool:
        """Raised while the poses are flagged ``off_map`` and for ``off_map_alarm_s`` after."""
        if pose.off_map:
            self.off_map_t = pose.t
            return True
        if self.off_map_t is not None and 0.0 <= pose.t - self.off_map_t <= self.config.off_map_alarm_s:
            return True
        self.off_map_t = None
        return False

    def judge(self, pose: PoseDomain, extra_alarms: Sequence[str] = ()) -> Integrity:
        """The pose against the alert limit (and the truth, where there is one), counted."""
        al = self.config.alert_limit_m
        self.counts["poses"] += 1
        hpl = horizontal_pl(pose)
        msg = Integrity(
            t=pose.t,
            R=pose.R,
            pl=pose.pl,
            alert_limit=al,
            available=available(pose, al),
            stale=False,
            alarms=[*self.alarms(pose), *extra_alarms],
        )
        tr = self.truth_at(pose.t)
        if tr is not None and pose.point is not None and pose.mode != "initializing":
            err = float(math.hypot(pose.point[0] - tr.e, pose.point[1] - tr.n))
            inside = pose_contains(pose.boxes, np.array([tr.e, tr.n, tr.heading]))
            msg.true_error, msg.truth_inside = err, inside
            self.counts["truth_inside" if inside else "truth_outside"] += 1
            self.counts[stanford_region(err, hpl, al)] += 1
            self.counts["misleading_information"] += int(err > hpl)
        msg.counters = dict(self.counts)
        return msg

    def stale(self, pose: PoseDomain, extra_alarms: Sequence[str] = ()) -> Integrity:
        """No pose came when one was due: the last one, unavailable, with the ``stale_pose`` alarm."""
        self.counts["stale_pose"] += 1
        return Integrity(
            t=pose.t,
            R=pose.R,
            pl=pose.pl,
            alert_limit=self.config.alert_limit_m,
            available=False,
            stale=True,
            alarms=["stale_pose", *self.alarms(pose), *extra_alarms],
            counters=dict(self.counts),
        )
