"""``setloc view``: the live picture of the stack, for the Foxglove app and for a browser.

One process subscribes to the vehicles' streams (``pose``, ``pose/robust``, ``cpf/pose``, ``truth``,
``fix``, ``integrity``) and the maps (``setloc/map/*``), and serves

- the channels of the recordings (:mod:`deploy.foxglove_export`) over Foxglove's WebSocket protocol
  (foxglove-sdk's server, ``--port``, 8765): the Foxglove app connects to a running stack;
- a page (``--http-port``, 8080; its files ship in the package, nothing is loaded from elsewhere)
  drawing the map, the current domains, the truth, the satellites in use, the mode, HPL and alarms,
  fed by server-sent events (``/events``) at the pose rate, with a fleet selector.

It is a viewer: it holds the viewer role under TLS and publishes nothing on the bus.

What it shows is measured honestly: a message's arrival is stamped before it is decoded; every
conversion (cubes, merged boxes, JSON) runs on one worker thread off the subscription callbacks,
which only keep the newest message of each stream (a burst is coalesced, never queued behind); the
domains are merged outward to ``max_boxes`` (every published box lies inside a drawn one). The page
reports what it drew (``POST /stats``: frames per second, latency from the pose's arrival here to
its draw), served back with the server's own figures on ``/stats.json``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib.resources import files
from typing import Any
from urllib.parse import parse_qs, urlparse

import foxglove
import numpy as np
import shapely
from shapely.ops import unary_union

from deploy import scene
from deploy.foxglove_export import FoxgloveLog
from deploy.view_access import Gate, foxglove_host
from shared.protocol import keys
from shared.protocol.messages import Fix, Integrity, MapData, PoseDomain, Truth
from shared.transport.bus import Bus

log = logging.getLogger("setloc.view")
LIGHT = {"pose": PoseDomain, "truth": Truth, "fix": Fix, "integrity": Integrity}
HEAVY = ("pose/robust", "cpf/pose")  # decoded on the worker thread, newest only
STATIC = {"/": ("index.html", "text/html"), "/view.js": ("view.js", "text/javascript")}
MAP_RESEND_S = 10.0


class ViewError(RuntimeError):
    pass


def _outward(boxes: np.ndarray) -> list[list[float]]:
    """(e0, e1, n0, n1) per box, rounded outward to the centimetre (the page's JSON stays small)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)[:, :4]
    lo, hi = np.floor(b[:, 0::2] * 100) / 100, np.ceil(b[:, 1::2] * 100) / 100
    return np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1).tolist()


def map_outline(map_data: MapData, tolerance: float = 0.2) -> dict[str, Any]:
    """The map's drivable space and buildings as 2D polygons (exterior rings, e-n), for the page."""

    def polygons(blob: bytes) -> list[list[list[float]]]:
        mesh = scene.load_ply(blob)
        if mesh is None:
            return []
        tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)][:, :, :2]
        polys = shapely.polygons(tri)
        polys = polys[shapely.area(polys) > 1e-9]
        merged = unary_union(polys).simplify(tolerance)
        parts = getattr(merged, "geoms", [merged])
        rings = []
        for p in parts:
            for ring in (p.exterior, *p.interiors):
                rings.append(np.round(np.asarray(ring.coords), 2).tolist())
        return rings

    return {
        "map_id": map_data.map_id,
        "origin": list(map_data.origin),
        "roads": polygons(map_data.drivable_ply),
        "buildings": polygons(map_data.buildings_ply),
    }


@dataclass
class VehicleState:
    """What the page shows of one vehicle (the newest of each stream)."""

    seq: int = 0
    frame: dict[str, Any] = field(default_factory=dict)
    truth: dict[float, Truth] = field(default_factory=dict)
    last_truth: Truth | None = None
    prns: list[str] = field(default_factory=list)
    integrity: Integrity | None = None
    robust: list[list[float]] = field(default_factory=list)
    cpf: list[list[float]] = field(default_factory=list)


