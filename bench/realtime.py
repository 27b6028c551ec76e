"""Sensors faster than the paper's trial, in real time on one host: the stack of
``deploy/stacks/fast-sensors.toml`` (router, recorder, positioner, horizon, predictor, integrity
monitor) fed by the simulator on ``paris-lap-fast`` — 10 Hz GNSS, 100 Hz odometry — at real speed.

From the recording (``setloc report``'s reading of it): every robust round against its 200 ms
budget (the horizon's compute time, measured by the horizon; a round for the newest fix each time
one ends, the fixes between buffered), the latency odometry sample → pose (both as
the recorder received them, so the same clock and the same scheduling for both); whether every
domain holds the truth.

Targets: no round over its budget; pose p99 ≤ 10 ms after its odometry sample; no miss.

    python bench/realtime.py [--duration 120] [--run-dir runs/realtime]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.report import build_summary  # noqa: E402
from shared.protocol.messages import Odometry, PoseDomain  # noqa: E402
from shared.protocol.runlog import read_run  # noqa: E402

BUDGET_MS = 200.0
TARGET_P99_MS = 10.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=120.0, help="seconds of the run (real time)")
    ap.add_argument("--run-dir", type=Path, default=ROOT / "runs" / "realtime")
    args = ap.parse_args()
    from rich.console import Console
    from rich.table import Table

    console = Console(width=120)
    shutil.rmtree(args.run_dir, ignore_errors=True)
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--stack", "fast-sensors", "--record", "--quiet"]
    cmd += ["--run-dir", str(args.run_dir), "--duration", str(args.duration)]
    console.print(f"running {' '.join(cmd[2:])} …")
    subprocess.run(cmd, cwd=ROOT, check=True)
    run = read_run(args.run_dir)
    summary, _, _ = build_summary(run, alert_limit=10.0)
    rounds = [p for _, p in run.stream("pose/robust") if isinstance(p, PoseDomain)]
    poses = run.stream("pose")
    odo = {m.t: tw for tw, m in run.stream("odom") if isinstance(m, Odometry)}
    lat = np.array([tw - odo[p.t] for tw, p in poses if p.t in odo]) * 1e3
    compute = np.array([p.compute_ms for p in rounds])
    smhf = next((v for k, v in summary.items() if k.startswith("smhf") and isinstance(v, dict)), {})
    n_odo = len(odo)
    span = max(odo.values()) - min(odo.values()) if odo else 0.0
    fig = {
        "odometry_rate_hz": round(n_odo / span, 1) if span else 0.0,
        "fix_rate_hz": round(len(run.stream("fix")) / span, 1) if span else 0.0,
        "poses": len(poses),
        "rounds": len(rounds),
        "round_ms_p50": round(float(np.median(compute)), 1) if compute.size else None,
        "round_ms_max": round(float(compute.max()), 1) if compute.size else None,
        "deadline_misses": int((compute > BUDGET_MS).sum()),
        "rounds_timed_out": int(sum(p.timed_out for p in rounds)),
        "pose_latency_ms_p50": round(float(np.median(lat)), 2) if lat.size else None,
        "pose_latency_ms_p99": round(float(np.percentile(lat, 99)), 2) if lat.size else None,
        "pose_latency_ms_max": round(float(lat.max()), 2) if lat.size else None,
        "misses": smhf.get("misses"),
        "consistency": smhf.get("consistency"),
    }
    t = Table(title=f"paris-lap-fast in real time, {span:.0f} s of odometry")
    t.add_column("figure")
    t.add_column("value", justify="right")
    for k, v in fig.items():
        t.add_row(k, str(v))
    console.print(t)
    met = (
        fig["rounds"] > 0
        and fig["deadline_misses"] == 0
        and fig["pose_latency_ms_p99"] is not None
        and fig["pose_latency_ms_p99"] <= TARGET_P99_MS
        and fig["misses"] == 0
        and fig["odometry_rate_hz"] >= 90.0
    )
    out = {
        "bench": "realtime",
        **fig,
        "targets": {
            "deadline_misses": 0,
            "pose_latency_ms_p99_max": TARGET_P99_MS,
            "misses": 0,
            "budget_ms": BUDGET_MS,
        },
        "met": bool(met),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
