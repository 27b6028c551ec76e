"""The simulated city: streets as drivable polygons, a 3D drivable-space mesh, buildings, road segments.

A grid city's streets run along the scenario's grid lines and its buildings fill the blocks between
them (set back by the sidewalk), as boxes. An OpenStreetMap city (``[city] osm``, :mod:`sim_feeder.osm`)
has the extract's roads and building footprints (set back from the carriageway by the sidewalk),
extruded to their mapped heights. Either way the union of the streets is the drivable footprint,
triangulated (constrained Delaunay, shapely) into a mesh whose vertices follow the terrain relief,
raised to antenna height; the streets between junctions are the map's road segments. The map id is a
hash of the two meshes' bytes.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import shapely
import trimesh
from shapely.geometry import MultiPolygon, Polygon, box

from shared.protocol.messages import RoadSegment
from sim_feeder.osm import OsmNetwork, read_osm
from sim_feeder.scenario import CityConfig, resolve_osm


@dataclass
class City:
    config: CityConfig
    footprint: Polygon | MultiPolygon  # the drivable area in (e, n)
    drivable: trimesh.Trimesh  # at antenna height
    buildings: trimesh.Trimesh
    footprints: list[tuple[Polygon, float]]  # (footprint in (e, n), top u) per building
    segments: list[RoadSegment] = field(default_factory=list)
    network: OsmNetwork | None = None  # an OSM city's network (routes are planned on it)
    world: trimesh.Trimesh | None = None  # the true drivable space, where the map lacks streets

    @property
    def published_segments(self) -> list[RoadSegment]:
        """The road segments the map has (the scenario's ``unmapped`` ones left out)."""
        gone = set(self.config.unmapped)
        return [s for s in self.segments if s.id not in gone]

    def relief(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Road surface height (m) of the terrain at (e, n): a gentle wave (grid) or a plane (OSM)."""
        c = self.config
        if c.osm is not None:
            return c.slope[0] * np.asarray(e, dtype=float) + c.slope[1] * np.asarray(n, dtype=float)
        k = 2.0 * np.pi / c.relief_wavelength_m
        return c.relief_m * (0.6 * np.sin(k * e + 0.3) + 0.4 * np.cos(0.8 * k * n - 0.5))

    def height(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Height of the true drivable space above (e, n), NaN off it (by a vertical ray)."""
        e, n = np.atleast_1d(e).astype(float), np.atleast_1d(n).astype(float)
        mesh = self.world if self.world is not None else self.drivable
        top = float(mesh.bounds[1, 2]) + 10.0
        origins = np.column_stack([e, n, np.full(e.shape, top)])
        dirs = np.tile([0.0, 0.0, -1.0], (e.size, 1))
        loc, idx_ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
        out = np.full(e.size, np.nan)
        out[idx_ray] = loc[:, 2]
        return out

    @cached_property
    def drivable_ply(self) -> bytes:
        return trimesh.exchange.ply.export_ply(self.drivable, encoding="binary")

    @cached_property
    def buildings_ply(self) -> bytes:
        return trimesh.exchange.ply.export_ply(self.buildings, encoding="binary")

    @cached_property
    def map_id(self) -> str:
        """Stable id: the first 16 hex digits of the SHA-256 of both meshes' PLY bytes."""
        return hashlib.sha256(self.drivable_ply + b"|" + self.buildings_ply).hexdigest()[:16]


def grid_segments(cfg: CityConfig) -> list[RoadSegment]:
    """A grid city's road segments: each street between two consecutive crossings (its crossings
    included), and its ends past the outermost crossings; ``e<i>.<j>`` along ``e = grid_e[i]``,
    ``n<j>.<i>`` along ``n = grid_n[j]``."""
    e0, n0, e1, n1 = _extent(cfg)
    out: list[RoadSegment] = []
    # per axis: the streets' name, their lines and widths, and the stops along them (crossing lines)
    for axis, lines, widths, ends, across, across_w in (
        ("e", cfg.grid_e, cfg.width_e, (n0, n1), cfg.grid_n, cfg.width_n),
        ("n", cfg.grid_n, cfg.width_n, (e0, e1), cfg.grid_e, cfg.width_e),
    ):
        stops = [ends[0], *across, ends[1]]
        half = [0.0, *(w / 2 for w in across_w), 0.0]
        for i, (c, w) in enumerate(zip(lines, widths, strict=True)):
            for j in range(len(stops) - 1):
                a, b = stops[j] - half[j], stops[j + 1] + half[j + 1]
                if axis == "e":
                    centre, rect = [[c, stops[j]], [c, stops[j + 1]]], box(c - w / 2, a, c + w / 2, b)
                else:
                    centre, rect = [[stops[j], c], [stops[j + 1], c]], box(a, c - w / 2, b, c + w / 2)
                out.append(
                    RoadSegment(
                        id=f"{axis}{i}.{j}",
                        name=f"street {axis}{i}",
                        lanes=max(1, round(w / 3.25)),
                        width_m=w,
                        centre=centre,
                        outline=[[float(x), float(y)] for x, y in rect.exterior.coords],
                    )
                )
    return out


def _extent(cfg: CityConfig) -> tuple[float, float, float, float]:
    m = cfg.margin
    return cfg.grid_e[0] - m, cfg.grid_n[0] - m, cfg.grid_e[-1] + m, cfg.grid_n[-1] + m


def street_footprint(cfg: CityConfig) -> Polygon:
    """Union of the street strips (the drivable area in the plane)."""
    e0, n0, e1, n1 = _extent(cfg)
    strips = [box(e - w / 2, n0, e + w / 2, n1) for e, w in zip(cfg.grid_e, cfg.width_e, strict=True)]
    strips += [box(e0, n - w / 2, e1, n + w / 2) for n, w in zip(cfg.grid_n, cfg.width_n, strict=True)]
    return shapely.union_all(strips)


def _triangulate(poly: Polygon, segment_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (v, 2) and faces (f, 3) of a constrained Delaunay triangulation of ``poly``."""
    dense = shapely.segmentize(poly, segment_m)
    tris = shapely.constrained_delaunay_triangles(dense)
    coords = np.array([np.asarray(t.exterior.coords)[:3] for t in tris.geoms])  # (f, 3, 2)
    flat = coords.reshape(-1, 2).round(6)
    verts, inverse = np.unique(flat, axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3)
    # counter-clockwise seen from above, so that normals point up
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    faces[cross < 0] = faces[cross < 0][:, [0, 2, 1]]
    return verts, faces


def _splits(lo: float, hi: float, rng: np.random.Generator, frontage: tuple[float, float]) -> list[float]:
    cuts = [lo]
    while hi - cuts[-1] > frontage[1]:
        cuts.append(cuts[-1] + rng.uniform(*frontage))
    cuts.append(hi)
    return cuts


def _drivable_mesh(city: City, footprint: Polygon | MultiPolygon | None = None) -> trimesh.Trimesh:
    """The mesh of ``footprint`` (default: the city's) on the terrain, at antenna height."""
    verts2, faces = _triangulate(city.footprint if footprint is None else footprint, city.config.segment_m)
    u = city.relief(verts2[:, 0], verts2[:, 1]) + city.config.antenna_height
    return trimesh.Trimesh(np.column_stack([verts2, u]), faces, process=False)


def build_city(cfg: CityConfig, seed: int) -> City:
    """Build the drivable mesh, the buildings and the road segments of a scenario's city
    (deterministic for a seed). Streets listed in ``unmapped`` are driven but left out of the map."""
    city = build_osm_city(cfg, seed) if cfg.osm is not None else _build_grid_city(cfg, seed)
    if cfg.unmapped:
        known = {s.id for s in city.segments}
        unknown = sorted(set(cfg.unmapped) - known)
        if unknown:
            raise ValueError(f"[city] unmapped: no road segment {', '.join(unknown)} (see setloc map build)")
        kept = [Polygon(s.outline) for s in city.published_segments]
        city.world = city.drivable
        city.drivable = _drivable_mesh(city, shapely.make_valid(shapely.union_all(kept)))
    return city


def _build_grid_city(cfg: CityConfig, seed: int) -> City:
    rng = np.random.default_rng(seed)
    footprint = street_footprint(cfg)
    city = City(cfg, footprint, trimesh.Trimesh(), trimesh.Trimesh(), [], grid_segments(cfg))
    city.drivable = _drivable_mesh(city)

    # blocks: the cells between street edges (set back by the sidewalk), including the outer ring
    e0, n0, e1, n1 = _extent(cfg)
    sw = cfg.sidewalk
    e_edges = [e0] + [x for e, w in zip(cfg.grid_e, cfg.width_e, strict=True) for x in (e - w / 2, e + w / 2)]
    e_edges.append(e1)
    n_edges = [n0] + [x for n, w in zip(cfg.grid_n, cfg.width_n, strict=True) for x in (n - w / 2, n + w / 2)]
    n_edges.append(n1)
    boxes, foot = [], []
    for bi in range(0, len(e_edges), 2):
        for bj in range(0, len(n_edges), 2):
            be0, be1 = (
                e_edges[bi] + (sw if bi > 0 else 0.0),
                e_edges[bi + 1] - (sw if bi + 2 < len(e_edges) else 0.0),
            )
            bn0, bn1 = (
                n_edges[bj] + (sw if bj > 0 else 0.0),
                n_edges[bj + 1] - (sw if bj + 2 < len(n_edges) else 0.0),
            )
            if be1 - be0 < 4.0 or bn1 - bn0 < 4.0:
                continue
            es = _splits(be0, be1, rng, cfg.building_frontage)
            ns = _splits(bn0, bn1, rng, cfg.building_frontage)
            for a0, a1 in itertools.pairwise(es):
                for c0, c1 in itertools.pairwise(ns):
                    h = rng.uniform(*cfg.building_height)
                    ce, cn = 0.5 * (a0 + a1), 0.5 * (c0 + c1)
                    base = float(city.relief(np.array([ce]), np.array([cn]))[0]) - cfg.relief_m - 1.0
                    top = base + cfg.relief_m + 1.0 + h
                    tf = trimesh.transformations.translation_matrix([ce, cn, 0.5 * (base + top)])
                    boxes.append(trimesh.creation.box(extents=[a1 - a0, c1 - c0, top - base], transform=tf))
                    foot.append((box(a0, c0, a1, c1), top))
    city.buildings = trimesh.util.concatenate(boxes)
    city.footprints = foot
    return city


def build_osm_city(cfg: CityConfig, seed: int) -> City:
    """A city from an OpenStreetMap extract: its roads, segments and buildings (:mod:`sim_feeder.osm`).

    A building without a mapped height draws one from ``building_height`` (seeded by its OSM id).
    """
    assert cfg.osm is not None
    bbox = tuple(cfg.osm_bbox) if cfg.osm_bbox is not None else None
    origin = tuple(cfg.origin) if cfg.origin is not None else None
    net = read_osm(resolve_osm(cfg.osm), origin=origin, bbox=bbox)  # type: ignore[arg-type]
    cfg.origin = list(net.origin)
    segments = net.segments()
    footprint = net.footprint(segments)
    city = City(cfg, footprint, trimesh.Trimesh(), trimesh.Trimesh(), [], segments, net)
    city.drivable = _drivable_mesh(city)
    setback = footprint.buffer(cfg.sidewalk, quad_segs=4)
    meshes, foot = [], []
    for b in net.buildings:
        fp = b.footprint.difference(setback)
        height = b.height_m
        if height is None:
            rng = np.random.default_rng([seed, int(b.osm_id[1:]), b.osm_id[0] == "r"])
            height = float(rng.uniform(*cfg.building_height))
        for poly in getattr(fp, "geoms", [fp]):
            if not isinstance(poly, Polygon) or poly.area < 4.0:
                continue
            c = np.array(poly.centroid.coords[0])
            base = float(city.relief(c[:1], c[1:])[0]) - 1.0
            verts2, faces = _triangulate(poly, 1e9)
            mesh = trimesh.creation.extrude_triangulation(verts2, faces, height + 1.0)
            mesh.apply_translation([0.0, 0.0, base])
            meshes.append(mesh)
            foot.append((poly, base + 1.0 + height))
    city.buildings = trimesh.util.concatenate(meshes) if meshes else trimesh.Trimesh()
    city.footprints = foot
    return city
