"""The positioner process: subscribes to ``gnss/epoch`` (and ``pose`` for its prior), publishes ``fix``.

The map comes from ``map_file`` (a PLY/OBJ/GLB mesh in the local ENU frame), or is fetched once by
id from ``setloc/map/<map_id>`` (the feeder serves it), or is built from a simulator ``scenario``.
Epochs are solved one at a time in arrival order; an epoch that arrives while one is being solved
waits (the queue holds the last few; older ones are dropped and counted, so that the output keeps
up with real time).
"""

from __future__ import annotations

import queue
import threading
import time

import numba
from pydantic import Field

from shared.estimators.positioner import Positioner, PositionerConfig
from shared.protocol import keys
from shared.protocol.messages import Fix, GnssEpoch, PoseDomain
from shared.transport.map_source import MapSource, load_map
from shared.transport.service import Service, ServiceConfig


class PositionerServiceConfig(ServiceConfig, MapSource):
    queue_depth: int = 4
    positioner: PositionerConfig = PositionerConfig()
    # the epoch thread's kernel threads: an epoch's kernels run on small batches, whose parallel
    # regions wait for a core another process holds (one busy process beside it: 40 ms p50 and
    # 277 ms at worst an epoch on two threads, 20 and 45 ms on one; idle, 12 and 13 ms)
    threads: int = Field(1, ge=1, le=64)


class PositionerService(Service):
    """Tightly coupled GPS – 3D map positioning, one fix per epoch."""

    name = "positioner"
    role = "estimator"
    config_model = PositionerServiceConfig

    def setup(self) -> None:
        cfg: PositionerServiceConfig = self.config  # type: ignore[assignment]
        self.drivable = load_map(self.bus, cfg)
        model = cfg.load_error_model()
        self.core = Positioner(self.drivable, cfg.positioner, error_model=model)
        self.log.info(
            "map %s: %d facets; risk r = %.3g; pseudorange bounds: %s",
            self.drivable.map_id,
            len(self.drivable.faces),
            cfg.positioner.risk,
            f"error model {cfg.error_model}, {model.describe()}" if model else "Eq. 6 with the stated σ",
        )
        self.fix_pub = self.bus.publisher(keys.stream(cfg.vehicle, "fix"), Fix, block=True)
        self.queue: queue.Queue[GnssEpoch] = queue.Queue(maxsize=cfg.queue_depth)
        self.reset_due = threading.Event()  # the data clock was reset: the epoch thread starts again
        self.subscribe_data("gnss/epoch", GnssEpoch, self._on_epoch)
        self.subscribe_data("pose", PoseDomain, lambda p, _k: self.core.on_pose(p))

    def warm_up(self) -> None:
        self.core.warm_up()

    def start(self) -> None:
        threading.Thread(target=self._work, name="positioner", daemon=True).start()

    def on_clock_reset(self) -> None:
        with self.queue.mutex:
            self.queue.queue.clear()
        self.reset_due.set()

    def _on_epoch(self, epoch: GnssEpoch, _key: str) -> None:
        self.counters.inc("in")
        try:
            self.queue.put_nowait(epoch)
        except queue.Full:
            self.queue.get_nowait()  # drop the oldest: keep up with real time
            self.counters.inc("epochs_dropped_late")
            self.queue.put_nowait(epoch)

    def _work(self) -> None:
        # numba's thread count is per calling thread: set it on the one that solves the epochs
        numba.set_num_threads(min(self.config.threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
        while not self.stop.is_set():
            try:
                epoch = self.queue.get(timeout=0.2)
            except queue.Empty:
                continue
            if self.reset_due.is_set():
                self.reset_due.clear()
                self.core.reset()
            t0 = time.perf_counter()
            try:
                fix = self.core.on_epoch(epoch)
            except Exception:
                self.log.exception("epoch at t=%.3f failed", epoch.t)
                self.counters.inc("errors")
                continue
            self.fix_pub.put(fix)
            self.counters.inc("out")
            self.counters.inc(f"fix_{fix.status}")
            self.counters.timing("epoch", time.perf_counter() - t0)
