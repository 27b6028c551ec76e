"""``setloc router``: a Zenoh router in a Python process (there is no zenohd package to install).

The local stack's peers connect to it to meet each other (multicast scouting is off); on several
hosts, every process is a client of a router (``deploy/zenoh/``) and routers may join each other.
With ``bus.access_control`` it enforces who may publish, subscribe, query and answer what. It
holds the liveliness token ``setloc/pool/alive/router/<id>`` so that the launcher can tell when it
is up.
"""

from __future__ import annotations

import logging
import os
import threading

from shared.protocol import keys
from shared.transport.bus import Bus, BusConfig


def router_config(
    base: BusConfig, listen: list[str] | None = None, connect: list[str] | None = None
) -> BusConfig:
    """The router's bus settings from a process's ``[bus]``, in router mode.

    It listens on ``listen``, else where its config file says, else on the endpoint the local
    stack's peers connect to (``bus.connect``); it joins the routers in ``connect`` and no other.
    ``bus.listen`` and ``bus.connect`` come from an environment the router shares with the other
    processes of a stack (where they say how *those* listen and which router they join), so they
    are not the router's own.
    """
    fields = {name: getattr(base, name) for name in base.model_fields_set}  # what was given
    fields.update(mode="router", connect=connect or [])
    if listen:
        fields["listen"] = listen
    elif base.config_file is not None:
        fields.pop("listen", None)  # the file's own
    else:
        fields["listen"] = base.connect
    fields.setdefault("tls_role", "router")
    return BusConfig.model_validate(fields)


#: The router's receive threads (Zenoh's ``rx`` runtime; its default is 2). Zenoh 1.10 gives its TCP
#: sockets a fixed 10 s SO_LINGER and closes a lost link's socket in a receive thread: while data to
#: the lost host is unacknowledged (a cut cable), that close blocks its thread until the peer answers
#: or 10 s pass. With two threads such closes starved the routing of every other link — the workers'
#: link cut, the vehicle's own streams through the router stopped for ~8 s in 4 of 8 runs
#: (tests/multihost/test_netns.py); with more threads the other links keep flowing (0 of 7 with 4).
#: Up to RX_THREADS - 1 sessions lost at once can close without stalling the rest.
RX_THREADS = 8


def runtime_env(environ: dict[str, str] | None = None) -> str:
    """Give Zenoh's runtime ``RX_THREADS`` receive threads through ``ZENOH_RUNTIME`` (read when the
    first session opens), unless the environment already says how; the value in force."""
    env = os.environ if environ is None else environ
    return env.setdefault("ZENOH_RUNTIME", f"(rx: (worker_threads: {RX_THREADS}))")


def run_router(cfg: BusConfig, instance: str, stop: threading.Event) -> None:
    """Run a router with the settings ``cfg`` (see :func:`router_config`) until ``stop``, with
    :data:`RX_THREADS` receive threads (:func:`runtime_env`)."""
    log = logging.getLogger("setloc.router")
    log.debug("Zenoh runtime: %s", runtime_env())
    with Bus(cfg, log) as bus:
        bus.token(keys.alive(keys.POOL, "router", instance))
        where = cfg.config_file if "listen" not in cfg.model_fields_set else ", ".join(cfg.listen)
        log.info("router %s listening on %s", bus.zid, where)
        stop.wait()
    log.info("router stopped")
