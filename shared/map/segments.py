"""Road identification with a guarantee: the road segments a pose domain touches.

A segment's surface is its outline in (e, n) (:class:`~shared.protocol.messages.RoadSegment`). If the
true pose lies in a box of the domain and on the surface of segment S, the box meets S's outline: so the
set of segments met by the domain's boxes holds every segment under the truth whenever the domain holds
the truth — with the pose's risk R (PAPER §VI), and no map-matching heuristic in between. Each box is
inflated by the map's horizontal vertex uncertainty δ and a rounding margin before the test, so that a
segment of the true map (vertices within ±δ of the stored ones) is never missed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely import STRtree
from shapely.geometry import Polygon

from shared.protocol.messages import MapData, PoseDomain, RoadMatch, RoadSegment

Array = np.ndarray
MARGIN_REL = 2.0**-40


@dataclass(frozen=True)
class RoadNetwork:
    """A map's road segments, indexed (an R-tree of their outlines) for box queries."""

    segments: tuple[RoadSegment, ...]
    outlines: tuple[Polygon, ...]
    tree: STRtree
    delta: float  # horizontal vertex uncertainty of the map (m)

    @classmethod
    def build(cls, segments: Sequence[RoadSegment], delta: float = 0.05) -> RoadNetwork:
        outlines = tuple(shapely.make_valid(Polygon(s.outline)) for s in segments)
        return cls(tuple(segments), outlines, STRtree(outlines), float(delta))

    @classmethod
    def from_map_data(cls, msg: MapData) -> RoadNetwork | None:
        """A served map's road segments with its vertex uncertainty; None when it has none."""
        return cls.build(msg.roads, msg.vertex_sigma_h) if msg.roads else None

    def __len__(self) -> int:
        return len(self.segments)

    def touched(self, boxes: Array) -> Array:
        """Indices (sorted, unique) of the segments whose outline meets one of ``boxes`` (k, ≥2, 2)
        in (e, n), each box grown by δ and the rounding margin."""
        return np.unique(self.touched_pairs(boxes)[1])

    def touched_pairs(self, boxes: Array) -> Array:
        """(2, m): box index, segment index, for every segment outline a box (grown) meets."""
        b = np.asarray(boxes, dtype=float).reshape(len(boxes), -1, 2)
        if not b.shape[0]:
            return np.zeros((2, 0), dtype=np.int64)
        scale = float(np.abs(b[:, :2]).max()) + 1.0
        grow = self.delta + MARGIN_REL * scale
        rects = shapely.box(b[:, 0, 0] - grow, b[:, 1, 0] - grow, b[:, 0, 1] + grow, b[:, 1, 1] + grow)
        return self.tree.query(rects, predicate="intersects")

    def under(self, e: float, n: float) -> Array:
        """Indices of the segments whose surface holds the point (e, n): the true segments there."""
        return np.sort(self.tree.query(shapely.Point(e, n), predicate="dwithin", distance=self.delta + 1e-9))

    def match(self, pose: PoseDomain) -> RoadMatch:
        """The :class:`RoadMatch` of a pose domain (same time, mode and risk)."""
        if pose.mode == "initializing" or not pose.boxes.shape[0]:
            return RoadMatch(
                t=pose.t,
                mode=pose.mode,
                R=1.0 if pose.mode == "initializing" else pose.R,
                off_map=pose.mode != "initializing",
            )
        idx = self.touched(pose.boxes.reshape(-1, 3, 2))
        segs = [self.segments[i] for i in idx]
        return RoadMatch(
            t=pose.t,
            mode=pose.mode,
            R=pose.R,
            segments=[s.id for s in segs],
            names=[s.name for s in segs],
            lanes=[s.lanes for s in segs],
            unique=len(segs) == 1,
            off_map=not segs,
        )
