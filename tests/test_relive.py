"""setloc eval --live-run (deploy/relive.py): the fixes solved inside a live pose count, in the replay,
for the replay's lineage of the same rounds (the lineage a cut live round started is not lost)."""

from __future__ import annotations

import numpy as np

from deploy.relive import Lineages, compare
from shared.protocol.messages import Fix, Odometry, PoseDomain


def robust(t: float, chain: float, fix_t: list[float]) -> PoseDomain:
    box = np.array([[0.0, 1.0, 0.0, 1.0, -0.1, 0.1]])
    return PoseDomain(t=t, source="horizon", mode="robust", boxes=box, R=1e-3, chain=chain, fix_t=fix_t)


def fix(t: float, chain: float | None) -> Fix:
    return Fix(
        t=t, status="ok", n_sats=5, risk=0.005, boxes=np.zeros((0, 4)), prior=chain is not None, chain=chain
    )


def test_a_live_lineage_is_the_replays_lineage_of_the_rounds_of_the_same_newest_fix():
    # live: two rounds on the same fixes were cut and each started a lineage; the third went on
    live = [
        robust(22.55, 22.55, [14.0, 22.5]),
        robust(23.05, 23.05, [14.0, 22.5]),
        robust(23.5, 23.5, [14.0, 22.5]),
    ]
    lin = Lineages(live)
    events = [(23.0, "odom", Odometry(t=23.0, speed=1.0, yaw_rate=0.0)), (24.0, "fix", fix(24.0, 23.5))]
    stream = lin.events(events)
    assert next(stream)[2].t == 23.0
    lin.on_replay_round(robust(22.6, 22.6, [14.0, 22.5]))  # the replay's round finished: one lineage
    t, name, f = next(stream)
    assert (t, name, f.chain, f.prior) == (24.0, "fix", 22.6, True)
    assert lin.fix(fix(25.0, None)).chain is None  # an independent fix stays one
    assert lin.fix(fix(25.0, 99.0)).chain == 99.0  # a lineage the replay has no round of: as it was
    agree = compare(live, [robust(22.6, 22.6, [14.0, 22.5])])
    assert agree["matched"] == 3 and agree["same_buffer_share"] == 1.0
