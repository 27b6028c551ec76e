"""``setloc report RUN_DIR``: Table I, the integrity figures and the paper's plots of a recorded run.

Reads every run log of the folder (:mod:`shared.protocol.runlog`), groups the poses by estimator — ``pose``
by the ``q`` its messages carry (``smhf_q0``, ``smhf_q1``), ``cpf/pose`` as ``cpf`` — and compares
each with the ``truth`` stream at the same data times. Writes ``summary.json``, ``report.md`` and the
figures (PNG) into the folder.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.estimators.cpf import CpfConfig
from shared.estimators.horizon import RobustConfig
from shared.integrity.metrics import Series, series, table_one
from shared.integrity.risk import misses_allowed
from shared.integrity.roads import identification
from shared.map.segments import RoadNetwork
from shared.protocol.messages import Fix, Odometry, PoseDomain, Truth
from shared.protocol.runlog import RunLog, read_map, read_run

Array = np.ndarray
REPORT_STREAMS = {
    "pose",
    "pose/robust",
    "cpf/pose",
    "wls/pose",
    "fix",
    "fix/noprior",
    "truth",
    "odom",
}  # what the report reads
ORDER = ("smhf_q0", "smhf_q1", "smhf_q2", "smhf_q3", "cpf", "wls")
LABELS = {"cpf": "CPF", "wls": "WLS"}
GAUSSIAN = ("cpf", "wls")  # estimators whose domain is a ±k·σ ellipse


def label(name: str) -> str:
    return LABELS.get(name) or (
        f"SMHF (q={name.removeprefix('smhf_q')})" if name.startswith("smhf_q") else name
    )


class ReportError(ValueError):
    """A run folder that holds nothing to report on."""


@dataclass
class Estimator:
    name: str
    poses: list[tuple[float, PoseDomain]] = field(default_factory=list)
    robust: list[tuple[float, PoseDomain]] = field(default_factory=list)
    fixes: list[Fix] = field(default_factory=list)


def _truth_table(run: RunLog) -> tuple[Array, Array]:
    tr = [m for _, m in run.stream("truth") if isinstance(m, Truth)]
    if not tr:
        raise ReportError(f"{run.folder}: the run has no truth stream: nothing to compare the poses with")
    tr.sort(key=lambda m: m.t)
    t = np.array([m.t for m in tr])
    xyz = np.array([[m.e, m.n, m.heading, m.u] for m in tr])
    return t, xyz


def truth_at(t_truth: Array, truth: Array, t: Array) -> Array:
    """Truth (e, n, ψ) at times ``t``, linearly interpolated (the heading unwrapped)."""
    psi = np.unwrap(truth[:, 2])
    return np.stack(
        [np.interp(t, t_truth, truth[:, 0]), np.interp(t, t_truth, truth[:, 1]), np.interp(t, t_truth, psi)],
        axis=-1,
    )


def _q_of_log(origin: str) -> int | None:
    """The q of an evaluation's SMHF log (``smhf_q1.msgpack``), None for any other log."""
    q = origin.removeprefix("smhf_q")
    return int(q) if q != origin and q.isdigit() else None


def estimators(run: RunLog) -> dict[str, Estimator]:
    """Poses, robust rounds and fixes of each estimator of the run."""
    by_q: dict[int | None, Estimator] = {}
    cpf = Estimator("cpf")
    for stream in ("pose", "pose/robust"):
        for tw, m, origin in run.stream_with_origin(stream):
            assert isinstance(m, PoseDomain)
            # a predictor says q only once it has a robust estimate: an evaluation's log says it
            q = m.q if m.q is not None else _q_of_log(origin)
            est = by_q.setdefault(q, Estimator(f"smhf_q{q}"))
            (est.poses if stream == "pose" else est.robust).append((tw, m))
    for tw, m in run.stream("cpf/pose"):
        assert isinstance(m, PoseDomain)
        cpf.poses.append((tw, m))
    # a live predictor's first poses (before its first robust estimate) join the run's only q
    if None in by_q:
        loose = by_q.pop(None)
        if len(by_q) == 1:
            (only,) = by_q.values()
            only.poses = sorted(loose.poses + only.poses, key=lambda x: (x[1].t, x[0]))
            only.robust = sorted(loose.robust + only.robust, key=lambda x: (x[1].t, x[0]))
        elif not by_q:
            q = RobustConfig().q if run.info.get("q") is None else run.info["q"]
            loose.name = f"smhf_q{q}"
            by_q[q] = loose
    out = {e.name: e for e in by_q.values() if e.poses}
    if cpf.poses:
        out["cpf"] = cpf
    wls = Estimator("wls", poses=[(tw, m) for tw, m in run.stream("wls/pose") if isinstance(m, PoseDomain)])
    if wls.poses:
        out["wls"] = wls
    fixes = [m for _, m in run.stream("fix") if isinstance(m, Fix)]
    for e in out.values():
        e.fixes = fixes
    return dict(sorted(out.items(), key=lambda kv: ORDER.index(kv[0]) if kv[0] in ORDER else 99))


