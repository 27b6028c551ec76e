"""Range rates (Doppler) as constraints between epochs: would bounds on them hold on a drive they were
not learned from, and how much could the heading they give narrow the domains?

1. **Held out.** Of the recordings here only the Hong Kong ones carry Doppler (the Berlin file has
   none): bounds on the range-rate residuals (:mod:`shared.gnss.range_rate`) are learned on the
   Hong Kong static point, by the pseudoranges' rule (:func:`shared.gnss.error_model.learn_bins`,
   margin 0.05 m/s), and their exceedance is counted on the Hong Kong drive by C/N0 band at
   p = 0.05 and 0.01 (the truth's velocity the central difference of its 1 Hz positions). A bound
   is usable where its exceedance stays within p. The truth's velocity is itself coarse (1 Hz
   positions): so also, per epoch, the fewest rates outside their bounds at the *best* velocity and
   drift (the velocity domain non-empty at that q: :func:`shared.gnss.range_rate.velocity_domain`,
   the antenna within 50 m of the truth), and the same with the velocity within ± 1.5 m/s of the
   truth's, against the binomial rule's ``Pr(Binomial(m, p) > q)``, as ``bench/real_width.py``
   checks the pseudoranges with the clocks free.
2. **The ceiling.** ``setloc eval``'s SMHF (q = 1) on the Hong Kong drive (model learned on Berlin),
   as is and with every round told the true heading within ± 5° (``bench/lib/heading_oracle``: an
   oracle, no product setting): what a perfect heading constraint could narrow at most.

    python bench/range_rates.py [--data ../shared/data] [--window S] [--out runs/range-rates]

The last line is a JSON object; ``met`` is whether the held-out exceedance stays within p in every
band at ≥ 35 dB-Hz (the product's mask) at both risks.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.lib.real_data import learn, missing, sources  # noqa: E402
from deploy.calibrate import RATE_MARGIN  # noqa: E402
from shared.gnss.error_model import learn_bins  # noqa: E402
from shared.gnss.range_rate import (  # noqa: E402
    epoch_rates,
    rate_constraints,
    rate_residuals,
    truth_velocity,
    velocity_domain,
)
from shared.integrity.risk import pose_risk  # noqa: E402

RISKS = (0.05, 0.01)
BANDS = [(0.0, 30.0), (30.0, 35.0), (35.0, 40.0), (40.0, 45.0), (45.0, 99.0)]
MASK = 35.0
ORACLE = ROOT / "bench" / "lib" / "heading_oracle"


def exceedance_by_band(bins, res) -> dict:
    """Per risk and C/N0 band: residuals with a bound, the share outside it, the bounds' mean width."""
    from shared.gnss.error_model import ErrorModel

    model = ErrorModel(risks=list(RISKS), bins=bins)
    out: dict = {}
    for p in RISKS:
        lo, hi = model.bounds(res.system, res.cn0, res.elevation, p)
        ok = np.isfinite(lo)
        miss = ok & ((res.value < lo) | (res.value > hi))
        out[str(p)] = {}
        for c0, c1 in BANDS:
            sel = ok & (res.cn0 >= c0) & (res.cn0 < c1)
            n = int(sel.sum())
            out[str(p)][f"{c0:g}-{c1:g}"] = {
                "n": n,
                "exceedance": float(miss[sel].mean()) if n else None,
                "width_mps": float(np.mean(hi[sel] - lo[sel])) if n else None,
            }
    return out


