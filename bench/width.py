"""What sets the width of the SMHF's domains on paris-loop: the same scenario (same sky, same
streets, same GNSS errors) with the odometry made more accurate step by step, each stated as its own
bounds, through the offline pipeline (``setloc eval``, q = 1, R = 1e-3).

Rows: the scenario as it is (gyro bias ≤ 0.002 + noise ≤ 0.002 rad/s, stated dw = 0.004); the noise
removed (dw = 0.002: the best a bias held as a sliced interval state could do, since the bias stays
unknown); dw = 5e-4 and 1e-4; then odometry nearly exact (speed and gyro). If even exact odometry
leaves the radius p95 above 10 m and HPL ≤ 10 m under 90 %, no estimator on these fixes and this
road reaches those figures: the width is the fixes' and the road's.

Targets (the horizon issue's, for the scenario as it is): radius p95 ≤ 10 m, HPL ≤ 10 m ≥ 90 %,
heading width p50 ≤ 10°, no miss.

    python bench/width.py [--duration 400] [--out runs/width]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from deploy.evaluate import EvalSettings, evaluate  # noqa: E402
from deploy.report import build_summary  # noqa: E402
from shared.protocol.runlog import read_run  # noqa: E402

#: (label, [odometry] overrides of paris-loop)
VARIANTS: list[tuple[str, dict[str, float]]] = [
    ("as stated (dw 0.004)", {}),
    ("bias only (dw 0.002)", {"gyro_noise_max": 0.0}),
    ("gyro dw 5e-4", {"gyro_bias_max": 5e-4, "gyro_noise_max": 0.0}),
    ("gyro dw 1e-4", {"gyro_bias_max": 1e-4, "gyro_noise_max": 0.0}),
    (
        "odometry ~exact",
        {"gyro_bias_max": 1e-5, "gyro_noise_max": 0.0, "speed_scale_max": 1e-4, "speed_noise_max": 1e-3},
    ),
]


def variant_file(folder: Path, i: int, overrides: dict[str, float]) -> Path:
    lines = ['extends = "paris-loop"', f'name = "paris-loop-width-{i}"', "[odometry]"]
    lines += [f"{k} = {v!r}" for k, v in overrides.items()]
    path = folder / f"variant{i}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def heading_p50_deg(folder: Path) -> float:
    """Median width of the published domains' heading interval (q = 1 poses)."""
    run = read_run(folder, streams={"pose"})
    w = [
        m.hull[5] - m.hull[4]
        for _, m in run.stream("pose", origin="smhf_q1")
        if m.hull is not None and len(m.hull) == 6
    ]
    return math.degrees(float(np.median(w))) if w else math.nan


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=400.0, help="seconds of paris-loop per variant")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "width")
    args = ap.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    console = Console()
    rows = []
    for i, (label, over) in enumerate(VARIANTS):
        console.print(f"[{i + 1}/{len(VARIANTS)}] {label}: {args.duration:g} s of paris-loop …")
        folder = args.out / f"variant{i}"
        settings = EvalSettings(
            scenario=str(variant_file(args.out, i, over)),
            out=folder,
            qs=[1],
            cpf=False,
            duration_s=args.duration,
        )
        evaluate(settings, show_progress=False)
        s = build_summary(read_run(folder), 10.0)[0]["smhf_q1"]
        rows.append(
            dict(
                variant=label,
                misses=int(s["misses"]),
                radius_mean_m=round(s["conf_radius_mean_m"], 2),
                radius_p95_m=round(s["conf_radius_p95_m"], 2),
                hpl_le_10m=round(s["availability_alert_limit"], 3),
                heading_p50_deg=round(heading_p50_deg(folder), 1),
            )
        )
    table = Table(
        title=f"paris-loop, first {args.duration:g} s, SMHF q = 1: the domain's width against the odometry's"
    )
    for col in ("variant", "misses", "radius mean", "radius p95", "HPL ≤ 10 m", "heading p50"):
        table.add_column(col, justify="left" if col == "variant" else "right")
    for r in rows:
        table.add_row(
            r["variant"],
            str(r["misses"]),
            f"{r['radius_mean_m']:.2f} m",
            f"{r['radius_p95_m']:.2f} m",
            f"{100 * r['hpl_le_10m']:.1f} %",
            f"{r['heading_p50_deg']:.1f}°",
        )
    console.print(table)
    stated, exact = rows[0], rows[-1]
    targets = dict(radius_p95_m=10.0, hpl_le_10m=0.9, heading_p50_deg=10.0, misses=0)
    met = (
        stated["radius_p95_m"] <= targets["radius_p95_m"]
        and stated["hpl_le_10m"] >= targets["hpl_le_10m"]
        and stated["heading_p50_deg"] <= targets["heading_p50_deg"]
        and all(r["misses"] == 0 for r in rows)
    )
    out = {
        "bench": "width",
        "duration_s": args.duration,
        "stated_radius_p95_m": stated["radius_p95_m"],
        "stated_hpl_le_10m": stated["hpl_le_10m"],
        "stated_heading_p50_deg": stated["heading_p50_deg"],
        "exact_odometry_radius_p95_m": exact["radius_p95_m"],
        "exact_odometry_hpl_le_10m": exact["hpl_le_10m"],
        "exact_odometry_heading_p50_deg": exact["heading_p50_deg"],
        "misses": sum(r["misses"] for r in rows),
        "rows": rows,
        "targets": targets,
        "met": bool(met),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
