"""``foxglove.mcap``: a run folder in Foxglove's well-known schemas, beside its run logs.

``setloc up --record`` writes it when the run stops, ``setloc eval`` when its estimators are done,
``setloc foxglove RUN_DIR`` for any run folder. Written through foxglove-sdk (protobuf-encoded
``foxglove.*`` schemas; JSON channels for the plottable figures). Channels, for vehicle ``V`` (an
evaluation's estimators each under their own name: ``/setloc/V/smhf_q1/domain``, …):

- ``/setloc/map`` (``foxglove.SceneUpdate``): the drivable space and the buildings, once;
- ``/setloc/V/domain``, ``/setloc/V/domain/robust``, ``/setloc/V/cpf/domain`` (``SceneUpdate``): the
  boxes of ``pose`` (the predicted domain), ``pose/robust`` and ``cpf/pose``;
- ``/setloc/V[/robust|/cpf]/estimate`` and ``/setloc/V/truth`` (``foxglove.PoseInFrame``);
- ``/setloc/V[/robust|/cpf]/location`` and ``/setloc/V/truth/location`` (``foxglove.LocationFix``,
  WGS-84, for the Map panel);
- ``/setloc/V[/robust|/cpf]/levels`` (JSON): HPL, along, cross, heading PL, HPE, truth inside, mode;
- ``/setloc/V/integrity``, ``/setloc/V/fix`` (JSON): alarms and availability; satellites in use.

Times: a message's log time is its data time, shifted for a real-time recording by the run's
(wall − data) time at its first pose, so the timeline shows when the run happened.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import foxglove
from foxglove.channels import LocationFixChannel, PoseInFrameChannel, SceneUpdateChannel

from deploy import scene
from shared.protocol import keys
from shared.protocol.messages import Fix, Integrity, MapData, PoseDomain, Truth
from shared.protocol.runlog import RunLog, read_map, read_run

FOXGLOVE_FILE = "foxglove.mcap"
RECORD_MAX_BOXES = 500  # cubes per domain in a recording; more are merged outward
STREAMS = {"pose", "pose/robust", "cpf/pose", "truth", "integrity", "fix"}
SOURCES = {  # stream: (the domain's topic, where its estimate and levels go, its colour)
    "pose": ("domain", "", "predicted"),
    "pose/robust": ("domain/robust", "/robust", "robust"),
    "cpf/pose": ("cpf/domain", "/cpf", "cpf"),
}
LEVELS_SCHEMA = {
    "type": "object",
    "properties": {
        k: {"type": t}
        for k, t in {
            "t": "number",
            "mode": "string",
            "R": "number",
            "boxes": "integer",
            "hpl": "number",
            "along": "number",
            "cross": "number",
            "heading_pl_deg": "number",
            "hpe": "number",
            "truth_inside": "boolean",
        }.items()
    },
}
OBJECT = {"type": "object"}


def run_map(folder: Path, run: RunLog | None = None) -> MapData | None:
    """The run's map: the one kept in its folder, else its scenario's (rebuilt); None when neither."""
    kept = read_map(folder)
    if kept is not None:
        return kept
    scenario = (run.info if run is not None else {}).get("scenario")
    if not scenario:
        return None
    try:
        from sim_feeder.provider import map_data

        return map_data(scenario)
    except Exception:  # an unknown or damaged scenario: a recording without its map
        return None


def topic_prefix(vehicle: str, origin: str, stream: str) -> str:
    """``/setloc/<veh>``, with an evaluation's estimator log name (``smhf_q1``) where the stream does
    not already say it (``cpf/pose`` in ``cpf.msgpack``)."""
    base = f"/{keys.ROOT}/{vehicle}"
    if origin in ("bus", "truth") or stream.startswith(origin):
        return base
    return f"{base}/{origin}"


class FoxgloveLog:
    """The channels of one Foxglove context (a recording or a live server), created on first use."""

    def __init__(self, context: foxglove.Context, max_boxes: int, heading_scale: float = 5.0) -> None:
        self.context = context
        self.max_boxes = max_boxes
        self.heading_scale = heading_scale
        self.channels: dict[str, Any] = {}
        self.counts: Counter[str] = Counter()
        self.geo: scene.Geodetic | None = None

    def _channel(self, topic: str, kind: type | None) -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            if kind is None:
                name = topic.rsplit("/", 1)[-1]
                schema = foxglove.Schema(
                    name=f"setloc.{name.capitalize()}",
                    encoding="jsonschema",
                    data=json.dumps(LEVELS_SCHEMA if name == "levels" else OBJECT).encode(),
                )
                ch = foxglove.Channel(topic, schema=schema, message_encoding="json", context=self.context)
            else:
                ch = kind(topic, context=self.context)
            self.channels[topic] = ch
        return ch

    def log(self, topic: str, kind: type | None, msg: Any, t_s: float) -> None:
        self._channel(topic, kind).log(msg, log_time=int(max(t_s, 0.0) * 1e9))
        self.counts[topic] += 1

    def wanted(self, topic: str, kind: type | None) -> bool:
        """Whether anything reads the channel (a recording always; a live client once subscribed):
        a message nobody reads is not built."""
        return bool(self._channel(topic, kind).has_sinks())

    def map(self, map_data: MapData, t_s: float) -> None:
        self.geo = scene.Geodetic.of(map_data)
        self.log(f"/{keys.ROOT}/map", SceneUpdateChannel, scene.map_update(map_data, t_s), t_s)

    def pose(
        self,
        prefix: str,
        stream: str,
        msg: PoseDomain,
        t_s: float,
        truth: Truth | None,
        merged: Any = None,
    ) -> None:
        """The domain's cubes (its boxes ``merged`` already, or merged here), estimate, location,
        levels."""
        suffix, sub, source = SOURCES[stream]
        topic, where = f"{prefix}/{suffix}", prefix + sub
        if self.wanted(topic, SceneUpdateChannel):
            update = scene.domain_update(msg, source, t_s, self.max_boxes, self.heading_scale, merged)
            self.log(topic, SceneUpdateChannel, update, t_s)
        if msg.point is not None:
            e, n, psi = (float(v) for v in msg.point)
            if self.wanted(f"{where}/estimate", PoseInFrameChannel):
                self.log(f"{where}/estimate", PoseInFrameChannel, scene.pose_in_frame(e, n, psi, t_s), t_s)
            if self.geo is not None and self.wanted(f"{where}/location", LocationFixChannel):
                sigma = msg.pl.horizontal if msg.pl is not None else None
                self.log(f"{where}/location", LocationFixChannel, self.geo.fix(e, n, t_s, sigma), t_s)
        if self.wanted(f"{where}/levels", None):
            self.log(f"{where}/levels", None, scene.levels(msg, truth), t_s)

    def truth(self, prefix: str, msg: Truth, t_s: float) -> None:
        self.log(
            f"{prefix}/truth", PoseInFrameChannel, scene.pose_in_frame(msg.e, msg.n, msg.heading, t_s), t_s
        )
        if self.geo is not None:
            self.log(f"{prefix}/truth/location", LocationFixChannel, self.geo.fix(msg.e, msg.n, t_s), t_s)

    def other(self, prefix: str, stream: str, msg: Integrity | Fix, t_s: float) -> None:
        fields = scene.integrity_fields(msg) if isinstance(msg, Integrity) else scene.fix_fields(msg)
        self.log(f"{prefix}/{stream}", None, fields, t_s)


def _time_base(run: RunLog) -> float:
    """Seconds to add to data times: a real-time run's (wall − data) time at its first pose."""
    if run.info.get("kind") == "offline":
        return 0.0
    for tw, _key, msg in run.records:
        if isinstance(msg, PoseDomain):
            return tw - msg.t
    return 0.0


