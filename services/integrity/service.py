"""The integrity monitor: one ``Integrity`` per pose on ``setloc/<veh>/integrity``, and a queryable
answering the latest one with the run's counters.

Each pose is judged against the alert limit: available when its horizontal protection level is
within it (and the predictor is past initialization). Alarms: ``stale_pose`` (no pose for two
odometry periods: published from a timer, since no pose comes to carry it), ``robust_stale`` (the
pose's robust estimate is older than ``robust_stale_s``), ``deadline_miss`` (the last robust round
was cut by its deadline), ``workers_lost``, ``positioner_inconsistent`` (share of inconsistent fixes
over the last ``fix_window`` above ``inconsistent_rate``), ``gone:<service>/<instance>`` (a
liveliness token of the vehicle or of the pool vanished). In simulation (a ``truth`` stream) it adds
the true horizontal error, whether the truth is inside the domain, and the running counts of the
Stanford-diagram regions and of misleading information, by the rules of
:mod:`shared.integrity.monitor` (the report applies the same ones).
"""

from __future__ import annotations

import bisect
import collections
import math
import threading
import time

import numpy as np
from pydantic import Field

from shared.integrity.monitor import REGIONS, available, horizontal_pl, stanford_region
from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.messages import Fix, Integrity, Odometry, PoseDomain, Truth
from shared.transport.bus import QueryRejected, Request
from shared.transport.service import Service, ServiceConfig


class IntegrityConfig(ServiceConfig):
    alert_limit_m: float = Field(10.0, gt=0.0)
    robust_stale_s: float = Field(3.0, gt=0.0)
    odometry_period_s: float = Field(0.05, gt=0.0)  # until measured from the odometry stream
    fix_window: int = Field(40, ge=1)
    inconsistent_rate: float = Field(0.25, ge=0.0, le=1.0)