class Viewer:
    """The bus side: subscriptions, the newest-message slots, the worker thread that converts."""

    def __init__(
        self,
        bus: Bus,
        vehicle: str | None,
        max_boxes: int,
        context: foxglove.Context,
        heading_scale: float = 5.0,
    ) -> None:
        self.bus, self.vehicle, self.max_boxes = bus, vehicle, max_boxes
        self.fox = FoxgloveLog(context, max_boxes, heading_scale)
        self.lock = threading.Condition()
        self.pending: dict[tuple[str, str], tuple[Any, float, float]] = {}  # newest per (vehicle, stream)
        self.vehicles: dict[str, VehicleState] = defaultdict(VehicleState)
        self.maps: dict[str, MapData] = {}
        self.outlines: dict[str, dict[str, Any]] = {}
        self.version = 0  # bumped on every new frame: the page streams wait on it
        self.stats: dict[str, Any] = {
            "frames": 0,
            "coalesced": 0,
            "convert_ms": deque(maxlen=2000),
            "pages": {},
        }
        self.map_wanted = threading.Event()
        self.stop = threading.Event()
        self.gate: Gate | None = None  # the page's door (its refusals are counted in the summary)

        def key(stream: str) -> str:  # one vehicle's stream, or every vehicle's
            return keys.stream(vehicle, stream) if vehicle else f"{keys.ROOT}/*/{stream}"

        for stream, model in LIGHT.items():
            bus.subscribe(key(stream), model, self._on_light, arrival=True)
        for stream in HEAVY:
            bus.subscribe_raw(key(stream), self._on_heavy)
        self.threads = [
            threading.Thread(target=self._work, name="view-convert", daemon=True),
            threading.Thread(target=self._fetch_maps, name="view-maps", daemon=True),
        ]
        for th in self.threads:
            th.start()

    # -- callbacks: keep the newest, stamp its arrival, nothing else ------------------------------------
    def _put(self, vehicle: str, stream: str, item: Any, t_arrival: float) -> None:
        with self.lock:
            if (vehicle, stream) in self.pending:
                self.stats["coalesced"] += 1
            # the wall time of the arrival (not of now: a light message was decoded in between)
            t_wall = time.time() - (time.monotonic() - t_arrival)
            self.pending[(vehicle, stream)] = (item, t_arrival, t_wall)
            self.lock.notify_all()

    def _on_light(self, msg: Any, key: str, t_arrival: float) -> None:
        vehicle, stream = keys.parse(key)
        if stream in ("truth", "fix"):  # small, and the truth must not be coalesced away: kept here
            with self.lock:
                st = self.vehicles[vehicle]
                if isinstance(msg, Truth):
                    st.truth[msg.t] = msg
                    st.last_truth = msg
                    if len(st.truth) > 400:
                        del st.truth[next(iter(st.truth))]
                else:
                    st.prns = list(msg.prns)
        self._put(vehicle, stream, msg, t_arrival)

    def _on_heavy(self, payload: bytes, key: str, t_arrival: float) -> None:
        vehicle, stream = keys.parse(key)
        self._put(vehicle, stream, payload, t_arrival)

    # -- the worker thread ------------------------------------------------------------------------------
    def _work(self) -> None:
        last_map = 0.0
        while not self.stop.is_set():
            with self.lock:
                if not self.pending:
                    self.lock.wait(0.5)
                batch, self.pending = self.pending, {}
            for (vehicle, stream), (item, t_arrival, t_wall) in batch.items():
                try:
                    self._convert(vehicle, stream, item, t_arrival, t_wall)
                except Exception as exc:  # a view must not die of one message: counted and logged
                    self.bus.errors.drop(f"view {stream}", f"{type(exc).__name__}: {exc}")
            if self.maps and (self.map_wanted.is_set() or time.monotonic() - last_map > MAP_RESEND_S):
                self.map_wanted.clear()
                last_map = time.monotonic()
                for m in list(self.maps.values()):
                    self.fox.map(m, time.time())

    def _convert(self, vehicle: str, stream: str, item: Any, t_arrival: float, t_wall: float) -> None:
        t0 = time.perf_counter()
        prefix = f"/{keys.ROOT}/{vehicle}"
        if isinstance(item, bytes):  # a heavy stream: decoded here, off the callbacks
            item = self.bus.decode_sample(keys.stream(vehicle, stream), item, PoseDomain)
            if item is None:
                return
        with self.lock:
            st = self.vehicles[vehicle]
            truth = st.truth.get(item.t) if isinstance(item, PoseDomain) else None
        if isinstance(item, PoseDomain):
            boxes = scene.merge_boxes(item.boxes, self.max_boxes)  # once, for both views
            self.fox.pose(prefix, stream, item, t_wall, truth, boxes)
            merged = _outward(boxes)
            if stream == "pose":
                self._frame(vehicle, item, merged, truth, t_wall)
            with self.lock:
                if stream == "pose/robust":
                    st.robust = merged
                elif stream == "cpf/pose":
                    st.cpf = merged
        elif isinstance(item, Truth):
            self.fox.truth(prefix, item, t_wall)
        elif isinstance(item, Integrity | Fix):
            self.fox.other(prefix, stream, item, t_wall)
            if isinstance(item, Integrity):
                with self.lock:
                    st.integrity = item
        with self.lock:
            self.stats["convert_ms"].append((time.perf_counter() - t0) * 1e3)

    def _frame(self, vehicle: str, pose: PoseDomain, boxes: list, truth: Truth | None, t_wall: float) -> None:
        with self.lock:
            st = self.vehicles[vehicle]
            shown = truth or st.last_truth
            integ = st.integrity
            st.seq += 1
            st.frame = {
                "vehicle": vehicle,
                "seq": st.seq,
                "t": pose.t,
                "mode": pose.mode,
                "R": pose.R,
                "boxes": boxes,
                "n_boxes": int(pose.boxes.shape[0]),
                "robust": st.robust,
                "cpf": st.cpf,
                "point": None if pose.point is None else [float(v) for v in pose.point],
                "truth": None if shown is None else [shown.e, shown.n, shown.heading],
                "hpl": None if pose.pl is None else pose.pl.horizontal,
                "available": None if integ is None else integ.available,
                "alarms": [] if integ is None else list(integ.alarms),
                "prns": st.prns,
                "arrival_ms": t_wall * 1e3,  # wall clock: the page, on this host, subtracts it
            }
            self.version += 1
            self.stats["frames"] += 1
            self.lock.notify_all()

    def _fetch_maps(self) -> None:
        """Ask for the maps until one is served, then again now and then (a vehicle may join)."""
        while not self.stop.is_set():
            try:
                replies = self.bus.get(f"{keys.ROOT}/map/*", MapData, timeout=3.0)
            except Exception as err:  # BusError, or the session closing under a stopping process
                if self.stop.is_set():
                    return
                log.warning("map query failed: %s", err)
                replies = []
            for _key, m in replies:
                if m.map_id not in self.maps:
                    outline = map_outline(m)
                    with self.lock:
                        self.maps[m.map_id] = m
                        self.outlines[m.map_id] = outline
                    self.map_wanted.set()
            self.stop.wait(3.0 if not self.maps else 30.0)

    # -- what the page reads ----------------------------------------------------------------------------
    def frames_since(self, seen: dict[str, int], vehicle: str | None) -> list[dict[str, Any]]:
        with self.lock:
            out = []
            for v, st in self.vehicles.items():
                if st.frame and seen.get(v) != st.seq and vehicle in (None, v):
                    seen[v] = st.seq
                    out.append(st.frame)
            return out

    def summary(self) -> dict[str, Any]:
        with self.lock:
            ms = np.array(self.stats["convert_ms"])
            return {
                "vehicles": sorted(v for v, st in self.vehicles.items() if st.frame),
                "modes": {v: st.frame.get("mode") for v, st in self.vehicles.items() if st.frame},
                "frames": self.stats["frames"],
                "coalesced": self.stats["coalesced"],
                "convert_ms_p50": float(np.percentile(ms, 50)) if ms.size else None,
                "convert_ms_p99": float(np.percentile(ms, 99)) if ms.size else None,
                "maps": sorted(self.maps),
                "foxglove_messages": dict(sorted(self.fox.counts.items())),
                "pages": dict(self.stats["pages"]),
                "refused": self.gate.refused if self.gate is not None else 0,
            }