def export_run(
    folder: str | Path,
    max_boxes: int = RECORD_MAX_BOXES,
    heading_scale: float = 5.0,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[Path, dict[str, int]]:
    """Write ``<folder>/foxglove.mcap`` from the folder's run logs; (its path, messages per topic)."""
    folder = Path(folder)
    run = read_run(folder, STREAMS)
    vehicle = run.info.get("vehicle", "car1")
    base = _time_base(run)
    records = sorted(zip(run.records, run.origins, strict=True), key=lambda r: getattr(r[0][2], "t", 0.0))
    truth: dict[float, Truth] = {m.t: m for (_, _, m), _ in records if isinstance(m, Truth)}
    out = folder / FOXGLOVE_FILE
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(out, allow_overwrite=True, context=ctx)
    fl = FoxgloveLog(ctx, max_boxes, heading_scale)
    try:
        map_data = run_map(folder, run)
        first_t = records[0][0][2].t if records else 0.0
        if map_data is not None:
            fl.map(map_data, base + first_t)
        last = time.monotonic()
        for i, ((_, key, msg), origin) in enumerate(records):
            scope, stream = keys.parse(key)
            if scope != vehicle:
                continue
            prefix, t_s = topic_prefix(vehicle, origin, stream), base + msg.t
            if isinstance(msg, PoseDomain) and stream in SOURCES:
                fl.pose(prefix, stream, msg, t_s, truth.get(msg.t))
            elif isinstance(msg, Truth):
                fl.truth(prefix, msg, t_s)
            elif isinstance(msg, Integrity | Fix):
                fl.other(prefix, stream, msg, t_s)
            if progress is not None and time.monotonic() - last > 1.0:
                progress(i + 1, len(records))
                last = time.monotonic()
    finally:
        writer.close()
    return out, dict(sorted(fl.counts.items()))
