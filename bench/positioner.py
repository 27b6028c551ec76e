"""Positioner cost: compute time per epoch on paris-loop by satellite count, and the road (facet)
contractor's throughput, numpy against numba, side by side in one run.

Epochs are solved in order with the service's default configuration and budget (as in real time);
the contractor throughput counts box–facet pairs whose bounding boxes meet (the work Alg. 3 does) on
4,000 random boxes over the city. Target: p99 ≤ 100 ms per epoch on this 2-core machine.

    python bench/positioner.py [--scenario paris-loop]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.estimators.positioner import Positioner
from shared.map.drivable import DrivableMap
from shared.map.road import RoadContractor, road_contract_numpy
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario

TARGET_P99_MS = 100.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paris-loop")
    args = ap.parse_args()
    from rich.console import Console
    from rich.table import Table

    run = simulate(load_scenario(args.scenario))
    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    pos = Positioner(dmap)
    pos.warm_up()
    rows = []
    for ep in run.epochs:
        t0 = time.perf_counter()
        fix = pos.on_epoch(ep)
        rows.append((fix.n_sats, fix.status, (time.perf_counter() - t0) * 1e3))
    ms = np.array([r[2] for r in rows])
    table = Table(title=f"positioner on {args.scenario}: time per epoch")
    for col in ("satellites", "epochs", "ok", "p50 ms", "p99 ms", "max ms"):
        table.add_column(col, justify="right")
    for m in sorted({r[0] for r in rows}):
        sel = np.array([r[0] == m for r in rows])
        ok = sum(1 for r in rows if r[0] == m and r[1] == "ok")
        table.add_row(
            str(m),
            str(sel.sum()),
            str(ok),
            f"{np.percentile(ms[sel], 50):.1f}",
            f"{np.percentile(ms[sel], 99):.1f}",
            f"{ms[sel].max():.1f}",
        )
    table.add_row(
        "all",
        str(len(rows)),
        str(sum(r[1] == "ok" for r in rows)),
        f"{np.percentile(ms, 50):.1f}",
        f"{np.percentile(ms, 99):.1f}",
        f"{ms.max():.1f}",
    )
    console = Console(width=150)
    console.print(table)

    # facet contractor throughput
    rng = np.random.default_rng(0)
    k = 4000
    lo_b, hi_b = dmap.bounds[:, 0], dmap.bounds[:, 1]
    cen = rng.uniform(lo_b, hi_b, (k, 3))
    half = np.column_stack([rng.uniform(0.5, 15, k), rng.uniform(0.5, 15, k), rng.uniform(0.2, 3, k)])
    boxes = np.stack([cen - half, cen + half], axis=-1)
    meet = np.ones((k, dmap.fbox.shape[0]), dtype=bool)
    for a in range(3):
        meet &= (dmap.fbox[None, :, a, 1] >= boxes[:, None, a, 0]) & (
            dmap.fbox[None, :, a, 0] <= boxes[:, None, a, 1]
        )
    pairs = int(meet.sum())
    kernel = RoadContractor(dmap)
    kernel.warm_up()
    timing = {}
    for name, fn in (
        ("numpy", lambda: road_contract_numpy(boxes, dmap.tri, dmap.fbox, dmap.delta)),
        ("numba", lambda: kernel(boxes)),
    ):
        best = np.inf
        for _ in range(5):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        timing[name] = best
    t2 = Table(
        title=f"road contractor: {k} boxes, {pairs:,} box–facet pairs meeting ({len(dmap.faces)} facets)"
    )
    for col in ("backend", "time", "pairs / s", "speed-up"):
        t2.add_column(col, justify="right")
    for name in ("numpy", "numba"):
        t2.add_row(
            name,
            f"{timing[name] * 1e3:.1f} ms",
            f"{pairs / timing[name]:,.0f}",
            f"{timing['numpy'] / timing[name]:.1f}×",
        )
    console.print(t2)
    p99 = float(np.percentile(ms, 99))
    figures = {
        "bench": "positioner",
        "scenario": args.scenario,
        "epochs": len(rows),
        "epoch_p50_ms": round(float(np.percentile(ms, 50)), 2),
        "epoch_p99_ms": round(p99, 2),
        "epoch_max_ms": round(float(ms.max()), 2),
        "facet_pairs_per_s_numpy": round(pairs / timing["numpy"]),
        "facet_pairs_per_s_numba": round(pairs / timing["numba"]),
        "numba_speedup": round(timing["numpy"] / timing["numba"], 2),
        "targets": {"epoch_p99_ms_max": TARGET_P99_MS},
        "met": p99 <= TARGET_P99_MS,
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
