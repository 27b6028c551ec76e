"""Where the width of the domains on the real drives comes from: each drive with the error model
learned on the other (as ``bench/real_integrity.py``), the position domain of sampled epochs taken
apart constraint by constraint, then the horizon over a window of the drive.

Stages, on the same epochs (no pose prior: the drive's whole region, the height plane):

1. **truth's clocks, q = 0**: each system's receiver clock is the interval the pseudorange bounds
   allow *at the true position*, so only the ranges' bounds are left (empty where a bound misses);
2. **clocks unknown, q = 0**: the clocks free, every pseudorange in its bound (may lose the truth:
   the containment column says how often);
3. **clocks unknown, q**: the positioner's fix, q from the binomial rule at p; 3'. the same with the
   product's box cap and budget (20,000 boxes, 0.3 s: the other stages get 60,000 and 5 s, so that
   they say what the constraints allow, not what the cap leaves);
4. **horizon**: ``setloc eval``'s SMHF (q = 1, R = 1e-3) over the drive (its first ``--window`` s).

Then the fix against the per-measurement risk p and q (clocks unknown): median radius, containment
and the median binomial risk ``Pr(Binomial(m, p) > q)`` of the epochs against the fix's risk r, at
the nominal p and at max(p, p̂), p̂ the model's held-out exceedance rate on this drive (the honest
one: a model that underbounds the drive at p spends more risk than p says).
Widths: the confidence radius along the error vector (§VII-C, from the domain's centre towards the
truth, the report's figure), the (e, n) area of the boxes (as the radius of a disc of that area) and
the hull's larger side. The table's last lines say which constraint costs most (the ratio of the
median √(area/π) of consecutive stages). Targets (the real-streets issue's, on the horizon run): SMHF
q = 1 radius mean ≤ 50 m and p95 ≤ 100 m on both drives, no miss beyond the binomial bound, a domain
within the 50 m alert limit in ≥ 60 % of the epochs, ≥ 95 % of all epochs with a domain, HPE median
≤ 1.2 × the WLS's.

    python bench/real_width.py [--data ../shared/data] [--epochs 20] [--window S] [--drives hong-kong,berlin]
                               [--budget S] [--cn0-mask DBHZ] [--fixes-only | --horizon-only]
                               [--out runs/real-width]

Before its tables, each drive's held-out exceedance by C/N0 band (25–30, 30–35, ≥ 35 dB-Hz) at
p = 0.05 and 0.01: a band that ``--cn0-mask`` lets in should be bounded within its rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.lib.real_data import (  # noqa: E402
    DRIVES,
    drive_run,
    held_out_epochs,
    held_out_exceedance,
    learn,
    missing,
    replay_settings,
    sources,
)
from shared.estimators.positioner import Positioner  # noqa: E402
from shared.gnss.error_model import TruthTable  # noqa: E402
from shared.integrity.metrics import radius_in_box  # noqa: E402
from shared.integrity.risk import pose_risk  # noqa: E402

R = 1e-3
TARGET_RADIUS_MEAN_M = 50.0
TARGET_RADIUS_P95_M = 100.0
ALERT_LIMIT_M = 50.0  # road level
TARGET_AVAIL_AL = 0.60  # of the epochs, a domain within the alert limit
TARGET_AVAIL_ALL = 0.95
TARGET_HPE_VS_WLS = 1.2
GRID_P = (0.1, 0.05, 0.01, 0.001)
GRID_Q = (0, 1, 2, 3)
#: the fix's risk r spent over k per-measurement risks (each test at r / k, the fix their
#: intersection: PositionerConfig.measurement_risks), none above 0.01, the largest at which a model
#: learned on one drive held on the other
SPEND = ((0.01,), (0.01, 0.005), (0.01, 0.002), (0.01, 0.005, 0.002, 0.001))
BUDGET_S = 5.0  # per solve, and room for 60,000 boxes: the stages are what the constraints allow,
ROOM_BOXES = 60_000  # not what the product's cap (20,000 boxes, 0.3 s) leaves (its own row)


class Probe(Positioner):
    """The positioner with its clocks or its q imposed, to take a fix's width apart."""

    truth: np.ndarray | None = None  # the clocks: the intervals the bounds allow at this point
    force_q: int | None = None  # the pseudoranges tolerated wrong, instead of the binomial rule's

    def _clock_from_ranges(self, box, sats, rho_lo, rho_hi, q=0):
        if self.truth is not None:
            box = np.stack([self.truth, self.truth], axis=-1)
        return Positioner._clock_from_ranges(box, sats, rho_lo, rho_hi, q)

    def _intervals(self, used, sats, centre, need):
        out = super()._intervals(used, sats, centre, need)
        if out is None or self.force_q is None:
            return out
        kept, pos, tests = out
        clocks = len({s.prn[0] for s in kept})
        q = self.force_q
        if len(kept) - q < max(need, 1) + clocks - 1 + (q > 0):
            return None
        self.last_q = q
        return kept, pos, [dataclasses.replace(t, q=q) for t in tests]


