"""The simulator as a scenario provider (entry point ``setloc.scenarios``): a named scenario's
drivable map and odometry bounds, for processes that are given ``scenario`` instead of a map, and
its map as the bus serves it (with its buildings and geodetic origin), for the views."""

from __future__ import annotations

from shared.map.drivable import DrivableMap
from shared.protocol.messages import MapData
from sim_feeder.city import build_city
from sim_feeder.generate import city_map_data
from sim_feeder.scenario import load_scenario


def drivable_map(name: str) -> DrivableMap:
    scn = load_scenario(name)
    city = build_city(scn.city, scn.seed)
    return DrivableMap.from_mesh(city.drivable, city.map_id)


def odometry_bounds(name: str) -> dict[str, float]:
    return load_scenario(name).odometry.bounds()


def map_data(name: str) -> MapData:
    scn = load_scenario(name)
    return city_map_data(scn, build_city(scn.city, scn.seed))