def epochs_at_best_velocity(bins, run, risk: float = 0.01, q_max: int = 2, near_mps: float = 1.5) -> dict:
    """Per epoch of ``run`` (≥ 4 rates at ≥ :data:`MASK` dB-Hz with a bound at ``risk``): the fewest
    rates outside their bounds at the best velocity and drift — the smallest q whose velocity domain
    is non-empty (more than ``q_max``: counted as q_max + 1) —, and the same with the horizontal
    velocity within ``near_mps`` of the truth's (the central difference of 1 Hz positions, itself
    that coarse), the shares of epochs needing more than q against the binomial rule's mean
    ``Pr(Binomial(m, p) > q)``. The first is what the heading test needs to find any heading, the
    second bounds how often it could keep a wrong one."""
    from shared.gnss.error_model import ErrorModel, TruthTable

    model = ErrorModel(risks=[risk], bins=bins)
    table = TruthTable(run.truth)
    need, near, expected = [], [], {q: [] for q in range(q_max + 1)}
    for ep in run.epochs:
        x, v_true = table.at(ep.t), truth_velocity(table, ep.t)
        idx, pos, vel, rate, cn0 = epoch_rates(ep)
        if x is None or v_true is None or idx.size < 4:
            continue
        d = pos - x
        el = np.degrees(np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1)))
        system = [ep.sats[i].prn[0] for i in idx]
        lo, hi = model.bounds(system, cn0, el, risk)
        use = np.isfinite(lo) & (cn0 >= MASK)
        if use.sum() < 4:
            continue
        c = rate_constraints(pos[use], vel[use], rate[use], lo[use], hi[use], np.c_[x - 50.0, x + 50.0])
        domains = [velocity_domain(c, q, eps=0.5) for q in range(q_max + 1)]
        lo_v, hi_v = v_true[None, :2] - near_mps, v_true[None, :2] + near_mps
        close = [b[((b[:, :, 0] <= hi_v) & (b[:, :, 1] >= lo_v)).all(axis=1)] for b in domains]
        need.append(next((q for q, b in enumerate(domains) if b.shape[0]), q_max + 1))
        near.append(next((q for q, b in enumerate(close) if b.shape[0]), q_max + 1))
        for q in expected:
            expected[q].append(pose_risk(int(use.sum()), q, risk))
    k, kn = np.array(need), np.array(near)
    return {
        "epochs": int(k.size),
        "risk": risk,
        "near_truth_mps": near_mps,
        "over_q": {str(q): float((k > q).mean()) if k.size else None for q in expected},
        "over_q_near_truth": {str(q): float((kn > q).mean()) if kn.size else None for q in expected},
        "binomial": {str(q): float(np.mean(v)) if v else None for q, v in expected.items()},
    }


