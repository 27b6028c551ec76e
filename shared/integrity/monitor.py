"""The integrity monitor's rules (PAPER §VII-C), one definition for the live monitor and the report.

Each epoch is judged by its horizontal position error HPE (the point estimate against the truth),
its horizontal protection level HPL and the alert limit AL, in the regions of the Stanford diagram:

| region | condition |
|---|---|
| ``nominal`` | HPE ≤ HPL ≤ AL |
| ``misleading`` | HPL < HPE ≤ AL |
| ``hazardously_misleading`` | HPL ≤ AL < HPE |
| ``unavailable`` | HPL > AL, HPE ≤ HPL |
| ``unavailable_misleading`` | AL < HPL < HPE |

*Misleading information* is any epoch whose error exceeds its protection level (HPE > HPL), whether
or not the protection level was within the alert limit: the last three rows but ``unavailable``.
"""

from __future__ import annotations

import math

import numpy as np

from shared.protocol.messages import PoseDomain

Array = np.ndarray

REGIONS = ("nominal", "misleading", "hazardously_misleading", "unavailable", "unavailable_misleading")


def stanford_region(hpe: float, hpl: float, al: float) -> str:
    """The Stanford-diagram region of one epoch (see the module's table)."""
    if hpl > al:
        return "unavailable_misleading" if hpe > hpl else "unavailable"
    if hpe <= hpl:
        return "nominal"
    return "misleading" if hpe <= al else "hazardously_misleading"


def stanford_counts(hpe: Array, hpl: Array, al: float) -> dict[str, int]:
    """Epochs per region, and ``misleading_information`` (HPE > HPL), over arrays of epochs."""
    hpe, hpl = np.asarray(hpe, dtype=float), np.asarray(hpl, dtype=float)
    over = hpe > hpl
    out = {
        "nominal": int(np.sum(~over & (hpl <= al))),
        "misleading": int(np.sum(over & (hpe <= al) & (hpl <= al))),
        "hazardously_misleading": int(np.sum((hpl <= al) & (hpe > al))),
        "unavailable": int(np.sum((hpl > al) & ~over)),
        "unavailable_misleading": int(np.sum((hpl > al) & over)),
    }
    out["misleading_information"] = int(np.sum(over))
    return out


def horizontal_pl(pose: PoseDomain) -> float:
    """The pose's horizontal protection level (∞ without one)."""
    return pose.pl.horizontal if pose.pl is not None else math.inf


def available(pose: PoseDomain, al: float) -> bool:
    """A pose serves the alert limit: past initialization, with a domain and HPL ≤ AL."""
    return pose.mode != "initializing" and pose.hull is not None and horizontal_pl(pose) <= al
