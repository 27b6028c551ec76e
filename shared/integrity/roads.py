"""Road identification figures of a run (the report's): how often the answer is one segment, and how
often it holds the segments under the truth — which it must with the pose's risk R
(:mod:`shared.map.segments`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from shared.integrity.risk import misses_allowed
from shared.map.segments import RoadNetwork
from shared.protocol.messages import PoseDomain

Array = np.ndarray


def under_truth(network: RoadNetwork, truth_en: Array) -> list[set[int]]:
    """Per truth point (n, 2): the indices of the segments whose surface holds it (within δ)."""
    pts = shapely.points(truth_en[:, 0], truth_en[:, 1])
    which, seg = network.tree.query(pts, predicate="dwithin", distance=network.delta + 1e-9)
    out: list[set[int]] = [set() for _ in range(len(pts))]
    for i, s in zip(which.tolist(), seg.tolist(), strict=True):
        out[i].add(s)
    return out


def identification(
    network: RoadNetwork, poses: Sequence[PoseDomain], truth_en: Array
) -> dict[str, float | int | None]:
    """Figures over the poses that claim a domain (past initialization), with the truth ``truth_en``
    (n, 2) at their times (NaN where unknown): ``unique_share`` (one segment), ``true_in_set_share``
    (every segment under the truth is in the set, over the epochs whose truth is on a segment),
    ``misses`` against ``misses_allowed_at_risk`` (the binomial allowance at the largest stated R),
    ``truth_off_map`` (epochs whose truth is on no segment of the map) and ``flagged_off_map``."""
    claims = [(k, p) for k, p in enumerate(poses) if p.mode != "initializing" and p.boxes.shape[0]]
    if not claims:
        return {"epochs": 0}
    idx = np.array([k for k, _ in claims])
    known = np.isfinite(truth_en[idx]).all(axis=1)
    under = under_truth(network, np.nan_to_num(truth_en[idx]))
    sizes, hits, on_map, flagged = [], 0, 0, 0
    for (_, p), u, ok in zip(claims, under, known, strict=True):
        touched = set(network.touched(p.boxes.reshape(-1, 3, 2)).tolist())
        sizes.append(len(touched))
        flagged += int(p.off_map)
        if ok and u:
            on_map += 1
            hits += int(u <= touched)
    sizes_a = np.array(sizes)
    risk = max(p.R for _, p in claims)
    misses = on_map - hits
    return {
        "epochs": len(claims),
        "unique_share": float(np.mean(sizes_a == 1)),
        "segments_mean": float(sizes_a.mean()),
        "segments_p95": float(np.percentile(sizes_a, 95)),
        "epochs_truth_on_map": on_map,
        "true_in_set_share": hits / on_map if on_map else None,
        "misses": misses,
        "stated_risk": risk,
        "misses_allowed_at_risk": misses_allowed(on_map, min(risk, 1.0)) if on_map else 0,
        "truth_off_map": int(np.sum(known)) - on_map,
        "flagged_off_map": flagged,
    }
