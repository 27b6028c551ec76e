"""``setloc router``: a Zenoh router in a Python process (there is no zenohd package to install).

The local stack's peers connect to it to meet each other (multicast scouting is off); it also lets
clients on other hosts join the stack. It holds the liveliness token ``setloc/pool/alive/router/<id>``
so that the launcher can tell when it is up.
"""

from __future__ import annotations

import logging
import threading

from shared import keys
from shared.bus import Bus, BusConfig


def run_router(listen: list[str], connect: list[str], instance: str, stop: threading.Event) -> None:
    """Run a router listening on ``listen`` (and joining other routers in ``connect``) until ``stop``."""
    log = logging.getLogger("setloc.router")
    cfg = BusConfig(mode="router", listen=listen, connect=connect)
    with Bus(cfg, log) as bus:
        bus.token(keys.alive(keys.POOL, "router", instance))
        log.info("router %s listening on %s", bus.zid, ", ".join(listen))
        stop.wait()
    log.info("router stopped")