def latency_ms(run: RunLog, poses: list[tuple[float, PoseDomain]]) -> dict[str, float] | None:
    """Odometry sample received → pose received (both at the recorder), p50 and p99, in ms."""
    if run.info.get("kind") != "realtime":
        return None
    odo = {m.t: tw for tw, m in run.stream("odom") if isinstance(m, Odometry)}
    lat = np.array([tw - odo[p.t] for tw, p in poses if p.t in odo]) * 1e3
    if not lat.size:
        return None
    return {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "n": int(lat.size)}


def positioner_figures(
    fixes: list[Fix], t_truth: Array, truth_enu: Array, tolerance_m: float = 0.0, dims: int = 2
) -> dict[str, Any]:
    """Fix availability (share of epochs with a domain: ``ok``, or stopped by its budget — coarser,
    still guaranteed), containment (share of those whose hull holds the truth in (e, n), or in
    (e, n, u) with ``dims`` 3, the hull grown by the truth's own ``tolerance_m``) and the median of
    the larger horizontal hull width (and the median widths per axis)."""
    ok = [f for f in fixes if f.status in ("ok", "timeout") and f.hull is not None]
    if not fixes:
        return {"epochs": 0, "fix_availability": 0.0, "fix_containment": None, "fix_box_width_median_m": None}
    inside, width, widths = [], [], []
    for f in ok:
        h = np.asarray(f.hull).reshape(3, 2)
        tru = np.array([np.interp(f.t, t_truth, truth_enu[:, a]) for a in range(truth_enu.shape[1])])
        d = min(dims, tru.size)
        inside.append(
            bool(np.all(h[:d, 0] - tolerance_m <= tru[:d]) and np.all(tru[:d] <= h[:d, 1] + tolerance_m))
        )
        width.append(max(h[0, 1] - h[0, 0], h[1, 1] - h[1, 0]))
        widths.append(h[:, 1] - h[:, 0])
    counts: dict[str, int] = {}
    for f in fixes:
        counts[f.status] = counts.get(f.status, 0) + 1
    return {
        "epochs": len(fixes),
        "risk": float(fixes[0].risk),
        "fix_availability": len(ok) / len(fixes),
        "fix_containment": float(np.mean(inside)) if ok else None,
        "fix_misses": int(len(ok) - np.sum(inside)),
        "fix_box_width_median_m": float(np.median(width)) if ok else None,
        "fix_box_widths_median_m": [float(x) for x in np.median(widths, axis=0)] if ok else None,
        "status": dict(sorted(counts.items())),
    }


def _positioner(fixes: list[Fix], t_truth: Array, truth_enu: Array) -> tuple[dict, dict]:
    """The positioner's figures: for the fixes of the default configuration's risk (or the most
    numerous), and per risk (an offline run with several q solves every epoch once per q)."""
    by_risk: dict[float, list[Fix]] = {}
    for f in fixes:
        by_risk.setdefault(round(f.risk, 12), []).append(f)
    per = {f"{r:.3g}": positioner_figures(fs, t_truth, truth_enu) for r, fs in sorted(by_risk.items())}
    if not by_risk:
        return positioner_figures([], t_truth, truth_enu), {}
    default = round(RobustConfig().r, 12)
    pick = default if default in by_risk else max(by_risk, key=lambda r: (len(by_risk[r]), r))
    return positioner_figures(by_risk[pick], t_truth, truth_enu), per


