"""``setloc watch``: a live terminal view of one vehicle — mode, protection levels, age, risk,
alarms, message rates and the odometry → pose latency measured here (arrival of a pose minus
arrival of the odometry sample of the same data time). ``setloc watch --fleet``: one line per
vehicle of the stack (every vehicle with a live process), and the shared worker pool.

The latency is the stack's, not the viewer's: it is the time between the two *puts* — the wall
times their publishers' sessions stamped on the samples (HLC timestamps; on one host, one clock;
across hosts, as synchronised as their clocks) — so that a viewer whose callbacks run late (a loaded
host, its own start) does not count its own delay. A stack whose samples carry no timestamp is
measured by arrival instead (taken before a sample is decoded); the heavy robust domains (up to
20,000 boxes) are decoded only when the view is drawn (the newest one), and the samples of the
view's first ``WARMUP_S`` seconds are left out."""

from __future__ import annotations

import collections
import threading
import time

import numpy as np
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from shared.protocol import keys
from shared.protocol.messages import Fix, Integrity, Odometry, PoseDomain, RoadMatch
from shared.transport.bus import Bus

STREAMS = {
    "odom": Odometry,
    "fix": Fix,
    "pose/robust": PoseDomain,
    "pose": PoseDomain,
    "integrity": Integrity,
    "road": RoadMatch,
}
WINDOW_S = 5.0
WARMUP_S = 2.0  # latencies of the samples that arrive this soon after subscribing are not counted
HEAVY = ("pose/robust",)  # decoded when drawn, never on a sample's arrival


def road_text(m: RoadMatch) -> str:
    """A road match in one line: the segments the domain touches (names, lanes), or off the map."""
    if m.mode == "initializing":
        return f"– (t {m.t:.2f} s: no domain yet)"
    if m.off_map:
        return f"OFF THE MAP (t {m.t:.2f} s): the domain touches no road segment of the map"
    what = ", ".join(
        f"{s} {n!r} ({k} lane{'s' * (k > 1)})" if n else f"{s} ({k} lane{'s' * (k > 1)})"
        for s, n, k in zip(m.segments, m.names, m.lanes, strict=True)
    )
    return f"{'unique' if m.unique else f'{len(m.segments)} segments'} (t {m.t:.2f} s, R {m.R:.3g}): {what}"


class Latest:
    """The newest raw payload of a heavy stream, decoded (and validated) only when asked for."""

    def __init__(self, bus: Bus, model: type[PoseDomain]) -> None:
        self.bus, self.model = bus, model
        self.lock = threading.Lock()
        self.raw: tuple[bytes, str] | None = None
        self.msg: PoseDomain | None = None

    def put(self, payload: bytes, key: str) -> None:
        with self.lock:
            self.raw = (payload, key)

    def get(self) -> PoseDomain | None:
        with self.lock:
            raw, self.raw = self.raw, None
        if raw is not None:
            msg = self.bus.decode_sample(raw[1], raw[0], self.model)
            self.msg = msg or self.msg
        return self.msg


