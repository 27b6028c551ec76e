"""A compromised client inside the security model, for minutes: the vehicle's stack (positioner,
horizon, predictor, integrity monitor, a SIVIA worker, the feeder on paris-loop in real time) over
mutual TLS through the router with access control, and the hostile client of ``tests/procs/hostile.py``
holding an ``estimator`` certificate of the deployment's CA (an authenticated client gone bad: the
role granted the most keys). Each process's resident memory every 30 s; at the end, whether every
process is up and every predictor pose with a claim holds the truth (``tests/hostile_tls.py``).

Targets: every process up; 0 misses; RSS levels off — over the second half of the attack no process
grows by more than max(20 MB, a quarter of its growth over the first half).

    python bench/hostile_tls.py [--minutes 10]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.hostile_tls import run_attack  # noqa: E402

LEVEL_MB = 20.0
LEVEL_SHARE = 0.25


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the attack (default 10)")
    ap.add_argument("--rate", type=float, default=100.0, help="the hostile client's rounds per second")
    args = ap.parse_args()
    from rich.console import Console
    from rich.table import Table

    console = Console(width=120)
    with tempfile.TemporaryDirectory(prefix="setloc-hostile-") as tmp:
        a = run_attack(Path(tmp), args.minutes, rate=args.rate, say=console.print)
    t = Table(title=f"a compromised estimator under TLS for {args.minutes:g} min (RSS, MB)")
    for col in ("process", "at start", "half-way", "end", "growth 1st / 2nd half", "plateau", "up"):
        t.add_column(col, justify="left" if col == "process" else "right")
    levelled = {}
    for s, samples in a.rss.items():
        g1, g2 = a.growth(s)
        levelled[s] = g2 <= max(LEVEL_MB, LEVEL_SHARE * g1)
        t.add_row(
            s,
            f"{samples[0][1]:.0f}",
            f"{a.halfway(s):.0f}",
            f"{samples[-1][1]:.0f}",
            f"{g1:+.0f} / {g2:+.0f}",
            f"{a.plateau(s):.0f}",
            "yes" if a.alive.get(s) else "NO",
        )
    console.print(t)
    console.print(
        f"{sum(a.sent.values()):,} hostile messages sent; {a.claimed:,} predictor poses with a claim during "
        f"the attack ({a.poses:,} in all), {len(a.misses)} missing the truth"
    )
    met = all(a.alive.values()) and not a.misses and a.claimed > 0 and all(levelled.values())
    out = {
        "bench": "hostile_tls",
        "minutes": args.minutes,
        "sent": sum(a.sent.values()),
        "poses_claimed": a.claimed,
        "misses": len(a.misses),
        "all_up": all(a.alive.values()),
        "rss_growth_mb": {s: [round(x, 1) for x in a.growth(s)] for s in a.rss},
        "rss_plateau_mb": {s: round(a.plateau(s), 1) for s in a.rss},
        "targets": {
            "misses": 0,
            "all_up": True,
            "second_half_growth_mb_max": f"max({LEVEL_MB:g}, {LEVEL_SHARE:g} x first half)",
        },
        "met": bool(met),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
