"""The simulated city: streets as drivable polygons, a 3D drivable-space mesh, buildings as blocks.

Streets run along the grid lines of the scenario; their union is the drivable footprint, which is
triangulated (constrained Delaunay, shapely) into a mesh whose vertices follow a gentle terrain
relief, raised to antenna height. Buildings fill the blocks between streets (set back by the
sidewalk), as boxes 12–40 m tall. The map id is a hash of the two meshes' bytes.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
import trimesh
from shapely.geometry import Polygon, box

from sim_feeder.scenario import CityConfig


@dataclass
class City:
    config: CityConfig
    footprint: Polygon  # the drivable area in (e, n)
    drivable: trimesh.Trimesh  # at antenna height
    buildings: trimesh.Trimesh
    footprints: list[tuple[float, float, float, float, float]]  # (e0, n0, e1, n1, top u) per building

    def relief(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Road surface height (m) of the terrain at (e, n)."""
        c = self.config
        k = 2.0 * np.pi / c.relief_wavelength_m
        return c.relief_m * (0.6 * np.sin(k * e + 0.3) + 0.4 * np.cos(0.8 * k * n - 0.5))

    def height(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Height of the drivable mesh above (e, n), NaN off the mesh (by a vertical ray)."""
        e, n = np.atleast_1d(e).astype(float), np.atleast_1d(n).astype(float)
        top = float(self.drivable.bounds[1, 2]) + 10.0
        origins = np.column_stack([e, n, np.full(e.shape, top)])
        dirs = np.tile([0.0, 0.0, -1.0], (e.size, 1))
        loc, idx_ray, _ = self.drivable.ray.intersects_location(origins, dirs, multiple_hits=False)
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


def build_city(cfg: CityConfig, seed: int) -> City:
    """Build the drivable mesh and the buildings of a scenario's city (deterministic for a seed)."""
    rng = np.random.default_rng(seed)
    footprint = street_footprint(cfg)
    verts2, faces = _triangulate(footprint, cfg.segment_m)
    city = City(cfg, footprint, trimesh.Trimesh(), trimesh.Trimesh(), [])
    u = city.relief(verts2[:, 0], verts2[:, 1]) + cfg.antenna_height
    city.drivable = trimesh.Trimesh(np.column_stack([verts2, u]), faces, process=False)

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
                    foot.append((a0, c0, a1, c1, top))
    city.buildings = trimesh.util.concatenate(boxes)
    city.footprints = foot
    return city