class Watch:
    def __init__(self, bus: Bus, vehicle: str) -> None:
        self.vehicle = vehicle
        self.lock = threading.Lock()
        self.arrivals: dict[str, collections.deque[float]] = {s: collections.deque() for s in STREAMS}
        self.odom_at: collections.OrderedDict[float, tuple[float | None, float]] = collections.OrderedDict()
        self.latency: collections.deque[float] = collections.deque(maxlen=2000)
        self.last: dict[str, object] = {}
        self.heavy = {s: Latest(bus, STREAMS[s]) for s in HEAVY}  # type: ignore[arg-type]
        self.t_start = time.monotonic()
        for stream, model in STREAMS.items():
            key = keys.stream(vehicle, stream)
            if stream in self.heavy:
                bus.subscribe_raw(key, self._on_heavy(stream))
            else:
                bus.subscribe(key, model, self._on(stream), published=True)

    def _arrived(self, stream: str, now: float) -> None:
        q = self.arrivals[stream]
        q.append(now)
        while q and q[0] < now - WINDOW_S:
            q.popleft()

    def _on_heavy(self, stream: str):
        def handle(payload: bytes, key: str, now: float) -> None:
            self.heavy[stream].put(payload, key)
            with self.lock:
                self._arrived(stream, now)

        return handle

    def _on(self, stream: str):
        def handle(msg, _key: str, now: float, put_at: float | None) -> None:
            with self.lock:
                self._arrived(stream, now)
                self.last[stream] = msg
                # the publishers' put times when both samples carry them; the arrivals otherwise
                at = (put_at, now)
                if stream == "odom":
                    if now - self.t_start >= WARMUP_S:
                        self.odom_at[msg.t] = at
                    while len(self.odom_at) > 400:
                        self.odom_at.popitem(last=False)
                elif stream == "pose" and msg.t in self.odom_at:
                    (o_put, o_now), (p_put, p_now) = self.odom_at[msg.t], at
                    stamped = o_put is not None and p_put is not None
                    self.latency.append(p_put - o_put if stamped else p_now - o_now)  # type: ignore[operator]

        return handle

    def render(self) -> Group:
        with self.lock:
            pose: PoseDomain | None = self.last.get("pose")  # type: ignore[assignment]
            integ: Integrity | None = self.last.get("integrity")  # type: ignore[assignment]
            road: RoadMatch | None = self.last.get("road")  # type: ignore[assignment]
            rates = {s: len(q) / WINDOW_S for s, q in self.arrivals.items()}
            lat = np.array(self.latency) * 1e3
        robust = self.heavy["pose/robust"].get()
        head = Table(title=f"setloc watch — {self.vehicle}", show_header=False)
        head.add_column("what")
        head.add_column("value")
        if pose is None:
            head.add_row("pose", "none yet (is the predictor running?)")
        else:
            head.add_row("mode", pose.mode)
            head.add_row("data time", f"{pose.t:.2f} s   age of its newest fix {pose.age_s:.2f} s")
            head.add_row("risk R", f"{pose.R:.3g}   boxes {pose.boxes.shape[0]}")
            if pose.point is not None:
                e, n, psi = pose.point
                head.add_row("point", f"e {e:.2f} m  n {n:.2f} m  ψ {np.degrees(psi):.1f}°")
            if pose.pl is not None:
                pl = pose.pl
                head.add_row(
                    "protection levels",
                    f"horizontal {pl.horizontal:.2f} m  along {pl.along:.2f} m  cross {pl.cross:.2f} m"
                    f"  heading {np.degrees(pl.heading):.1f}°",
                )
        if integ is not None:
            avail = "available" if integ.available else "NOT available"
            head.add_row(
                "integrity",
                f"{avail} (alert limit {integ.alert_limit:g} m){'  STALE' if integ.stale else ''}",
            )
            head.add_row("alarms", ", ".join(integ.alarms) or "none")
            if integ.true_error is not None:
                head.add_row("true error (sim)", f"{integ.true_error:.2f} m  inside: {integ.truth_inside}")
        if road is not None:
            head.add_row("road", road_text(road))
        if robust is not None:
            head.add_row(
                "last robust round",
                f"t {robust.t:.2f} s  {robust.compute_ms:.0f} ms  timed out {robust.timed_out}"
                f"  workers {robust.workers_used} (lost {robust.workers_lost})",
            )
        rt = Table(title="messages (last 5 s)")
        for col in ("stream", "rate /s"):
            rt.add_column(col, justify="right")
        for s, r in rates.items():
            rt.add_row(s, f"{r:.1f}")
        if lat.size:
            rt.add_row("odom → pose p50", f"{np.percentile(lat, 50):.2f} ms")
            rt.add_row("odom → pose p99", f"{np.percentile(lat, 99):.2f} ms")
            rt.add_row("odom → pose n", f"{lat.size} (after the first {WARMUP_S:g} s)")
        return Group(head, rt)