class _MapListener:
    """Foxglove server listener: a client that subscribes to the map gets it at once."""

    def __init__(self, viewer: Viewer) -> None:
        self.viewer = viewer

    def on_subscribe(self, client: Any, channel: Any) -> None:
        if channel.topic == f"/{keys.ROOT}/map":
            self.viewer.map_wanted.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        pass


def _handler(viewer: Viewer, gate: Gate) -> type[BaseHTTPRequestHandler]:
    static = files("deploy") / "view_static"

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        set_cookie = False  # this answer sets the token's cookie (the token came in the query)

        def log_message(self, fmt: str, *args: Any) -> None:  # the access log: debug only
            log.debug(fmt, *args)

        def _send(self, body: bytes, ctype: str, status: int = 200) -> None:
            self.send_response(status)
            if self.set_cookie:
                self.send_header("Set-Cookie", gate.cookie())
            if status == HTTPStatus.UNAUTHORIZED:
                self.send_header("WWW-Authenticate", 'Bearer realm="setloc view"')
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, obj: Any, status: int = 200) -> None:
            self._send(json.dumps(obj).encode(), "application/json", status)

        def _admitted(self) -> bool:
            """Whether the request carries the view's token (always, without one); answered if not."""
            ok, self.set_cookie = gate.admits(urlparse(self.path).query, self.headers)
            if not ok:
                log.debug("refused %s %s: no valid token", self.command, urlparse(self.path).path)
                self._json({"error": "this view needs its token: open the address it printed"}, 401)
            return ok

        def do_GET(self) -> None:
            url = urlparse(self.path)
            if not self._admitted():
                return
            if url.path in STATIC:
                name, ctype = STATIC[url.path]
                self._send((static / name).read_bytes(), f"{ctype}; charset=utf-8")
            elif url.path == "/map.json":
                with viewer.lock:
                    self._json({"maps": list(viewer.outlines.values())})
            elif url.path == "/stats.json":
                self._json(viewer.summary())
            elif url.path == "/events":
                self._events(parse_qs(url.query).get("vehicle", [None])[0] or None)
            else:
                self._json({"error": f"no such page: {url.path}"}, HTTPStatus.NOT_FOUND)

        def do_POST(self) -> None:
            if not self._admitted():
                return
            if urlparse(self.path).path != "/stats":
                self._json({"error": "POST /stats only"}, HTTPStatus.NOT_FOUND)
                return
            try:
                n = min(int(self.headers.get("Content-Length", "0")), 65536)
                report = json.loads(self.rfile.read(n) or b"{}")
                page = str(report.get("page", "?"))[:64]
            except (ValueError, AttributeError):
                self._json({"error": "a stats report is a JSON object"}, HTTPStatus.BAD_REQUEST)
                return
            with viewer.lock:
                viewer.stats["pages"][page] = {**report, "received": time.time()}
            self._json({"ok": True})

        def _events(self, vehicle: str | None) -> None:
            """Server-sent events: every new frame of the vehicle (or of all), newest only."""
            self.send_response(200)
            if self.set_cookie:
                self.send_header("Set-Cookie", gate.cookie())
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            seen: dict[str, int] = {}
            last_beat = time.monotonic()
            try:
                while not viewer.stop.is_set():
                    with viewer.lock:
                        version = viewer.version
                    frames = viewer.frames_since(seen, vehicle)
                    for fr in frames:
                        self.wfile.write(b"data: " + json.dumps(fr).encode() + b"\n\n")
                    if frames:
                        self.wfile.flush()
                    elif time.monotonic() - last_beat > 5.0:
                        self.wfile.write(b": alive\n\n")
                        self.wfile.flush()
                        last_beat = time.monotonic()
                    with viewer.lock:
                        if viewer.version == version:
                            viewer.lock.wait(1.0)
            except (BrokenPipeError, ConnectionResetError):
                return
            self.close_connection = True

    return Handler


