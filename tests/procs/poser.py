"""Test process: publishes a pose on ``setloc/<veh>/pose`` at 20 Hz (initializing, or with ``boxes``
> 0 a robust domain of that many boxes moving east at 10 m/s, with its truth on ``truth``), silent
from ``silent_from_s`` to ``silent_to_s`` after its start, and exits cleanly at ``exit_after_s``."""

from __future__ import annotations

import sys
import time

import numpy as np

from shared.protocol import keys
from shared.protocol.messages import PoseDomain, Truth
from shared.transport.service import Service, ServiceConfig


class PoserConfig(ServiceConfig):
    exit_after_s: float = 4.0
    silent_from_s: float = 1e9
    silent_to_s: float = 1e9
    boxes: int = 0


class Poser(Service):
    name = "poser"
    config_model = PoserConfig
    tick_period_s = 0.05

    def setup(self) -> None:
        self.pub = self.bus.publisher(keys.stream(self.config.vehicle, "pose"), PoseDomain)
        self.truth = self.bus.publisher(keys.stream(self.config.vehicle, "truth"), Truth)
        self.rng = np.random.default_rng(0)

    def tick(self) -> None:
        cfg: PoserConfig = self.config  # type: ignore[assignment]
        age = time.monotonic() - self.started
        if age >= cfg.exit_after_s:
            self.stop.set()
        elif not cfg.silent_from_s <= age < cfg.silent_to_s:
            if cfg.boxes == 0:
                self.pub.put(
                    PoseDomain(t=age, source="poser", mode="initializing", boxes=np.zeros((0, 6)), R=1.0)
                )
                return
            e = 10.0 * age
            lo = np.stack(
                [e + self.rng.uniform(-6, 4, cfg.boxes), self.rng.uniform(-6, 4, cfg.boxes)], axis=1
            )
            lo = np.concatenate([lo, self.rng.uniform(-0.2, 0.1, (cfg.boxes, 1))], axis=1)
            hi = lo + self.rng.uniform(0.2, 2.0, (cfg.boxes, 3)) * [1.0, 1.0, 0.1]
            boxes = np.stack([lo, hi], axis=2).reshape(-1, 6)
            self.truth.put(Truth(t=age, e=e, n=0.0, u=0.0, heading=0.0))
            self.pub.put(
                PoseDomain(t=age, source="poser", mode="robust", boxes=boxes, point=[e, 0, 0], R=1e-3)
            )


if __name__ == "__main__":
    sys.exit(Poser.main())
