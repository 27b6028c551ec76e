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


def identification(
    network: RoadNetwork, poses: Sequence[PoseDomain], truth_en: Array
) -> dict[str, float | int | None]:
    """Figures over the poses that claim a domain (past initialization), with the truth ``truth_en``
    (n, 2) at their times (NaN where unknown): ``unique_share`` (one segment), ``true_in_set_share``
    (every segment under the truth is in the set, over the epochs whose truth is on a segment),
    ``misses`` against ``misses_allowed_at_risk`` (the binomial allowance at the largest stated R),
    ``truth_off_map`` (epochs whose truth is on no segment of the map) and ``flagged_off_map``.
    All the poses' boxes go through the segments' R-tree in one query."""
    claims = [k for k, p in enumerate(poses) if p.mode != "initializing" and p.boxes.shape[0]]
    if not claims:
        return {"epochs": 0}
    n_seg = len(network)
    boxes = [poses[k].boxes.reshape(-1, 3, 2) for k in claims]
    owner = np.repeat(np.arange(len(claims)), [b.shape[0] for b in boxes])
    touched = np.unique(owner[(pairs := network.touched_pairs(np.concatenate(boxes)))[0]] * n_seg + pairs[1])
    sizes = np.bincount(touched // n_seg, minlength=len(claims))
    idx = np.array(claims)
    known = np.isfinite(truth_en[idx]).all(axis=1)
    pts = np.nan_to_num(truth_en[idx])
    which, seg = network.tree.query(
        shapely.points(pts[:, 0], pts[:, 1]), predicate="dwithin", distance=network.delta + 1e-9
    )
    keep = known[which]
    which, seg = which[keep], seg[keep]
    on_map = np.zeros(len(claims), bool)
    on_map[which] = True
    missed = ~np.isin(which * n_seg + seg, touched)  # a segment under the truth not in the set
    miss_epochs = np.unique(which[missed])
    risk = max(poses[k].R for k in claims)
    n_on = int(on_map.sum())
    misses = int(miss_epochs.size)
    return {
        "epochs": len(claims),
        "unique_share": float(np.mean(sizes == 1)),
        "segments_mean": float(sizes.mean()),
        "segments_p95": float(np.percentile(sizes, 95)),
        "epochs_truth_on_map": n_on,
        "true_in_set_share": (n_on - misses) / n_on if n_on else None,
        "misses": misses,
        "stated_risk": risk,
        "misses_allowed_at_risk": misses_allowed(n_on, min(risk, 1.0)) if n_on else 0,
        "truth_off_map": int(known.sum()) - n_on,
        "flagged_off_map": int(sum(poses[k].off_map for k in claims)),
    }
