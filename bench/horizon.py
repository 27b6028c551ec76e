"""Horizon rounds on paris-loop: the converged round by heading slices against the paper's 3D SIVIA
on the same rounds, live rounds on 2 SIVIA workers (real processes over a real Zenoh router on
loopback), o, and what bounds a round's domain.

Rounds are those the robust estimator (o = 15, q = 1) meets offline with the positioner's fixes,
sampled along the run after initialization; o = 5 and 10 keep the newest fixes of the same rounds.
Rounds use the service's configuration (rotated macro-steps of 10 samples, the road raster in the
passes, ε = 0.5 m, 0.5 m, 2°).

- **converged**: by heading slices in process (both cores), no budget: every box narrower than ε or
  settled, no cap reached (``stopped_by == "done"``);
- **3D SIVIA** (the estimator before heading slices, ``--set horizon.method=sivia``): until ε or its
  20,000-box cap, no time budget, same rounds, same process;
- **live**: 2 workers, the 400 ms budget of a live round: hull area against the converged one.

Targets (o = 10, q = 1): converged p95 ≤ 200 ms; live hull area ≤ 1.05× the converged one, every
live round within its budget (+ 50 ms for the replies).

    python bench/horizon.py [--rounds 8] [--figure docs/horizon_rounds.png]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deploy.evaluate import worker_pool
from shared.estimators.heading_slices import slice_offsets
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

LIVE_S = 0.4
TARGET_CONVERGED_P95_MS = 200.0
TARGET_LIVE_AREA = 1.05
REPLY_MARGIN_S = 0.05
UNBUDGETED = 60.0


def area(boxes: np.ndarray) -> float:
    h = iv.box_hull(boxes)
    return float((h[0, 1] - h[0, 0]) * (h[1, 1] - h[1, 0])) if h is not None else 0.0


def heading_width(boxes: np.ndarray) -> float:
    h = iv.box_hull(boxes)
    return float(h[2, 1] - h[2, 0]) if h is not None else 0.0


def newest(p: HorizonProblem, o: int) -> HorizonProblem:
    """The same round with only its newest ``o`` fixes (and the odometry they need)."""
    fix_t, fixes = p.fix_t[-o:], p.fixes[-o:]
    i = max(int(np.searchsorted(p.odom[:, 0], fix_t[0], side="right")) - 1, 0)
    return replace(p, fix_t=fix_t, fixes=fixes, odom=p.odom[i:])


def timed(fn, *a):
    t0 = time.perf_counter()
    r = fn(*a)
    return r, time.perf_counter() - t0


def capture(scenario: str, n: int, console):
    """``n`` rounds (problem with o = 15, initial domain, truth) along an offline run of ``scenario``."""
    logging.getLogger("setloc.horizon").setLevel(logging.ERROR)  # fixes at o = 10's risk, rounds at 15
    run = simulate(load_scenario(scenario))
    console.print(f"{scenario}: {len(run.epochs)} epochs; solving the fixes …")
    fixes = positioner_fixes(run)
    recs = list(robust_rounds(run, fixes, RobustConfig(o=15, q=1), every=8, budget_s=0.4))
    captured = [(r.problem, r.x0, r.truth) for r in recs if r.problem is not None and r.pose.o == 15]
    pick = np.linspace(0, len(captured) - 1, n).round().astype(int)
    console.print(
        f"{len(recs)} rounds offline, {len(captured)} with o = 15; benchmarking {len(pick)} of them"
    )
    return run, [captured[j] for j in pick]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--scenario", default="paris-loop")
    ap.add_argument("--figure", type=Path, default=None, help="write the per-round figure (PNG) here")
    args = ap.parse_args()
    from rich.console import Console

    console = Console(width=160)
    run, rounds = capture(args.scenario, args.rounds, console)
    dmap = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    road, raster = pose_road(dmap, RobustConfig().raster_cell)
    road.warm_up()
    raster.warm_up()
    local = LocalSolver(road, raster)
    from shared.estimators.horizon_contractor import warm_up

    warm_up()
    local(newest(rounds[0][0], 10), rounds[0][1], UNBUDGETED)  # first call: caches

    with worker_pool(2, prefix="b") as ep, Bus(BusConfig(connect=[ep])) as bus:
        msg = run.map_data()
        bus.queryable(keys.map_key(msg.map_id), lambda _r: msg)
        bus.wait_alive("setloc/pool/alive/sivia_worker/*", timeout=120, count=2)
        pool = WorkerPool(bus, "bench", local)
        p, x0, _ = rounds[0]
        for _ in range(3):  # the first jobs fetch the map and compile: not timed
            pool(newest(p, 10), x0, 2.0)
        rows = measure(console, rounds, local, pool)
        pool.close()
    why = bounds_of_a_round(console, rounds, road, raster, run.scenario.odometry.bounds())
    if args.figure is not None:
        figure(args.figure, rounds, local, raster)
        console.print(f"figure: {args.figure}")
    print(json.dumps(headline(rows, why)))
    return 0


def measure(console, rounds, local, pool) -> list[dict]:
    from rich.table import Table

    rows = []
    for p15, x0, truth in rounds:
        row: dict = {"t": p15.t}
        for o in (5, 10, 15):
            p = newest(p15, o)
            conv, dt = timed(local, p, x0, UNBUDGETED)
            row[f"o{o}_ms"] = dt * 1e3
            if o != 10:
                continue
            ref, t_ref = timed(local, replace(p, method="sivia"), x0, UNBUDGETED)
            live, t_live = timed(pool, p, x0, LIVE_S)
            a = area(conv.boxes)
            row.update(
                converged_ms=dt * 1e3,
                converged_done=not conv.timed_out,
                converged_boxes=int(conv.boxes.shape[0]),
                converged_judged=int(conv.n_processed),
                converged_area=a,
                converged_heading_deg=math.degrees(heading_width(conv.boxes)),
                x0_area=area(iv.as_boxes(x0)),
                sivia_ms=t_ref * 1e3,
                sivia_capped=bool(ref.timed_out),
                sivia_boxes=int(ref.boxes.shape[0]),
                sivia_area_ratio=area(ref.boxes) / max(a, 1e-9),
                live_ms=t_live * 1e3,
                live_area_ratio=area(live.boxes) / max(a, 1e-9),
                live_timed_out=bool(live.timed_out),
                live_workers=live.workers_used,
                truth_in=bool(iv.pose_contains(conv.boxes, truth)),
            )
        rows.append(row)

    t = Table(
        title="o = 10, q = 1: converged (heading slices) vs the 3D SIVIA, same rounds; live on 2 workers"
    )
    cols = (
        "data t",
        "converged",
        "boxes",
        "cells judged",
        "hull area / initial",
        "ψ width",
        "3D SIVIA",
        "its boxes",
        "its hull / converged",
        "live 400 ms",
        "live hull / converged",
        "o=5",
        "o=15",
    )
    for c in cols:
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(
            f"{r['t']:.0f}",
            f"{r['converged_ms']:.0f} ms" + ("" if r["converged_done"] else " (cap)"),
            f"{r['converged_boxes']}",
            f"{r['converged_judged']}",
            f"{r['converged_area'] / max(r['x0_area'], 1e-9):.3f}",
            f"{r['converged_heading_deg']:.1f}°",
            f"{r['sivia_ms']:.0f} ms" + (" (cap)" if r["sivia_capped"] else ""),
            f"{r['sivia_boxes']}",
            f"{r['sivia_area_ratio']:.3f}",
            f"{r['live_ms']:.0f} ms",
            f"{r['live_area_ratio']:.3f}",
            f"{r['o5_ms']:.0f} ms",
            f"{r['o15_ms']:.0f} ms",
        )
    console.print(t)
    return rows


def bounds_of_a_round(console, rounds, road, raster, bounds) -> dict:
    """What bounds the converged domain: the road (none / in the passes), the newest k fixes, and the
    heading the gyro bound lets through over the horizon."""
    from rich.table import Table

    solver_road, solver_free = LocalSolver(road, raster), LocalSolver(None, None)
    ratios = {k: [] for k in ("no_road", "newest_2", "newest_3")}
    horizon_s, drift_deg, heading_deg = [], [], []
    for p15, x0, _ in rounds:
        p = newest(p15, 10)
        res = solver_road(p, x0, UNBUDGETED).boxes
        base = area(res)
        ratios["no_road"].append(area(solver_free(p, x0, UNBUDGETED).boxes) / max(base, 1e-9))
        for k in (2, 3):
            pk = replace(newest(p, k), q=0)
            ratios[f"newest_{k}"].append(area(solver_road(pk, x0, UNBUDGETED).boxes) / max(base, 1e-9))
        span = p.t - p.fix_t[0]
        horizon_s.append(span)
        drift_deg.append(math.degrees(2 * bounds["dw"] * span))
        heading_deg.append(math.degrees(heading_width(res)))
        # the offsets' growth: the oldest fix's reach for a 2° slice
        hc = p.horizon(None)
        j0 = int(hc.fix_node.min())
        _, acc = slice_offsets(0.0, math.radians(2.0), hc.gam, hc.disp, j0)
        acc = acc[j0]
        ratios.setdefault("oldest_reach_m", []).append(float(max(acc[:, 1] - acc[:, 0])))
    t = Table(title="what bounds a converged round (o = 10, q = 1; medians over the rounds)")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_row("hull area without the road / with it", f"{np.median(ratios['no_road']):.2f}")
    t.add_row("hull area from the newest 2 fixes (q = 0) / all 10", f"{np.median(ratios['newest_2']):.2f}")
    t.add_row("hull area from the newest 3 fixes (q = 0) / all 10", f"{np.median(ratios['newest_3']):.2f}")
    t.add_row("horizon (oldest fix to now)", f"{np.median(horizon_s):.0f} s")
    t.add_row(
        "the oldest fix's reach (2° slice, largest side)", f"{np.median(ratios['oldest_reach_m']):.0f} m"
    )
    t.add_row("heading spread the gyro bound allows over it (2·dw·T)", f"{np.median(drift_deg):.0f}°")
    t.add_row("converged heading width", f"{np.median(heading_deg):.1f}°")
    console.print(t)
    return {
        "no_road_area_ratio": round(float(np.median(ratios["no_road"])), 3),
        "newest_2_area_ratio": round(float(np.median(ratios["newest_2"])), 3),
        "newest_3_area_ratio": round(float(np.median(ratios["newest_3"])), 3),
        "horizon_s_median": round(float(np.median(horizon_s)), 1),
        "converged_heading_deg_median": round(float(np.median(heading_deg)), 1),
    }


def figure(path: Path, rounds, local, raster) -> None:
    """Per round: the initial domain, each fix's region for the truth's heading slice, the result."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    picks = rounds[:: max(1, len(rounds) // 4)][:4]
    fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 4.4))
    for ax, (p15, x0, truth) in zip(np.atleast_1d(axes), picks, strict=True):
        p = newest(p15, 10)
        res = local(p, x0, UNBUDGETED).boxes
        h0 = iv.box_hull(iv.as_boxes(x0))
        ax.add_patch(Rectangle((h0[0, 0], h0[1, 0]), *(h0[:2, 1] - h0[:2, 0]), fill=False, ec="0.5", ls="--"))
        psi = truth[2] + 2 * math.pi * round((0.5 * (h0[2, 0] + h0[2, 1]) - truth[2]) / (2 * math.pi))
        hc = p.horizon(None)
        _, acc = slice_offsets(
            psi - math.radians(1), psi + math.radians(1), hc.gam, hc.disp, int(hc.fix_node.min())
        )
        for k in range(p.o):
            a = acc[hc.fix_node[k]]
            lo, hi = p.fixes[k, :, 0] - a[:, 1], p.fixes[k, :, 1] - a[:, 0]
            ax.add_patch(
                Rectangle(lo, *(hi - lo), fill=False, ec=plt.cm.viridis(k / max(p.o - 1, 1)), lw=0.8)
            )
        for b in res[:: max(1, res.shape[0] // 3000)]:
            ax.add_patch(
                Rectangle(
                    (b[0, 0], b[1, 0]),
                    b[0, 1] - b[0, 0],
                    b[1, 1] - b[1, 0],
                    color="tab:red",
                    alpha=0.15,
                    lw=0,
                )
            )
        ax.plot(truth[0], truth[1], "k+", ms=10)
        pad = 8.0
        ax.set_xlim(h0[0, 0] - pad, h0[0, 1] + pad)
        ax.set_ylim(h0[1, 0] - pad, h0[1, 1] + pad)
        ax.set_aspect("equal")
        ax.set_title(f"t = {p.t:.0f} s: ψ {math.degrees(heading_width(res)):.0f}° wide", fontsize=9)
        ax.set_xlabel("e (m)")
    np.atleast_1d(axes)[0].set_ylabel("n (m)")
    fig.suptitle(
        "initial domain (dashed), each fix's region at the true heading (oldest violet → newest yellow), "
        "domain (red)",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def headline(rows: list[dict], why: dict) -> dict:
    conv = np.array([r["converged_ms"] for r in rows])
    live_ratio = max(r["live_area_ratio"] for r in rows)
    live_ms = max(r["live_ms"] for r in rows)
    all_done = all(r["converged_done"] for r in rows)
    met = (
        float(np.percentile(conv, 95)) <= TARGET_CONVERGED_P95_MS
        and all_done
        and live_ratio <= TARGET_LIVE_AREA
        and live_ms <= (LIVE_S + REPLY_MARGIN_S) * 1e3
        and all(r["truth_in"] for r in rows)
    )
    return {
        "bench": "horizon",
        "rounds": len(rows),
        "converged_ms_p50": round(float(np.median(conv)), 1),
        "converged_ms_p95": round(float(np.percentile(conv, 95)), 1),
        "converged_all_done": all_done,
        "converged_boxes_median": int(np.median([r["converged_boxes"] for r in rows])),
        "converged_judged_median": int(np.median([r["converged_judged"] for r in rows])),
        "converged_area_over_initial_median": round(
            float(np.median([r["converged_area"] / max(r["x0_area"], 1e-9) for r in rows])), 3
        ),
        "sivia_ms_p50": round(float(np.median([r["sivia_ms"] for r in rows])), 1),
        "sivia_capped_share": round(float(np.mean([r["sivia_capped"] for r in rows])), 3),
        "sivia_area_over_converged_median": round(float(np.median([r["sivia_area_ratio"] for r in rows])), 3),
        "speedup_converged_over_sivia_median": round(
            float(np.median([r["sivia_ms"] / r["converged_ms"] for r in rows])), 1
        ),
        "live_area_ratio_max": round(live_ratio, 4),
        "live_ms_max": round(live_ms, 1),
        "o5_ms_median": round(float(np.median([r["o5_ms"] for r in rows])), 1),
        "o15_ms_median": round(float(np.median([r["o15_ms"] for r in rows])), 1),
        **why,
        "targets": {
            "converged_ms_p95_max": TARGET_CONVERGED_P95_MS,
            "live_area_ratio_max": TARGET_LIVE_AREA,
            "live_ms_max": (LIVE_S + REPLY_MARGIN_S) * 1e3,
        },
        "met": bool(met),
    }


if __name__ == "__main__":
    raise SystemExit(main())
