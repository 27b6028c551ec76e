"""OpenStreetMap XML (``.osm``, ``.osm.bz2``) → a street network in a local ENU frame.

Read with pyosmium (node locations joined to the ways, multipolygon buildings assembled by osmium).

- **Roads**: ways whose ``highway`` is drivable (:data:`DEFAULT_WIDTH_M`). Width from ``width``, else
  ``lanes`` × :data:`LANE_WIDTH_M`, else the highway's default. A road's surface is its centre line
  buffered by half its width with round joins and caps, so that the union of the roads meeting at a
  junction covers the crossing. Roads are split into **segments** at junctions (nodes shared by two
  drivable ways, or met twice by one); ``oneway=-1`` ways are reversed so that their points run along
  the traffic.
- **Buildings**: areas tagged ``building``; height from ``height``, else ``building:levels`` ×
  :data:`LEVEL_HEIGHT_M`, else None (the caller states a default).
- ``bbox`` (min lon, min lat, max lon, max lat; default: the file's ``<bounds>``, inside which an
  extract is complete) keeps the road nodes inside it (a way leaving it is cut into its runs inside)
  and the buildings whose centre is inside. ``bbox=False``: everything in the file.

Anything that cannot be used (a way without enough located nodes, an unreadable tag value) is counted
in :attr:`OsmNetwork.skipped`, never silently lost.
"""

from __future__ import annotations

import heapq
import itertools
import math
import re
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon

from shared.gnss.geodesy import LocalFrame, geodetic_to_ecef
from shared.protocol.messages import RoadSegment

LANE_WIDTH_M = 3.25
LEVEL_HEIGHT_M = 3.0
#: Carriageway width (m) of a drivable ``highway`` without ``width`` or ``lanes``.
DEFAULT_WIDTH_M = {
    "motorway": 11.0,
    "trunk": 10.0,
    "primary": 9.0,
    "secondary": 8.0,
    "tertiary": 7.0,
    "unclassified": 6.0,
    "residential": 6.0,
    "living_street": 5.0,
    "road": 6.0,
    "service": 4.0,
    "motorway_link": 5.0,
    "trunk_link": 5.0,
    "primary_link": 5.0,
    "secondary_link": 5.0,
    "tertiary_link": 5.0,
}
_LENGTH = re.compile(r"^\s*([0-9]+(?:\.[0-9]+)?)\s*(m|km|ft|')?\s*$")


class OsmError(ValueError):
    """An OSM file that cannot be read, or a request it cannot answer (unknown node, no path)."""


def parse_length(text: str | None, most: float = math.inf) -> float | None:
    """Metres from an OSM length (``7``, ``7.5 m``, ``0.01 km``, ``24 ft``, ``24'``) up to ``most``;
    None if unreadable."""
    if text is None:
        return None
    m = _LENGTH.match(text)
    if not m:
        return None
    value = float(m.group(1)) * {"km": 1000.0, "ft": 0.3048, "'": 0.3048}.get(m.group(2) or "m", 1.0)
    return value if 0.0 < value <= most and value < math.inf else None


MAX_LANES = 32
MAX_WIDTH_M = 100.0  # a carriageway wider than this is a tagging error
MAX_HEIGHT_M = 1000.0
MAX_LEVELS = 300


def parse_count(text: str | None, most: int = 1000) -> int | None:
    """A positive count up to ``most`` (``2``; ``2;3`` → the largest); None if unreadable."""
    if text is None:
        return None
    try:
        values = [int(float(x)) for x in text.split(";")]
    except (ValueError, OverflowError):
        return None
    return max(values) if values and 0 < max(values) <= most else None


@dataclass
class Road:
    """One drivable way (or its run inside the bbox): node ids and centre line in (e, n)."""

    way_id: int
    name: str
    highway: str
    width_m: float
    lanes: int
    oneway: bool
    nodes: list[int]
    line: LineString

    @property
    def surface(self) -> Polygon:
        return self.line.buffer(self.width_m / 2.0, quad_segs=8)


