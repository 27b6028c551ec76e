"""The recorder process: validates and writes all traffic of ``setloc/<veh>/**`` to a run folder.

``<run_dir>/bus.msgpack`` is a stream of msgpack arrays ``[t_received, key, payload]`` holding every
valid message as it came over the bus; ``<run_dir>/recording.json`` counts them per key, with the
drops, when the recorder stops. Invalid messages are not written: they are counted and logged.
``<run_dir>/map.data`` is the vehicle's map, for the views of the run (``foxglove.mcap``, ``setloc
view``): the one its feeder serves on ``setloc/<vehicle>/map``; where nothing answers there for
``own_map_wait_s`` (30 s), the one map served on ``setloc/map/*`` if only one is (a fleet on several
maps: none of them, until the vehicle's own answers). Asked again every few seconds until it is kept.

Flush policy: what was received is handed to the operating system at least every
``flush_period_s`` (0.5 s) — on the message that finds the last flush older, and from a timer when
the bus is quiet — so a recorder killed outright (SIGKILL) loses at most that much; the log then
ends with at most one truncated record, which the readers skip and name (``setloc report`` reads
such a folder). A power cut can lose what the operating system had not yet written to the disk.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

from pydantic import Field

from shared.protocol import keys
from shared.protocol.messages import MapData, Message, encode
from shared.protocol.runlog import MAP_FILE, RunWriter, write_map
from shared.transport.service import Service, ServiceConfig


class RecorderConfig(ServiceConfig):
    run_dir: str = "runs/latest"
    flush_period_s: float = Field(0.5, gt=0.0)
    #: how long the vehicle's own ``setloc/<vehicle>/map`` is waited for before the one map served on
    #: ``setloc/map/*`` is taken instead (a vehicle's feeder may start after its recorder, and in a
    #: fleet another vehicle's map may be the only one served by then)
    own_map_wait_s: float = Field(30.0, ge=0.0)


class RecorderService(Service):
    """Records every valid message of one vehicle into a run folder."""

    name = "recorder"
    config_model = RecorderConfig
    tick_period_s = 0.1

    def setup(self) -> None:
        cfg: RecorderConfig = self.config  # type: ignore[assignment]
        self.run_dir = Path(cfg.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._file: RunWriter | None = RunWriter(self.run_dir / "bus.msgpack")
        self.per_key: dict[str, int] = {}
        self.flushed_at = time.monotonic()
        self.bus.subscribe(keys.vehicle_streams(cfg.vehicle), keys.model_for_key, self._on_message)
        self.log.info("recording %s into %s", keys.vehicle_streams(cfg.vehicle), self.run_dir)
        self._said_several = False  # that several maps are served and none is the vehicle's
        threading.Thread(target=self._keep_map, name="recorder-map", daemon=True).start()

    def _keep_map(self) -> None:
        """Ask for the vehicle's map until it is kept as ``map.data`` (see the module)."""
        cfg: RecorderConfig = self.config  # type: ignore[assignment]
        since = time.monotonic()
        while not self.stop.is_set():
            try:
                replies = self.bus.get(keys.vehicle_map(cfg.vehicle), MapData, timeout=3.0)
                if not replies and time.monotonic() - since >= cfg.own_map_wait_s:
                    replies = self._the_one_map_served()
            except Exception as err:  # BusError, or the session closing under a stopping process
                if self.stop.is_set():
                    return
                self.log.warning("map query failed: %s", err)
                replies = []
            if replies:
                key, map_data = replies[0]
                write_map(self.run_dir, map_data)
                self.log.info("kept the map of %s (%s) as %s", key, map_data.map_id, self.run_dir / MAP_FILE)
                return
            self.stop.wait(3.0)

    def _the_one_map_served(self) -> list[tuple[str, MapData]]:
        """The map on ``setloc/map/*`` when a single one is served (as a reply list); none when
        several are (said once: which of them is this vehicle's is unknown)."""
        served = self.bus.get(f"{keys.ROOT}/map/*", MapData, timeout=3.0)
        ids = {m.map_id for _, m in served}
        if len(ids) == 1:
            return served[:1]
        if ids and not self._said_several:
            self._said_several = True
            self.log.warning(
                "%d maps served (%s), none on %s: waiting for the vehicle's own",
                len(ids),
                ", ".join(sorted(ids)),
                keys.vehicle_map(self.config.vehicle),
            )
        return []

    def _on_message(self, msg: Message, key: str) -> None:
        t_wall, payload = time.time(), encode(msg)
        with self._lock:
            if self._file is None:  # stopping: the recording is closed
                return
            self._file.write_payload(key, payload, t_wall)
            self.per_key[key] = self.per_key.get(key, 0) + 1
            self._flush_due()
        self.counters.inc("in")

    def _flush_due(self) -> None:
        """Flush when the last flush is older than ``flush_period_s`` (under the lock)."""
        cfg: RecorderConfig = self.config  # type: ignore[assignment]
        now = time.monotonic()
        if self._file is not None and now - self.flushed_at >= cfg.flush_period_s:
            self._file.flush()
            self.flushed_at = now

    def tick(self) -> None:
        with self._lock:
            self._flush_due()

    def teardown(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
            summary = {
                "messages": dict(sorted(self.per_key.items())),
                "dropped": self.bus.drops.snapshot(),
                "duration_s": time.monotonic() - self.started,
            }
        (self.run_dir / "recording.json").write_text(json.dumps(summary, indent=2) + "\n")
        self.log.info("wrote %s (%d messages)", self.run_dir / "recording.json", sum(self.per_key.values()))
