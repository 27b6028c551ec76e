"""SIVIA on a GPS problem: setloc's batched SIVIA against codac 2's ``pave``, side by side in one run.

Problem (bench/lib/gps_problem.py): 4 satellites at 2.2e7 m, az/el (0°,60°) (120°,30°) (240°,45°)
(300°,15°); initial box e, n ∈ [−100, 100], u ∈ [−10, 10], b ∈ [−1e4, 1e4]; pseudoranges = truth
± 4 m; a plane u = 0.01e − 0.02n + c ± 0.05 through the truth (12.3, −40.1, 1.5), b = 300 m.

Both sides apply one contractor per constraint (the four pseudoranges, then the plane), bisect the
largest side at lo + 0.49·width and stop at width < ε. setloc runs its compiled contractor (and, for
reference, the numpy one); codac runs in a subprocess (importing it switches the process's rounding
mode) with CtcInverse, with and without centered form. Compared: box counts, hull containment,
hull width ratios, and time against the faster codac configuration.

Hull containment is checked twice. Literally (is codac's hull inside ours?), and by the oracle:
where codac's hull pokes out of ours, codac itself paves that slab of the initial box at ε/10 and
must find no solution there. The two subpavings round differently at each step, so their boundary
boxes differ by parts per million either way; the oracle check is what proves that setloc lost no
solution that codac can find. Targets: no solution outside our hull; width ratio ≤ 1.01; ≥ 20×
faster than codac at ε = 0.2.

    python bench/sivia_gps.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.lib import gps_problem as gp  # noqa: E402
from bench.lib.codac_pave import pack, unpack  # noqa: E402
from shared.gnss.pseudorange_kernel import PseudorangeKernel, warm_up  # noqa: E402
from shared.intervals.contractors import Chain, Linear, Pseudorange  # noqa: E402
from shared.intervals.sivia import sivia  # noqa: E402

EPS = (0.5, 0.2)
RATIO = 0.49  # codac 2's pave bisects at lb + 0.49·diam
TARGET_WIDTH_RATIO = 1.01
TARGET_SPEEDUP = 20.0


def run_codac(runs: list[dict]) -> list[dict]:
    sats, rlo, rhi, plo, phi = gp.measurements()
    problem = {
        "sats": sats.tolist(),
        "rho_lo": rlo.tolist(),
        "rho_hi": rhi.tolist(),
        "plane_a": gp.PLANE_A[:3].tolist(),
        "plane_lo": plo,
        "plane_hi": phi,
        "x0": gp.X0.tolist(),
        "runs": runs,
    }
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "lib" / "codac_pave.py")],
        input=json.dumps(pack(problem)),
        capture_output=True,
        text=True,
        timeout=1800,
    )
    if proc.returncode != 0:
        raise RuntimeError(
            f"codac failed (is the bench extra installed? pip install -e '.[bench]'):\n{proc.stderr}"
        )
    return unpack(json.loads(proc.stdout))


def run_ours(repeats: int) -> list[dict]:
    sats, rlo, rhi, plo, phi = gp.measurements()
    warm_up()
    kernel = PseudorangeKernel(sats, rlo, rhi, [(gp.PLANE_A, plo, phi)])
    numpy_ctc = Chain([Pseudorange(sats, rlo, rhi), Linear(gp.PLANE_A, plo, phi)])
    out = []
    for eps in EPS:
        for name, ctc, reps in (("numba", kernel, repeats), ("numpy", numpy_ctc, 1)):
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                sp = sivia(gp.X0, ctc, eps, ratio=RATIO)
                times.append(time.perf_counter() - t0)
            out.append(
                {
                    "eps": eps,
                    "backend": name,
                    "n_boxes": sp.boxes.shape[0],
                    "hull": sp.hull.tolist(),
                    "time_s": statistics.median(times),
                }
            )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    ours = run_ours(args.repeats)
    codac = run_codac(
        [
            {"eps": eps, "centered": centered, "repeats": args.repeats if eps >= 0.5 else 1}
            for eps in EPS
            for centered in (False, True)
        ]
    )
    # the oracle check: slabs of the initial box outside our hull where codac's hull pokes out
    slabs = []
    for o in (o for o in ours if o["backend"] == "numba"):
        ref = next(c for c in codac if c["eps"] == o["eps"] and not c["centered"])
        ours_h, ref_h = np.array(o["hull"]), np.array(ref["hull"])
        for j in range(4):
            for side in (0, 1):
                out = ref_h[j, 0] < ours_h[j, 0] if side == 0 else ref_h[j, 1] > ours_h[j, 1]
                if out:
                    x0 = gp.X0.copy()
                    x0[j] = [gp.X0[j, 0], ours_h[j, 0]] if side == 0 else [ours_h[j, 1], gp.X0[j, 1]]
                    slabs.append(
                        {
                            "eps": o["eps"] / 10,
                            "centered": False,
                            "repeats": 1,
                            "x0": x0.tolist(),
                            "of_eps": o["eps"],
                            "dim": j,
                            "side": side,
                        }
                    )
    slab_results = run_codac(slabs) if slabs else []
    table = Table(title="SIVIA, 4 satellites + plane: setloc vs codac 2 pave (same run)")
    for col in (
        "ε",
        "solver",
        "boxes",
        "time",
        "codac(no cf) / this",
        "hull ⊇ codac's",
        "solutions outside",
        "max width ratio",
    ):
        table.add_column(col, justify="right")
    figures: dict = {"bench": "sivia_gps"}
    met = True
    for eps in EPS:
        ref = next(c for c in codac if c["eps"] == eps and not c["centered"])
        ref_hull = np.array(ref["hull"])
        for c in (c for c in codac if c["eps"] == eps):
            label = "codac 2 " + ("(centered form)" if c["centered"] else "(no centered form)")
            table.add_row(
                f"{eps}",
                label,
                f"{c['n_boxes']:,}",
                f"{c['time_s']:.3f} s",
                f"{ref['time_s'] / c['time_s']:.2f}",
                "—",
                "—",
                "—",
            )
        for o in (o for o in ours if o["eps"] == eps):
            h = np.array(o["hull"])
            contains = bool((h[:, 0] <= ref_hull[:, 0]).all() and (ref_hull[:, 1] <= h[:, 1]).all())
            excess = float(max(0.0, (h[:, 0] - ref_hull[:, 0]).max(), (ref_hull[:, 1] - h[:, 1]).max()))
            ratio = float(((h[:, 1] - h[:, 0]) / (ref_hull[:, 1] - ref_hull[:, 0])).max())
            speedup = ref["time_s"] / o["time_s"]
            key = f"{o['backend']}_eps{eps}"
            figures[f"{key}_speedup"] = round(speedup, 2)
            figures[f"{key}_boxes"] = o["n_boxes"]
            figures[f"{key}_hull_contains_codac_hull"] = contains
            figures[f"{key}_hull_excess_of_codac_m"] = excess
            figures[f"{key}_width_ratio"] = round(ratio, 6)
            outside = "—"
            if o["backend"] == "numba":
                found = sum(r["n_boxes"] for r in slab_results if r["of_eps"] == eps)
                outside = f"{found} (codac at ε={eps / 10:g})"
                figures[f"{key}_codac_solutions_outside_hull"] = found
                met &= found == 0 and ratio <= TARGET_WIDTH_RATIO
                if eps == 0.2:
                    met &= speedup >= TARGET_SPEEDUP
            table.add_row(
                f"{eps}",
                f"setloc ({o['backend']})",
                f"{o['n_boxes']:,}",
                f"{o['time_s']:.3f} s",
                f"{speedup:.1f}×",
                "yes" if contains else f"by {excess:.1e} m",
                outside,
                f"{ratio:.6f}",
            )
        figures[f"codac_eps{eps}_boxes"] = ref["n_boxes"]
        figures[f"codac_eps{eps}_time_s"] = round(ref["time_s"], 3)
        cf = next(c for c in codac if c["eps"] == eps and c["centered"])
        figures[f"codac_cf_eps{eps}_time_s"] = round(cf["time_s"], 3)
    Console(width=150).print(table)
    print(
        "speed-ups are against codac's faster configuration (no centered form); targets apply to the"
        " compiled backend; the numpy backend is the reference implementation it is tested against."
    )
    figures["targets"] = {
        "codac_solutions_outside_hull": 0,
        "width_ratio_max": TARGET_WIDTH_RATIO,
        "speedup_eps0.2_min": TARGET_SPEEDUP,
    }
    figures["met"] = bool(met)
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