def ceiling(srcs, window_s: float | None, out: Path, model_path: Path, truth=None) -> dict:
    """The Hong Kong SMHF (as ``bench/real_width.py --horizon-only`` runs it), with the heading oracle
    told ``truth``'s headings or not, in a process of its own (the oracle is installed at the
    interpreter's start)."""
    env = dict(os.environ)
    if truth is not None:
        table = out.parent / "true-heading.npy"
        table.parent.mkdir(parents=True, exist_ok=True)
        np.save(table, np.array([(tr.t, tr.heading) for tr in truth]))
        env["SETLOC_HEADING_ORACLE"] = str(table)
        env["PYTHONPATH"] = os.pathsep.join([str(ORACLE), str(ROOT), env.get("PYTHONPATH", "")])
    code = (
        "import json, sys; from pathlib import Path; sys.path.insert(0, {root!r});"
        "from bench.real_width import horizon; from bench.lib.real_data import sources;"
        "print(json.dumps(horizon('hong-kong', sources(Path({data!r}))['hong-kong'], Path({model!r}),"
        " {window!r}, Path({out!r}), 0.4)))"
    ).format(root=str(ROOT), data=str(srcs["hong-kong"].obs.parents[2]), model=str(model_path),
             window=window_s, out=str(out))  # fmt: skip
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"the horizon run failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--window", type=float, help="seconds of the drive for the ceiling (default: all)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "range-rates")
    args = ap.parse_args()
    srcs = sources(args.data)
    gone = missing(srcs, ["hong-kong", "hong-kong-static", "berlin"])
    if gone:
        print(f"range_rates: recordings missing under {args.data}: {', '.join(gone)}", file=sys.stderr)
        return 2
    console = Console(width=140)
    t0 = time.perf_counter()
    static = srcs["hong-kong-static"].run()
    learned_on = rate_residuals(static.epochs, static.truth)
    drive = srcs["hong-kong"].run()
    held_out = rate_residuals(drive.epochs, drive.truth)
    bins = learn_bins(
        learned_on, RISKS, margin_m=RATE_MARGIN
    )  # what ``setloc calibrate`` writes as [[rates]]
    console.print(
        f"range rates: {len(learned_on)} learned on (Hong Kong static), {len(held_out)} held out "
        f"(Hong Kong drive), {time.perf_counter() - t0:.0f} s"
    )
    own, other = exceedance_by_band(bins, learned_on), exceedance_by_band(bins, held_out)
    table = Table(title="Range-rate bounds learned on the Hong Kong static point")
    cols = ("C/N0 band (dB-Hz)", "p", "n held out", "bound width (m/s)", "exceedance: learned on", "held out")
    for col in cols:
        table.add_column(col, justify="right")
    met = True
    for p in map(str, RISKS):
        for band, cell in other[p].items():
            mine = own[p][band]
            if cell["n"] and float(band.split("-")[0]) >= MASK:
                met &= cell["exceedance"] <= float(p)
            pct = lambda x: "–" if x is None else f"{100 * x:.1f} %"  # noqa: E731
            width = "–" if cell["width_mps"] is None else f"{cell['width_mps']:.2f}"
            table.add_row(band, p, str(cell["n"]), width, pct(mine["exceedance"]), pct(cell["exceedance"]))
    console.print(table)
    best_v = epochs_at_best_velocity(bins, drive)
    per_epoch = Table(title=f"Held out per epoch (p = 0.01, {best_v['epochs']} epochs): more than q out")
    near = f"within ± {best_v['near_truth_mps']:g} m/s of the truth's"
    for col in ("q", "at the best velocity", near, "binomial"):
        per_epoch.add_column(col, justify="right")
    for q in best_v["over_q"]:
        per_epoch.add_row(
            q,
            f"{100 * best_v['over_q'][q]:.1f} %",
            f"{100 * best_v['over_q_near_truth'][q]:.1f} %",
            f"{100 * best_v['binomial'][q]:.2f} %",
        )
    console.print(per_epoch)
    with tempfile.TemporaryDirectory() as scratch:
        model_path = Path(scratch) / "berlin.toml"
        learn(srcs["berlin"]).save(model_path)
        base = ceiling(srcs, args.window, args.out / "as-is", model_path)
        best = ceiling(srcs, args.window, args.out / "true-heading", model_path, drive.truth)
    hz = Table(title="Hong Kong ← Berlin model, SMHF q = 1: as is and with the true heading (± 5°) told")
    for col in ("run", "radius mean / p95", "misses (allowed)", "epochs with a domain"):
        hz.add_column(col, justify="right")
    for name, r in (("as is", base), ("true heading ± 5°", best)):
        hz.add_row(
            name,
            f"{r['radius_mean_m']:.0f} / {r['radius_p95_m']:.0f} m",
            f"{r['misses']} ({r['allowed']})",
            f"{100 * r['availability_all']:.1f} %",
        )
    console.print(hz)
    gain = base["radius_mean_m"] / best["radius_mean_m"] if best["radius_mean_m"] else None
    console.print(
        f"held out at ≥ {MASK:g} dB-Hz: {'within' if met else 'beyond'} p; a perfect heading would narrow "
        f"the radius mean ×{gain:.2f}"
        if gain
        else ""
    )
    print(
        json.dumps(
            {
                "bench": "range_rates",
                "learned_on": {"recording": "hong-kong-static", "residuals": len(learned_on)},
                "held_out": {
                    "recording": "hong-kong",
                    "residuals": len(held_out),
                    "by_band": other,
                    "epochs_at_best_velocity": best_v,
                },
                "learned_on_by_band": own,
                "ceiling": {"as_is": base, "true_heading_5deg": best, "radius_mean_ratio": gain},
                "targets": {"held_out_exceedance": f"<= p at >= {MASK:g} dB-Hz"},
                "met": bool(met),
            },
            separators=(",", ":"),
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