#: C/N0 bands (dB-Hz) whose held-out exceedance the bench shows, and at which risks: a band the mask
#: lets in should be bounded within its rate (weak signals are the reflected ones)
CN0_BANDS = ((25.0, 30.0), (30.0, 35.0), (35.0, math.inf))
BAND_P = (0.05, 0.01)


def widths(fix, truth: np.ndarray) -> dict | None:
    """A fix's figures against the truth: radius along the error vector, √(area/π), larger side,
    whether its boxes hold the truth; None when it has no domain."""
    if fix.status not in ("ok", "timeout") or fix.hull is None or not fix.boxes.shape[0]:
        return None
    from shapely import box as sbox
    from shapely import union_all

    hull = np.asarray(fix.hull, dtype=float).reshape(3, 2)[:2]
    en = np.asarray(fix.boxes, dtype=float).reshape(-1, 2, 2)
    centre = hull.mean(axis=1)
    d = truth[:2] - centre
    h = float(np.hypot(*d))
    inside = bool(np.any(np.all((en[:, :, 0] <= truth[:2]) & (truth[:2] <= en[:, :, 1]), axis=1)))
    area = union_all([sbox(b[0, 0], b[1, 0], b[0, 1], b[1, 1]) for b in en]).area
    return {
        "radius": radius_in_box(centre, hull, d / h if h > 0 else np.zeros(2)),
        "disc": math.sqrt(area / math.pi),
        "side": float(np.max(hull[:, 1] - hull[:, 0])),
        "inside": inside,
        "timeout": fix.status == "timeout",
    }


class Probes:
    """One :class:`Probe` per (p, q) imposed (None: the positioner's own choice), made once."""

    def __init__(self, model, drivable, cfg) -> None:
        self.model, self.drivable, self.cfg = model, drivable, cfg
        self.made: dict[tuple, Probe] = {}

    def solve(self, epoch, truth=None, q=None, p=None, product: bool = False):
        """One epoch in the whole region: the fix, its q and its satellite count. With room (5 s,
        60,000 boxes), unless ``product``: then the positioner's own budget and box cap."""
        key = (p, q, product)
        probe = self.made.get(key)
        if probe is None:
            update: dict = {} if product else {"max_boxes": ROOM_BOXES}
            if isinstance(p, tuple):
                update["measurement_risks"] = p
            elif p is not None:
                update["measurement_risk"] = p
            if q is not None:
                update["risk"] = 0.999  # q imposed: the binomial rule's choice is not used
            probe = Probe(self.drivable, self.cfg.model_copy(update=update), error_model=self.model)
            probe.force_q = q
            self.made[key] = probe
        probe.reset()
        probe.truth = truth
        try:
            fix = probe.on_epoch(epoch, budget_s=None if product else BUDGET_S)
        except ValueError:  # more boxes than a fix may carry: the product's cap, cut (so flagged)
            if product:
                raise
            return self.solve(epoch, truth, q, p, product=True)
        return fix, probe.last_q, len(fix.prns)


def summarise(rows: list[dict | None]) -> dict:
    ok = [r for r in rows if r is not None]
    if not ok:
        return {"n": 0, "of": len(rows)}
    med = lambda k: float(np.median([r[k] for r in ok]))  # noqa: E731
    return {
        "n": len(ok),
        "of": len(rows),
        "radius_median_m": med("radius"),
        "disc_median_m": med("disc"),
        "side_median_m": med("side"),
        "containment": float(np.mean([r["inside"] for r in ok])),
        "cut": float(np.mean([r["timeout"] for r in ok])),
    }


