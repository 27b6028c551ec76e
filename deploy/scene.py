"""setloc's messages as Foxglove well-known messages (``foxglove.SceneUpdate``, ``PoseInFrame``,
``LocationFix``), for the recordings (:mod:`deploy.foxglove_export`) and the live feed
(:mod:`deploy.view`): one converter, so both show the same picture.

A pose domain (a subpaving of boxes in east, north, heading) becomes one scene entity of cubes in the
local ENU frame ``enu``: a cube per box, its east-north extent the box's, its height the heading
interval (``heading_scale`` metres per radian above the ground; 0: flat slabs), a colour per source.
Beyond ``max_boxes`` the boxes are merged (:func:`merge_boxes`), always outward: a merged cube holds
every box it replaces, so the picture never shows less than the domain.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from foxglove.messages import (
    Color,
    CubePrimitive,
    LocationFix,
    LocationFixPositionCovarianceType,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    TriangleListPrimitive,
    Vector3,
)

from shared.gnss.geodesy import LocalFrame, ecef_to_geodetic
from shared.intervals.interval import pose_contains
from shared.protocol.messages import Fix, Integrity, MapData, PoseDomain, Truth

Array = np.ndarray
FRAME = "enu"
#: (r, g, b, a) per source of a domain: the predictor's pose, the horizon's robust one, the CPF's
COLORS: dict[str, tuple[float, float, float, float]] = {
    "predicted": (0.12, 0.47, 0.71, 0.45),
    "robust": (0.58, 0.40, 0.74, 0.45),
    "cpf": (0.17, 0.63, 0.17, 0.45),
}
ROAD = (0.78, 0.78, 0.78, 1.0)
BUILDING = (0.80, 0.66, 0.48, 0.55)
FLAT_M = 0.3  # a flat slab's height (m)


def merge_boxes(boxes: Array, max_boxes: int) -> Array:
    """At most ``max_boxes`` boxes (k, 6) that together hold every one of ``boxes``: the boxes are
    grouped by the cell of an east-north grid their centre falls in (the grid as fine as the count
    allows) and each group replaced by its hull. Returned unchanged when already few enough."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.shape[0] <= max_boxes:
        return boxes
    centre = 0.5 * (boxes[:, 0:4:2] + boxes[:, 1:4:2])  # (k, 2): e, n
    lo, hi = centre.min(axis=0), centre.max(axis=0)
    cell = max(float(np.sqrt(np.prod(np.maximum(hi - lo, 1e-6)) / max_boxes)), 1e-6)
    while True:
        ij = np.floor((centre - lo) / cell).astype(np.int64)
        cells, group = np.unique(ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1], return_inverse=True)
        if cells.shape[0] <= max_boxes:
            break
        cell *= 1.25
    group = group.reshape(-1)
    out = np.empty((cells.shape[0], 6))
    out[:, 0::2] = np.inf
    out[:, 1::2] = -np.inf
    for c in range(3):
        np.minimum.at(out[:, 2 * c], group, boxes[:, 2 * c])
        np.maximum.at(out[:, 2 * c + 1], group, boxes[:, 2 * c + 1])
    return out


def stamp(t_s: float) -> Timestamp:
    return Timestamp.from_epoch_secs(max(t_s, 0.0))


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _yaw(psi: float) -> Quaternion:
    """The rotation of a heading ψ (rad, from east counter-clockwise) about the up axis."""
    return Quaternion(x=0.0, y=0.0, z=float(np.sin(psi / 2)), w=float(np.cos(psi / 2)))


