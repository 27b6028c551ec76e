"""What every setloc process shares: config, logging, liveliness, counters, status, graceful stop.

A service subclasses :class:`Service`, declares its subscriptions in :meth:`Service.setup`, warms its
kernels up in :meth:`Service.warm_up` and may do periodic work in :meth:`Service.tick`. Its liveliness
token ``setloc/<veh>/alive/<service>/<instance>`` is declared only once set-up and warm-up are done,
so "alive" means "ready to serve". Its counters are published every ``status_period_s`` on
``setloc/<veh>/status/<service>/<instance>`` and answered by a queryable on the same key.

Run one with ``Service.main()`` from its ``__main__``: it parses ``--config FILE``, ``--set k=v``,
``--vehicle`` and ``--instance``, stops cleanly on SIGINT/SIGTERM and returns the exit code.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from shared.protocol import keys
from shared.protocol.clock import ClockConfig, DataClock
from shared.protocol.config import ConfigError, load_config
from shared.protocol.counters import Counters
from shared.protocol.messages import Message, ServiceStatus
from shared.transport.bus import Bus, BusConfig, BusError, Request, stop_event


class ServiceConfig(BaseModel):
    """Settings every process has; services extend this model with their own keys."""

    model_config = ConfigDict(extra="forbid")

    vehicle: str = "car1"
    instance: str = "0"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    log_format: Literal["text", "json"] = "text"
    status_period_s: float = Field(1.0, gt=0.0)
    bus: BusConfig = BusConfig()
    clock: ClockConfig = ClockConfig()  # the data clock's checks of every data stream's times


# --------------------------------------------------------------------------------------------------------
# logging


class _TextFormatter(logging.Formatter):
    def __init__(self, who: str) -> None:
        super().__init__()
        self.who = who

    def format(self, record: logging.LogRecord) -> str:
        ts = time.strftime("%H:%M:%S", time.localtime(record.created)) + f".{int(record.msecs):03d}"
        text = f"{ts} {record.levelname:<7} {self.who} {record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class _JsonFormatter(_TextFormatter):
    def format(self, record: logging.LogRecord) -> str:
        doc = {"t": record.created, "level": record.levelname, "who": self.who, "msg": record.getMessage()}
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc)


def setup_logging(who: str, level: str = "INFO", fmt: str = "text") -> logging.Logger:
    """Log to stderr, one line per record, prefixed by ``who`` (``service/instance``)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonFormatter(who) if fmt == "json" else _TextFormatter(who))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    return logging.getLogger(f"setloc.{who.split('/')[0]}")


# --------------------------------------------------------------------------------------------------------
# counters


# --------------------------------------------------------------------------------------------------------
# the service


