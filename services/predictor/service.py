"""The predictor process: subscribes to ``odom`` and ``pose/robust``, publishes ``pose`` at every
odometry sample and answers the ``pose`` queryable.

The queryable answers the latest pose, or with ``?t=<data time>`` the nearest earlier pose from a
ring buffer of the last ``ring_s`` seconds (a clear error reply when ``t`` is not in it); with
``format=json`` in the selector the reply is JSON, for generic Zenoh tools. Odometry and robust
estimates come on two subscriber threads (Zenoh runs each subscriber's callbacks on its own thread),
one at a time under a lock: between the two streams the order is the order they are handled in.
A pose is in the ring buffer before it is published, so a query after a pose arrived finds it.
"""

from __future__ import annotations

import math
import threading
import time

from pydantic import Field

from shared.estimators.predictor import Predictor, PredictorConfig
from shared.protocol import keys
from shared.protocol.messages import Odometry, PoseDomain
from shared.transport.map_source import MapSource, load_map
from shared.transport.ring import TimeRing
from shared.transport.service import Service, ServiceConfig


class PredictorServiceConfig(ServiceConfig, MapSource):
    predictor: PredictorConfig = PredictorConfig()
    ring_s: float = Field(300.0, gt=0.0)
    #: answer raw pings on setloc/<veh>/probe/ping with the same bytes on setloc/<veh>/probe/pong, so
    #: that a bench can compare the bus's own latency between the same processes
    probe: bool = False


class PredictorService(Service):
    """Map-constrained box-particle predictor: a pose domain at every odometry sample."""

    name = "predictor"
    role = "estimator"
    config_model = PredictorServiceConfig

    def setup(self) -> None:
        cfg: PredictorServiceConfig = self.config  # type: ignore[assignment]
        bounds = cfg.odometry_bounds()
        self.core = Predictor(bounds, load_map(self.bus, cfg), cfg.predictor)
        self.ring: TimeRing[PoseDomain] = TimeRing(cfg.ring_s, "pose")
        self.core_lock = threading.Lock()  # odometry and robust estimates come on two callback threads
        self.pub = self.bus.publisher(keys.stream(cfg.vehicle, "pose"), PoseDomain)
        # handled right in the subscribers' callbacks: a hop to another thread costs a wake-up per sample
        self.subscribe_data("odom", Odometry, self._on_message)
        self.subscribe_data("pose/robust", PoseDomain, self._on_message)
        self.bus.queryable(keys.stream(cfg.vehicle, "pose"), self.ring.answer)
        if cfg.probe:
            root = f"{keys.ROOT}/{cfg.vehicle}/probe"
            self.bus.echo(f"{root}/ping", f"{root}/pong")

    def warm_up(self) -> None:
        self.core.warm_up()

    def on_clock_reset(self) -> None:
        with self.core_lock:
            self.core.reset()
        self.ring.clear()

    def _on_message(self, msg: Odometry | PoseDomain, _key: str) -> None:
        if self.stop.is_set():
            return
        try:
            if isinstance(msg, Odometry):
                self.counters.inc("in")
                t0 = time.perf_counter()
                with self.core_lock:
                    gaps, carried = self.core.counts["odometry_gaps"], self.core.counts["gaps_carried"]
                    pose = self.core.on_odometry(msg)
                    gapped = self.core.counts["odometry_gaps"] > gaps
                    carried = self.core.counts["gaps_carried"] > carried
                if gapped:
                    self.counters.inc("odometry_gaps")
                    if carried:
                        self.counters.inc("gaps_carried")
                        self.log.warning(
                            "odometry gap before t = %.3f s: the state carried across it by the "
                            "dynamics alone (HPL %.0f m)",
                            msg.t,
                            pose.pl.horizontal if pose is not None and pose.pl is not None else math.nan,
                        )
                    else:
                        self.log.warning("odometry gap before t = %.3f s: the state starts again", msg.t)
                if pose is None:
                    self.counters.inc("odometry_out_of_order")
                    return
                self.ring.append(pose)
                self.pub.put(pose)
                self.counters.inc("out")
                self.counters.inc(f"mode_{pose.mode}")
                self.counters.timing("predict", time.perf_counter() - t0)
            else:
                t0 = time.perf_counter()
                with self.core_lock:
                    used = self.core.on_robust(msg)
                self.counters.inc("robust_used" if used else "robust_unused")
                self.counters.timing("catch_up", time.perf_counter() - t0)
        except Exception:
            self.log.exception("failed on %s at t=%.3f", type(msg).__name__, msg.t)
            self.counters.inc("errors")