class FleetWatch:
    """Every vehicle on the bus: found by its processes' liveliness tokens, followed by its streams."""

    def __init__(self, bus: Bus) -> None:
        self.lock = threading.Lock()
        self.alive: dict[str, set[str]] = collections.defaultdict(set)  # scope -> "service/instance"
        self.last: dict[tuple[str, str], object] = {}
        self.poses: dict[str, collections.deque[float]] = collections.defaultdict(collections.deque)
        self.rounds: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0, 0])  # all, pool, late
        bus.watch(keys.alive_all(), self._on_token)
        for stream in ("pose", "pose/robust", "integrity"):
            bus.subscribe(f"{keys.ROOT}/*/{stream}", STREAMS[stream], self._on(stream))

    def _on_token(self, key: str, alive: bool) -> None:
        scope, rest = keys.parse(key)
        who = rest.removeprefix("alive/")
        with self.lock:
            (self.alive[scope].add if alive else self.alive[scope].discard)(who)

    def _on(self, stream: str):
        def handle(msg, key: str) -> None:
            vehicle, _ = keys.parse(key)
            now = time.monotonic()
            with self.lock:
                self.last[(vehicle, stream)] = msg
                if stream == "pose":
                    q = self.poses[vehicle]
                    q.append(now)
                    while q and q[0] < now - WINDOW_S:
                        q.popleft()
                elif stream == "pose/robust":
                    r = self.rounds[vehicle]
                    r[0] += 1
                    r[1] += int(msg.workers_used > 0)
                    r[2] += int(msg.timed_out)

        return handle

    def vehicles(self) -> list[str]:
        with self.lock:
            seen = {s for s, who in self.alive.items() if who and s != keys.POOL}
            seen |= {v for v, _ in self.last}
        return sorted(seen)

    def render(self) -> Group:
        vehicles = self.vehicles()
        table = Table(title=f"setloc watch — fleet of {len(vehicles)} vehicle(s)")
        cols = ("vehicle", "processes", "mode", "data t (s)", "HPL (m)", "integrity", "alarms")
        for col in (*cols, "pose /s", "rounds (pool, timed out)", "last round"):
            table.add_column(col)
        now = time.monotonic()
        with self.lock:
            for q in self.poses.values():  # a vehicle gone quiet shows 0 /s, not its last rate
                while q and q[0] < now - WINDOW_S:
                    q.popleft()
            for v in vehicles:
                pose: PoseDomain | None = self.last.get((v, "pose"))  # type: ignore[assignment]
                robust: PoseDomain | None = self.last.get((v, "pose/robust"))  # type: ignore[assignment]
                integ: Integrity | None = self.last.get((v, "integrity"))  # type: ignore[assignment]
                n, pool, late = self.rounds[v]
                table.add_row(
                    v,
                    str(len(self.alive.get(v, ()))),
                    pose.mode if pose else "no pose yet",
                    f"{pose.t:.1f}" if pose else "–",
                    f"{pose.pl.horizontal:.2f}" if pose and pose.pl else "–",
                    ("available" if integ.available else "NOT available") if integ else "–",
                    ", ".join(integ.alarms) if integ and integ.alarms else "none",
                    f"{len(self.poses[v]) / WINDOW_S:.1f}",
                    f"{n} ({pool}, {late})",
                    f"{robust.compute_ms:.0f} ms, workers {robust.workers_used} (lost {robust.workers_lost})"
                    if robust
                    else "–",
                )
            pool_procs = sorted(self.alive.get(keys.POOL, ()))
        workers = [w.split("/", 1)[1] for w in pool_procs if w.startswith("sivia_worker/")]
        foot = Table(show_header=False, box=None)
        foot.add_row("pool", f"{len(workers)} SIVIA worker(s): {', '.join(workers) or 'none'}")
        return Group(table, foot)


def watch(bus: Bus, vehicle: str | None, duration: float | None, once: bool) -> int:
    """Show the live view until Ctrl-C (or ``duration``); ``once`` prints one view at the end instead.

    ``vehicle`` None: the fleet view.
    """
    w = Watch(bus, vehicle) if vehicle is not None else FleetWatch(bus)
    console = Console()
    t_end = time.monotonic() + duration if duration is not None else None
    try:
        if once:
            time.sleep(duration or 3.0)
            console.print(w.render())
            return 0
        with Live(w.render(), console=console, refresh_per_second=4) as live:
            while t_end is None or time.monotonic() < t_end:
                time.sleep(0.25)
                live.update(w.render())
    except KeyboardInterrupt:
        pass
    return 0
