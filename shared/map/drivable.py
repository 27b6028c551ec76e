"""The drivable-space map (PAPER §IV-A): a triangle mesh in the local ENU frame, with vertex uncertainty,
and a facet index that answers "which facets can meet this box" for many boxes at once.

Vertex uncertainty is an interval per coordinate: each true vertex lies within ``±sigma_h`` (e, n)
and ``±sigma_v`` (u) of the stored one (default ±5 cm). Facet bounding boxes are stored inflated by
it, so that pruning by bounding box never drops a facet the true map could have there.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from shared.intervals import interval as iv
from shared.protocol.messages import MapData

Array = np.ndarray


class MapError(ValueError):
    """A map that cannot be loaded (missing file, not a triangle mesh, empty)."""


@dataclass
class FacetIndex:
    """Uniform grid over (e, n): cell ``c`` lists the facets whose inflated bounding box meets it (CSR)."""

    origin: Array  # (2,) lower corner
    cell: float
    shape: tuple[int, int]
    start: Array  # (n_cells + 1,) offsets into ids
    ids: Array  # facet ids

    @classmethod
    def build(cls, fbox: Array, cell: float) -> FacetIndex:
        lo = fbox[:, :2, 0].min(axis=0)
        hi = fbox[:, :2, 1].max(axis=0)
        shape = (max(1, int(np.ceil((hi[0] - lo[0]) / cell))), max(1, int(np.ceil((hi[1] - lo[1]) / cell))))
        c0 = np.clip(np.floor((fbox[:, :2, 0] - lo) / cell).astype(int), 0, np.array(shape) - 1)
        c1 = np.clip(np.floor((fbox[:, :2, 1] - lo) / cell).astype(int), 0, np.array(shape) - 1)
        buckets: list[list[int]] = [[] for _ in range(shape[0] * shape[1])]
        for f in range(fbox.shape[0]):
            for i in range(c0[f, 0], c1[f, 0] + 1):
                for j in range(c0[f, 1], c1[f, 1] + 1):
                    buckets[i * shape[1] + j].append(f)
        start = np.zeros(len(buckets) + 1, dtype=np.int64)
        start[1:] = np.cumsum([len(b) for b in buckets])
        ids = np.array([f for b in buckets for f in b], dtype=np.int64)
        return cls(lo, float(cell), shape, start, ids)


@dataclass
class DrivableMap:
    """A drivable-space mesh with vertex uncertainty and a facet index."""

    map_id: str
    vertices: Array  # (V, 3)
    faces: Array  # (F, 3)
    sigma_h: float = 0.05
    sigma_v: float = 0.05
    cell: float = 10.0
    tri: Array = field(init=False)  # (F, 3, 3) vertex coordinates of each facet
    fbox: Array = field(init=False)  # (F, 3, 2) facet bounding boxes, inflated by the vertex uncertainty
    index: FacetIndex = field(init=False)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if (
            self.vertices.ndim != 2
            or self.vertices.shape[1] != 3
            or self.faces.ndim != 2
            or self.faces.shape[1] != 3
        ):
            raise MapError("a map is a triangle mesh: vertices (V, 3) and faces (F, 3)")
        if self.faces.shape[0] == 0:
            raise MapError("the map has no facet")
        if not np.isfinite(self.vertices).all():
            raise MapError("the map has a non-finite vertex")
        self.tri = np.ascontiguousarray(self.vertices[self.faces])
        lo, hi = self.tri.min(axis=1), self.tri.max(axis=1)
        delta = self.delta
        self.fbox = np.stack([iv.down(lo - delta), iv.up(hi + delta)], axis=-1)
        self.index = FacetIndex.build(self.fbox, self.cell)

    @property
    def delta(self) -> Array:
        """Vertex uncertainty per coordinate (e, n, u)."""
        return np.array([self.sigma_h, self.sigma_h, self.sigma_v])

    @property
    def bounds(self) -> Array:
        """Box (3, 2) holding every point of every facet the true map can have."""
        return np.stack([self.fbox[..., 0].min(axis=0), self.fbox[..., 1].max(axis=0)], axis=-1)

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, map_id: str = "map", **kw: float) -> DrivableMap:
        return cls(map_id, np.asarray(mesh.vertices), np.asarray(mesh.faces), **kw)

    @classmethod
    def from_file(cls, path: str | Path, map_id: str | None = None, **kw: float) -> DrivableMap:
        """Load a PLY, OBJ or GLB mesh (through trimesh), in the local ENU frame."""
        path = Path(path)
        if not path.exists():
            raise MapError(f"map file {path} does not exist")
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as exc:
            raise MapError(f"{path}: not a mesh trimesh can read ({exc})") from None
        return cls.from_mesh(mesh, map_id or path.stem, **kw)

    @classmethod
    def from_bytes(cls, data: bytes, file_type: str = "ply", map_id: str = "map", **kw: float) -> DrivableMap:
        try:
            mesh = trimesh.load(io.BytesIO(data), file_type=file_type, force="mesh")
        except Exception as exc:
            raise MapError(f"not a {file_type} mesh ({exc})") from None
        return cls.from_mesh(mesh, map_id, **kw)

    @classmethod
    def from_map_data(cls, msg: MapData) -> DrivableMap:
        return cls.from_bytes(
            msg.drivable_ply, "ply", msg.map_id, sigma_h=msg.vertex_sigma_h, sigma_v=msg.vertex_sigma_v
        )

    def to_map_data(self, origin: list[float]) -> MapData:
        """The map as the bus serves it (the inverse of :meth:`from_map_data`); ``origin``: the local
        frame's (lat, lon, h)."""
        mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        return MapData(
            t=0.0,
            map_id=self.map_id,
            origin=origin,
            drivable_ply=mesh.export(file_type="ply"),
            vertex_sigma_h=self.sigma_h,
            vertex_sigma_v=self.sigma_v,
        )

    def extract_facets(self, boxes: Array) -> list[Array]:
        """For each box (k, d ≥ 2, 2) in (e, n, …), the ids of the facets whose inflated bounding box meets
        its (e, n) part (Alg. 3, ``extract_facets``)."""
        out = []
        top = np.array(self.index.shape) - 1
        for b in boxes:
            if not (b[:2, 0] <= b[:2, 1]).all():
                out.append(np.empty(0, dtype=np.int64))
                continue
            c0 = np.clip(np.floor((b[:2, 0] - self.index.origin) / self.cell), 0, top).astype(int)
            c1 = np.clip(np.floor((b[:2, 1] - self.index.origin) / self.cell), 0, top).astype(int)
            cells = [
                i * self.index.shape[1] + j for i in range(c0[0], c1[0] + 1) for j in range(c0[1], c1[1] + 1)
            ]
            ids = np.unique(
                np.concatenate([self.index.ids[self.index.start[c] : self.index.start[c + 1]] for c in cells])
            )
            fb = self.fbox[ids]
            meet = (fb[:, 0, 0] <= b[0, 1]) & (b[0, 0] <= fb[:, 0, 1])
            meet &= (fb[:, 1, 0] <= b[1, 1]) & (b[1, 0] <= fb[:, 1, 1])
            out.append(ids[meet])
        return out

    def footprint_2d(self) -> Array:
        """(F, 3, 2) facet footprints in (e, n), for the 2D road contractor of the pose estimators."""
        return np.ascontiguousarray(self.tri[:, :, :2])
