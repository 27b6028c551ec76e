"""The feeder process: publishes a simulated (or recorded) run on the bus, in real time or faster.

It publishes ``gnss/epoch``, ``odom`` and ``truth`` of its vehicle at the scenario's rates, divided
by ``speed``; serves the map on ``setloc/map/<map_id>`` and ``setloc/<vehicle>/map``; can record
what it publishes to an MCAP file; or replays a recording exactly (same messages, same order, same
relative timing). It stops by itself at the end of the run (``exit_when_done``).
"""

from __future__ import annotations

import itertools
import sys
import threading
import time

from pydantic import BaseModel, ConfigDict, Field

from shared.protocol import keys
from shared.protocol.messages import MapData, Message
from shared.transport.bus import Publisher, Request
from shared.transport.service import Service, ServiceConfig
from sim_feeder.generate import SimRun, simulate
from sim_feeder.receiver import ReceiverSource, build_replay
from sim_feeder.record import McapRecorder, read_recording
from sim_feeder.scenario import load_scenario
from sim_feeder.smartloc import SmartLocRun, read_smartloc


class FeederConfig(ServiceConfig):
    scenario: str = "paris-loop"
    speed: float = Field(1.0, gt=0.0)
    record: str | None = None
    replay: str | None = None
    wait_subscribers_s: float = 0.0
    exit_when_done: bool = True
    duration_s: float | None = None
    #: publish the run this many times, data time going on (each lap shifted by the run's span and
    #: one step): a closed route (paris-loop) then loops for a soak
    loops: int = Field(1, ge=1)
    receiver: ReceiverSource | None = None  # real receiver files (RINEX) instead of the scenario
    smartloc: SmartLocSource | None = None  # a smartLoc drive instead of the scenario


class SmartLocSource(BaseModel):
    """A smartLoc drive to publish (``setloc replay --smartloc``)."""

    model_config = ConfigDict(extra="forbid")
    input: str
    truth: str
    flat_height: tuple[float, float] | None = None
    duration_s: float | None = Field(None, gt=0.0)

    def run(self) -> SmartLocRun:
        return read_smartloc(self.input, self.truth, flat_height=self.flat_height, duration_s=self.duration_s)


def histogram_text(run: SimRun) -> str:
    """The satellites-in-use histogram (C/N0 ≥ 35 dB-Hz), one bar per count."""
    hist = run.histogram()
    total = sum(hist.values()) or 1
    lines = [f"satellites in use (C/N0 >= 35 dB-Hz) over {total} epochs:"]
    for n, c in hist.items():
        lines.append(f"  {n:2d} | {'#' * round(50 * c / total):<50} {100 * c / total:5.1f}%")
    b = run.scenario.odometry.bounds()
    lines.append(
        f"odometry bounds an estimator should assume: |v - v_meas| <= {b['dv_rel']:.4f}*|v_meas| + "
        f"{b['dv_abs']:.4f} m/s, |w - w_meas| <= {b['dw']:.4f} rad/s"
    )
    n_in = run.sats_in_use()
    lines.append(
        f"  fewer than 4: {100 * (n_in < 4).mean():.0f}% of epochs; "
        f"at most 2: {100 * (n_in <= 2).mean():.0f}%"
    )
    return "\n".join(lines)


def record_offline(run: SimRun, path: str, vehicle: str) -> int:
    """Write a whole run to an MCAP recording as fast as it goes (log time = data time); message count."""
    with McapRecorder(path) as rec:
        for t, stream, msg in run.events():
            rec.write(keys.stream(vehicle, stream), msg, round(t * 1e9))
        return rec.count


