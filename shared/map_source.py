"""Where a process gets its drivable map (a mesh file, the bus ``setloc/map/<id>``, or a scenario)
and its odometry error bounds (stated, or the scenario's)."""

from __future__ import annotations

import time

from pydantic import BaseModel, Field

from shared import keys
from shared.bus import Bus, BusError
from shared.drivable import DrivableMap, MapError
from shared.messages import MapData


class MapSource(BaseModel):
    """``map_file`` (PLY/OBJ/GLB in the local ENU frame) wins over ``map_id`` (fetched once from the
    bus) which wins over ``scenario`` (the simulator's city, built locally)."""

    map_file: str | None = None
    map_id: str | None = None
    scenario: str | None = None
    map_timeout_s: float = Field(30.0, gt=0.0)
    #: odometry error bounds |Δv| ≤ dv_rel·|v| + dv_abs, |Δω| ≤ dw; default: the scenario's
    bounds: dict[str, float] | None = None

    def odometry_bounds(self) -> dict[str, float]:
        """The stated odometry bounds, or the scenario's; a clear error when neither is there."""
        bounds = self.bounds
        if bounds is None:
            if not self.scenario:
                raise ValueError("set the odometry bounds (bounds.dv_rel, .dv_abs, .dw) or a scenario")
            from sim_feeder.scenario import load_scenario

            bounds = load_scenario(self.scenario).odometry.bounds()
        missing = {"dv_rel", "dv_abs", "dw"} - set(bounds)
        if missing:
            raise ValueError(f"the odometry bounds lack {', '.join(sorted(missing))}")
        return dict(bounds)


def fetch_map(bus: Bus, map_id: str, timeout_s: float) -> DrivableMap:
    """The map served on ``setloc/map/<map_id>``, waiting up to ``timeout_s`` for a server."""
    key = keys.map_key(map_id)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            replies = bus.get(key, MapData, timeout=min(5.0, timeout_s), wait=True)
        except BusError as err:
            raise MapError(f"{key}: {err}") from None
        if replies:
            return DrivableMap.from_map_data(replies[0][1])
    raise MapError(f"nobody served the map on {key} within {timeout_s:g} s")


def load_map(bus: Bus, src: MapSource) -> DrivableMap:
    if src.map_file:
        return DrivableMap.from_file(src.map_file)
    if src.map_id:
        return fetch_map(bus, src.map_id, src.map_timeout_s)
    if src.scenario:
        from sim_feeder.city import build_city
        from sim_feeder.scenario import load_scenario

        scn = load_scenario(src.scenario)
        city = build_city(scn.city, scn.seed)
        return DrivableMap.from_mesh(city.drivable, city.map_id)
    raise MapError("no map: set map_file, map_id or scenario")