def _deadlines(e: Estimator, budget_ms: float, realtime: bool) -> dict[str, int | None]:
    """Robust rounds: how many, stopped by their budget, empty; in a real-time run, how many took
    longer than the round budget (offline, no deadline applies)."""
    rounds = [p for _, p in e.robust]
    return {
        "robust_rounds": len(rounds),
        "rounds_timed_out": sum(p.timed_out for p in rounds),
        "deadline_misses": sum(p.compute_ms > budget_ms for p in rounds) if realtime else None,
        "rounds_empty": sum(not p.boxes.shape[0] for p in rounds),
    }


def hpe_on_epochs_of(s: Series, ref: Series, within_s: float = 0.1) -> dict[str, Any]:
    """The HPE medians of ``s`` and of the baseline ``ref`` on the baseline's epochs with an answer,
    each against the estimate of ``s`` in force then (its latest at or before that data time, at
    most ``within_s`` older; a receiver's epochs and the odometry's need not share a clock):
    ``same_epochs``, ``hpe_median_same_epochs_m``, ``wls_hpe_median_same_epochs_m`` (None without
    a common epoch)."""
    order = np.argsort(s.t, kind="stable")
    t, hpe = s.t[order], s.hpe[order]
    pairs = []
    for tr, h in zip(ref.t, ref.hpe, strict=True):
        i = int(np.searchsorted(t, tr + 1e-9, side="right")) - 1  # (a float's width of slack)
        if np.isfinite(h) and i >= 0 and tr - t[i] <= within_s and np.isfinite(hpe[i]):
            pairs.append((hpe[i], h))
    both = np.array(pairs).reshape(-1, 2)
    return {
        "same_epochs": int(both.shape[0]),
        "hpe_median_same_epochs_m": float(np.median(both[:, 0])) if both.size else None,
        "wls_hpe_median_same_epochs_m": float(np.median(both[:, 1])) if both.size else None,
    }


def build_summary(run: RunLog, alert_limit: float) -> tuple[dict[str, Any], dict[str, Series], dict]:
    t_truth, truth = _truth_table(run)
    ests = estimators(run)
    static = sorted({o for o in run.origins if o.startswith("positioner_q")})
    if not ests and not static:
        raise ReportError(f"{run.folder}: the run has no pose stream (pose or cpf/pose) to report on")
    cpf_k = run.info.get("cpf_k_sigma", CpfConfig().k_sigma)
    budget_ms = 1e3 * float(run.info.get("budget_s", RobustConfig().budget_s))
    summary: dict[str, Any] = {
        "scenario": run.info.get("scenario"),
        "kind": run.info.get("kind", "unknown"),
        "duration_s": float(t_truth[-1] - t_truth[0]),
        "alert_limit_m": alert_limit,
    }
    all_series: dict[str, Series] = {}
    epochs = 0
    for name, e in ests.items():
        tt = truth_at(t_truth, truth, np.array([p.t for _, p in e.poses]))
        s = series(name, e.poses, tt, gaussian_k=cpf_k if name in GAUSSIAN else None)
        all_series[name] = s
        fig = table_one(s, alert_limit)
        fig["latency_ms"] = latency_ms(run, e.poses)
        if name not in GAUSSIAN:
            fig.update(_deadlines(e, budget_ms, realtime=summary["kind"] == "realtime"))
        summary[name] = fig
        epochs = max(epochs, len(e.poses))
    summary["epochs"] = epochs
    if "wls" in all_series:  # each point estimate against the baseline where the baseline has one
        for name, s in all_series.items():
            if name != "wls":
                summary[name].update(hpe_on_epochs_of(s, all_series["wls"]))
    if ests:
        fixes = next(iter(ests.values())).fixes
        summary["positioner"], summary["positioner_by_risk"] = _positioner(
            fixes, t_truth, np.column_stack([truth[:, 0], truth[:, 1]])
        )
    tol = float(run.info.get("reference_tolerance_m", 0.0))
    for origin in static:  # a static station: the positioner's boxes against the point, in 3D
        fixes = [m for _, m in run.stream("fix", origin=origin) if isinstance(m, Fix)]
        enu = np.column_stack([truth[:, 0], truth[:, 1], truth[:, 3]])
        summary[origin] = positioner_figures(fixes, t_truth, enu, tolerance_m=tol, dims=3)
        with_domain = sum(f.status in ("ok", "timeout") and f.hull is not None for f in fixes)
        risk = summary[origin].get("risk")
        summary[origin]["misses_allowed_at_risk"] = misses_allowed(with_domain, risk) if risk else 0
    noprior = [m for _, m in run.stream("fix/noprior") if isinstance(m, Fix)]
    if noprior:  # the positioner without the pose prior, the prior's effect on containment
        summary["positioner_noprior"], _ = _positioner(
            noprior, t_truth, np.column_stack([truth[:, 0], truth[:, 1]])
        )
    model = run.info.get("error_model")
    if model is not None:
        summary["error_model"] = model
        summary["self_evaluation"] = bool(model.get("self_evaluation"))
    if static and "positioner" not in summary:
        summary["positioner"] = summary[static[0]]
        summary["epochs"] = summary[static[0]]["epochs"]
    roads = _road_network(run)
    if roads is not None:
        summary["roads"] = {
            name: identification(
                roads,
                [p for _, p in e.poses],
                truth_at(t_truth, truth, np.array([p.t for _, p in e.poses]))[:, :2],
            )
            for name, e in ests.items()
            if name not in GAUSSIAN
        }
        summary["roads_segments"] = len(roads)
    faults = run.info.get("faults")
    if faults:
        summary["faults"] = {"notes": faults.get("notes", [])}
        summary["faults"].update({name: fault_figures(s, faults) for name, s in all_series.items()})
    summary["skipped_records"] = run.skipped
    return summary, all_series, ests