def serve(
    bus: Bus,
    vehicle: str | None,
    host: str = "127.0.0.1",
    port: int = 8765,
    http_port: int = 8080,
    max_boxes: int = 300,
    heading_scale: float = 5.0,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    token: str | None = None,
) -> int:
    """Run both servers until ``stop`` (SIGINT/SIGTERM) or ``duration_s``; with ``token``
    (:func:`deploy.view_access.check_token`), every request of the page needs it and the Foxglove
    server stays on loopback when ``host`` reaches beyond it."""
    from shared.transport.bus import stop_event

    stop = stop or stop_event()
    ctx = foxglove.Context()
    viewer = Viewer(bus, vehicle, max_boxes, ctx, heading_scale)
    gate = Gate(token)
    viewer.gate = gate
    fox_host = foxglove_host(host, token)
    try:
        fox = foxglove.start_server(
            name="setloc view", host=fox_host, port=port, context=ctx, server_listener=_MapListener(viewer)
        )
    except Exception as exc:
        viewer.stop.set()
        raise ViewError(f"cannot start the Foxglove server on {fox_host}:{port}: {exc}") from None
    try:
        http = ThreadingHTTPServer((host, http_port), _handler(viewer, gate))
    except OSError as exc:
        fox.stop()
        viewer.stop.set()
        raise ViewError(f"cannot serve the page on {host}:{http_port}: {exc}") from None
    http.daemon_threads = True
    threading.Thread(target=http.serve_forever, name="view-http", daemon=True).start()
    who = f"vehicle {vehicle}" if vehicle else "every vehicle"
    print(f"setloc view ({who}):", flush=True)
    query = f"?token={token}" if token else ""
    print(f"  browser:  http://{host}:{http.server_address[1]}/{query}", flush=True)
    print(f"  Foxglove: ws://{fox_host}:{fox.port} (Open connection > Foxglove WebSocket)", flush=True)
    if fox_host != host:
        print(
            "  (Foxglove stays on loopback: its protocol cannot check a token; from another host,"
            f" ssh -L {fox.port}:{fox_host}:{fox.port} to this one)",
            flush=True,
        )
    t_end = time.monotonic() + duration_s if duration_s else None
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            stop.wait(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop.set()
        with viewer.lock:
            viewer.lock.notify_all()
        http.shutdown()
        http.server_close()
        fox.stop()
    s = viewer.summary()
    print(f"setloc view: {s['frames']} frames of {len(s['vehicles'])} vehicle(s) shown", flush=True)
    return 0