def domain_cubes(
    boxes: Array, rgba: tuple[float, float, float, float], heading_scale: float = 5.0
) -> list[CubePrimitive]:
    """One cube per box (e, n, ψ): its e-n extent the box's, its z the heading interval (ψ mod 2π)
    × ``heading_scale`` (m/rad)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    if heading_scale > 0:  # ψ in [0, 2π) from the ground up; a box's height its heading width
        z0 = np.mod(b[:, 4], 2 * np.pi) * heading_scale
        z1 = z0 + np.clip(b[:, 5] - b[:, 4], 0.0, 2 * np.pi) * heading_scale
    else:
        z0, z1 = np.zeros(len(b)), np.full(len(b), FLAT_M)
    col, q = _color(rgba), Quaternion(w=1.0)
    return [
        CubePrimitive(
            pose=Pose(
                position=Vector3(x=0.5 * (e0 + e1), y=0.5 * (n0 + n1), z=0.5 * (za + zb)), orientation=q
            ),
            size=Vector3(x=e1 - e0, y=n1 - n0, z=max(zb - za, 0.01)),
            color=col,
        )
        for (e0, e1, n0, n1), za, zb in zip(b[:, :4].tolist(), z0.tolist(), z1.tolist(), strict=True)
    ]


def domain_update(
    pose: PoseDomain,
    source: str,
    t_s: float,
    max_boxes: int,
    heading_scale: float = 5.0,
    merged: Array | None = None,
) -> SceneUpdate:
    """The pose domain as one scene entity ``<source>`` replacing the previous one (``merged``: its
    boxes already merged to ``max_boxes``)."""
    boxes = merge_boxes(pose.boxes, max_boxes) if merged is None else merged
    entity = SceneEntity(
        timestamp=stamp(t_s),
        frame_id=FRAME,
        id=source,
        cubes=domain_cubes(boxes, COLORS.get(source, COLORS["predicted"]), heading_scale),
    )
    return SceneUpdate(entities=[entity])


def _triangles(mesh: trimesh.Trimesh, rgba: tuple[float, float, float, float]) -> TriangleListPrimitive:
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)].reshape(-1, 3)
    return TriangleListPrimitive(
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        points=[Point3(x=x, y=y, z=z) for x, y, z in tri.tolist()],
        color=_color(rgba),
    )


def load_ply(data: bytes) -> trimesh.Trimesh | None:
    if not data:
        return None
    mesh = trimesh.load(io.BytesIO(data), file_type="ply", force="mesh")
    return mesh if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) else None


def map_update(map_data: MapData, t_s: float) -> SceneUpdate:
    """The drivable space (grey) and the buildings (translucent): entities ``drivable/<map id>`` and
    ``buildings/<map id>``."""
    entities = []
    for name, blob, rgba in (
        ("drivable", map_data.drivable_ply, ROAD),
        ("buildings", map_data.buildings_ply, BUILDING),
    ):
        mesh = load_ply(blob)
        if mesh is not None:
            entities.append(
                SceneEntity(
                    timestamp=stamp(t_s),
                    frame_id=FRAME,
                    id=f"{name}/{map_data.map_id}",  # a fleet's maps side by side
                    triangles=[_triangles(mesh, rgba)],
                )
            )
    return SceneUpdate(entities=entities)


def pose_in_frame(e: float, n: float, psi: float, t_s: float) -> PoseInFrame:
    return PoseInFrame(
        timestamp=stamp(t_s),
        frame_id=FRAME,
        pose=Pose(position=Vector3(x=e, y=n, z=0.0), orientation=_yaw(psi)),
    )


@dataclass
class Geodetic:
    """ENU of a map's origin → WGS-84, for the Map panel's ``LocationFix``."""

    frame: LocalFrame

    @classmethod
    def of(cls, map_data: MapData) -> Geodetic:
        lat, lon, h = (float(v) for v in map_data.origin)
        return cls(LocalFrame.at_geodetic(lat, lon, h))

    def fix(
        self, e: float, n: float, t_s: float, sigma_m: float | None = None, u: float = 0.0
    ) -> LocationFix:
        lat, lon, h = (float(v) for v in ecef_to_geodetic(self.frame.to_ecef(np.array([e, n, 0.0]))))
        cov = [0.0] * 9
        kind = LocationFixPositionCovarianceType.Unknown
        if sigma_m is not None:
            cov = [sigma_m**2, 0.0, 0.0, 0.0, sigma_m**2, 0.0, 0.0, 0.0, sigma_m**2]
            kind = LocationFixPositionCovarianceType.DiagonalKnown
        return LocationFix(
            timestamp=stamp(t_s),
            frame_id=FRAME,
            latitude=lat,
            longitude=lon,
            altitude=h,
            position_covariance=cov,
            position_covariance_type=kind,
        )


def levels(pose: PoseDomain, truth: Truth | None) -> dict[str, Any]:
    """The plottable figures of one pose (JSON): protection levels, the true error where the truth is
    known (HPE), whether the domain holds it, the mode and the box count."""
    out: dict[str, Any] = {"t": pose.t, "mode": pose.mode, "R": pose.R, "boxes": int(pose.boxes.shape[0])}
    if pose.pl is not None:
        out |= {
            "hpl": pose.pl.horizontal,
            "along": pose.pl.along,
            "cross": pose.pl.cross,
            "heading_pl_deg": float(np.degrees(pose.pl.heading)),
        }
    if truth is not None and pose.point is not None:
        out["hpe"] = float(np.hypot(pose.point[0] - truth.e, pose.point[1] - truth.n))
    if truth is not None and pose.boxes.shape[0]:
        out["truth_inside"] = bool(pose_contains(pose.boxes, np.array([truth.e, truth.n, truth.heading])))
    return out


def integrity_fields(msg: Integrity) -> dict[str, Any]:
    return {
        "t": msg.t,
        "available": msg.available,
        "stale": msg.stale,
        "alert_limit": msg.alert_limit,
        "alarms": list(msg.alarms),
        "hpl": msg.pl.horizontal if msg.pl is not None else None,
        "true_error": msg.true_error,
        "truth_inside": msg.truth_inside,
    }


def fix_fields(msg: Fix) -> dict[str, Any]:
    return {"t": msg.t, "status": msg.status, "n_sats": msg.n_sats, "prns": list(msg.prns)}