def fault_figures(s: Series, faults: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """An estimator's figures around injected faults (``run.json``'s ``faults``): in the range errors'
    windows (its domains must still hold the truth) and after the last outage (they must come back)."""
    from sim_feeder.faults import FaultPlan, after, during_bias

    plan, t0 = FaultPlan.model_validate(faults["plan"]), float(faults["t0"])
    out = {}
    for key, sel in (("during_bias", during_bias(s.t, t0, plan)), ("after_outage", after(s.t, t0, plan))):
        if (key == "during_bias" and not plan.biases) or (key == "after_outage" and not plan.outages):
            continue
        ok = s.available[sel]
        misses = int(np.sum(ok & ~s.inside[sel]))
        risk = float(np.max(s.R[sel][ok])) if ok.any() else 1.0
        out[key] = {
            "epochs": int(sel.sum()),
            "availability": float(ok.mean()) if ok.size else 0.0,
            "misses": misses,
            "misses_allowed_at_risk": misses_allowed(int(ok.sum()), min(risk, 1.0)) if ok.any() else 0,
        }
    return out


def faults_markdown(summary: dict[str, Any]) -> list[str]:
    """The injected faults and each estimator's figures around them."""
    f = summary["faults"]
    lines = ["", "## Injected faults", "", *[f"- {n.removeprefix('fault: ')}" for n in f["notes"]], ""]
    lines += ["| estimator | window | epochs | availability | misses (allowed) |", "|---|---|---|---|---|"]
    for name, figs in f.items():
        if name == "notes":
            continue
        for key, g in figs.items():
            lines.append(
                f"| {label(name)} | {key.replace('_', ' ')} | {g['epochs']} "
                f"| {_fmt(g['availability'], pct=True)} | {g['misses']} ({g['misses_allowed_at_risk']}) |"
            )
    return lines


def _road_network(run: RunLog) -> RoadNetwork | None:
    """The road segments of the run's map (kept in its folder), None without them."""
    msg = read_map(run.folder)
    return RoadNetwork.from_map_data(msg) if msg is not None else None


def _fmt(x: Any, unit: str = "", pct: bool = False) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if pct:
        return f"{100 * x:.2f} %"
    return f"{x:.2f}{unit}"


def table_markdown(summary: dict[str, Any]) -> str:
    """Table I (and the integrity rows) as a Markdown table."""
    names = [k for k in ORDER if k in summary] + [
        k for k, v in summary.items() if k not in ORDER and isinstance(v, dict) and "hpe_mean_m" in v
    ]
    rows = [
        ("Mean HPE", lambda f: _fmt(f["hpe_mean_m"], " m")),
        ("Median HPE", lambda f: _fmt(f["hpe_median_m"], " m")),
        ("95th percentile HPE", lambda f: _fmt(f["hpe_p95_m"], " m")),
        ("Max HPE", lambda f: _fmt(f["hpe_max_m"], " m")),
        ("Consistency (truth in domain)", lambda f: _fmt(f["consistency"], pct=True)),
        ("Miss rate, 99 % upper bound", lambda f: _fmt(f["miss_rate_upper99"], pct=True)),
        ("Stated risk", lambda f: f"{f['stated_risk']:.3g}"),
        ("Availability", lambda f: _fmt(f["availability"], pct=True)),
        ("Mean confidence radius", lambda f: _fmt(f["conf_radius_mean_m"], " m")),
        ("95th pct confidence radius", lambda f: _fmt(f["conf_radius_p95_m"], " m")),
        (
            "Latency p50 / p99",
            lambda f: (
                "–"
                if not f.get("latency_ms")
                else f"{f['latency_ms']['p50']:.1f} / {f['latency_ms']['p99']:.1f} ms"
            ),
        ),
        ("Deadline misses", lambda f: "–" if f.get("deadline_misses") is None else str(f["deadline_misses"])),
        ("Epochs (after init.)", lambda f: str(f["epochs"])),
    ]
    if not names:
        return positioner_markdown(summary)
    head = "| | " + " | ".join(label(n) for n in names) + " |"
    sep = "|---|" + "---:|" * len(names)
    body = [f"| {r} | " + " | ".join(fn(summary[n]) for n in names) + " |" for r, fn in rows]
    return "\n".join([head, sep, *body])


def positioner_markdown(summary: dict[str, Any]) -> str:
    """The positioner's figures of a static station, one column per q."""
    names = sorted(k for k in summary if k.startswith("positioner_q"))
    rows = [
        ("Epochs", lambda f: str(f["epochs"])),
        ("Position risk r", lambda f: f"{f['risk']:.3g}"),
        ("Epochs with a domain", lambda f: _fmt(f["fix_availability"], pct=True)),
        (
            "Domains missing the reference",
            lambda f: f"{f['fix_misses']} (allowed {f['misses_allowed_at_risk']})",
        ),
        ("Containment", lambda f: _fmt(f["fix_containment"], pct=True)),
        (
            "Median box e × n × u",
            lambda f: (
                "–"
                if not f["fix_box_widths_median_m"]
                else " × ".join(f"{w:.1f}" for w in f["fix_box_widths_median_m"]) + " m"
            ),
        ),
    ]
    head = "| | " + " | ".join(f"positioner (q={n.removeprefix('positioner_q')})" for n in names) + " |"
    sep = "|---|" + "---:|" * len(names)
    body = [f"| {r} | " + " | ".join(fn(summary[n]) for n in names) + " |" for r, fn in rows]
    return "\n".join([head, sep, *body])


def write_report(folder: str | Path, alert_limit: float = 10.0, figures: bool = True) -> dict[str, Any]:
    """Read the run folder, write ``summary.json``, ``report.md`` and the figures; the summary."""
    from deploy import figures as figs

    folder = Path(folder)
    run = read_run(folder, streams=REPORT_STREAMS)
    summary, all_series, ests = build_summary(run, alert_limit)
    pngs: list[str] = []
    if figures:
        pngs = figs.draw_all(folder, run, summary, all_series, ests)
    summary["figures"] = pngs
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (folder / "report.md").write_text(report_markdown(summary, run))
    return summary


def roads_markdown(summary: dict[str, Any]) -> str:
    """The road identification table: the segments each pose domain touches (the map has
    ``roads_segments``), against the segments under the truth."""
    rows = summary["roads"]
    names = [n for n in ORDER if n in rows] + [n for n in rows if n not in ORDER]
    head = "| | " + " | ".join(label(n) for n in names) + " |"
    lines = [
        f"The road segments (of {summary.get('roads_segments', '?')}) each claimed pose domain touches; "
        "the set must hold the segments under the truth with the pose's risk R.",
        "",
        head,
        "|---|" + "---:|" * len(names),
    ]
    spec = [
        ("Unique answer (one segment)", "unique_share", True),
        ("Segments in the set, mean / p95", None, False),
        ("Truth's segments in the set", "true_in_set_share", True),
        ("Misses / binomial allowance at R", None, False),
        ("Epochs with the truth off the map", "truth_off_map", False),
        ("Epochs flagged off_map", "flagged_off_map", False),
    ]
    for title, key, pct in spec:
        cells = []
        for n in names:
            r = rows[n]
            if not r.get("epochs"):
                cells.append("–")
            elif title.startswith("Segments"):
                cells.append(f"{r['segments_mean']:.2f} / {r['segments_p95']:.0f}")
            elif title.startswith("Misses"):
                cells.append(f"{r['misses']} / {r['misses_allowed_at_risk']}")
            else:
                cells.append(_fmt(r.get(key), pct=pct) if pct else str(r.get(key)))
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_markdown(summary: dict[str, Any], run: RunLog) -> str:
    p = summary["positioner"]
    lines = [f"# setloc run report — {summary.get('scenario') or run.folder.name}", ""]
    model = summary.get("error_model")
    if summary.get("self_evaluation"):
        lines += [
            "> **SELF-EVALUATION — these figures do not show integrity.** The error model was learned "
            "from the data evaluated here (" + ", ".join(s["name"] for s in model.get("sources", [])) + "); "
            "judge a model on other data.",
            "",
        ]
    if model is not None:
        lines += [f"Error model: `{model.get('name')}`, {model.get('describe')}.", ""]
    lines += [
        f"{summary['kind']} run, {summary['duration_s']:.0f} s of data, {summary['epochs']} pose epochs; "
        f"alert limit {summary['alert_limit_m']:g} m. HPE: horizontal position error of the point estimate "
        "(the domain's volume-weighted centre; the CPF's mean). Consistency: share of epochs after "
        "initialization whose confidence domain holds the truth (SMHF: the boxes; CPF: the ±3.29σ "
        "ellipse). Epochs at the odometry rate are strongly correlated: the miss-rate bound assumes "
        "independence and is optimistic.",
        "",
        "## Table I",
        "",
        table_markdown(summary),
        "",
        "## Positioner (tightly coupled GPS – map fixes)",
        "",
        f"- fixes `ok` in {_fmt(p['fix_availability'], pct=True)} of {p['epochs']} epochs; "
        f"the hull holds the truth in {_fmt(p['fix_containment'], pct=True)} of them "
        f"(risk r = {p.get('risk', float('nan')):.3g}); "
        f"median hull width {_fmt(p['fix_box_width_median_m'], ' m')}",
    ]
    if summary.get("positioner_noprior"):
        n = summary["positioner_noprior"]
        lines.append(
            f"- without the pose prior: `ok` in {_fmt(n['fix_availability'], pct=True)}, containment "
            f"{_fmt(n['fix_containment'], pct=True)} ({n['fix_misses']} misses), median hull width "
            f"{_fmt(n['fix_box_width_median_m'], ' m')}"
        )
    for r, f in summary.get("positioner_by_risk", {}).items():
        lines.append(
            f"- at r = {r}: ok {_fmt(f['fix_availability'], pct=True)}, containment "
            f"{_fmt(f['fix_containment'], pct=True)}, median width {_fmt(f['fix_box_width_median_m'], ' m')}"
        )
    if summary.get("faults"):
        lines += faults_markdown(summary)
    if summary.get("roads"):
        lines += ["", "## Road identification", "", roads_markdown(summary)]
    if run.info.get("settings"):
        lines += ["", "## Settings", "", "```json", json.dumps(run.info["settings"], indent=2), "```"]
    if summary["figures"]:
        lines += ["", "## Figures", ""]
        lines += [f"![{Path(f).stem}]({f})" for f in summary["figures"]]
    if summary.get("skipped_records"):
        lines += ["", f"{summary['skipped_records']} invalid records were skipped ({run.first_skip})."]
    return "\n".join(lines) + "\n"