class SimFeeder(Service):
    """Publishes a simulated run (or replays a recording) on the bus."""

    name = "sim_feeder"
    role = "sensor"
    config_model = FeederConfig

    def setup(self) -> None:
        cfg: FeederConfig = self.config  # type: ignore[assignment]
        self.pubs: dict[str, Publisher] = {}
        self.map: MapData | None = None
        if cfg.replay:
            self.events = [(t / 1e9, key, msg) for t, key, msg in read_recording(cfg.replay)]
            self.log.info("replaying %d messages from %s", len(self.events), cfg.replay)
        elif cfg.smartloc is not None or cfg.receiver is not None:
            t0 = time.perf_counter()
            if cfg.smartloc is not None:
                src = cfg.smartloc
                run = read_smartloc(
                    src.input, src.truth, flat_height=src.flat_height, duration_s=src.duration_s
                )
                name = src.input
            else:
                run, name = build_replay(cfg.receiver.settings()), cfg.receiver.obs
            drivable = run.drivable_map()
            self.log.info(
                "replaying %s: %d epochs, %.0f s, map %s (read in %.1f s)",
                name,
                len(run.epochs),
                run.duration_s,
                drivable.map_id if drivable is not None else "none",
                time.perf_counter() - t0,
            )
            for note in run.notes:
                self.log.warning("%s", note)
            if drivable is not None:
                self._serve_map(run.map_data())
            self.events = [(t, keys.stream(cfg.vehicle, s), m) for t, s, m in run.events()]
        else:
            scn = load_scenario(cfg.scenario)
            if cfg.duration_s is not None:
                scn.route.duration_s = cfg.duration_s
            t0 = time.perf_counter()
            run = simulate(scn)
            self.log.info(
                "simulated %s: %.0f s of driving in %.1f s; map %s",
                scn.name,
                run.duration_s,
                time.perf_counter() - t0,
                run.city.map_id,
            )
            print(histogram_text(run), file=sys.stderr, flush=True)
            self._serve_map(run.map_data())
            self.events = [(t, keys.stream(cfg.vehicle, s), m) for t, s, m in run.events()]
        # every publisher up front, so that routes are up before the first message (else it is lost)
        for _, key, msg in self.events:
            self._publisher(key, msg)
        self.recorder = McapRecorder(cfg.record) if cfg.record else None
        self.published = 0

    def _serve_map(self, map_data: MapData) -> None:
        """Answer the map on ``setloc/map/<map_id>`` and on this vehicle's ``setloc/<vehicle>/map``."""
        self.map = map_data
        self.bus.queryable(keys.map_key(map_data.map_id), self._answer_map)
        self.bus.queryable(keys.vehicle_map(self.config.vehicle), self._answer_map)

    def _answer_map(self, _req: Request) -> MapData | None:
        return self.map

    def _publisher(self, key: str, msg: Message) -> Publisher:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.bus.publisher(key, type(msg), block=True)
        return pub

    def start(self) -> None:
        threading.Thread(target=self._publish_all, name="feeder", daemon=True).start()

    def _publish_all(self) -> None:
        cfg: FeederConfig = self.config  # type: ignore[assignment]
        try:
            if cfg.wait_subscribers_s > 0:
                deadline = time.monotonic() + cfg.wait_subscribers_s
                for pub in self.pubs.values():
                    if not pub.wait_matching(max(0.0, deadline - time.monotonic())):
                        self.log.warning(
                            "nobody subscribes to %s after %g s: publishing anyway",
                            pub.key,
                            cfg.wait_subscribers_s,
                        )
            n = len(self.events) * cfg.loops
            t_first = self.events[0][0] if self.events else 0.0
            times = sorted({t for t, _, _ in self.events})
            step = min((b - a for a, b in itertools.pairwise(times)), default=0.0)
            lap_s = (times[-1] - t_first + step) if times else 0.0
            wall0 = time.monotonic()
            next_report = 0.1
            laps = ((lap, t, key, msg) for lap in range(cfg.loops) for t, key, msg in self.events)
            for i, (lap, t, key, msg) in enumerate(laps):
                if lap:
                    t += lap * lap_s
                    msg = msg.model_copy(update={"t": msg.t + lap * lap_s})
                due = wall0 + (t - t_first) / cfg.speed
                delay = due - time.monotonic()
                if self.stop.is_set() or (delay > 0 and self.stop.wait(delay)):
                    break
                self._publisher(key, msg).put(msg)
                self.counters.inc("out")
                self.published += 1
                if self.recorder is not None:
                    self.recorder.write(key, msg, time.time_ns())
                if (i + 1) / n >= next_report:
                    self.log.info(
                        "published %d/%d messages (%.0f%%), data time %.1f s",
                        i + 1,
                        n,
                        100 * (i + 1) / n,
                        t - t_first,
                    )
                    next_report += 0.1
            self.log.info("done: %d messages published", self.published)
        except Exception:
            self.log.exception("feeder failed")
            self.counters.inc("errors")
            self.exit_code = 1
        finally:
            if self.recorder is not None:
                self.recorder.close()
                self.log.info("recorded %d messages to %s", self.recorder.count, self.recorder.path)
            if cfg.exit_when_done:
                self.stop.set()
