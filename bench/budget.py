"""The price of a smaller CPU: paris-loop through the live pipeline (``setloc eval``: a round per fix,
the measured latencies, rounds solved on SIVIA worker processes over a real Zenoh router) at round
budgets of 0.02 … 0.4 s, on 1 and 2 workers, for q = 0 and q = 1 (R = 1e-3).

Less compute may cost width or availability, never the truth: at every budget the misses must stay
within the binomial allowance at R (0 expected). Each row says what the budget costs against the
reference (0.4 s, 2 workers): the confidence radius, the availability (a domain at all, and one under
the 10 m alert limit), the HPE, and how many rounds their budget cut.

    python bench/budget.py [--budgets 0.02,0.05,0.1,0.2,0.4] [--workers 1,2] [--duration S] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from deploy.evaluate import EvalSettings, evaluate  # noqa: E402
from deploy.report import build_summary  # noqa: E402
from shared.protocol.runlog import read_run  # noqa: E402

ALERT_LIMIT_M = 10.0
REFERENCE = (0.4, 2)  # (budget s, workers): the price of every other row is against it


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budgets", type=floats, default=[0.02, 0.05, 0.1, 0.2, 0.4], help="round budgets (s)")
    ap.add_argument("--workers", type=floats, default=[1, 2], help="SIVIA worker processes (0: in process)")
    ap.add_argument("--duration", type=float, default=None, help="seconds of paris-loop (default: all)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "budget")
    args = ap.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    console = Console(width=max(Console().width, 150))  # the table whole, also in a log
    rows = []
    combos = [(b, int(w)) for w in args.workers for b in args.budgets]
    for i, (budget, workers) in enumerate(combos):
        folder = args.out / f"b{budget:g}-w{workers}"
        console.print(f"[{i + 1}/{len(combos)}] budget {budget:g} s, {workers} worker(s) …")
        t0 = time.monotonic()
        evaluate(
            EvalSettings(
                "paris-loop",
                folder,
                qs=[0, 1],
                cpf=False,
                budget_s=budget,
                workers=workers,
                duration_s=args.duration,
                foxglove=False,
            ),
            show_progress=False,
        )
        summary = build_summary(read_run(folder), ALERT_LIMIT_M)[0]
        for q in (0, 1):
            s = summary[f"smhf_q{q}"]
            rounds = s.get("robust_rounds") or 0
            rows.append(
                dict(
                    q=q,
                    budget_s=budget,
                    workers=workers,
                    epochs=s["epochs"],
                    misses=s["misses"],
                    allowed=s["misses_allowed_at_risk"],
                    consistency=round(s["consistency"], 5),
                    availability=round(s["availability"], 4),
                    under_alert_limit=round(s["availability_alert_limit"], 4),
                    radius_mean_m=round(s["conf_radius_mean_m"], 2),
                    radius_p95_m=round(s["conf_radius_p95_m"], 2),
                    hpe_median_m=round(s["hpe_median_m"], 2),
                    hpe_p95_m=round(s["hpe_p95_m"], 2),
                    hpe_max_m=round(s["hpe_max_m"], 2),
                    rounds=rounds,
                    rounds_cut=round(s["rounds_timed_out"] / rounds, 3) if rounds else None,
                    wall_s=round(time.monotonic() - t0, 1),
                )
            )
    ref = {r["q"]: r for r in rows if (r["budget_s"], r["workers"]) == REFERENCE}
    table = Table(title="paris-loop, the live pipeline per round budget: what a smaller CPU costs (R = 1e-3)")
    cols = (
        "q",
        "workers",
        "budget",
        "misses / allowed",
        "consistency",
        "available",
        f"HPL ≤ {ALERT_LIMIT_M:g} m",
    )
    cols += ("radius mean / p95", "× reference", "HPE med / max", "rounds cut")
    for c in cols:
        table.add_column(c, justify="right")
    for r in rows:
        base = ref.get(r["q"])
        ratio = f"{r['radius_mean_m'] / base['radius_mean_m']:.2f}" if base else "–"
        table.add_row(
            str(r["q"]),
            str(r["workers"]),
            f"{r['budget_s']:g} s",
            f"{r['misses']} / {r['allowed']}",
            f"{100 * r['consistency']:.2f} %",
            f"{100 * r['availability']:.1f} %",
            f"{100 * r['under_alert_limit']:.1f} %",
            f"{r['radius_mean_m']:.1f} / {r['radius_p95_m']:.1f} m",
            ratio,
            f"{r['hpe_median_m']:.2f} / {r['hpe_max_m']:.1f} m",
            "–" if r["rounds_cut"] is None else f"{100 * r['rounds_cut']:.0f} %",
        )
    console.print(table)
    within = all(r["misses"] <= r["allowed"] for r in rows)
    out = {
        "bench": "budget",
        "duration_s": args.duration,
        "misses": sum(r["misses"] for r in rows),
        "misses_allowed_min": min(r["allowed"] for r in rows),
        "worst_radius_ratio": max(
            (r["radius_mean_m"] / ref[r["q"]]["radius_mean_m"] for r in rows if r["q"] in ref), default=None
        ),
        "rows": rows,
        "targets": {"misses": "within the binomial allowance at R at every budget (0 expected)"},
        "met": bool(within),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
