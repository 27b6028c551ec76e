"""The real recordings of ``../shared/data`` as calibration sources, and the drives as the
evaluation builds them (a height plane; Hong Kong's odometry from its truth), for the real-data
benchmarks. Each drive is evaluated with the model learned from the other."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from deploy.calibrate import CalibrationSource, calibrate
from shared.gnss.error_model import ErrorModel, Residuals, outliers_at_best_clock, run_residuals
from shared.integrity.risk import pose_risk

STATIONS = {
    "0759": (-3976219.5082, 3382372.5671, 3652512.9849),
    "3040": (-3978242.4348, 3382841.1715, 3649902.7667),
}

#: the drives: (evaluated, model learned from, the height plane (H, DH) of its evaluation)
DRIVES = {"hong-kong": ("berlin", (3.0, 6.0)), "berlin": ("hong-kong", (0.0, 5.0))}


def sources(data: Path) -> dict[str, CalibrationSource]:
    """Every recording with truth under ``data`` (``../shared/data``), by name."""
    g = data / "gnss"
    hk, st, be, geo = g / "hk-tst-drive", g / "hk-tst-static", g / "berlin-potsdamer-platz", g / "rtklib-gsi"
    out = {
        "hong-kong": CalibrationSource(
            "rinex", obs=hk / "COM3_190428_124409.obs", nav=[hk / "hksc1180.19n", hk / "hksc1180.19b"],
            truth=hk / "groundTruth_TST.csv",
        ),
        "hong-kong-static": CalibrationSource(
            "rinex", obs=st / "2020_06_03_TST_03.obs", nav=[st / "hksc155d.20n", st / "hksc155d.20b"],
            truth=st / "groundTruth_TST.csv",
        ),
        "berlin": CalibrationSource(
            "smartloc", smartloc=be / "Berlin_Potsdamer_Platz_Input.txt",
            truth=be / "Berlin_Potsdamer_Platz_GT.txt",
        ),
    }  # fmt: skip
    for name, ref in STATIONS.items():
        out[f"geonet-{name}"] = CalibrationSource(
            "rinex",
            obs=geo / f"{name}0920.05o",
            nav=[geo / f"{name}0920.05n"],
            reference_ecef=ref,
            systems=("G",),
        )
    return out


def missing(srcs: dict[str, CalibrationSource], names=None) -> list[str]:
    """The sources (of ``names``, default all) whose files are not there."""
    names = list(srcs) if names is None else names
    return [n for n in names if not all(f.is_file() for f in srcs[n].measurement_files())]


_RESIDUALS: dict[str, Residuals] = {}


def residuals_of(src: CalibrationSource) -> Residuals:
    """The recording's residuals at its truth (:func:`run_residuals`), read and computed once per
    process: the benches judge several models, bands and risks on the same data."""
    key = repr(src)
    if key not in _RESIDUALS:
        run = src.run()
        _RESIDUALS[key] = run_residuals(run.epochs, run.truth)
    return _RESIDUALS[key]


def held_out_exceedance(
    model: ErrorModel, src: CalibrationSource, risks=(0.1, 0.05, 0.01), cn0_band=(35.0, math.inf)
) -> dict[str, float]:
    """Share of the evaluated data's residuals (C/N0 in ``cn0_band``, dB-Hz, from the mask of 35
    by default) outside the model's bounds at each risk."""
    res = residuals_of(src)
    used = (res.cn0 >= cn0_band[0]) & (res.cn0 < cn0_band[1])
    out = {}
    for p in risks:
        lo, hi = model.bounds(res.system, res.cn0, res.elevation, p)
        ok = np.isfinite(lo) & used
        out[f"{p:g}"] = float((((res.value < lo) | (res.value > hi)) & ok).sum() / max(ok.sum(), 1))
    return out


def held_out_epochs(
    model: ErrorModel, src: CalibrationSource, risk: float = 0.01, cn0_band=(35.0, math.inf), q_max: int = 2
) -> dict:
    """What a fix relies on, on the evaluated data: per epoch (≥ 4 satellites in ``cn0_band`` with a
    bound at ``risk``), the fewest residuals outside their bounds at the true position with the
    clocks free (:func:`outliers_at_best_clock`); the share of epochs needing more than q of them
    against the binomial rule's ``Pr(Binomial(m, p) > q)`` (mean over the epochs), q = 0 … q_max.
    The per-measurement rate of :func:`held_out_exceedance` fixes the clock by the calibration's
    rule; the positioner searches it, so this is the share its q must cover."""
    res = residuals_of(src)
    lo, hi = model.bounds(res.system, res.cn0, res.elevation, risk)
    used = np.flatnonzero(np.isfinite(lo) & (res.cn0 >= cn0_band[0]) & (res.cn0 < cn0_band[1]))
    system = np.array(res.system)
    need, expected = [], {q: [] for q in range(q_max + 1)}
    order = used[np.argsort(res.t[used], kind="stable")]
    starts = np.flatnonzero(np.r_[True, np.diff(res.t[order]) != 0])
    for i in np.split(order, starts[1:]):  # one epoch's residuals each
        if i.size < 4:
            continue
        need.append(outliers_at_best_clock(res.value[i], lo[i], hi[i], system[i]))
        for q in expected:
            expected[q].append(pose_risk(i.size, q, risk))
    k = np.array(need)
    return {
        "epochs": int(k.size),
        "risk": risk,
        "over_q": {str(q): float((k > q).mean()) if k.size else None for q in expected},
        "binomial": {str(q): float(np.mean(v)) if v else None for q, v in expected.items()},
    }


def learn(src: CalibrationSource, **kw) -> ErrorModel:
    """The error model of one source (``setloc calibrate``'s rule), quietly."""
    model, _ = calibrate([src], progress=lambda _msg: None, **kw)
    return model


def drive_run(name: str, src: CalibrationSource, model: ErrorModel, duration_s: float | None = None):
    """A drive as ``setloc eval`` builds it: the smartLoc drive with the model's odometry bounds, the
    Hong Kong RINEX drive (GPS + BeiDou) with odometry from its truth; both on their height plane."""
    plane = DRIVES[name][1]
    if src.kind == "smartloc":
        from sim_feeder.smartloc import read_smartloc

        odo = model.odometry
        return read_smartloc(
            src.smartloc,
            src.truth,
            flat_height=plane,
            duration_s=duration_s,
            bounds=odo.bounds() if odo is not None else None,
        )
    from sim_feeder.receiver import build_replay

    return build_replay(replay_settings(name, src, duration_s))


def replay_settings(name: str, src: CalibrationSource, duration_s: float | None = None):
    """The replay of a RINEX drive as ``setloc eval`` takes it (GPS + BeiDou, odometry from its
    truth, on its height plane)."""
    from sim_feeder.receiver import ReplaySettings

    return ReplaySettings(
        obs=src.obs,
        nav=list(src.nav),
        truth=src.truth,
        odometry_from_truth=True,
        flat_height=DRIVES[name][1],
        systems=("G", "C"),
        duration_s=duration_s,
        reference_ecef=np.array(src.reference_ecef) if src.reference_ecef else None,
    )