@dataclass
class Building:
    osm_id: str  # "w<id>" (a closed way) or "r<id>" (a multipolygon)
    footprint: Polygon | MultiPolygon
    height_m: float | None


@dataclass
class OsmNetwork:
    origin: tuple[float, float, float]  # latitude °, longitude °, height m of the ENU frame
    nodes: dict[int, tuple[float, float]]  # (e, n) of every road node
    roads: list[Road]
    buildings: list[Building]
    skipped: Counter[str] = field(default_factory=Counter)

    def footprint(self, segments: list[RoadSegment] | None = None) -> Polygon | MultiPolygon:
        """The drivable area: the union of the road segments' outlines (so that the map's drivable
        space and its segments are the same set: a point on it is on a segment)."""
        segs = self.segments() if segments is None else segments
        return shapely.make_valid(shapely.union_all([Polygon(s.outline) for s in segs]))

    def junctions(self) -> set[int]:
        """Nodes where a segment ends: shared by two roads, met twice by one, or a road's end."""
        uses: Counter[int] = Counter()
        for r in self.roads:
            uses.update(r.nodes)
            uses.update([r.nodes[0], r.nodes[-1]])  # ends count as junctions
        return {n for n, k in uses.items() if k >= 2}

    def segments(self) -> list[RoadSegment]:
        """The roads cut at their junctions: one :class:`RoadSegment` per piece."""
        cuts = self.junctions()
        out: list[RoadSegment] = []
        for r in self.roads:
            start, k = 0, 0
            for i in range(1, len(r.nodes)):
                if r.nodes[i] in cuts or i == len(r.nodes) - 1:
                    piece = r.nodes[start : i + 1]
                    line = LineString([self.nodes[n] for n in piece])
                    if line.length > 0.0:
                        out.append(_segment(f"w{r.way_id}.{k}", r, line))
                        k += 1
                    start = i
        return out

    def edges(self) -> dict[int, list[tuple[int, float]]]:
        """The drivable graph: node → [(next node, length m)], one-way roads in their direction only."""
        adj: dict[int, list[tuple[int, float]]] = defaultdict(list)
        for r in self.roads:
            for a, b in zip(r.nodes[:-1], r.nodes[1:], strict=True):
                d = math.dist(self.nodes[a], self.nodes[b])
                adj[a].append((b, d))
                if not r.oneway:
                    adj[b].append((a, d))
        return adj

    def shortest_path(self, a: int, b: int) -> list[int]:
        """Node ids of the shortest drivable path from ``a`` to ``b`` (Dijkstra)."""
        for n in (a, b):
            if n not in self.nodes:
                raise OsmError(f"node {n} is not on a drivable road of the map")
        adj = self.edges()
        dist, prev, heap = {a: 0.0}, {}, [(0.0, a)]
        while heap:
            d, n = heapq.heappop(heap)
            if n == b:
                break
            if d > dist[n]:
                continue
            for m, w in adj.get(n, []):
                if d + w < dist.get(m, math.inf):
                    dist[m], prev[m] = d + w, n
                    heapq.heappush(heap, (d + w, m))
        if b not in dist:
            raise OsmError(f"no drivable path from node {a} to node {b}")
        path = [b]
        while path[-1] != a:
            path.append(prev[path[-1]])
        return path[::-1]

    def check_path(self, nodes: list[int]) -> None:
        """Raise unless each consecutive pair of ``nodes`` is joined by a road (in its direction)."""
        adj = self.edges()
        for a, b in itertools.pairwise(nodes):
            if a not in self.nodes:
                raise OsmError(f"node {a} is not on a drivable road of the map")
            if all(m != b for m, _ in adj.get(a, [])):
                raise OsmError(f"nodes {a} → {b} are not consecutive along a drivable road (or one way)")


