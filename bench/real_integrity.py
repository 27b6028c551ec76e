"""Integrity on real streets, leave-one-drive-out: each recording evaluated with an error model learned
from the *other* data (``setloc calibrate``, here into a scratch folder), then ``setloc eval``.

- Hong Kong drive (GPS + BeiDou, odometry from the truth, a height plane) ← model of the Berlin drive;
- Berlin drive (GPS + GLONASS, its own odometry, a height plane) ← model of the Hong Kong drive;
- Hong Kong static point (map-less positioner) ← model of the Berlin drive;
- GEONET 0759 ← model of 3040, and the reverse (open sky, map-less positioner);
- the Berlin drive again with injected faults (:data:`FAULTS`: +250 m on the highest satellite for 10 s,
  then 30 s without pseudoranges): its domains must hold the truth through both and be back, in
  ≥ 95 % of the epochs after the outage.

For each: the held-out exceedance rate of the model's bounds at the per-measurement risks (does the
model overbound data it never saw?), the positioner's fix containment (with and without the pose
prior) against 1 − r within its binomial bound, the SMHF (q = 1) containment after initialisation
against 1 − R (R = 1e-3) within its binomial bound, its availability (after initialisation, and over
all epochs), HPE median / p95 of the SMHF, weighted least squares and the CPF (same model), and the
confidence radius. Targets as stated; where one is not met the table says by how much.

    python bench/real_integrity.py [--data ../shared/data] [--duration S] [--out runs/real-integrity]
                                   [--only berlin,berlin-faults,…]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.lib.real_data import held_out_epochs, held_out_exceedance, learn, sources  # noqa: E402
from deploy.calibrate import CalibrationSource  # noqa: E402
from shared.gnss.error_model import ErrorModel  # noqa: E402
from shared.integrity.risk import misses_allowed  # noqa: E402

R = 1e-3
TARGET_BOX_M = 15.0
TARGET_AVAILABILITY = 0.95


#: (case, evaluated, model learned from, kind)
CASES = [
    ("hong-kong", "hong-kong", "berlin", "drive"),
    ("berlin", "berlin", "hong-kong", "drive"),
    ("hong-kong-static", "hong-kong-static", "berlin", "static"),
    ("geonet-0759", "geonet-0759", "geonet-3040", "static"),
    ("geonet-3040", "geonet-3040", "geonet-0759", "static"),
    ("berlin-faults", "berlin", "hong-kong", "faults"),
]
#: the faults of the ``faults`` case (s from the drive's first epoch): a reflection the model never saw
#: on the satellite every fix trusts most, then a tunnel
FAULTS = ["--fault-bias", "30", "10", "250", "--fault-outage", "60", "30"]
#: the range rates' (Doppler) bounds of a case, learned on another recording with Doppler (Berlin's
#: file has none; the Hong Kong drive's come from the Hong Kong static point: bench/range_rates.py)
RATE_MODELS = {"hong-kong": "hong-kong-static"}
FAULTS_END_S = 90.0


def eval_args(name: str, src: CalibrationSource, duration: float | None, kind: str = "drive") -> list[str]:
    dur = ["--duration", f"{duration:g}"] if duration else []
    if kind == "faults":
        return ["--smartloc", str(src.smartloc), "--truth", str(src.truth), "--flat-height", "0", "5",
                "--q", "1", *FAULTS, *dur]  # fmt: skip
    if src.kind == "smartloc":
        return ["--smartloc", str(src.smartloc), "--truth", str(src.truth), "--flat-height", "0", "5",
                "--q", "1", "--cpf", "--wls", "--no-prior-fixes", *dur]  # fmt: skip
    base = ["--obs", str(src.obs), *[x for n in src.nav for x in ("--nav", str(n))]]
    if src.reference_ecef is not None:
        return [*base, "--reference-ecef", *(f"{v}" for v in src.reference_ecef), "--no-map", "--q", "0"]
    if name == "hong-kong-static":
        return [*base, "--systems", "G,C", "--truth", str(src.truth), "--no-map", "--q", "0"]
    return [*base, "--systems", "G,C", "--truth", str(src.truth), "--odometry-from-truth",
            "--flat-height", "3", "6", "--q", "1", "--cpf", "--wls", *dur]  # fmt: skip


def fixes(p: dict | None) -> dict | None:
    if not p:
        return None
    n = round(p["fix_availability"] * p["epochs"])
    allowed = misses_allowed(n, p["risk"]) if n else 0
    return {
        "fixes": n,
        "epochs": p["epochs"],
        "containment": p["fix_containment"],
        "misses": p["fix_misses"],
        "allowed": allowed,
        "box_median_m": p["fix_box_width_median_m"],
        "met": bool(n) and p["fix_misses"] <= allowed,
    }


def _faults_cell(f: dict | None) -> str:
    if not f:
        return "–"
    b, a = f["during_bias"], f["after_outage"]
    return (
        f"{b['misses']}/{b['misses_allowed_at_risk']} of {b['epochs']} / "
        f"{a['misses']}/{a['misses_allowed_at_risk']} of {a['epochs']}, {100 * a['availability']:.1f}%"
    )


def _epochs_cell(ep: dict) -> str:
    """The epochs needing more than q = 0, 1 outliers at the truth (clocks free) against the
    binomial rule's expectation (:func:`bench.lib.real_data.held_out_epochs`)."""
    if not ep["epochs"]:
        return ""
    cell = lambda q: f"{100 * ep['over_q'][q]:.1f}% ({100 * ep['binomial'][q]:.1f}%)"  # noqa: E731
    return f" · {cell('0')} / {cell('1')}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--duration", type=float, help="seconds of each drive (default: all of it)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "real-integrity")
    ap.add_argument(
        "--only", help="these cases, comma-separated (default all: " + ", ".join(c[0] for c in CASES) + ")"
    )
    args = ap.parse_args()
    cases = CASES
    if args.only:
        names = args.only.split(",")
        unknown = sorted(set(names) - {c[0] for c in CASES})
        if unknown:
            ap.error(f"--only: no case {', '.join(unknown)} (cases: {', '.join(c[0] for c in CASES)})")
        cases = [c for c in CASES if c[0] in names]
    if (
        args.duration is not None
        and args.duration < FAULTS_END_S + 30
        and any(c[3] == "faults" for c in cases)
    ):
        ap.error(
            f"--duration: the faults case needs at least {FAULTS_END_S + 30:g} s "
            f"(its outage ends at {FAULTS_END_S:g} s)"
        )
    from rich.console import Console
    from rich.table import Table

    srcs = sources(args.data)
    needed = {n for c in cases for n in c[1:3]}
    missing = [
        n for n, s in srcs.items() if n in needed and not all(f.is_file() for f in s.measurement_files())
    ]
    if missing:
        print(f"real_integrity: recordings missing under {args.data}: {', '.join(missing)}", file=sys.stderr)
        return 2
    console = Console(width=230)
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as scratch:
        models: dict[str, Path] = {}
        for learned in sorted(
            {c[2] for c in cases} | {RATE_MODELS[c[0]] for c in cases if c[0] in RATE_MODELS}
        ):
            path = Path(scratch) / f"{learned}.toml"
            # a station's C/N0 is not in its file (all 45 dB-Hz): one bin, not two elevation bins
            extra = {"elevation_edges": []} if learned.startswith("geonet") else {}
            model = learn(srcs[learned], **extra)
            model.save(path)
            models[learned] = path
            console.print(f"model {learned}: {len(model.bins)} bins, {model.describe()}")
        for case, evaluated, learned, kind in cases:
            out = args.out / case
            t0 = time.perf_counter()
            cmd = [
                *(sys.executable, "-m", "deploy.cli", "eval"),
                *eval_args(evaluated, srcs[evaluated], args.duration, kind),
                *("--error-model", str(models[learned]), "--out", str(out), "--quiet"),
                *(("--rate-model", str(models[RATE_MODELS[case]])) if case in RATE_MODELS else ()),
            ]
            res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if res.returncode != 0:
                console.print(f"[red]{case}: setloc eval failed[/red]\n{res.stderr[-2000:]}")
                results[case] = {"model": learned, "failed": True, "met": False}
                continue
            s = json.loads((out / "summary.json").read_text())
            row: dict = {"model": learned, "kind": kind, "seconds": round(time.perf_counter() - t0, 1)}
            if case in RATE_MODELS:
                row["rate_model"] = RATE_MODELS[case]
            row["exceedance"] = held_out_exceedance(ErrorModel.load(models[learned]), srcs[evaluated])
            row["held_out_epochs"] = held_out_epochs(ErrorModel.load(models[learned]), srcs[evaluated])
            static_key = next((k for k in s if k.startswith("positioner_q")), None)
            row["fixes"] = fixes(s.get(static_key) if kind == "static" else s.get("positioner"))
            row["fixes_without_prior"] = fixes(s.get("positioner_noprior"))
            if kind in ("drive", "faults"):
                f = s["smhf_q1"]
                allowed = misses_allowed(f["epochs"], R) if f["epochs"] else 0
                total = f["epochs"] + f["epochs_before_start"]
                row["smhf"] = {
                    "epochs": f["epochs"],
                    "misses": f["misses"],
                    "allowed": allowed,
                    "containment": f["consistency"],
                    "availability_after_init": f["availability"],
                    "availability_all": f["epochs"] * f["availability"] / total if total else 0.0,
                    "hpe_median_m": f["hpe_median_m"],
                    "hpe_p95_m": f["hpe_p95_m"],
                    # against the WLS where it has an answer (the target's "same epochs")
                    "same_epochs": f.get("same_epochs"),
                    "hpe_median_same_epochs_m": f.get("hpe_median_same_epochs_m"),
                    "wls_hpe_median_same_epochs_m": f.get("wls_hpe_median_same_epochs_m"),
                    "hpl_median_m": f["hpl_median_m"],
                    "radius_mean_m": f["conf_radius_mean_m"],
                    "radius_p95_m": f["conf_radius_p95_m"],
                }
                contained = bool(f["epochs"]) and f["misses"] <= allowed
                if kind == "faults":  # the outage takes epochs away: availability counts after it
                    figs = s["faults"]["smhf_q1"]
                    row["faults"] = {"notes": s["faults"]["notes"], **figs}
                    row["smhf"]["met"] = (
                        contained
                        and all(g["misses"] <= g["misses_allowed_at_risk"] for g in figs.values())
                        and figs["after_outage"]["availability"] >= TARGET_AVAILABILITY
                    )
                else:
                    row["smhf"]["met"] = contained and row["smhf"]["availability_all"] >= TARGET_AVAILABILITY
                for b in ("wls", "cpf"):
                    if b in s:
                        row[b] = {"hpe_median_m": s[b]["hpe_median_m"], "hpe_p95_m": s[b]["hpe_p95_m"],
                                  "containment": s[b]["consistency"]}  # fmt: skip
            met = [x["met"] for x in (row["fixes"], row.get("smhf")) if x]
            if evaluated.startswith("geonet") and row["fixes"]:
                met.append(row["fixes"]["box_median_m"] <= TARGET_BOX_M)
            row["met"] = bool(met) and all(met)
            results[case] = row

    t = Table(title="Integrity on real data, each with a model learned elsewhere")
    for col in ("data ← model", "exceed @.1/.05/.01 · epochs > q=0/1 (binomial)",
                "fixes: in / n (allowed miss)", "box med",
                "no prior", "SMHF in (miss/allowed)", "avail after/all", "HPE med/p95 SMHF · WLS · CPF",
                "HPL med · radius mean/p95",
                "faults: bias / after outage (miss/allowed, avail)", "met"):  # fmt: skip
        t.add_column(col)

    def pct(x: float | None) -> str:
        return "–" if x is None else f"{100 * x:.1f}%"

    for name, r in results.items():
        if r.get("failed"):
            t.add_row(f"{name} ← {r['model']}", *["failed"] * 9, "no")
            continue
        ex = r["exceedance"]
        fx, nf, sm = r["fixes"], r["fixes_without_prior"], r.get("smhf")
        hpe = "–"
        if sm:
            parts = [f"{sm['hpe_median_m']:.0f}/{sm['hpe_p95_m']:.0f}"]
            parts += [f"{r[b]['hpe_median_m']:.0f}/{r[b]['hpe_p95_m']:.0f}" for b in ("wls", "cpf") if b in r]
            hpe = " · ".join(parts)
            if sm.get("hpe_median_same_epochs_m") is not None:
                same = (sm["hpe_median_same_epochs_m"], sm["wls_hpe_median_same_epochs_m"])
                hpe += " (WLS's epochs: {:.0f} vs {:.0f})".format(*same)
        t.add_row(
            f"{name} ← {r['model']}" + (f" (rates ← {r['rate_model']})" if r.get("rate_model") else ""),
            " / ".join(pct(ex[k]) for k in ("0.1", "0.05", "0.01")) + _epochs_cell(r["held_out_epochs"]),
            f"{pct(fx['containment'])} / {fx['fixes']} ({fx['misses']}/{fx['allowed']})" if fx else "–",
            f"{fx['box_median_m']:.1f} m" if fx else "–",
            f"{pct(nf['containment'])} ({nf['misses']}/{nf['allowed']}), {nf['box_median_m']:.0f} m"
            if nf
            else "–",
            f"{pct(sm['containment'])} ({sm['misses']}/{sm['allowed']})" if sm else "–",
            f"{pct(sm['availability_after_init'])} / {pct(sm['availability_all'])}" if sm else "–",
            hpe,
            f"{sm['hpl_median_m']:.0f} · {sm['radius_mean_m']:.0f}/{sm['radius_p95_m']:.0f} m" if sm else "–",
            _faults_cell(r.get("faults")),
            "yes" if r["met"] else "no",
        )
    console.print(t)
    summary = {
        "bench": "real_integrity",
        "results": results,
        "targets": {
            "fix_misses": "<= the binomial bound at the positioner's r",
            "smhf_misses": f"<= the binomial bound at R = {R:g}",
            "smhf_availability_all": TARGET_AVAILABILITY,
            "geonet_box_median_m": TARGET_BOX_M,
            "faults_availability_after_outage": TARGET_AVAILABILITY,
        },
        "met": all(r["met"] for r in results.values()),
    }
    print(json.dumps(summary, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
