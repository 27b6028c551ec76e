"""The CPF process: subscribes to ``gnss/epoch`` and ``odom``, publishes ``cpf/pose`` at every
odometry sample (PAPER §II-C, Alg. 1). The baseline the set-membership estimates are compared with;
its ±k·σ bounds carry no guarantee. Messages are handled in the subscribers' callbacks under one
lock, in arrival order.
"""

from __future__ import annotations

import threading
import time

from shared.estimators.cpf import ConstrainedParticleFilter, CpfConfig
from shared.protocol import keys
from shared.protocol.messages import GnssEpoch, Odometry, PoseDomain
from shared.transport.map_source import MapSource, load_map
from shared.transport.service import Service, ServiceConfig


class CpfServiceConfig(ServiceConfig, MapSource):
    cpf: CpfConfig = CpfConfig()


class CpfService(Service):
    """Constrained particle filter: a Gaussian pose at every odometry sample."""

    name = "cpf"
    role = "estimator"
    config_model = CpfServiceConfig

    def setup(self) -> None:
        cfg: CpfServiceConfig = self.config  # type: ignore[assignment]
        self.core = ConstrainedParticleFilter(
            cfg.odometry_bounds(), load_map(self.bus, cfg), cfg.cpf, cfg.load_error_model()
        )
        self.lock = threading.Lock()
        self.pub = self.bus.publisher(keys.stream(cfg.vehicle, "cpf/pose"), PoseDomain)
        self.subscribe_data("odom", Odometry, self._on_message)
        self.subscribe_data("gnss/epoch", GnssEpoch, self._on_message)
        self.log.info("%d particles, ±%.2fσ bounds", cfg.cpf.particles, cfg.cpf.k_sigma)

    def on_clock_reset(self) -> None:
        with self.lock:
            self.core.reset()

    def _on_message(self, msg: Odometry | GnssEpoch, _key: str) -> None:
        if self.stop.is_set():
            return
        try:
            t0 = time.perf_counter()
            if isinstance(msg, GnssEpoch):
                with self.lock:
                    used = self.core.on_epoch(msg)
                self.counters.inc("gps_used" if used else "gps_unused")
                return
            self.counters.inc("in")
            with self.lock:
                pose = self.core.on_odometry(msg)
            pose.compute_ms = (time.perf_counter() - t0) * 1e3
            self.pub.put(pose)
            self.counters.inc("out")
            self.counters.inc(f"mode_{pose.mode}")
            self.counters.timing("step", time.perf_counter() - t0)
        except Exception:
            self.log.exception("failed on %s at t=%.3f", type(msg).__name__, msg.t)
            self.counters.inc("errors")
