"""codac 2 side of bench/sivia_gps.py, run in its own process: importing codac switches the whole
process's floating-point rounding mode to upward, so it never shares a process with setloc's code.

Reads the problem as JSON on stdin, paves it with codac's ``pave`` and writes JSON on stdout: per ε
and configuration, the box count, the hull of the outer subpaving and the median time of the repeats.
Every float crosses the process boundary as the hex of its 8 bytes (:func:`pack`, :func:`unpack`):
under upward rounding even parsing or printing a decimal float literal can be off by one ulp.
"""

from __future__ import annotations

import json
import statistics
import struct
import sys
import time
from typing import Any


def pack(x: Any) -> Any:
    """Floats (nested in lists and dicts) to the hex of their IEEE-754 bytes: exact in any rounding mode."""
    if isinstance(x, float):
        return {"f64": struct.pack("<d", x).hex()}
    if isinstance(x, list | tuple):
        return [pack(v) for v in x]
    if isinstance(x, dict):
        return {k: pack(v) for k, v in x.items()}
    return x


def unpack(x: Any) -> Any:
    if isinstance(x, dict) and set(x) == {"f64"}:
        return struct.unpack("<d", bytes.fromhex(x["f64"]))[0]
    if isinstance(x, list):
        return [unpack(v) for v in x]
    if isinstance(x, dict):
        return {k: unpack(v) for k, v in x.items()}
    return x


def main() -> int:
    raw = sys.stdin.read()
    import codac as cd  # from here on the process rounds upward

    p = unpack(json.loads(raw))
    x = cd.VectorVar(4)
    # one contractor per constraint (each pseudorange, then the plane), intersected in this order,
    # as setloc's contractor applies them
    constraints = []
    for (se, sn, su), lo, hi in zip(p["sats"], p["rho_lo"], p["rho_hi"], strict=True):
        expr = cd.sqrt(cd.sqr(x[0] - se) + cd.sqr(x[1] - sn) + cd.sqr(x[2] - su)) + x[3]
        constraints.append((cd.AnalyticFunction([x], expr), cd.Interval(lo, hi)))
    a = p["plane_a"]
    plane = cd.AnalyticFunction([x], a[0] * x[0] + a[1] * x[1] + a[2] * x[2])
    constraints.append((plane, cd.Interval(p["plane_lo"], p["plane_hi"])))
    out = []
    for run in p["runs"]:
        ctcs = [cd.CtcInverse(f, y, with_centered_form=run["centered"]) for f, y in constraints]
        ctc = ctcs[0]
        for c in ctcs[1:]:
            ctc = ctc & c
        times, boxes = [], []
        x0 = run.get("x0", p["x0"])
        for _ in range(run["repeats"]):
            t0 = time.perf_counter()
            paving = cd.pave(cd.IntervalVector(x0), ctc, run["eps"])
            times.append(time.perf_counter() - t0)
            boxes = [b for b in paving.boxes(cd.PavingOut.outer) if not b.is_empty()]
        hull = (
            [[min(b[i].lb() for b in boxes), max(b[i].ub() for b in boxes)] for i in range(4)]
            if boxes
            else None
        )
        out.append({**run, "n_boxes": len(boxes), "hull": hull, "time_s": statistics.median(times)})
    sys.stdout.write(json.dumps(pack(out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
