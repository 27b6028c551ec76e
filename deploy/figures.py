"""The report's figures, after the paper's: trajectory and domains (Figs. 16–17), errors and bounds
over time (18–19), error vs confidence radius (20, 22), error CDF (21), integrity plots (23–24)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import PatchCollection, PolyCollection
from matplotlib.patches import Rectangle

from shared.integrity.metrics import Series
from shared.protocol.runlog import RunLog

COLORS = {"smhf_q0": "tab:blue", "smhf_q1": "tab:purple", "cpf": "tab:green"}


def _label(name: str) -> str:
    from deploy.report import label

    return label(name)


def _footprint(scenario: str | None) -> np.ndarray | None:
    """The scenario's drivable triangles (F, 3, 2), rebuilt from its seed (None when unknown)."""
    if not scenario:
        return None
    try:
        from sim_feeder.city import build_city
        from sim_feeder.scenario import load_scenario

        scn = load_scenario(scenario)
        city = build_city(scn.city, scn.seed)
    except Exception:  # a report must not fail for want of a background
        return None
    return np.asarray(city.drivable.vertices)[np.asarray(city.drivable.faces)][:, :, :2]


def _road(ax: Any, tri: np.ndarray | None) -> None:
    if tri is not None:
        ax.add_collection(PolyCollection(tri, facecolors="0.88", edgecolors="none", zorder=0))


def _save(fig: Any, folder: Path, name: str, out: list[str]) -> None:
    fig.tight_layout()
    fig.savefig(folder / name, dpi=110)
    plt.close(fig)
    out.append(name)


