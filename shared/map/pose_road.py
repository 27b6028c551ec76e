"""The drivable space as a constraint on poses (e, n, ψ): the one place the planar road contractors
of the horizon, the predictor and the SIVIA workers are built."""

from __future__ import annotations

from shared.map.drivable import DrivableMap
from shared.map.raster import RoadRaster
from shared.map.road import RoadContractor


def pose_road(drivable: DrivableMap, raster_cell: float | None) -> tuple[RoadContractor, RoadRaster | None]:
    """The exact planar road contractor on (e, n) (Alg. 3) and, with a cell size (m), the raster that
    stands in for it inside the passes (None without one)."""
    road = RoadContractor(drivable, dims=(0, 1), planar=True)
    return road, (RoadRaster.from_map(drivable, raster_cell) if raster_cell else None)
