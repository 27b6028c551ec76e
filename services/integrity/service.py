"""The integrity monitor: one ``Integrity`` per pose on ``setloc/<veh>/integrity``, and a queryable
answering the latest one with the run's counters.

Each pose is judged against the alert limit: available when its horizontal protection level is
within it (and the predictor is past initialization). Alarms: ``stale_pose`` (no pose for two
odometry periods: published from a timer, since no pose comes to carry it), ``robust_stale`` (the
pose's robust estimate is older than ``robust_stale_s``), ``deadline_miss`` (the last robust round
was cut by its deadline), ``workers_lost``, ``positioner_inconsistent`` (share of inconsistent fixes
over the last ``fix_window`` above ``inconsistent_rate``), ``no_fix`` (the last epochs gave no
position: a tunnel), ``odometry_gap`` (odometry resumed after a gap), ``gone:<service>/<instance>`` (a
liveliness token of the vehicle or of the pool vanished), ``clock_<kind>:<stream>`` (a message of
that stream whose data time the data clock rejected in the last ten seconds: ``future``, ``stale``,
``backwards``, ``repeat``; :mod:`shared.protocol.clock`) and ``clock_reset`` (the streams' clock
started again, e.g. a feeder restarted at zero: the state built on the old one was dropped). In
simulation (a ``truth`` stream) it adds the true horizontal error, whether the truth is inside the
domain, and the running counts of the Stanford-diagram regions and of misleading information, by
the rules of :mod:`shared.integrity.monitor` (the report applies the same ones).

With a map (``scenario``, ``map_id`` or ``map_file`` with its ``roads.json``) that has road segments,
it also publishes a :class:`RoadMatch` per pose on ``setloc/<veh>/road``: the road segments the pose
domain touches (:mod:`shared.map.segments`), holding the true one with the pose's risk, and answers
queries on that key (the newest, or ``?t=T`` from the last ``road_ring_s``: ``setloc pose``).
"""

from __future__ import annotations

import threading
import time

from pydantic import Field

from shared.integrity.monitor import IntegrityMonitor, MonitorConfig
from shared.protocol import keys
from shared.protocol.messages import Fix, Integrity, Odometry, PoseDomain, RoadMatch, Truth
from shared.transport.bus import QueryRejected, Request
from shared.transport.map_source import MapSource, load_roads
from shared.transport.ring import TimeRing
from shared.transport.service import Service, ServiceConfig


class IntegrityConfig(ServiceConfig, MonitorConfig, MapSource):
    odometry_period_s: float = Field(0.05, gt=0.0)  # until measured from the odometry stream
    road_ring_s: float = Field(300.0, gt=0.0)  # the road matches answered by ``setloc/<veh>/road?t=``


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
        self.core = IntegrityMonitor(MonitorConfig.model_validate(cfg.model_dump(include=MONITOR_FIELDS)))
        self.gone: set[str] = set()
        self.last_pose: PoseDomain | None = None
        self.last_pose_at = 0.0
        self.last_odo_t: float | None = None
        self.odo_period = cfg.odometry_period_s
        self.latest: Integrity | None = None
        self.pub = self.bus.publisher(keys.stream(v, "integrity"), Integrity)
        self.roads = load_roads(self.bus, cfg)
        self.road_pub = self.bus.publisher(keys.stream(v, "road"), RoadMatch) if self.roads else None
        self.road_ring: TimeRing[RoadMatch] = TimeRing(cfg.road_ring_s, "road match")
        if self.roads:
            self.log.info("road identification on %d road segments", len(self.roads))
            self.bus.queryable(keys.stream(v, "road"), self.road_ring.answer)
        self.subscribe_data("pose", PoseDomain, self._on_pose)
        self.subscribe_data("pose/robust", PoseDomain, self._locked(self.core.on_robust))
        self.subscribe_data("fix", Fix, self._locked(self.core.on_fix))
        self.subscribe_data("truth", Truth, self._locked(self.core.on_truth))
        self.subscribe_data("odom", Odometry, self._on_odometry)
        self.bus.watch(keys.alive_all(v), self._on_token)
        self.bus.watch(keys.alive_all(keys.POOL), self._on_token)
        self.bus.queryable(keys.stream(v, "integrity"), self._answer)

    def _locked(self, fn):
        def call(msg, _key: str) -> None:
            with self.lock:
                fn(msg)

        return call

    def _on_token(self, key: str, alive: bool) -> None:
        who = "/".join(key.rsplit("/", 2)[-2:])
        with self.lock:
            if alive:
                self.gone.discard(who)
            elif who != f"{self.name}/{self.config.instance}":
                self.gone.add(who)

    def _on_odometry(self, odo: Odometry, _key: str) -> None:
        with self.lock:
            self.core.on_odometry(odo)
            if self.last_odo_t is not None and odo.t > self.last_odo_t:
                self.odo_period = 0.9 * self.odo_period + 0.1 * (odo.t - self.last_odo_t)
            self.last_odo_t = odo.t

    def on_clock_reset(self) -> None:
        with self.lock:
            self.core.reset()
            self.last_odo_t = None
        self.road_ring.clear()

    def _own_alarms(self) -> list[str]:
        """The alarms only this process knows: services gone, and the data clock's faults."""
        return [f"gone:{g}" for g in sorted(self.gone)] + self.clock.alarms()

    def _on_pose(self, pose: PoseDomain, _key: str) -> None:
        self.counters.inc("in")
        with self.lock:
            self.last_pose, self.last_pose_at = pose, time.monotonic()
            msg = self.latest = self.core.judge(pose, self._own_alarms())
        self.pub.put(msg)
        self.counters.inc("out")
        if self.roads is not None and self.road_pub is not None:
            match = self.roads.match(pose)
            self.road_ring.append(match)
            self.road_pub.put(match)
            self.counters.inc("road_unique" if match.unique else "road_ambiguous")

    def tick(self) -> None:
        """Staleness: no pose for two odometry periods raises the alarm on a message of its own."""
        with self.lock:
            if self.last_pose is None or time.monotonic() - self.last_pose_at <= 2 * self.odo_period:
                return
            msg = self.latest = self.core.stale(self.last_pose, self._own_alarms())
        self.pub.put(msg)

    def _answer(self, _req: Request) -> Integrity:
        with self.lock:
            if self.latest is None:
                raise QueryRejected("no pose judged yet")
            return self.latest


MONITOR_FIELDS = set(MonitorConfig.model_fields)