def _segment(seg_id: str, r: Road, line: LineString) -> RoadSegment:
    surface = line.buffer(r.width_m / 2.0, quad_segs=8)
    return RoadSegment(
        id=seg_id,
        name=r.name[:200],
        lanes=min(r.lanes, MAX_LANES),
        oneway=r.oneway,
        width_m=r.width_m,
        centre=[[float(x), float(y)] for x, y in line.coords],
        outline=[[float(x), float(y)] for x, y in surface.exterior.coords],
    )


def _tag(tags: dict[str, str], key: str, parse: Callable[[str], Any], skipped: Counter[str]) -> Any:
    """``tags[key]`` read by ``parse``; None when absent, or unreadable (then counted in ``skipped``)."""
    if key not in tags:
        return None
    value = parse(tags[key])
    if value is None:
        skipped[f"unreadable {key}"] += 1
    return value


def _road_tags(tags: dict[str, str], skipped: Counter[str]) -> tuple[float, int, bool, bool] | None:
    """(width m, lanes, oneway, reversed) of a drivable way, None if the way is not drivable."""
    hw = tags.get("highway")
    if hw not in DEFAULT_WIDTH_M or tags.get("area") == "yes":
        return None
    lanes = _tag(tags, "lanes", lambda v: parse_count(v, MAX_LANES), skipped)
    width = _tag(tags, "width", lambda v: parse_length(v, MAX_WIDTH_M), skipped)
    if width is None:
        width = lanes * LANE_WIDTH_M if lanes else DEFAULT_WIDTH_M[hw]
    if lanes is None:
        lanes = max(1, round(width / LANE_WIDTH_M))
    ow = tags.get("oneway", "no")
    return width, lanes, ow in ("yes", "1", "true", "-1"), ow == "-1"


def _building_height(tags: dict[str, str], skipped: Counter[str]) -> float | None:
    """``height``, else ``building:levels`` × :data:`LEVEL_HEIGHT_M`, else None."""
    h = _tag(tags, "height", lambda v: parse_length(v, MAX_HEIGHT_M), skipped)
    if h is None:
        levels = _tag(tags, "building:levels", lambda v: parse_count(v, MAX_LEVELS), skipped)
        h = levels * LEVEL_HEIGHT_M if levels else None
    return h


def file_bounds(path: str | Path) -> tuple[float, float, float, float] | None:
    """The ``<bounds>`` of an OSM file (min lon, min lat, max lon, max lat), None if it has none."""
    import osmium

    try:
        reader = osmium.io.Reader(str(path), osmium.osm.osm_entity_bits.NOTHING)
        box = reader.header().box()
        reader.close()
    except RuntimeError as err:
        raise OsmError(f"{path}: not readable as OSM: {err}") from None
    if not box.valid():
        return None
    return (box.bottom_left.lon, box.bottom_left.lat, box.top_right.lon, box.top_right.lat)