def take_apart(
    name: str, run, model, n_epochs: int, progress, exceedance: dict[str, float], cn0_mask: float = 35.0
) -> dict:
    """Stages 1–3 and the (p, q) grid on ``n_epochs`` epochs spread over the drive; ``exceedance``:
    the model's held-out exceedance rate at each p on this drive."""
    from deploy.evaluate import EvalSettings, _positioner_config

    cfg = _positioner_config(EvalSettings(name, Path("."), cn0_mask=cn0_mask), model)  # as setloc eval's
    r_fix = cfg.risk
    table = TruthTable(run.truth)
    probes = Probes(model, run.drivable_map(), cfg)
    epochs = [ep for ep in run.epochs if table.at(ep.t) is not None and len(ep.sats) >= 4]
    pick = np.unique(np.linspace(0, len(epochs) - 1, min(n_epochs, len(epochs))).round().astype(int))
    stages: dict[str, list] = {"truth_clocks": [], "clocks_q0": [], "fix": [], "product": []}
    grid: dict[tuple[float, int], list] = {(p, q): [] for p in GRID_P for q in GRID_Q}
    risk_of: dict[tuple[float, int], list] = {k: [] for k in grid}
    honest_of: dict[tuple[float, int], list] = {k: [] for k in grid}
    spend: dict[tuple[float, ...], list] = {ps: [] for ps in SPEND if set(ps) <= set(model.risks)}
    qs = []
    for i, k in enumerate(pick):
        ep, x = epochs[k], table.at(epochs[k].t)
        fix, q, _ = probes.solve(ep)
        stages["fix"].append(widths(fix, x))
        qs.append(q)
        stages["truth_clocks"].append(widths(probes.solve(ep, truth=x, q=0)[0], x))
        stages["clocks_q0"].append(widths(probes.solve(ep, q=0)[0], x))
        stages["product"].append(widths(probes.solve(ep, product=True)[0], x))
        for ps in spend:
            spend[ps].append(widths(probes.solve(ep, p=ps)[0], x))
        for p, qq in grid:
            if p not in model.risks:
                continue
            f, _, mm = probes.solve(ep, q=qq, p=p)
            grid[(p, qq)].append(widths(f, x))
            if mm > qq:  # (with m ≤ q the fix is the whole region)
                risk_of[(p, qq)].append(pose_risk(mm, qq, p))
                if (ph := exceedance.get(f"{p:g}")) is not None:  # never less than the model claims
                    honest_of[(p, qq)].append(pose_risk(mm, qq, min(max(ph, p), 1 - 1e-12)))
        progress(f"{name}: epoch {i + 1}/{pick.size}")
    return {
        "epochs": int(pick.size),
        "fix_risk": r_fix,
        "q_median": float(np.median(qs)) if qs else None,
        "stages": {s: summarise(v) for s, v in stages.items()},
        "spend": [{"p": list(ps), **summarise(v)} for ps, v in spend.items()],
        "grid": [
            {
                "p": p,
                "q": q,
                **summarise(v),
                "risk_median": float(np.median(risk_of[(p, q)])) if risk_of[(p, q)] else None,
                "held_out_p": exceedance.get(f"{p:g}"),
                "honest_risk_median": float(np.median(honest_of[(p, q)])) if honest_of[(p, q)] else None,
            }
            for (p, q), v in grid.items()
            if p in model.risks
        ],
    }


def _print_epochs(console: Console, name: str, ep: dict) -> None:
    """The held-out check a fix relies on (:func:`bench.lib.real_data.held_out_epochs`)."""
    t = Table(
        title=f"{name}: epochs needing more than q outliers at the truth, clocks free (p = {ep['risk']:g}, "
        f"{ep['epochs']} epochs) against Pr(Bin(m, p) > q)"
    )
    for c in ("q", "epochs needing > q", "binomial (mean)", "within"):
        t.add_column(c, justify="right")
    for q, share in ep["over_q"].items():
        expect = ep["binomial"][q]
        ok = share is not None and expect is not None and share <= expect
        t.add_row(q, "–" if share is None else f"{100 * share:.2f} %",
                  "–" if expect is None else f"{100 * expect:.2f} %", "yes" if ok else "no")  # fmt: skip
    console.print(t)


