"""A bench-only oracle, never part of the product: with ``SETLOC_HEADING_ORACLE`` set (an ``.npy`` of
the truth's (t, heading) rows), every round of the horizon is told the true heading now within ±
``SETLOC_HEADING_ORACLE_DEG`` (5°): the restart's initial box and the prior's heading slices are cut
to it. It measures the most a heading constraint (from Doppler, say) could narrow the domains; such
domains claim nothing. Loaded at the start of every Python process whose ``PYTHONPATH`` begins with
this folder (``bench/range_rates.py`` sets it for the evaluation's worker processes)."""

from __future__ import annotations

import math
import os


def install() -> None:
    import numpy as np

    from shared.estimators import horizon

    truth = np.load(os.environ["SETLOC_HEADING_ORACLE"])
    half = math.radians(float(os.environ.get("SETLOC_HEADING_ORACLE_DEG", "5")))
    wide_x0, prior = horizon.RobustEstimator._wide_x0, horizon.RobustEstimator._prior

    def true_heading(t: float) -> float:
        i = int(np.clip(np.searchsorted(truth[:, 0], t), 0, truth.shape[0] - 1))
        return math.remainder(float(truth[i, 1]), 2 * math.pi)

    def oracle_wide_x0(self, p, q=None):
        x0 = wide_x0(self, p, q)
        h = true_heading(p.t)
        x0[2] = (h - half, h + half)
        return x0

    def oracle_prior(self, p, wide):
        roots = prior(self, p, wide)
        if roots is None or not roots.shape[0]:
            return roots
        h = true_heading(p.t)
        mid, hw = roots[:, 2].mean(axis=1), 0.5 * (roots[:, 2, 1] - roots[:, 2, 0])
        off = np.abs(np.remainder(mid - h + math.pi, 2 * math.pi) - math.pi)
        return roots[off <= half + hw]

    horizon.RobustEstimator._wide_x0 = oracle_wide_x0
    horizon.RobustEstimator._prior = oracle_prior


if os.environ.get("SETLOC_HEADING_ORACLE"):
    install()