class Service:
    """Base of every setloc process (see the module docstring)."""

    name: ClassVar[str] = "service"
    config_model: ClassVar[type[ServiceConfig]] = ServiceConfig
    #: Pool processes (``sivia_worker``) live under ``setloc/pool/``; the others under their vehicle.
    pool: ClassVar[bool] = False
    #: Seconds between calls of :meth:`tick`; None: no periodic work.
    tick_period_s: ClassVar[float | None] = None
    #: Its certificate's role in a TLS deployment (``bus.tls_dir``): what the router lets it do.
    role: ClassVar[str] = "viewer"

    def __init__(self, config: ServiceConfig, bus: Bus, log: logging.Logger | None = None) -> None:
        self.config = config
        self.bus = bus
        self.log = log or logging.getLogger(f"setloc.{self.name}")
        self.counters = Counters()
        self.clock = DataClock(config.clock)
        self.started = time.monotonic()
        self.stop = threading.Event()
        self.exit_code = 0  # what main() returns after a stop; a service that failed sets it
        keys.check_id(config.instance, "instance")
        if not self.pool:
            keys.check_vehicle(config.vehicle)

    # -- hooks ------------------------------------------------------------------------------------------
    def setup(self) -> None:
        """Declare subscriptions, publishers and queryables."""

    def warm_up(self) -> None:
        """Compile and exercise hot kernels before the process announces itself alive."""

    def tick(self) -> None:
        """Periodic work on the main thread, every :attr:`tick_period_s`."""

    def start(self) -> None:
        """Called once the process is alive (e.g. to start a publishing thread); set ``self.stop`` to end."""

    def teardown(self) -> None:
        """Release what :meth:`setup` took beyond bus entities (which the bus closes)."""

    def on_clock_reset(self) -> None:
        """The data clock was reset (:mod:`shared.protocol.clock`): drop every state built on the old
        one. Called on the subscriber thread, before the message that reset it is delivered."""

    # -- data streams -----------------------------------------------------------------------------------
    def subscribe_data(self, name: str, model: type[Message], callback: Callable[[Any, str], None]) -> None:
        """Subscribe to the vehicle's data stream ``name`` (e.g. ``"odom"``) through the data clock: a
        message whose time the clock rejects is counted as a drop (``clock <kind> on <name>``) and not
        delivered; a reset of the clock calls :meth:`on_clock_reset` first."""

        def checked(msg: Message, key: str) -> None:
            verdict = self.clock.check(name, msg.t)
            if verdict.reset:
                self.log.warning(
                    "%s (on %s): the state built on the old clock is dropped", verdict.detail, name
                )
                self.counters.inc("clock_resets")
                self.on_clock_reset()
            elif not verdict.ok:
                self.bus.drops.drop(f"clock {verdict.kind} on {name}", verdict.detail)
                return
            callback(msg, key)

        self.bus.subscribe(keys.stream(self.config.vehicle, name), model, checked)

    # -- keys and status --------------------------------------------------------------------------------
    @property
    def scope(self) -> str:
        return keys.POOL if self.pool else self.config.vehicle

    @property
    def alive_key(self) -> str:
        return keys.alive(self.scope, self.name, self.config.instance)

    @property
    def status_key(self) -> str:
        return keys.status(self.scope, self.name, self.config.instance)

    def status(self) -> ServiceStatus:
        """Current counters: messages in/out, drops per kind, callback errors, processing times."""
        counts, proc = self.counters.snapshot()
        counts["dropped"] = self.bus.drops.total
        counts["errors"] = self.bus.errors.total
        drops = self.bus.drops.snapshot()
        drops.update({f"error: {k}": v for k, v in self.bus.errors.snapshot().items()})
        return ServiceStatus(
            t=time.time(),
            service=self.name,
            instance=self.config.instance,
            vehicle=self.scope,
            pid=os.getpid(),
            uptime_s=time.monotonic() - self.started,
            counters=counts,
            drops=drops,
            proc_ms=proc,
        )

    def _answer_status(self, _req: Request) -> ServiceStatus:
        return self.status()

    # -- life cycle -------------------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None) -> None:
        """Set up, warm up, announce liveliness, then publish status and tick until ``stop`` is set."""
        stop = stop or self.stop
        self.stop = stop
        self.setup()
        self.warm_up()
        status_pub = self.bus.publisher(self.status_key, ServiceStatus)
        self.bus.queryable(self.status_key, self._answer_status)
        self.bus.token(self.alive_key)
        self.log.info("alive as %s (zid %s)", self.alive_key, self.bus.zid)
        self.start()
        next_status = time.monotonic()
        next_tick = time.monotonic()
        try:
            while not stop.is_set():
                now = time.monotonic()
                if now >= next_status:
                    status_pub.put(self.status())
                    next_status = now + self.config.status_period_s
                if self.tick_period_s is not None and now >= next_tick:
                    self.tick()
                    next_tick = now + self.tick_period_s
                wake = min(next_status, next_tick if self.tick_period_s is not None else next_status)
                stop.wait(max(0.0, wake - time.monotonic()))
        finally:
            self.teardown()

    @classmethod
    def arg_parser(cls) -> argparse.ArgumentParser:
        p = argparse.ArgumentParser(prog=f"python -m services.{cls.name}", description=cls.__doc__)
        p.add_argument("--config", help="TOML configuration file")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key")
        p.add_argument("--vehicle", help="vehicle id (same as --set vehicle=...)")
        p.add_argument("--instance", help="instance id (same as --set instance=...)")
        p.add_argument(
            "--zenoh-config",
            metavar="FILE",
            help="Zenoh JSON5 file to start from (same as --set bus.config_file=...)",
        )
        if "error_model" in cls.config_model.model_fields:
            p.add_argument(
                "--error-model",
                metavar="F",
                help="learned error model (setloc calibrate; same as --set error_model=...)",
            )
        return p

    @classmethod
    def main(cls, argv: list[str] | None = None) -> int:
        """Entry point of the process: 0 after a clean stop, 2 on bad configuration or bus failure."""
        args = cls.arg_parser().parse_args(argv)
        sets = list(args.set)
        if args.vehicle:
            sets.append(f"vehicle={json.dumps(args.vehicle)}")
        if args.instance:
            sets.append(f"instance={json.dumps(args.instance)}")
        if args.zenoh_config:
            sets.append(f"bus.config_file={json.dumps(args.zenoh_config)}")
        if getattr(args, "error_model", None):
            sets.append(f"error_model={json.dumps(args.error_model)}")
        try:
            config = load_config(cls.config_model, args.config, sets)
        except ConfigError as err:
            print(f"{cls.name}: {err}", file=sys.stderr)
            return 2
        if "tls_role" not in config.bus.model_fields_set:
            config.bus.tls_role = cls.role
        log = setup_logging(f"{cls.name}/{config.instance}", config.log_level, config.log_format)
        stop = stop_event()
        try:
            with Bus(config.bus, log) as bus:
                service = cls(config, bus, log)
                service.run(stop)
        except (BusError, keys.InvalidKey, ValueError) as err:
            # bad configuration, map or scenario: one clear line; a message the code itself built
            # wrong (a pydantic error) is a bug: show where
            log.error("%s", err, exc_info=isinstance(err, ValidationError))
            return 2
        log.info(
            "stopped" if service.exit_code == 0 else f"stopped after a failure (exit {service.exit_code})"
        )
        return service.exit_code

    @classmethod
    def configure(cls, **overrides: Any) -> ServiceConfig:
        """Config with overrides, for tests and in-process use."""
        return cls.config_model.model_validate(overrides)
