"""The horizon process: subscribes to ``fix`` and ``odom``, publishes ``pose/robust`` once per fix.

The schedule is :class:`shared.estimators.pipeline.HorizonStage`'s, the one ``setloc eval`` runs:
each incoming fix (one per GNSS epoch) is offered to the position buffer and starts a round at the
time of the latest odometry sample, with a deadline of ``robust.budget_s`` (keep it below the GNSS
period). Rounds run on the SIVIA worker pool when workers are alive (``use_pool``), in this process
otherwise; a worker that gave no reply is suspended until it answers again (``shared.transport.pool``).
Fixes that arrive while a round runs wait; only the newest round is worth running, so older
pending fixes are buffered without a round of their own (counted). A fix whose position risk
differs from the one the configuration implies (R, o, q) raises an alarm: it is counted, logged
and shown in the status.
"""

from __future__ import annotations

import collections
import threading

from shared.estimators.horizon import RobustConfig
from shared.estimators.pipeline import HorizonStage, off_map_reckoning
from shared.protocol import keys
from shared.protocol.messages import Fix, Odometry, PoseDomain, ServiceStatus
from shared.transport.map_source import MapSource, load_map
from shared.transport.pool import WorkerPool
from shared.transport.service import Service, ServiceConfig


class HorizonServiceConfig(ServiceConfig, MapSource):
    robust: RobustConfig = RobustConfig()
    use_pool: bool = True
    chunks_per_worker: int = 8


class HorizonService(Service):
    """Robust pose estimation on the data horizon with the q-relaxed horizon contractor."""

    name = "horizon"
    role = "estimator"
    config_model = HorizonServiceConfig

    def setup(self) -> None:
        cfg: HorizonServiceConfig = self.config  # type: ignore[assignment]
        bounds = cfg.odometry_bounds()
        self.drivable = load_map(self.bus, cfg)
        # fixes bounded by a learned error model are tens to hundreds of metres wide: the buffer's
        # spacing and ε follow them (the settings left at their defaults, as setloc eval's)
        robust = cfg.robust.for_learned_model() if cfg.error_model else cfg.robust
        self.stage = HorizonStage(bounds, self.drivable, robust, self.counters, self.log)
        self.worker_pool = (
            WorkerPool(
                self.bus, cfg.vehicle, self.stage.core.local_solver(), chunks_per_worker=cfg.chunks_per_worker
            )
            if cfg.use_pool
            else None
        )
        self.log.info(
            "map %s; R = %.3g, o = %d, q = %d → position risk r = %.3g; round budget %.0f ms; "
            "buffer density %g, ε share %g",
            self.drivable.map_id,
            robust.R,
            robust.o,
            robust.q,
            self.stage.core.r,
            robust.budget_s * 1e3,
            robust.density,
            robust.eps_share,
        )
        self.pub = self.bus.publisher(keys.stream(cfg.vehicle, "pose/robust"), PoseDomain, block=True)
        self.odo_in: collections.deque[Odometry] = collections.deque()
        self.fix_in: collections.deque[Fix] = collections.deque()
        self.wake = threading.Event()
        self.reset_due = threading.Event()  # the data clock was reset: the round thread starts again
        self.subscribe_data("odom", Odometry, self._on_odometry)
        self.subscribe_data("fix", Fix, self._on_fix)
        self.off_map_t: float | None = None  # the newest pose flagged off the map (its fixes go)
        self.off_map_lock = threading.Lock()
        self.pose_in: PoseDomain | None = None
        self.subscribe_data("pose", PoseDomain, self._on_pose)

    def warm_up(self) -> None:
        self.stage.core.warm_up()

    def status(self) -> ServiceStatus:
        """The counters, with the pool's workers that gave no reply and those back since."""
        st = super().status()
        if getattr(self, "worker_pool", None) is not None:
            for name in ("workers_suspended", "workers_resumed"):
                st.counters[name] = self.worker_pool.counts[name]
        return st

    def start(self) -> None:
        self.thread = threading.Thread(target=self._work, name="horizon", daemon=True)
        self.thread.start()

    def teardown(self) -> None:
        if hasattr(self, "thread"):
            self.thread.join(timeout=2.0)  # a round ends by its deadline; then the bus may close
        if self.worker_pool is not None:
            self.worker_pool.close()

    def on_clock_reset(self) -> None:
        self.pose_in = None  # of the old clock: never a prior on the new one
        self.odo_in.clear()
        self.fix_in.clear()
        self.reset_due.set()
        self.wake.set()

    def _on_odometry(self, odo: Odometry, _key: str) -> None:
        self.odo_in.append(odo)  # deque appends are atomic; the round thread drains them

    def _on_pose(self, pose: PoseDomain, _key: str) -> None:
        self.pose_in = pose  # the newest: the prior of a horizon that has none (read by the round thread)
        if off_map_reckoning(pose):
            with self.off_map_lock:  # read and cleared by the round thread
                self.off_map_t = max(pose.t, self.off_map_t if self.off_map_t is not None else pose.t)
            self.wake.set()

    def _on_fix(self, fix: Fix, _key: str) -> None:
        self.counters.inc("in")
        self.fix_in.append(fix)
        self.wake.set()

    def _work(self) -> None:
        while not self.stop.is_set():
            if not self.wake.wait(0.2):
                continue
            self.wake.clear()
            if self.reset_due.is_set():
                self.reset_due.clear()
                self.stage.reset()
            with self.off_map_lock:
                off, self.off_map_t = self.off_map_t, None
            if off is not None:
                self.stage.off_map(off)
            fixes = []  # the fixes first: odometry that came meanwhile is then in for their round
            while self.fix_in:
                fixes.append(self.fix_in.popleft())
            while self.odo_in:
                self.stage.on_odometry(self.odo_in.popleft())
            pose_in = self.pose_in
            if pose_in is not None:
                self.stage.adopt(pose_in)  # taken only while there is no last domain
            if not self.stage.offer(fixes):
                continue
            try:
                pose = self.stage.round(self.worker_pool)
            except Exception:
                self.log.exception("round at t=%.3f failed", fixes[-1].t)
                self.counters.inc("errors")
                continue
            if pose is not None:
                self.pub.put(pose)
