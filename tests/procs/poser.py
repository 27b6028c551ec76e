"""Test process: publishes an initializing pose on ``setloc/<veh>/pose`` at 20 Hz, silent from
``silent_from_s`` to ``silent_to_s`` after its start, and exits cleanly at ``exit_after_s``."""

from __future__ import annotations

import sys
import time

import numpy as np

from shared.protocol import keys
from shared.protocol.messages import PoseDomain
from shared.transport.service import Service, ServiceConfig


class PoserConfig(ServiceConfig):
    exit_after_s: float = 4.0
    silent_from_s: float = 1e9
    silent_to_s: float = 1e9


class Poser(Service):
    name = "poser"
    config_model = PoserConfig
    tick_period_s = 0.05

    def setup(self) -> None:
        self.pub = self.bus.publisher(keys.stream(self.config.vehicle, "pose"), PoseDomain)

    def tick(self) -> None:
        cfg: PoserConfig = self.config  # type: ignore[assignment]
        age = time.monotonic() - self.started
        if age >= cfg.exit_after_s:
            self.stop.set()
        elif not cfg.silent_from_s <= age < cfg.silent_to_s:
            self.pub.put(
                PoseDomain(t=age, source="poser", mode="initializing", boxes=np.zeros((0, 6)), R=1.0)
            )


if __name__ == "__main__":
    sys.exit(Poser.main())
