"""Where a process gets its drivable map (a mesh file, the bus ``setloc/map/<id>``, or a named scenario)
and its odometry error bounds (stated, or the scenario's).

A scenario is resolved by the *scenario provider* registered under the ``setloc.scenarios`` entry-point
group (the simulator registers ``sim_feeder.provider``): this layer knows the provider's two functions,
``drivable_map(name)`` and ``odometry_bounds(name)``, and nothing of the simulator behind them.
"""

from __future__ import annotations

import time
from functools import cache
from importlib.metadata import entry_points
from pathlib import Path
from typing import Protocol

from pydantic import BaseModel, Field, TypeAdapter, ValidationError

from shared.gnss.error_model import ErrorModel, model_path
from shared.map.drivable import DrivableMap, MapError
from shared.map.segments import RoadNetwork
from shared.protocol import keys
from shared.protocol.messages import MapData, RoadSegment
from shared.transport.bus import Bus, BusError

PROVIDER_GROUP = "setloc.scenarios"


class ScenarioProvider(Protocol):
    def drivable_map(self, name: str) -> DrivableMap: ...
    def odometry_bounds(self, name: str) -> dict[str, float]: ...
    def map_data(self, name: str) -> MapData: ...


@cache
def scenario_provider() -> ScenarioProvider:
    """The installed scenario provider (the first one registered under ``setloc.scenarios``)."""
    found = sorted(entry_points(group=PROVIDER_GROUP), key=lambda ep: ep.name)
    if not found:
        raise MapError(f"no scenario provider is installed (entry-point group {PROVIDER_GROUP!r})")
    return found[0].load()


class MapSource(BaseModel):
    """``map_file`` (PLY/OBJ/GLB in the local ENU frame) wins over ``map_id`` (fetched once from the
    bus) which wins over ``scenario`` (a named scenario's map, built locally by the provider)."""

    map_file: str | None = None
    map_id: str | None = None
    scenario: str | None = None
    map_timeout_s: float = Field(30.0, gt=0.0)
    #: odometry error bounds |Δv| ≤ dv_rel·|v| + dv_abs, |Δω| ≤ dw; default: the error model's, else
    #: the scenario's
    bounds: dict[str, float] | None = None
    #: a learned error model (``setloc calibrate``): pseudorange bounds for the positioner and the CPF,
    #: odometry bounds for the horizon, the predictor and the CPF; None: Eq. 6 with the stated σ
    error_model: str | None = None

    def load_error_model(self) -> ErrorModel | None:
        return ErrorModel.load(model_path(self.error_model)) if self.error_model else None

    def odometry_bounds(self) -> dict[str, float]:
        """The stated odometry bounds, the error model's, or the scenario's (else a clear error)."""
        bounds = self.bounds
        model = self.load_error_model() if bounds is None else None
        if model is not None and model.odometry is not None:
            bounds = model.odometry.bounds()
        if bounds is None:
            if not self.scenario:
                raise ValueError("set the odometry bounds (bounds.dv_rel, .dv_abs, .dw) or a scenario")
            bounds = scenario_provider().odometry_bounds(self.scenario)
        missing = {"dv_rel", "dv_abs", "dw"} - set(bounds)
        if missing:
            raise ValueError(f"the odometry bounds lack {', '.join(sorted(missing))}")
        return dict(bounds)


def fetch_map(bus: Bus, map_id: str, timeout_s: float) -> DrivableMap:
    """The map served on ``setloc/map/<map_id>``, waiting up to ``timeout_s`` for a server."""
    return DrivableMap.from_map_data(fetch_map_data(bus, map_id, timeout_s))


def fetch_map_data(bus: Bus, map_id: str, timeout_s: float) -> MapData:
    """The :class:`MapData` served on ``setloc/map/<map_id>``, waiting up to ``timeout_s``."""
    key = keys.map_key(map_id)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            replies = bus.get(key, MapData, timeout=min(5.0, timeout_s), wait=True)
        except BusError as err:
            raise MapError(f"{key}: {err}") from None
        if replies:
            return replies[0][1]
    raise MapError(f"nobody served the map on {key} within {timeout_s:g} s")


def load_map(bus: Bus, src: MapSource) -> DrivableMap:
    if src.map_file:
        return DrivableMap.from_file(src.map_file)
    if src.map_id:
        return fetch_map(bus, src.map_id, src.map_timeout_s)
    if src.scenario:
        return scenario_provider().drivable_map(src.scenario)
    raise MapError("no map: set map_file, map_id or scenario")


ROADS_FILE = "roads.json"  # beside a map file: its road segments, as ``setloc map build`` writes them


def load_roads(bus: Bus, src: MapSource) -> RoadNetwork | None:
    """The road segments of the map ``src`` names (None when it has none: a bare mesh file)."""
    if src.map_file:
        path = Path(src.map_file).with_name(ROADS_FILE)
        if not path.exists():
            return None
        try:
            segments = TypeAdapter(list[RoadSegment]).validate_json(path.read_bytes())
        except ValidationError as err:
            raise MapError(f"{path}: not a list of road segments: {err.errors()[0]['msg']}") from None
        return RoadNetwork.build(segments) if segments else None
    if src.map_id:
        msg = fetch_map_data(bus, src.map_id, src.map_timeout_s)
    elif src.scenario:
        msg = scenario_provider().map_data(src.scenario)
    else:
        return None
    return RoadNetwork.from_map_data(msg)