def trajectory(folder: Path, run: RunLog, series: dict[str, Series], ests: dict, out: list[str]) -> None:
    """Fig. 16 (estimated trajectories over the truth) and Fig. 17 (the subpaving at two epochs)."""
    tri = _footprint(run.info.get("scenario"))
    truth = [(m.t, m.e, m.n) for _, m in run.stream("truth")]
    tr = np.array(truth)
    fig, ax = plt.subplots(figsize=(8, 6))
    _road(ax, tri)
    ax.plot(tr[:, 1], tr[:, 2], color="red", lw=0.8, label="ground truth", zorder=3)
    for name, s in series.items():
        pts = s.err + np.column_stack(
            [np.interp(s.t, tr[:, 0], tr[:, 1]), np.interp(s.t, tr[:, 0], tr[:, 2])]
        )
        ax.plot(
            pts[:, 0],
            pts[:, 1],
            lw=1.6 if name != "cpf" else 1.0,
            alpha=0.8,
            color=COLORS.get(name),
            label=_label(name),
            zorder=2,
        )
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("Trajectory: point estimates and ground truth (Fig. 16)")
    ax.legend(loc="best", fontsize=8)
    _save(fig, folder, "fig16_trajectory.png", out)

    smhf = next((e for n, e in ests.items() if n != "cpf" and e.robust), None)
    if smhf is None:
        return
    rounds = [p for _, p in smhf.robust if p.boxes.shape[0]]
    risks = [f.risk for f in smhf.fixes if f.status == "ok"]
    smhf_risk = max(set(risks), key=risks.count) if risks else None
    if not rounds:
        return
    picks = [rounds[0], rounds[len(rounds) // 2]]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    fixes = {f.t: f for f in smhf.fixes if f.status == "ok" and f.hull is not None and f.risk == smhf_risk}
    for ax, p, tag in zip(axes, picks, ("a", "b"), strict=True):
        b = p.boxes.reshape(-1, 3, 2)
        _road(ax, tri)
        rects = [Rectangle((x[0, 0], x[1, 0]), x[0, 1] - x[0, 0], x[1, 1] - x[1, 0]) for x in b]
        ax.add_collection(PatchCollection(rects, facecolor="none", edgecolor="tab:blue", lw=0.6, zorder=2))
        e = np.interp(p.t, tr[:, 0], tr[:, 1])
        n = np.interp(p.t, tr[:, 0], tr[:, 2])
        ax.plot([e], [n], "r+", ms=12, mew=2, zorder=4, label="truth")
        lo, hi = b[:, :2, 0].min(axis=0), b[:, :2, 1].max(axis=0)
        # the position history: the last o ok fixes up to the round (thin grey), outliers in orange
        hist = [f for t, f in sorted(fixes.items()) if t <= p.t][-(p.o or 10) :]
        for f in hist:
            h = np.asarray(f.hull).reshape(3, 2)
            wrong = f.t in p.outlier_t or f.t in p.dropped_t
            ax.add_patch(
                Rectangle(
                    (h[0, 0], h[1, 0]),
                    h[0, 1] - h[0, 0],
                    h[1, 1] - h[1, 0],
                    fill=False,
                    ec="orange" if wrong else "0.4",
                    lw=1.0 if wrong else 0.5,
                    zorder=3,
                )
            )
            lo, hi = np.minimum(lo, h[:2, 0]), np.maximum(hi, h[:2, 1])
        span = max(hi - lo) + 10.0
        c = 0.5 * (lo + hi)
        ax.set_xlim(c[0] - span / 2, c[0] + span / 2)
        ax.set_ylim(c[1] - span / 2, c[1] + span / 2)
        ax.set_aspect("equal")
        psi = b[:, 2]
        ax.set_title(
            f"({tag}) t = {p.t:.1f} s: {b.shape[0]} boxes, ψ ∈ [{np.degrees(psi[:, 0].min()):.0f}°, "
            f"{np.degrees(psi[:, 1].max()):.0f}°]",
            fontsize=9,
        )
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"Solution subpaving of {_label(smhf.name)} at two epochs (Fig. 17)")
    _save(fig, folder, "fig17_domains.png", out)


def errors(folder: Path, s: Series, out: list[str]) -> None:
    """Figs. 18–19: east and north errors of the estimate and the domain's bounds, both relative to
    the truth (the zero line); pink where the truth is outside the bounds."""
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for a, (ax, axis) in enumerate(zip(axes, ("east", "north"), strict=True)):
        ax.fill_between(s.t, s.lo[:, a], s.hi[:, a], color="0.75", lw=0, label="confidence bounds")
        ax.plot(s.t, s.err[:, a], color="tab:blue", lw=0.7, label="estimate error")
        bad = s.available & ((s.lo[:, a] > 0) | (s.hi[:, a] < 0))
        if bad.any():
            ymin, ymax = np.nanmin(s.lo[:, a]), np.nanmax(s.hi[:, a])
            ax.fill_between(s.t, ymin, ymax, where=bad, color="pink", alpha=0.6, lw=0, label="inconsistent")
        ax.axhline(0, color="k", lw=0.4)
        ax.set_ylabel(f"{axis} error (m)")
        lim = (
            np.nanpercentile(np.abs(np.concatenate([s.lo[:, a], s.hi[:, a]])), 99) if s.available.any() else 1
        )
        ax.set_ylim(-1.2 * lim, 1.2 * lim)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{_label(s.name)}: position error and confidence bounds (Figs. 18–19)")
    _save(fig, folder, f"fig18_errors_{s.name}.png", out)


def radius(folder: Path, s: Series, out: list[str]) -> None:
    """Figs. 20, 22: 2D position error (black) and the confidence radius along it (grey)."""
    fig, ax = plt.subplots(figsize=(10, 3.5))
    ax.fill_between(s.t, 0, np.nan_to_num(s.radius), color="0.75", lw=0, label="confidence radius")
    ax.plot(s.t, s.hpe, color="k", lw=0.7, label="horizontal error")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("m")
    ax.set_title(f"{_label(s.name)}: error and confidence radius along it (Figs. 20, 22)")
    ax.legend(loc="upper right", fontsize=8)
    _save(fig, folder, f"fig20_radius_{s.name}.png", out)


def cdf(folder: Path, series: dict[str, Series], out: list[str]) -> None:
    """Fig. 21: cumulative distribution of the horizontal error."""
    fig, ax = plt.subplots(figsize=(6, 4))
    right = 0.0
    for name, s in series.items():
        h = np.sort(s.hpe[s.available])
        if h.size:
            ax.plot(h, np.arange(1, h.size + 1) / h.size, color=COLORS.get(name), label=_label(name))
            right = max(right, float(np.percentile(h, 99)))
    if right > 0:
        ax.set_xlim(0, 1.5 * right)  # the tails beyond: the max HPE of Table I
    ax.set_xlabel("horizontal position error (m)")
    ax.set_ylabel("share of epochs")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("Error CDF (Fig. 21)")
    _save(fig, folder, "fig21_cdf.png", out)


def integrity(folder: Path, s: Series, alert_limit: float, out: list[str]) -> None:
    """Figs. 23–24: the protection level against the actual error, the bisector and the alert limit
    (a Stanford diagram: below the bisector the bound was misleading)."""
    ok = s.available & np.isfinite(s.hpl)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    if ok.any():
        top = max(float(np.nanpercentile(s.hpl[ok], 99.5)), float(s.hpe[ok].max()), alert_limit) * 1.1
        hb = ax.hexbin(
            s.hpe[ok], s.hpl[ok], gridsize=60, extent=(0, top, 0, top), bins="log", mincnt=1, cmap="viridis"
        )
        fig.colorbar(hb, ax=ax, label="epochs")
        ax.plot([0, top], [0, top], "k-", lw=0.8, label="bisector")
        ax.axhline(alert_limit, color="r", ls="--", lw=0.8, label=f"alert limit {alert_limit:g} m")
        ax.axvline(alert_limit, color="r", ls=":", lw=0.6)
        ax.set_xlim(0, top)
        ax.set_ylim(0, top)
    bad = int(np.sum(s.hpe[ok] > s.hpl[ok]))
    ax.set_xlabel("horizontal position error (m)")
    ax.set_ylabel("horizontal protection level (m)")
    ax.set_title(
        f"Integrity: {_label(s.name)} (Figs. 23–24)\nbelow the bisector: {bad} / {int(ok.sum())}",
        fontsize=10,
    )
    ax.legend(loc="center right", fontsize=8)
    _save(fig, folder, f"fig23_integrity_{s.name}.png", out)


def draw_all(folder: Path, run: RunLog, summary: dict, series: dict[str, Series], ests: dict) -> list[str]:
    out: list[str] = []
    if not series:
        return out  # a static station: the positioner's table says it all
    trajectory(folder, run, series, ests, out)
    for s in series.values():
        errors(folder, s, out)
        radius(folder, s, out)
    cdf(folder, series, out)
    for s in series.values():
        integrity(folder, s, summary["alert_limit_m"], out)
    return out
