"""Horizon rounds on paris-loop: round time in process and on a pool of 1 and 2 SIVIA workers (real
processes over a real Zenoh router on loopback), vs the buffer size o, the pessimism curve (hull
area vs time budget, relative to the unbudgeted result), and what the rotated macro-steps and the
road raster cost in pessimism against the per-sample path.

Rounds are those the robust estimator (o = 15, q = 1) meets offline with the positioner's fixes,
sampled along the run after initialization; o = 5 and 10 keep the newest fixes of the same rounds.
"Unbudgeted" means SIVIA until ε or its box cap (20,000). Rounds use the service's configuration
(rotated macro-steps of 10 samples, the road raster in the passes). Workers run their kernels on
one thread each (a pool scales by processes); "in process" uses both cores.

Targets (o = 10, q = 1): with 2 workers every round meets a 500 ms deadline with a hull area
≤ 1.25× the unbudgeted one; 2 workers ≥ 1.7× faster than 1 on unbudgeted rounds (the median ratio).

    python bench/horizon.py [--rounds 8]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deploy.evaluate import worker_pool
from shared.estimators.horizon import HorizonProblem, LocalSolver, RobustConfig
from shared.estimators.pipeline import positioner_fixes, robust_rounds
from shared.intervals import interval as iv
from shared.map.drivable import DrivableMap
from shared.map.pose_road import pose_road
from shared.protocol import keys
from shared.transport.bus import Bus, BusConfig
from shared.transport.pool import WorkerPool
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario

DEADLINE_S = 0.5
TARGET_AREA = 1.25
TARGET_SPEEDUP = 1.7
UNBUDGETED = 60.0


def area(boxes: np.ndarray) -> float:
    h = iv.box_hull(boxes)
    return float((h[0, 1] - h[0, 0]) * (h[1, 1] - h[1, 0])) if h is not None else 0.0


def newest(p: HorizonProblem, o: int) -> HorizonProblem:
    """The same round with only its newest ``o`` fixes (and the odometry they need)."""
    fix_t, fixes = p.fix_t[-o:], p.fixes[-o:]
    i = max(int(np.searchsorted(p.odom[:, 0], fix_t[0], side="right")) - 1, 0)
    return replace(p, fix_t=fix_t, fixes=fixes, odom=p.odom[i:])


def timed(fn, *a):
    t0 = time.perf_counter()
    r = fn(*a)
    return r, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--scenario", default="paris-loop")
    args = ap.parse_args()
    from rich.console import Console
    from rich.table import Table

    console = Console(width=150)
    run = simulate(load_scenario(args.scenario))
    console.print(f"{args.scenario}: {len(run.epochs)} epochs; solving the fixes …")
    fixes = positioner_fixes(run)
    # collect rounds from an o = 15 run (every 8th epoch, the service's budget)
    cfg = RobustConfig(o=15, q=1)
    rounds: list[tuple[HorizonProblem, np.ndarray, np.ndarray]] = []
    recs = list(robust_rounds(run, fixes, cfg, every=8, budget_s=0.4))
    captured = [(r.problem, r.x0) for r in recs if r.problem is not None and r.pose.o == 15]
    pick = np.linspace(0, len(captured) - 1, args.rounds).round().astype(int)
    tr = run.track
    for j in pick:
        p, x0 = captured[j]
        k = round(p.t * run.scenario.odometry.rate_hz)
        rounds.append((p, x0, np.array([tr.e[k], tr.n[k], tr.psi[k]])))
    console.print(
        f"{len(recs)} rounds offline, {len(captured)} with o = 15; benchmarking {len(rounds)} of them"
    )

    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    road, raster = pose_road(dmap, cfg.raster_cell)
    road.warm_up()
    if raster is not None:
        raster.warm_up()
    local = LocalSolver(road, raster)  # the service's configuration: the road raster in the passes
    from shared.estimators.horizon_contractor import warm_up

    warm_up()

    results: dict = {}
    # a router and two workers on a private port
    with worker_pool(2, prefix="b") as ep, Bus(BusConfig(connect=[ep])) as bus:
        msg = run.map_data()
        bus.queryable(keys.map_key(msg.map_id), lambda _r: msg)
        bus.wait_alive("setloc/pool/alive/sivia_worker/*", timeout=120, count=2)
        pool2 = WorkerPool(bus, "bench", local)
        # one-worker pool: only b1
        pool1 = WorkerPool(bus, "bench", local, max_workers=1)
        for pool in (pool1, pool2):  # first jobs fetch the map: not timed
            p, x0, _ = rounds[0]
            pool(newest(p, 10), x0, 2.0)
        results = measure(console, Table, rounds, local, pool1, pool2)
        pool1.close()
        pool2.close()
    print(json.dumps(results))
    return 0


def measure(console, Table, rounds, local, pool1, pool2) -> dict:
    rows = []
    for p15, x0, _truth in rounds:
        row = {"t": p15.t}
        for o in (5, 10, 15):
            p = newest(p15, o)
            ref, t_loc = timed(local, p, x0, UNBUDGETED)
            row[f"o{o}_local_s"] = t_loc
            row[f"o{o}_area"] = area(ref.boxes)
            if o == 10:
                _, t1 = timed(pool1, p, x0, UNBUDGETED)
                _, t2 = timed(pool2, p, x0, UNBUDGETED)
                d2, td = timed(pool2, p, x0, DEADLINE_S)
                row.update(
                    pool1_s=t1,
                    pool2_s=t2,
                    deadline_s=td,
                    deadline_area_ratio=area(d2.boxes) / max(area(ref.boxes), 1e-9),
                    deadline_lost=d2.workers_lost,
                    deadline_used=d2.workers_used,
                    ref=ref,
                    p10=p,
                )
        rows.append(row)

    t = Table(title="round time (unbudgeted: until ε or 20,000 boxes) and o")
    for col in (
        "data t",
        "o=5 local",
        "o=10 local",
        "o=15 local",
        "o=10 1 worker",
        "o=10 2 workers",
        "speed-up 2/1",
        "2 workers @500 ms",
        "area ratio",
    ):
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(
            f"{r['t']:.0f}",
            f"{r['o5_local_s'] * 1e3:.0f} ms",
            f"{r['o10_local_s'] * 1e3:.0f} ms",
            f"{r['o15_local_s'] * 1e3:.0f} ms",
            f"{r['pool1_s'] * 1e3:.0f} ms",
            f"{r['pool2_s'] * 1e3:.0f} ms",
            f"{r['pool1_s'] / r['pool2_s']:.2f}×",
            f"{r['deadline_s'] * 1e3:.0f} ms",
            f"{r['deadline_area_ratio']:.3f}",
        )
    console.print(t)

    # the pessimism curve: in process, hull area and volume vs time budget, relative to unbudgeted;
    # also with exact passes (no raster), relative to the same reference
    budgets = (0.05, 0.1, 0.2, 0.4, 0.8)
    curve = {(b, ras): [] for b in budgets for ras in (True, False)}
    for r in rows:
        ref = r["ref"].boxes
        ref_area, ref_vol = area(ref), float(iv.box_volume(ref).sum())
        x0 = next(x for (pp, x, _) in rounds if pp.t == r["t"])
        for ras in (True, False):
            p = replace(r["p10"], raster_cell=r["p10"].raster_cell if ras else None)
            for b in budgets:
                res = local(p, x0, b)
                vol = float(iv.box_volume(res.boxes).sum())
                curve[(b, ras)].append((area(res.boxes) / max(ref_area, 1e-9), vol / max(ref_vol, 1e-12)))
    t2 = Table(title="pessimism curve (o = 10, in process): result / unbudgeted result")
    for col in (
        "budget",
        "hull area p50",
        "hull area max",
        "volume p50",
        "volume max",
        "exact passes: volume p50",
    ):
        t2.add_column(col, justify="right")
    for b in budgets:
        a = np.array(curve[(b, True)])
        ae = np.array(curve[(b, False)])
        t2.add_row(
            f"{b * 1e3:.0f} ms",
            f"{np.median(a[:, 0]):.3f}",
            f"{a[:, 0].max():.3f}",
            f"{np.median(a[:, 1]):.3f}",
            f"{a[:, 1].max():.3f}",
            f"{np.median(ae[:, 1]):.3f}",
        )
    console.print(t2)
    x0_share = [
        area(r["ref"].boxes) / area(next(x for (pp, x, _) in rounds if pp.t == r["t"])[None]) for r in rows
    ]
    console.print(f"unbudgeted hull area / initial-domain area: median {np.median(x0_share):.3f}")

    # the price of the shortcuts, on the first three rounds: macro-steps and the raster vs per sample
    t3 = Table(title="pessimism of the shortcuts (o = 10, unbudgeted): vs the per-sample path (macro = 1)")
    for col in ("variant", "time (sum)", "hull area (sum) ratio", "volume (sum) ratio"):
        t3.add_column(col, justify="right")
    variants = {
        "per sample (macro = 1)": (1, False),
        "rotated macro-steps m = 10": (10, False),
        "m = 10 + raster road in the passes": (10, True),
        "rotated macro-steps m = 20": (20, False),
    }
    sums = {}
    raster = local.raster  # the service default has one (raster_cell = 0.25 m)
    for name, (m, ras) in variants.items():
        tot_t = tot_a = tot_v = 0.0
        for r in rows[:3]:
            x0 = next(x for (pp, x, _) in rounds if pp.t == r["t"])
            p = replace(r["p10"], macro=m, raster_cell=raster.cell if ras else None)
            solver = LocalSolver(local.road, raster)
            res, dt = timed(solver, p, x0, UNBUDGETED)
            tot_t += dt
            tot_a += area(res.boxes)
            tot_v += float(iv.box_volume(res.boxes).sum())
        sums[name] = (tot_t, tot_a, tot_v)
    base = sums["per sample (macro = 1)"]
    for name, (tt, a, v) in sums.items():
        t3.add_row(name, f"{tt:.2f} s", f"{a / base[1]:.3f}", f"{v / base[2]:.3f}")
    console.print(t3)

    speedups = [r["pool1_s"] / r["pool2_s"] for r in rows]
    ratios = [r["deadline_area_ratio"] for r in rows]
    deadline = [r["deadline_s"] for r in rows]
    met_deadline = max(deadline) <= DEADLINE_S and max(ratios) <= TARGET_AREA
    met_speed = float(np.median(speedups)) >= TARGET_SPEEDUP
    return {
        "bench": "horizon",
        "rounds": len(rows),
        "o10_local_ms_median": round(float(np.median([r["o10_local_s"] for r in rows])) * 1e3, 1),
        "o5_local_ms_median": round(float(np.median([r["o5_local_s"] for r in rows])) * 1e3, 1),
        "o15_local_ms_median": round(float(np.median([r["o15_local_s"] for r in rows])) * 1e3, 1),
        "pool1_ms_median": round(float(np.median([r["pool1_s"] for r in rows])) * 1e3, 1),
        "pool2_ms_median": round(float(np.median([r["pool2_s"] for r in rows])) * 1e3, 1),
        "speedup_2_over_1_median": round(float(np.median(speedups)), 3),
        "deadline_round_ms_max": round(max(deadline) * 1e3, 1),
        "deadline_area_ratio_max": round(max(ratios), 4),
        "macro10_area_ratio": round(sums["rotated macro-steps m = 10"][1] / base[1], 4),
        "raster_area_ratio": round(sums["m = 10 + raster road in the passes"][1] / base[1], 4),
        "volume_ratio_at_400ms": round(float(np.median(np.array(curve[(0.4, True)])[:, 1])), 4),
        "volume_ratio_at_400ms_exact_passes": round(float(np.median(np.array(curve[(0.4, False)])[:, 1])), 4),
        "targets": {
            "deadline_ms": DEADLINE_S * 1e3,
            "deadline_area_ratio_max": TARGET_AREA,
            "speedup_2_over_1": TARGET_SPEEDUP,
        },
        "met": bool(met_deadline and met_speed),
    }


if __name__ == "__main__":
    raise SystemExit(main())