def horizon(
    name: str,
    src,
    model_path: Path,
    window_s: float | None,
    out: Path,
    budget_s: float,
    cn0_mask: float = 35.0,
) -> dict:
    """The SMHF (q = 1) of ``setloc eval`` over the first ``window_s`` seconds of the drive, the
    satellites under ``cn0_mask`` (dB-Hz) left out."""
    from deploy.evaluate import EvalSettings, evaluate
    from deploy.report import build_summary
    from shared.protocol.runlog import read_run

    plane = DRIVES[name][1]
    common = dict(
        qs=[1],
        cpf=False,
        wls=True,
        error_model=model_path,
        foxglove=False,
        density=0.1,
        duration_s=window_s,
        budget_s=budget_s,
        cn0_mask=cn0_mask,
    )
    if src.kind == "smartloc":
        settings = EvalSettings(name, out, smartloc=(src.smartloc, src.truth), flat_height=plane, **common)
    else:
        replay = replay_settings(name, src, window_s)
        settings = EvalSettings(name, out, replay=replay, **common)
    settings.measured_files = src.measurement_files()
    evaluate(settings, show_progress=False)
    summary = build_summary(read_run(out), ALERT_LIMIT_M)[0]
    s, wls = summary["smhf_q1"], summary.get("wls", {})
    total = s["epochs"] + s["epochs_before_start"]
    return {
        "window_s": window_s,
        "epochs": s["epochs"],
        "misses": s["misses"],
        "allowed": s["misses_allowed_at_risk"],
        "availability": s["availability"],
        "availability_all": s["epochs"] * s["availability"] / total if total else 0.0,
        "budget_s": budget_s,
        "cn0_mask": cn0_mask,
        "rounds": s.get("robust_rounds"),
        "rounds_cut": s.get("rounds_timed_out"),
        "availability_at_alert_limit": s["availability_alert_limit"],
        "wls_hpe_median_m": wls.get("hpe_median_m"),
        # the SMHF's and the WLS's HPE medians on the epochs the WLS has an answer (the target's)
        "hpe_median_same_epochs_m": s.get("hpe_median_same_epochs_m"),
        "wls_hpe_median_same_epochs_m": s.get("wls_hpe_median_same_epochs_m"),
        "radius_mean_m": s["conf_radius_mean_m"],
        "radius_p95_m": s["conf_radius_p95_m"],
        "hpe_median_m": s["hpe_median_m"],
    }


def unmet(hz: dict) -> list[str]:
    """The real-streets targets the horizon run misses, each with its figure."""
    if not hz["epochs"]:
        return ["no robust pose at all"]
    out = []
    checks = [
        ("misses", hz["misses"], hz["allowed"], "{:.0f}"),
        ("radius mean", hz["radius_mean_m"], TARGET_RADIUS_MEAN_M, "{:.0f} m"),
        ("radius p95", hz["radius_p95_m"], TARGET_RADIUS_P95_M, "{:.0f} m"),
        (
            "HPE median / WLS's (same epochs)",
            _div(hz.get("hpe_median_same_epochs_m"), hz.get("wls_hpe_median_same_epochs_m")),
            TARGET_HPE_VS_WLS,
            "×{:.2f}",
        ),
    ]
    for label, x, limit, fmt in checks:
        if x is None or x > limit:
            out.append(f"{label} {'–' if x is None else fmt.format(x)} > {fmt.format(limit)}")
    for label, x, limit in (
        ("availability at the alert limit", hz["availability_at_alert_limit"], TARGET_AVAIL_AL),
        ("availability over all epochs", hz["availability_all"], TARGET_AVAIL_ALL),
    ):
        if x < limit:
            out.append(f"{label} {100 * x:.1f} % < {100 * limit:.0f} %")
    return out


