"""The one module that knows Zenoh: sessions, typed publish/subscribe/query, liveliness, asyncio bridge.

Every payload is encoded and validated here (``shared.protocol.messages``); an invalid message is counted per
kind and logged at a limited rate, and the callback never sees it — a process never dies of a bad
message. Exceptions raised by user callbacks are caught and counted too (Zenoh would only print them).

Traps of zenoh-python 1.10 handled here (see the project README, "The bus"):

- a live session with callback entities keeps the interpreter from exiting: :class:`Bus` is a context
  manager and :func:`stop_event` turns SIGINT/SIGTERM into a clean close;
- a dropped liveliness token is undeclared: :class:`Bus` keeps every entity it declares;
- samples published before a link is up are lost: :meth:`Publisher.wait_matching` and liveliness;
- there is no asyncio API: :meth:`Bus.aio_subscribe` and :meth:`Bus.aget` bridge through threads;
- Zenoh enums are unhashable: only ``==`` comparisons are used.

Never ``fork`` a process after opening a session (it deadlocks the child): use ``spawn``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Generic, Literal, TypeVar

import zenoh
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from shared.protocol.messages import (
    MAX_PAYLOAD_BYTES,
    Message,
    MessageError,
    decode,
    decode_json,
    encode,
    encode_json,
)

log = logging.getLogger("setloc.bus")

M = TypeVar("M", bound=Message)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
#: the largest message Zenoh takes (the default configuration's; a configuration file sets its own)
ZENOH_MAX_MESSAGE_BYTES = 2 * MAX_PAYLOAD_BYTES


def _split_list(value: Any) -> Any:
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    return value


EndpointList = Annotated[list[str], BeforeValidator(_split_list)]


class BusConfig(BaseModel):
    """How a process joins the bus (section ``[bus]`` of every process config).

    The default is the local stack: a peer on loopback, multicast scouting off, connecting to the
    stack's router on ``tcp/127.0.0.1:7447`` (a Python process, ``setloc router``) and meeting the
    other peers through it by gossip; peers keep talking to each other if the router goes away.

    Deployments on several hosts use ``client`` sessions joined to routers (``deploy/zenoh/``):
    ``config_file`` names a Zenoh JSON5 configuration to start from; the fields given explicitly
    (in the process's TOML, ``SETLOC_BUS__*`` or ``--set bus.*``) are applied on top of it, so that
    one file serves every host of a layout. ``lease_ms`` shortens the time a silent link (a cut
    cable, a frozen host) takes to be declared lost (Zenoh's default: 10 s).

    TLS on ``tls/`` endpoints is mutual: every session shows a certificate signed by the
    deployment's CA, whose common name is its *role* (``sensor``, ``estimator``, ``worker``,
    ``viewer``, ``router``), and the router's access control grants each role its keys
    (``deploy/zenoh/router-tls.json5``). ``tls_dir`` is a folder made by ``setloc certs``: the
    process takes ``ca.pem`` and ``<tls_role>.pem``/``.key`` from it, its role being its service's
    unless ``tls_role`` says otherwise; ``tls_root_ca``, ``tls_cert`` and ``tls_key`` name the PEM
    files one by one instead.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = "peer"
    connect: EndpointList = [DEFAULT_ROUTER]
    listen: EndpointList = ["tcp/127.0.0.1:0"]
    connect_timeout_ms: int = 0
    lease_ms: int | None = Field(None, ge=500, le=600_000)
    tls_dir: str | None = None
    tls_role: str = "viewer"
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    config_file: str | None = None

    @model_validator(mode="after")
    def _check(self) -> BusConfig:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together")
        if self.tls_dir is not None and not Path(self.tls_dir).is_dir():
            raise ValueError(f"tls_dir: no folder {self.tls_dir} (make one with 'setloc certs')")
        uses_tls = any(e.startswith("tls/") for e in (*self.connect, *self.listen))
        if uses_tls and self.tls_files()[0] is None and self.config_file is None:
            raise ValueError(
                "tls/ endpoints need tls_dir or tls_root_ca (the CA that signs the certificates)"
            )
        for name in ("tls_root_ca", "tls_cert", "tls_key", "config_file"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{name}: no file {path}")
        return self

    def tls_files(self) -> tuple[str | None, str | None, str | None]:
        """(CA, certificate, key) this process uses: the named files, else those of ``tls_dir``."""
        ca, cert, key = self.tls_root_ca, self.tls_cert, self.tls_key
        if self.tls_dir is not None:
            d = Path(self.tls_dir)
            ca = ca or str(d / "ca.pem")
            if cert is None:
                cert, key = str(d / f"{self.tls_role}.pem"), str(d / f"{self.tls_role}.key")
        return ca, cert, key


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """Build the Zenoh configuration of a :class:`BusConfig` (see there for what overrides what)."""
    if cfg.config_file:
        try:
            zc = zenoh.Config.from_file(cfg.config_file)
        except zenoh.ZError as exc:
            raise BusError(f"Zenoh configuration {cfg.config_file}: {exc}") from None
        given = cfg.model_fields_set
    else:
        zc = zenoh.Config()
        zc.insert_json5("scouting/multicast/enabled", "false")
        zc.insert_json5("scouting/delay", "0")
        retry = "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}"
        zc.insert_json5("connect/retry", retry)
        # Zenoh takes messages up to 1 GiB by default: one hostile put could hold that much in every
        # process; setloc refuses payloads over MAX_PAYLOAD_BYTES anyway
        zc.insert_json5("transport/link/rx/max_message_size", str(ZENOH_MAX_MESSAGE_BYTES))
        given = set(BusConfig.model_fields)
    # every sample carries its publisher's clock (HLC) at the put: a viewer measures the stack's
    # latencies from these, not from when its own (maybe starved) callbacks ran
    zc.insert_json5("timestamping/enabled", "true")
    values: list[tuple[str, str]] = []
    if "mode" in given:
        values.append(("mode", json.dumps(cfg.mode)))
    if "connect" in given:
        values.append(("connect/endpoints", json.dumps(cfg.connect)))
    if "listen" in given:
        values.append(("listen/endpoints", json.dumps(cfg.listen)))
    if cfg.connect_timeout_ms:
        values.append(("connect/timeout_ms", str(cfg.connect_timeout_ms)))
    if cfg.lease_ms is not None:
        values.append(("transport/link/tx/lease", str(cfg.lease_ms)))
    ca, cert, key = cfg.tls_files()
    for path in (ca, cert, key):
        if path is not None and not Path(path).is_file():
            raise BusError(f"TLS: no file {path} (role {cfg.tls_role}; make them with 'setloc certs')")
    if ca is not None:
        values.append(("transport/link/tls/root_ca_certificate", json.dumps(ca)))
    if cert is not None and key is not None:
        for side in ("listen", "connect"):  # a router listens, a client connects: both show it
            values.append((f"transport/link/tls/{side}_certificate", json.dumps(cert)))
            values.append((f"transport/link/tls/{side}_private_key", json.dumps(key)))
        values.append(("transport/link/tls/enable_mtls", "true"))
    for name, value in values:
        try:
            zc.insert_json5(name, value)
        except zenoh.ZError as exc:
            raise BusError(f"Zenoh configuration {name}: {exc}") from None
    return zc


def published_at(sample: zenoh.Sample) -> float | None:
    """The wall time (s since the epoch) of the put that made ``sample``, from its HLC timestamp
    (every setloc session stamps its puts); None for a sample without one."""
    ts = sample.timestamp
    return ts.get_time().timestamp() if ts is not None else None


class BusError(RuntimeError):
    """The bus could not be opened, or a request got no valid answer."""


class QueryTimeout(BusError):
    """A query's only replies were Zenoh's timeout: nobody answered in time (unlike an error reply)."""


# --------------------------------------------------------------------------------------------------------
# counted drops


class DropCounter:
    """Counts invalid messages and callback errors per kind; logs each kind at most once per period."""

    def __init__(self, logger: logging.Logger = log, period_s: float = 10.0) -> None:
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}
        self._log = logger
        self._period = period_s

    def drop(self, kind: str, reason: str) -> None:
        """Count one dropped message of ``kind`` and log it if this kind was quiet for a period."""
        now = time.monotonic()
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            last = self._last_log.get(kind)
            if last is not None and now - last < self._period:
                self._unlogged[kind] = self._unlogged.get(kind, 0) + 1
                return
            self._last_log[kind] = now
            skipped = self._unlogged.pop(kind, 0)
        more = f" ({skipped} more since the last report)" if skipped else ""
        self._log.warning("dropped %s: %s%s", kind, reason, more)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


# --------------------------------------------------------------------------------------------------------
# entities


def _encoding(model: type[Message] | Message, json_form: bool = False) -> zenoh.Encoding:
    name = model.__name__ if isinstance(model, type) else type(model).__name__
    return zenoh.Encoding(f"application/{'json' if json_form else 'msgpack'};setloc.{name}")


class Publisher(Generic[M]):
    """A declared publisher of one message type on one concrete key."""

    def __init__(self, bus: Bus, key: str, model: type[M], pub: zenoh.Publisher) -> None:
        self.bus, self.key, self.model, self._pub = bus, key, model, pub
        self._encoding = _encoding(model)
        self.sent = 0

    def put(self, msg: M, attachment: bytes | None = None) -> None:
        """Encode and publish one message (which must be of this publisher's type).

        ``attachment`` travels beside the payload, unvalidated (e.g. a trace stamp).
        """
        if not isinstance(msg, self.model):
            raise TypeError(f"{self.key} carries {self.model.__name__}, not {type(msg).__name__}")
        self._pub.put(encode(msg), encoding=self._encoding, attachment=attachment)
        self.sent += 1

    def put_raw(self, payload: bytes) -> None:
        """Publish raw bytes on this key (tools and fault tests only: nothing is validated)."""
        self._pub.put(payload, encoding=self._encoding)

    @property
    def matching(self) -> bool:
        """True when at least one subscriber matches this key."""
        return bool(self._pub.matching_status.matching)

    def wait_matching(self, timeout: float) -> bool:
        """Wait until a subscriber matches (samples sent before are lost); False on timeout."""
        deadline = time.monotonic() + timeout
        while not self.matching:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True


@dataclass
class Request:
    """One incoming query, as handed to a queryable's handler."""

    key: str
    params: dict[str, str]
    payload: bytes | None

    @property
    def wants_json(self) -> bool:
        return self.params.get("format", "").lower() == "json"

    def decode(self, model: type[M]) -> M:
        """Decode the query's payload as ``model`` (raises :class:`MessageError`)."""
        if self.payload is None:
            raise MessageError(model.__name__, "the query carries no payload")
        return decode(self.payload, model)


class QueryRejected(Exception):
    """Raised by a queryable's handler to answer with an error reply carrying this text."""


Handler = Callable[[Request], Message | None]
Callback = Callable[[M, str], None]


class Bus:
    """A Zenoh session with typed, validated, counted publish/subscribe/query and liveliness.

    Use it as a context manager (or call :meth:`close`): closing undeclares everything it declared.
    """

    def __init__(self, config: BusConfig | None = None, logger: logging.Logger | None = None) -> None:
        self.config = config or BusConfig()
        self.log = logger or log
        self.drops = DropCounter(self.log)
        self.errors = DropCounter(self.log)
        self.received = 0
        self._entities: list[Any] = []
        self._closed = False
        try:
            self.session = zenoh.open(zenoh_config(self.config))
        except zenoh.ZError as exc:
            where = self.config.config_file or ", ".join(self.config.connect)
            raise BusError(f"cannot open a Zenoh session ({self.config.mode}, {where}): {exc}") from None

    # -- life cycle -------------------------------------------------------------------------------------
    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare every entity and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for ent in reversed(self._entities):
            with contextlib.suppress(Exception):  # already gone with a closing session
                ent.undeclare()
        self._entities.clear()
        self.session.close()

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    def _keep(self, entity: Any) -> Any:
        self._entities.append(entity)
        return entity

    def _guard(self, kind: str, fn: Callable[..., None]) -> Callable[..., None]:
        """Wrap a callback so that its exceptions are counted and logged, never lost or fatal."""

        def run(*args: Any) -> None:
            try:
                fn(*args)
            except Exception as exc:
                self.errors.drop(f"{kind} callback error", f"{type(exc).__name__}: {exc}")

        return run

    # -- publish ----------------------------------------------------------------------------------------
    def publisher(
        self,
        key: str,
        model: type[M],
        *,
        express: bool = False,
        block: bool = False,
        priority: zenoh.Priority | None = None,
    ) -> Publisher[M]:
        """Declare a publisher; ``block`` selects BLOCK congestion control (default DROP)."""
        pub = self.session.declare_publisher(
            key,
            encoding=_encoding(model),
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            priority=priority or zenoh.Priority.DATA,
            express=express,
        )
        return Publisher(self, key, model, self._keep(pub))

    def put(self, key: str, msg: Message) -> None:
        """Publish one message without declaring a publisher."""
        self.session.put(key, encode(msg), encoding=_encoding(msg))

    # -- subscribe --------------------------------------------------------------------------------------
    def subscribe(
        self,
        key_expr: str,
        model: type[M] | Callable[[str], type[Message] | None],
        callback: Callback[M],
        *,
        remote_only: bool = False,
        arrival: bool = False,
        published: bool = False,
    ) -> zenoh.Subscriber:
        """Subscribe with decoding and validation; ``callback(msg, key)`` sees valid messages only
        (``arrival``: ``callback(msg, key, t_arrival)``, the sample's arrival in monotonic seconds,
        taken before it was decoded; ``published``: ``callback(msg, key, t_arrival, t_published)``
        too, the wall time of its publisher's put — :func:`published_at` — or None).

        ``model`` is either one message type or a function from the sample's key to its type (None
        drops the sample as unknown).
        """
        resolve = (lambda _k: model) if isinstance(model, type) else model

        def on_sample(sample: zenoh.Sample) -> None:
            t_arrival = time.monotonic()  # before any work: what a viewer's latency is measured from
            key = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT:
                return
            msg = self.decode_sample(key, sample.payload.to_bytes(), resolve(key))
            if msg is None:
                return
            self.received += 1
            if published:
                callback(msg, key, t_arrival, published_at(sample))  # type: ignore[call-arg]
            elif arrival:
                callback(msg, key, t_arrival)  # type: ignore[call-arg]
            else:
                callback(msg, key)

        kwargs = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
        sub = self.session.declare_subscriber(key_expr, self._guard(key_expr, on_sample), **kwargs)
        return self._keep(sub)

    def decode_sample(self, key: str, payload: bytes, typ: type[M] | None) -> M | None:
        """Decode and validate one payload of ``key``; None (counted as a drop) when it is invalid."""
        if typ is None:
            self.drops.drop(f"unknown key {key}", "no message type is known for it")
            return None
        try:
            return decode(payload, typ)
        except MessageError as err:
            self.drops.drop(f"{typ.__name__} on {key}", err.reason)
            return None

    def subscribe_raw(self, key_expr: str, callback: Callable[[bytes, str, float], None]) -> zenoh.Subscriber:
        """Subscribe without decoding: ``callback(payload, key, t_arrival)`` (monotonic seconds), for
        a viewer that decodes a heavy stream later, off the path of the others
        (:meth:`decode_sample` then validates it)."""

        def on_sample(sample: zenoh.Sample) -> None:
            t_arrival = time.monotonic()
            if sample.kind == zenoh.SampleKind.PUT:
                callback(sample.payload.to_bytes(), str(sample.key_expr), t_arrival)

        return self._keep(self.session.declare_subscriber(key_expr, self._guard(key_expr, on_sample)))

    # -- query ------------------------------------------------------------------------------------------
    def queryable(self, key_expr: str, handler: Handler, *, complete: bool = True) -> zenoh.Queryable:
        """Declare a queryable; ``handler(request)`` returns the message to reply (None: no reply).

        The reply is msgpack, or JSON when the selector has ``format=json``. A handler that raises
        :class:`QueryRejected` answers with an error reply; a :class:`MessageError` in the request is
        counted as a drop and answered with an error reply; any other exception is counted and
        answered with ``internal error``.
        """
        concrete = "*" not in key_expr

        def on_query(query: zenoh.Query) -> None:
            with query:
                key = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else None
                req = Request(key=key, params=dict(query.parameters), payload=payload)
                try:
                    reply = handler(req)
                except QueryRejected as rej:
                    query.reply_err(str(rej).encode())
                    return
                except MessageError as err:
                    self.drops.drop(f"{err.kind} query on {key}", err.reason)
                    query.reply_err(str(err).encode())
                    return
                except Exception as exc:
                    self.errors.drop(f"queryable {key_expr}", f"{type(exc).__name__}: {exc}")
                    query.reply_err(b"internal error")
                    return
                if reply is None:
                    return
                body = encode_json(reply) if req.wants_json else encode(reply)
                query.reply(key_expr if concrete else key, body, encoding=_encoding(reply, req.wants_json))

        q = self.session.declare_queryable(key_expr, on_query, complete=complete)
        return self._keep(q)

    def get(
        self,
        selector: str,
        model: type[M],
        *,
        payload: Message | bytes | None = None,
        timeout: float = 2.0,
        wait: bool = False,
    ) -> list[tuple[str, M]]:
        """Query and return the valid replies as ``(key, message)``; invalid replies are counted drops.

        An empty list means nobody answered (in Zenoh 1.10 a queryable that dies mid-query also gives
        no reply). Error replies raise :class:`BusError` when no valid reply came. ``wait`` first waits
        (within ``timeout``) for a matching queryable to be reachable, as a freshly opened session must.
        """
        key_expr = selector.partition("?")[0]
        if wait and "*" in key_expr:
            # queriers only report matching for queryables that cover the whole expression: ask again
            # until someone answers
            deadline = time.monotonic() + timeout
            while True:
                left = deadline - time.monotonic()
                replies = self.get(selector, model, payload=payload, timeout=max(0.05, min(left, 0.5)))
                if replies or time.monotonic() >= deadline:
                    return replies
                time.sleep(0.05)
        if wait:
            t0 = time.monotonic()
            if not self.wait_queryable(key_expr, timeout):
                return []
            timeout = max(0.05, timeout - (time.monotonic() - t0))
        body = encode(payload) if isinstance(payload, Message) else payload
        kwargs: dict[str, Any] = {"timeout": timeout}
        if body is not None:
            kwargs["payload"] = body
        out: list[tuple[str, M]] = []
        errors: list[str] = []
        json_form = "format=json" in selector.partition("?")[2]
        for reply in self.session.get(selector, **kwargs):
            if reply.ok is None:
                errors.append(reply.err.payload.to_bytes().decode(errors="replace"))
                continue
            key = str(reply.ok.key_expr)
            raw = reply.ok.payload.to_bytes()
            try:
                msg = decode_json(raw, model) if json_form else decode(raw, model)
            except MessageError as err:
                self.drops.drop(f"{model.__name__} reply from {key}", err.reason)
                continue
            out.append((key, msg))
        if not out and errors:
            if all(e == "Timeout" for e in errors):
                raise QueryTimeout(f"{selector}: no reply within {timeout:g} s")
            raise BusError(f"{selector}: {'; '.join(errors)}")
        return out

    def wait_queryable(self, key_expr: str, timeout: float) -> bool:
        """Wait until a complete queryable for ``key_expr`` is reachable (a query sent before gets no reply).

        Zenoh reports this only for queryables that cover the whole expression: use it with concrete keys.
        """
        querier = self.session.declare_querier(key_expr)
        try:
            deadline = time.monotonic() + timeout
            while not querier.matching_status.matching:
                if time.monotonic() > deadline:
                    return False
                time.sleep(0.01)
            return True
        finally:
            querier.undeclare()

    def get_raw(
        self, selector: str, *, timeout: float = 2.0, wait: bool = False
    ) -> list[tuple[str, bytes, bool]]:
        """Query and return every reply as ``(key, payload, ok)``, undecoded (for tools)."""
        if wait and not self.wait_queryable(selector.partition("?")[0], timeout):
            return []
        out = []
        for reply in self.session.get(selector, timeout=timeout):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), True))
            else:
                out.append(("", reply.err.payload.to_bytes(), False))
        return out

    # -- liveliness -------------------------------------------------------------------------------------
    def echo(self, src_key: str, dst_key: str) -> None:
        """Republish every sample of ``src_key`` unchanged on ``dst_key``: a raw probe, so that a
        bench can measure the bus's own latency between the same processes as a service's."""
        pub = self._keep(self.session.declare_publisher(dst_key))
        self._keep(self.session.declare_subscriber(src_key, lambda s: pub.put(s.payload.to_bytes())))

    def token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token, kept until :meth:`close` (a dropped token would be undeclared)."""
        return self._keep(self.session.liveliness().declare_token(key))

    def watch(
        self, key_expr: str, on_change: Callable[[str, bool], None], *, history: bool = True
    ) -> zenoh.Subscriber:
        """Call ``on_change(key, alive)`` when a matching token appears (True) or vanishes (False)."""

        def on_sample(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(
            key_expr, self._guard(f"liveliness {key_expr}", on_sample), history=history
        )
        return self._keep(sub)

    def alive(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        """Keys of the live tokens matching ``key_expr`` right now."""
        keys = []
        for reply in self.session.liveliness().get(key_expr, timeout=timeout):
            if reply.ok is not None:
                keys.append(str(reply.ok.key_expr))
        return sorted(keys)

    def wait_alive(self, key_expr: str, timeout: float, count: int = 1) -> list[str]:
        """Wait until at least ``count`` tokens match ``key_expr``; return them (maybe fewer on timeout)."""
        deadline = time.monotonic() + timeout
        while True:
            keys = self.alive(key_expr, timeout=min(1.0, max(0.05, deadline - time.monotonic())))
            if len(keys) >= count or time.monotonic() > deadline:
                return keys
            time.sleep(0.05)

    # -- asyncio bridge ---------------------------------------------------------------------------------
    def aio_subscribe(
        self,
        key_expr: str,
        model: type[M] | Callable[[str], type[Message] | None],
        *,
        maxsize: int = 1000,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> asyncio.Queue[tuple[M, str]]:
        """Subscribe into an asyncio queue of ``(msg, key)``; when full, new messages are counted drops."""
        loop = loop or asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[M, str]] = asyncio.Queue(maxsize=maxsize)

        def push(item: tuple[M, str]) -> None:
            try:
                queue.put_nowait(item)
            except asyncio.QueueFull:
                self.drops.drop(f"asyncio queue for {key_expr}", "consumer too slow, queue full")

        self.subscribe(key_expr, model, lambda msg, key: loop.call_soon_threadsafe(push, (msg, key)))
        return queue

    async def aget(
        self, selector: str, model: type[M], *, payload: Message | bytes | None = None, timeout: float = 2.0
    ) -> list[tuple[str, M]]:
        """:meth:`get` without blocking the event loop."""
        return await asyncio.to_thread(self.get, selector, model, payload=payload, timeout=timeout)


# --------------------------------------------------------------------------------------------------------
# signals


def stop_event(signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM)) -> threading.Event:
    """An event set by SIGINT/SIGTERM, so that the main thread can leave its loop and close the bus.

    Handlers are installed explicitly, which also re-enables SIGINT in processes started in the
    background by a non-interactive shell (where it begins ignored).
    """
    event = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        event.set()

    for sig in signals:
        signal.signal(sig, handler)
    return event
