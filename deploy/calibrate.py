"""``setloc calibrate``: an error model (:mod:`shared.gnss.error_model`) learned from recordings with truth.

Each source is a RINEX recording (observations, navigation, a truth CSV or a reference point) or a
smartLoc drive (input and truth files); the residuals of all of them are pooled per bin, the
odometry bounds come from the sources with real odometry (smartLoc). The model records every file
it was read from (name, SHA-256) and the rule its bounds follow; :func:`overbound_figure` draws,
per bin, the residuals' empirical tails against the bounds.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.gnss.error_model import (
    DEFAULT_CN0_EDGES,
    DEFAULT_ELEVATION_EDGES,
    DEFAULT_RISKS,
    ErrorModel,
    OdometryModel,
    Residuals,
    Source,
    file_sha256,
    learn_bins,
    learn_odometry,
    run_residuals,
)

RULE = (
    "a bound at risk p leaves out the k residuals of its bin whose one-sided Clopper-Pearson upper "
    "confidence limit (at 'confidence') on the exceedance rate is <= p (the largest such k; the "
    "narrowest interval leaving k out), widened by margin_m on each side; no bound where even k = 0 "
    "is too many"
)

#: the range rates' bounds are widened by this much (m/s) on each side
RATE_MARGIN = 0.05


@dataclass
class CalibrationSource:
    """One recording with truth: ``kind`` ``rinex`` (obs, nav…, truth or reference) or ``smartloc``."""

    kind: str
    obs: Path | None = None
    nav: list[Path] = field(default_factory=list)
    truth: Path | None = None
    reference_ecef: tuple[float, float, float] | None = None
    smartloc: Path | None = None
    systems: tuple[str, ...] = ("G", "C")

    def measurement_files(self) -> list[Path]:
        """The files whose data the model learns from (the ones an evaluation must not reuse)."""
        files = [self.obs if self.kind == "rinex" else self.smartloc, self.truth]
        return [f for f in files if f is not None]

    def check(self) -> None:
        for f in [*self.measurement_files(), *self.nav]:
            if not f.is_file():
                raise ValueError(f"{f} does not exist")
        if self.kind == "rinex" and not self.nav:
            raise ValueError(f"{self.obs}: a RINEX source needs its --nav file(s)")
        if self.truth is None and self.reference_ecef is None:
            raise ValueError(f"{self.obs or self.smartloc}: a source needs --truth (or --reference-ecef)")

    def run(self):  # -> ReceiverRun | SmartLocRun
        if self.kind == "smartloc":
            from sim_feeder.smartloc import read_smartloc

            assert self.smartloc is not None and self.truth is not None
            return read_smartloc(self.smartloc, self.truth)
        from sim_feeder.receiver import ReplaySettings, build_replay

        assert self.obs is not None
        return build_replay(
            ReplaySettings(
                obs=self.obs,
                nav=list(self.nav),
                truth=self.truth,
                reference_ecef=np.array(self.reference_ecef) if self.reference_ecef else None,
                systems=self.systems,
            )
        )


def calibrate(
    sources: Sequence[CalibrationSource],
    risks: Sequence[float] = DEFAULT_RISKS,
    cn0_edges: Sequence[float] = DEFAULT_CN0_EDGES,
    elevation_edges: Sequence[float] = DEFAULT_ELEVATION_EDGES,
    confidence: float = 0.95,
    margin_m: float = 0.5,
    progress=print,
    rate_margin: float = RATE_MARGIN,
) -> tuple[ErrorModel, Residuals]:
    """The model learned from every source, and the pooled residuals (of the ranges); the range
    rates' bounds from the sources with Doppler (:mod:`shared.gnss.range_rate`), widened by
    ``rate_margin`` (m/s) instead of ``margin_m``."""
    from shared.gnss.range_rate import rate_residuals

    parts, recorded, odometry, rate_parts = [], [], [], []
    for src in sources:
        src.check()
        t0 = time.perf_counter()
        run = src.run()
        res = run_residuals(run.epochs, run.truth)
        if not len(res):
            raise ValueError(f"{src.measurement_files()[0]}: no epoch with a true position to learn from")
        parts.append(res)
        rates = rate_residuals(run.epochs, run.truth)
        if len(rates):
            rate_parts.append(rates)
        if src.kind == "smartloc":
            odo = learn_odometry(run.odometry, run.truth)
            if odo is not None:
                odometry.append((src, odo))
        for f in src.measurement_files():
            recorded.append(Source(name=f.name, sha256=file_sha256(f), kind=src.kind, samples=len(res)))
        for f in src.nav:  # inputs too, though not measurements of the drive
            recorded.append(Source(name=f.name, sha256=file_sha256(f), kind="navigation", samples=0))
        with_rates = f", {len(rates)} range rates" if len(rates) else ""
        progress(
            f"{src.measurement_files()[0].name}: {len(res)} residuals{with_rates} "
            f"({time.perf_counter() - t0:.1f} s)"
        )
    pooled = Residuals.concat(parts)
    rate_bins = (
        learn_bins(Residuals.concat(rate_parts), risks, cn0_edges, elevation_edges, confidence, rate_margin)
        if rate_parts
        else []
    )
    model = ErrorModel(
        created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        rule=RULE,
        confidence=confidence,
        margin_m=margin_m,
        risks=sorted(risks, reverse=True),
        sources=recorded,
        bins=learn_bins(pooled, risks, cn0_edges, elevation_edges, confidence, margin_m),
        rates=rate_bins,
        odometry=_widest(odometry),
    )
    return model, pooled


def _widest(found: list) -> OdometryModel | None:
    if not found:
        return None
    models = [m for _, m in found]
    names = ", ".join(s.smartloc.name for s, _ in found)
    return OdometryModel(
        dv_rel=max(m.dv_rel for m in models),
        dv_abs=max(m.dv_abs for m in models),
        dw=max(m.dw for m in models),
        rule=f"{models[0].rule}; from {names}" + ("; the widest of each" if len(models) > 1 else ""),
        samples=sum(m.samples for m in models),
    )


def overbound_figure(model: ErrorModel, res: Residuals, path: Path, system: str = "*") -> Path:
    """Per bin of ``system``: the residuals' empirical tails Pr(e < x) (left) and Pr(e > x) (right),
    log scale, and each bound as a point (bound, risk); a bound overbounds its bin when its point lies
    beyond the tail curve it faces."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bins = [b for b in model.bins if b.system == system and b.n >= 20]
    cols = 4
    rows = max(1, -(-len(bins) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    sysarr = np.array(res.system)
    for ax, b in zip(axes.flat, bins, strict=False):
        sel = (res.cn0 >= b.cn0[0]) & (res.cn0 < b.cn0[1]) & (res.elevation >= b.elevation[0])
        sel &= res.elevation < b.elevation[1]
        if system != "*":
            sel &= sysarr == system
        v = np.sort(res.value[sel])
        n = v.size
        if n:
            ax.semilogy(v, np.arange(1, n + 1) / n, color="tab:blue", lw=1, label="Pr(e ≤ x)")
            ax.semilogy(v, 1.0 - np.arange(0, n) / n, color="tab:orange", lw=1, label="Pr(e ≥ x)")
        ax.scatter(b.lower, b.risk, marker="<", color="tab:blue", s=14, label="lower bound @ risk")
        ax.scatter(b.upper, b.risk, marker=">", color="tab:orange", s=14, label="upper bound @ risk")
        c0, c1 = b.cn0
        e0, e1 = b.elevation
        ax.set_title(f"C/N0 [{c0:g}, {c1:g}) · el [{e0:g}, {e1:g})° · n={b.n}", fontsize=8)
        ax.set_ylim(max(1.0 / max(n, 1) / 2, 1e-4), 1.0)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("residual (m)", fontsize=7)
    for ax in list(axes.flat)[len(bins) :]:
        ax.axis("off")
    if bins:
        axes.flat[0].legend(fontsize=6)
    fig.suptitle(f"Overbounding ({system}): empirical tails against the learned bounds", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