def _div(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def verdict(row: dict) -> str:
    """Which step costs most: the ratio of consecutive stages' median √(area/π) (the area is the
    steadier figure: the radius along the error vector turns with the error's direction)."""
    st, hz = row["stages"], row["horizon"]
    steps = {
        "the pseudorange bounds (truth's clocks)": st["truth_clocks"].get("disc_median_m"),
        "the unknown clocks": _ratio(st["clocks_q0"], st["truth_clocks"]),
        "the relaxation q": _ratio(st["fix"], st["clocks_q0"]),
        "the product's box cap and budget": _ratio(st["product"], st["fix"]),
    }
    worst = max(
        (k for k in steps if k != "the pseudorange bounds (truth's clocks)" and steps[k]),
        key=lambda k: steps[k],
        default=None,
    )
    base = steps["the pseudorange bounds (truth's clocks)"]
    fix = st["fix"].get("radius_median_m")
    gain = hz["radius_mean_m"] / fix if fix and hz.get("radius_mean_m") else None
    parts = [f"bounds alone √(area/π) {base:.0f} m" if base else "bounds alone: no domain"]
    if worst:
        parts.append(f"largest factor: {worst} ×{steps[worst]:.2f}")
    if gain:
        parts.append(f"horizon mean / fix median ×{gain:.2f}")
    return "; ".join(parts)


def _span(window_s: float | None) -> str:
    return "the drive" if window_s is None else f"its first {window_s:g} s"


def _print_horizon(console, name: str, row: dict, m) -> None:
    """The horizon run's line: width, misses, availability, HPE, cut rounds, the targets."""
    hz = row["horizon"]
    console.print(
        f"{name} horizon (SMHF q = 1, {_span(hz['window_s'])}, C/N0 ≥ {hz['cn0_mask']:g} dB-Hz): radius mean "
        f"{m(hz['radius_mean_m'])}, p95 {m(hz['radius_p95_m'])}; {hz['misses']} misses "
        f"({hz['allowed']} allowed) in {hz['epochs']} epochs; availability {100 * hz['availability']:.1f} % "
        f"after its start, {100 * hz['availability_all']:.1f} % of all epochs, "
        f"{100 * hz['availability_at_alert_limit']:.1f} % at the {ALERT_LIMIT_M:g} m alert limit; "
        f"HPE median {m(hz['hpe_median_m'])} (WLS {m(hz['wls_hpe_median_m'])}; on the WLS's epochs "
        f"{m(hz.get('hpe_median_same_epochs_m'))} against {m(hz.get('wls_hpe_median_same_epochs_m'))}); "
        f"{hz['rounds_cut']} of {hz['rounds']} rounds cut by their {hz['budget_s']:g} s budget; "
        + ("targets met" if row["met"] else "not met: " + "; ".join(row["unmet"]))
    )


def _ratio(a: dict, b: dict) -> float | None:
    x, y = a.get("disc_median_m"), b.get("disc_median_m")
    return x / y if x and y else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--epochs", type=int, default=20, help="epochs sampled over each drive (default 20)")
    ap.add_argument("--window", type=float, help="seconds of each drive for the horizon (default: all)")
    ap.add_argument(
        "--budget", type=float, default=0.4, help="the horizon rounds' budget, s (default 0.4, the live one)"
    )
    ap.add_argument("--drives", default="hong-kong,berlin", help="comma-separated: hong-kong, berlin")
    ap.add_argument(
        "--fixes-only", action="store_true", help="the fix's stages and grids only (minutes), not the horizon"
    )
    ap.add_argument(
        "--horizon-only", action="store_true", help="the horizon only (its rows and the exceedance by C/N0)"
    )
    ap.add_argument(
        "--cn0-mask",
        type=float,
        default=35.0,
        help="satellites under it (dB-Hz) are not used (default 35, the product's)",
    )
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "real-width")
    args = ap.parse_args()
    if args.epochs < 1 or (args.window is not None and args.window <= 0):
        ap.error("--epochs ≥ 1 and --window > 0")
    if args.fixes_only and args.horizon_only:
        ap.error("--fixes-only or --horizon-only, not both")

    console = Console(width=max(Console().width, 160))
    srcs = sources(args.data)
    drives = [d.strip() for d in args.drives.split(",") if d.strip()]
    if unknown := [d for d in drives if d not in DRIVES]:
        ap.error(f"unknown drive(s): {', '.join(unknown)} (hong-kong, berlin)")
    gone = missing(srcs, sorted({*drives, *(DRIVES[d][0] for d in drives)}))
    if gone:
        print(f"real_width: recordings missing under {args.data}: {', '.join(gone)}", file=sys.stderr)
        return 2
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as scratch:
        for name in drives:
            learned = DRIVES[name][0]
            t0 = time.monotonic()
            model = learn(srcs[learned])
            path = Path(scratch) / f"{learned}.toml"
            model.save(path)
            run = drive_run(name, srcs[name], model)
            used = (args.cn0_mask, math.inf)
            exceedance = held_out_exceedance(
                model, srcs[name], risks=[p for p in GRID_P if p in model.risks], cn0_band=used
            )
            by_cn0 = {  # is each band the mask lets in bounded as honestly as the model says?
                (f"{lo:g}–{hi:g}" if math.isfinite(hi) else f"≥ {lo:g}"): held_out_exceedance(
                    model, srcs[name], risks=BAND_P, cn0_band=(lo, hi)
                )
                for lo, hi in CN0_BANDS
            }
            epochs_ok = held_out_epochs(model, srcs[name], 0.01, used)
            if args.horizon_only:
                console.print(f"{name}: the horizon over {_span(args.window)} …" + " " * 20)
                hz = horizon(name, srcs[name], path, args.window, args.out / name, args.budget, args.cn0_mask)
                results[name] = {"model": learned, "horizon": hz, "exceedance_by_cn0": by_cn0}
                results[name]["held_out_epochs"] = epochs_ok
                results[name].update(unmet=unmet(hz), met=not unmet(hz), verdict="", stages={}, spend=[])
                results[name]["seconds"] = round(time.monotonic() - t0, 1)
                continue
            say = lambda msg: console.print(msg, end="\r")  # noqa: E731
            row = take_apart(name, run, model, args.epochs, say, exceedance, args.cn0_mask)
            row["model"] = learned
            row["exceedance_by_cn0"] = by_cn0
            row["held_out_epochs"] = epochs_ok
            if args.fixes_only:
                row["horizon"], row["unmet"], row["met"], row["verdict"] = (
                    None,
                    ["horizon not run"],
                    False,
                    "",
                )
                row["seconds"] = round(time.monotonic() - t0, 1)
                results[name] = row
                continue
            console.print(f"{name}: the horizon over {_span(args.window)} …" + " " * 20)
            row["horizon"] = horizon(
                name, srcs[name], path, args.window, args.out / name, args.budget, args.cn0_mask
            )
            row["seconds"] = round(time.monotonic() - t0, 1)
            row["unmet"] = unmet(row["horizon"])
            row["met"] = not row["unmet"]
            row["verdict"] = verdict(row)
            results[name] = row

    def m(x: float | None) -> str:
        return "–" if x is None else f"{x:.0f} m"

    for name, row in results.items():
        b = Table(title=f"{name} ← model of {row['model']}: held-out exceedance by C/N0 band")
        for c in ("C/N0 (dB-Hz)", *(f"p = {p:g}" for p in BAND_P), "used (mask)"):
            b.add_column(c, justify="right")
        for (lo, _hi), (band, ex) in zip(CN0_BANDS, row["exceedance_by_cn0"].items(), strict=True):
            cells = [f"{100 * ex[f'{p:g}']:.2f} %" + (" > p" if ex[f"{p:g}"] > p else "") for p in BAND_P]
            b.add_row(band, *cells, "yes" if lo >= args.cn0_mask else "no")
        console.print(b)
        _print_epochs(console, name, row["held_out_epochs"])
        if args.horizon_only:
            _print_horizon(console, name, row, m)
            continue
        t = Table(
            title=f"{name} ← model of {row['model']}: the width, constraint by constraint "
            f"({row['epochs']} epochs; fix risk r = {row['fix_risk']:.2g}, median q {row['q_median']})"
        )
        for c in (
            "stage",
            "domains",
            "radius (median)",
            "√(area/π)",
            "larger side",
            "holds the truth",
            "cut",
        ):
            t.add_column(c, justify="right")
        labels = {
            "truth_clocks": "1 truth's clocks, q = 0",
            "clocks_q0": "2 clocks unknown, q = 0",
            "fix": "3 clocks unknown, q (the fix)",
            "product": "3' the fix, the product's cap and budget",
        }
        for k, lab in labels.items():
            s = row["stages"][k]
            if not s["n"]:
                t.add_row(lab, f"0 / {s['of']}", *["–"] * 5)
                continue
            t.add_row(
                lab,
                f"{s['n']} / {s['of']}",
                m(s["radius_median_m"]),
                m(s["disc_median_m"]),
                m(s["side_median_m"]),
                f"{100 * s['containment']:.0f} %",
                f"{100 * s['cut']:.0f} %",
            )
        hz = row["horizon"]
        if hz is not None:
            span = "the drive" if hz["window_s"] is None else f"first {hz['window_s']:g} s"
            t.add_row(
                f"4 horizon (SMHF q = 1), {span}",
                f"{hz['epochs']} (misses {hz['misses']} / {hz['allowed']})",
                f"mean {m(hz['radius_mean_m'])}, p95 {m(hz['radius_p95_m'])}",
                "–",
                "–",
                f"{100 * (1 - hz['misses'] / hz['epochs']):.2f} %" if hz["epochs"] else "–",
                "",
            )
        console.print(t)
        if hz is not None:
            _print_horizon(console, name, row, m)
        sp = Table(
            title=f"{name}: the fix's risk r spent over k per-measurement risks (each r / k, intersected)"
        )
        for c in ("p (k of them)", "domains", "radius (median)", "√(area/π)", "holds the truth", "cut"):
            sp.add_column(c, justify="right")
        for cell in row["spend"]:
            sp.add_row(
                ", ".join(f"{p:g}" for p in cell["p"]),
                f"{cell['n']} / {cell['of']}",
                m(cell.get("radius_median_m")),
                m(cell.get("disc_median_m")),
                f"{100 * cell['containment']:.0f} %" if cell["n"] else "–",
                f"{100 * cell['cut']:.0f} %" if cell["n"] else "–",
            )
        console.print(sp)
        g = Table(
            title=f"{name}: the fix (clocks unknown) against p and q — risk ≤ r = {row['fix_risk']:.2g}?"
        )
        for c in (
            "p",
            "q",
            "domains",
            "radius (median)",
            "√(area/π)",
            "holds the truth",
            "Pr(Bin(m,p)>q) median",
            "held-out p̂",
            "Pr(Bin(m,max(p,p̂))>q) median",
            "≤ r",
        ):
            g.add_column(c, justify="right")
        for cell in row["grid"]:
            rk, hk, ph = cell["risk_median"], cell["honest_risk_median"], cell["held_out_p"]
            g.add_row(
                f"{cell['p']:g}",
                str(cell["q"]),
                f"{cell['n']} / {cell['of']}",
                m(cell.get("radius_median_m")),
                m(cell.get("disc_median_m")),
                f"{100 * cell['containment']:.0f} %" if cell["n"] else "–",
                "–" if rk is None else f"{rk:.2g}",
                "–" if ph is None else f"{100 * ph:.2g} %",
                "–" if hk is None else f"{hk:.2g}",
                "–" if hk is None else ("yes" if hk <= row["fix_risk"] else "no"),
            )
        console.print(g)
        console.print(f"{name}: {row['verdict']}")
    summary = {
        "bench": "real_width",
        "results": {
            k: {
                "model": v["model"],
                "stages_radius_median_m": {s: v["stages"][s].get("radius_median_m") for s in v["stages"]},
                "stages_disc_median_m": {s: v["stages"][s].get("disc_median_m") for s in v["stages"]},
                "spend_disc_median_m": {
                    ",".join(f"{p:g}" for p in c["p"]): c.get("disc_median_m") for c in v["spend"]
                },
                "horizon": v["horizon"],
                "exceedance_by_cn0": v["exceedance_by_cn0"],
                "held_out_epochs": v["held_out_epochs"],
                "verdict": v["verdict"],
                "unmet": v["unmet"],
                "met": v["met"],
            }
            for k, v in results.items()
        },
        "targets": {
            "smhf_radius_mean_m": TARGET_RADIUS_MEAN_M,
            "smhf_radius_p95_m": TARGET_RADIUS_P95_M,
            "availability_at_alert_limit": TARGET_AVAIL_AL,
            "alert_limit_m": ALERT_LIMIT_M,
            "availability_all": TARGET_AVAIL_ALL,
            "hpe_median_vs_wls": TARGET_HPE_VS_WLS,
            "smhf_misses": f"<= the binomial bound at R = {R:g}",
        },
        "met": bool(results) and all(v["met"] for v in results.values()),
    }
    print(json.dumps(summary, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