class IntegrityService(Service):
    """Integrity monitor: availability against the alert limit, staleness and fault alarms."""

    name = "integrity"
    role = "estimator"
    config_model = IntegrityConfig
    tick_period_s = 0.05

    def setup(self) -> None:
        cfg: IntegrityConfig = self.config  # type: ignore[assignment]
        v = cfg.vehicle
        self.lock = threading.Lock()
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
        self.truth_t: collections.deque[float] = collections.deque()
        self.truth: collections.deque[Truth] = collections.deque()
        self.fixes: collections.deque[str] = collections.deque(maxlen=cfg.fix_window)
        self.gone: set[str] = set()
        self.last_pose: PoseDomain | None = None
        self.last_pose_at = 0.0
        self.last_odo_t: float | None = None
        self.odo_period = cfg.odometry_period_s
        self.last_robust: PoseDomain | None = None
        self.latest: Integrity | None = None
        self.pub = self.bus.publisher(keys.stream(v, "integrity"), Integrity)
        self.bus.subscribe(keys.stream(v, "pose"), PoseDomain, self._on_pose)
        self.bus.subscribe(keys.stream(v, "pose/robust"), PoseDomain, self._on_robust)
        self.bus.subscribe(keys.stream(v, "fix"), Fix, self._on_fix)
        self.bus.subscribe(keys.stream(v, "truth"), Truth, self._on_truth)
        self.bus.subscribe(keys.stream(v, "odom"), Odometry, self._on_odometry)
        self.bus.watch(keys.alive_all(v), self._on_token)
        self.bus.watch(keys.alive_all(keys.POOL), self._on_token)
        self.bus.queryable(keys.stream(v, "integrity"), self._answer)

    def _on_token(self, key: str, alive: bool) -> None:
        who = "/".join(key.rsplit("/", 2)[-2:])
        with self.lock:
            if alive:
                self.gone.discard(who)
            elif who != f"{self.name}/{self.config.instance}":
                self.gone.add(who)

    def _on_odometry(self, odo: Odometry, _key: str) -> None:
        with self.lock:
            if self.last_odo_t is not None and odo.t > self.last_odo_t:
                self.odo_period = 0.9 * self.odo_period + 0.1 * (odo.t - self.last_odo_t)
            self.last_odo_t = odo.t

    def _on_truth(self, tr: Truth, _key: str) -> None:
        with self.lock:
            self.truth.append(tr)
            self.truth_t.append(tr.t)
            while self.truth_t and self.truth_t[0] < tr.t - 30.0:
                self.truth.popleft()
                self.truth_t.popleft()

    def _on_fix(self, fix: Fix, _key: str) -> None:
        with self.lock:
            self.fixes.append(fix.status)

    def _on_robust(self, pose: PoseDomain, _key: str) -> None:
        with self.lock:
            self.last_robust = pose
            self.counts["robust_rounds"] += 1
            self.counts["deadline_misses"] += int(pose.timed_out)
            self.counts["workers_lost"] += pose.workers_lost

    def _truth_at(self, t: float) -> Truth | None:
        i = bisect.bisect_left(self.truth_t, t - 1e-6)
        if i < len(self.truth_t) and abs(self.truth_t[i] - t) < 1e-6:
            return self.truth[i]
        return None

    def _alarms(self, pose: PoseDomain | None, stale: bool) -> list[str]:
        cfg: IntegrityConfig = self.config  # type: ignore[assignment]
        alarms = []
        if stale:
            alarms.append("stale_pose")
        if pose is not None and pose.mode != "initializing" and pose.age_s > cfg.robust_stale_s:
            alarms.append("robust_stale")
        rob = self.last_robust
        if rob is not None and rob.timed_out:
            alarms.append("deadline_miss")
        if rob is not None and rob.workers_lost:
            alarms.append("workers_lost")
        if self.fixes and self.fixes.count("inconsistent") / len(self.fixes) > cfg.inconsistent_rate:
            alarms.append("positioner_inconsistent")
        alarms += [f"gone:{g}" for g in sorted(self.gone)]
        return alarms

    def _on_pose(self, pose: PoseDomain, _key: str) -> None:
        cfg: IntegrityConfig = self.config  # type: ignore[assignment]
        self.counters.inc("in")
        with self.lock:
            self.last_pose, self.last_pose_at = pose, time.monotonic()
            self.counts["poses"] += 1
            hpl = horizontal_pl(pose)
            msg = Integrity(
                t=pose.t,
                R=pose.R,
                pl=pose.pl,
                alert_limit=cfg.alert_limit_m,
                available=available(pose, cfg.alert_limit_m),
                stale=False,
                alarms=self._alarms(pose, False),
            )
            tr = self._truth_at(pose.t)
            if tr is not None and pose.point is not None and pose.mode != "initializing":
                err = float(math.hypot(pose.point[0] - tr.e, pose.point[1] - tr.n))
                inside = pose_contains(pose.boxes, np.array([tr.e, tr.n, tr.heading]))
                msg.true_error, msg.truth_inside = err, inside
                self.counts["truth_inside" if inside else "truth_outside"] += 1
                self.counts[stanford_region(err, hpl, cfg.alert_limit_m)] += 1
                self.counts["misleading_information"] += int(err > hpl)
            msg.counters = dict(self.counts)
            self.latest = msg
        self.pub.put(msg)
        self.counters.inc("out")

    def tick(self) -> None:
        """Staleness: no pose for two odometry periods raises the alarm on a message of its own."""
        cfg: IntegrityConfig = self.config  # type: ignore[assignment]
        with self.lock:
            if self.last_pose is None or time.monotonic() - self.last_pose_at <= 2 * self.odo_period:
                return
            self.counts["stale_pose"] += 1
            msg = Integrity(
                t=self.last_pose.t,
                R=self.last_pose.R,
                pl=self.last_pose.pl,
                alert_limit=cfg.alert_limit_m,
                available=False,
                stale=True,
                alarms=self._alarms(self.last_pose, True),
                counters=dict(self.counts),
            )
            self.latest = msg
        self.pub.put(msg)

    def _answer(self, _req: Request) -> Integrity:
        with self.lock:
            if self.latest is None:
                raise QueryRejected("no pose judged yet")
            return self.latest
