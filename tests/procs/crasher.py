"""Test process: a service that exits with code 7 after ``crash_after_s`` (once, if ``once_file`` is set)."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from shared.transport.service import Service, ServiceConfig


class CrasherConfig(ServiceConfig):
    crash_after_s: float = 1.0
    once_file: str = ""


class Crasher(Service):
    name = "crasher"
    config_model = CrasherConfig
    tick_period_s = 0.05

    def tick(self) -> None:
        cfg: CrasherConfig = self.config  # type: ignore[assignment]
        if time.monotonic() - self.started < cfg.crash_after_s:
            return
        if cfg.once_file:
            marker = Path(cfg.once_file)
            if marker.exists():
                return
            marker.write_text("crashed once\n")
        print("crasher: crashing now", flush=True)
        os._exit(7)


if __name__ == "__main__":
    sys.exit(Crasher.main())