def read_osm(
    path: str | Path,
    origin: tuple[float, float, float] | None = None,
    bbox: tuple[float, float, float, float] | bool | None = None,
) -> OsmNetwork:
    """Read an OSM XML file into an :class:`OsmNetwork` (ENU at ``origin``, default: the bbox's centre)."""
    import osmium  # only here: reading OSM is a build step

    path = Path(path)
    if not path.exists():
        raise OsmError(f"{path}: no such OSM file")
    if bbox is None:
        bbox = file_bounds(path)
    elif bbox is False:
        bbox = None
    elif bbox is True:
        raise OsmError("bbox: give (min lon, min lat, max lon, max lat), None or False")
    elif not (bbox[0] < bbox[2] and bbox[1] < bbox[3]):
        raise OsmError(f"bbox {bbox}: want min lon < max lon and min lat < max lat")
    skipped: Counter[str] = Counter()
    ways: list[tuple[int, dict[str, str], list[tuple[int, float, float]]]] = []
    areas: list[tuple[str, dict[str, str], list[list[list[tuple[float, float]]]]]] = []
    try:
        for obj in osmium.FileProcessor(str(path)).with_locations().with_areas():
            if obj.is_area():
                if "building" not in obj.tags:
                    continue
                rings = []
                for outer in obj.outer_rings():
                    inner = [[(n.lon, n.lat) for n in ring] for ring in obj.inner_rings(outer)]
                    rings.append([[(n.lon, n.lat) for n in outer], *inner])
                areas.append((("w" if obj.from_way() else "r") + str(obj.orig_id()), dict(obj.tags), rings))
            elif obj.is_way() and "highway" in obj.tags:
                pts = []
                for n in obj.nodes:
                    if n.location.valid():
                        pts.append((n.ref, n.location.lon, n.location.lat))
                    else:
                        skipped["road nodes without a location"] += 1
                ways.append((obj.id, dict(obj.tags), pts))
    except RuntimeError as err:
        raise OsmError(f"{path}: not readable as OSM: {err}") from None
    lonlat = np.array([(lon, lat) for _, _, pts in ways for _, lon, lat in pts]).reshape(-1, 2)
    if origin is None and bbox is not None:
        origin = ((bbox[1] + bbox[3]) / 2.0, (bbox[0] + bbox[2]) / 2.0, 0.0)
    if origin is None:
        if not lonlat.size:
            raise OsmError(f"{path}: no road with located nodes: give the frame's origin")
        lo, hi = lonlat.min(axis=0), lonlat.max(axis=0)
        origin = (float(lo[1] + hi[1]) / 2.0, float(lo[0] + hi[0]) / 2.0, 0.0)
    frame = LocalFrame.at_geodetic(*origin)

    def enu(lon_lat: np.ndarray) -> np.ndarray:
        xyz = geodetic_to_ecef(lon_lat[:, 1], lon_lat[:, 0], origin[2])
        return frame.to_enu(xyz)[:, :2]

    def inside(lon: float, lat: float) -> bool:
        return bbox is None or (bbox[0] <= lon <= bbox[2] and bbox[1] <= lat <= bbox[3])

    nodes: dict[int, tuple[float, float]] = {}
    roads: list[Road] = []
    for way_id, tags, pts in ways:
        spec = _road_tags(tags, skipped)
        if spec is None:
            skipped[f"highway={tags['highway']} (not drivable)"] += 1
            continue
        width, lanes, oneway, backwards = spec
        runs: list[list[tuple[int, float, float]]] = [[]]
        for p in pts:
            if inside(p[1], p[2]):
                runs[-1].append(p)
            elif runs[-1]:
                runs.append([])
        for run in runs:
            if len(run) < 2:
                if run or len(runs) == 1:
                    skipped["roads with fewer than 2 located nodes in the bbox"] += 1
                continue
            if backwards:
                run = run[::-1]
            xy = enu(np.array([(lon, lat) for _, lon, lat in run]))
            for (ref, _, _), p in zip(run, xy, strict=True):
                nodes[ref] = (float(p[0]), float(p[1]))
            ids = [ref for ref, _, _ in run]
            name = tags.get("name", tags.get("ref", ""))
            roads.append(Road(way_id, name, tags["highway"], width, lanes, oneway, ids, LineString(xy)))
    buildings: list[Building] = []
    for osm_id, tags, rings in areas:
        polys = []
        for outer, *inner in rings:
            if len(outer) < 4:
                skipped["buildings with fewer than 3 corners"] += 1
                continue
            polys.append(Polygon(enu(np.array(outer)), [enu(np.array(r)) for r in inner if len(r) >= 4]))
        if not polys:
            continue
        fp = shapely.make_valid(shapely.union_all(polys))
        centre = np.array(rings[0][0]).mean(axis=0)
        if fp.is_empty or not inside(float(centre[0]), float(centre[1])):
            continue
        buildings.append(Building(osm_id, fp, _building_height(tags, skipped)))
    if not roads:
        raise OsmError(f"{path}: no drivable road (highway = {', '.join(DEFAULT_WIDTH_M)}) in the map")
    return OsmNetwork(origin, nodes, roads, buildings, skipped)
