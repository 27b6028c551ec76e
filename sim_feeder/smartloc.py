"""smartLoc recordings (TU Chemnitz; ``../shared/data/gnss/berlin-potsdamer-platz``) as a run.

The input file holds one measurement a line: ``pseudorange3 t rho var X Y Z sat_id system elevation
cn0`` (satellite clock and atmospheric delays already removed, the satellite's ECEF position at
emission) and ``odom3 t vx vy vz wx wy wz`` + six variances (``vx`` the wheel speed, ``wz`` the yaw
rate); the ground-truth file ``point3 t X Y Z`` + nine zeros. Times are seconds from the start of
the drive. Systems: 1 GPS (``G01``…), 4 GLONASS (ids 301… → ``R01``…); other systems are left out
and counted in the run's notes.

The satellite positions are given in the ECEF frame of their emission time: the Earth turns by
ω_E·τ during the transit τ, so each is rotated into the frame of reception (the Sagnac correction),
τ from a rough position of the receiver (a weighted least-squares fix per epoch on the uncorrected
positions, one clock per system); :func:`earth_rotation_check` measures what that does to a
least-squares fix against the truth. The receiver keeps one clock per system: the pseudoranges are
the range plus that clock (and the residual errors), as the file gives them.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.gnss.ephemeris import SYSTEMS, C, rotate_z
from shared.gnss.geodesy import LocalFrame
from shared.gnss.pseudorange import CorrectedEpoch, single_point, to_message
from shared.map.drivable import DrivableMap
from shared.protocol.messages import GnssEpoch, MapData, Message, Odometry, Truth
from sim_feeder.receiver import flat_map, merge_events

Array = np.ndarray
SYSTEM_LETTERS = {1: "G", 4: "R"}
OMEGA_E = SYSTEMS["G"][1]  # rad/s (WGS-84)
STATED_SPEED_SIGMA = 0.05  # m/s, the dataset's stated standard deviations
STATED_YAW_RATE_SIGMA = 0.002  # rad/s


class SmartLocError(ValueError):
    """A smartLoc file that cannot be read (missing, no measurement, a malformed line)."""


def prn_of(system: int, sat_id: int) -> str | None:
    """The setloc PRN (``G12``, ``R20``) of a smartLoc satellite, None for a system not read."""
    letter = SYSTEM_LETTERS.get(system)
    if letter is None:
        return None
    n = sat_id - 300 if letter == "R" and sat_id > 300 else sat_id
    if not 1 <= n <= 99:
        raise SmartLocError(f"satellite id {sat_id} of system {system} is not a PRN")
    return f"{letter}{n:02d}"


def _rows(path: Path, tag: str, width: int) -> Array:
    """The numeric columns of the lines starting with ``tag`` (at least ``width`` numbers each)."""
    if not path.is_file():
        raise SmartLocError(f"{path}: no such file")
    rows = []
    with path.open() as fh:
        for i, line in enumerate(fh, 1):
            parts = line.split()
            if not parts or parts[0] != tag:
                continue
            try:
                vals = [float(x) for x in parts[1 : width + 1]]
            except ValueError:
                raise SmartLocError(f"{path}:{i}: not a number in {line.strip()!r}") from None
            if len(vals) < width:
                raise SmartLocError(f"{path}:{i}: {tag} needs {width} values, has {len(vals)}")
            rows.append(vals)
    return np.array(rows, dtype=float).reshape(-1, width)


def rough_fix(ce: CorrectedEpoch, x0: Array) -> Array | None:
    """A weighted least-squares position (ECEF) with one clock per system, or None."""
    sol = single_point(ce, x0, systems=sorted({p[0] for p in ce.prns}))
    return None if sol is None else sol[0]


def with_earth_rotation(ce: CorrectedEpoch, rx: Array) -> CorrectedEpoch:
    """The satellites rotated from their emission frames into the frame of reception at ``rx``."""
    tau = np.linalg.norm(ce.sat_ecef - rx, axis=1) / C
    for _ in range(2):
        tau = np.linalg.norm(rotate_z(ce.sat_ecef, OMEGA_E * tau) - rx, axis=1) / C
    return _replace(ce, sat_ecef=rotate_z(ce.sat_ecef, OMEGA_E * tau))


def _replace(ce: CorrectedEpoch, **kw) -> CorrectedEpoch:
    fields = {k: getattr(ce, k) for k in ce.__dataclass_fields__}
    return CorrectedEpoch(**{**fields, **kw})


@dataclass
class SmartLocRun:
    """A smartLoc drive as a :class:`shared.estimators.pipeline.Run`; no map of it exists:
    ``drivable_map`` is a height plane when one is asked for, else None."""

    name: str
    frame: LocalFrame
    corrected: list[CorrectedEpoch]
    epochs: list[GnssEpoch]
    odometry: list[Odometry]
    truth: list[Truth]
    truth_ecef: Array
    bounds: dict[str, float]
    notes: list[str] = field(default_factory=list)
    sats_per_system: dict[str, int] = field(default_factory=dict)
    region: Array | None = None  # (e, n, u) box (3, 2) holding the drive: the rough fixes' hull ± a margin
    drivable: DrivableMap | None = None  # a height plane (``flat_height``), or None: no map

    @property
    def duration_s(self) -> float:
        ts = [m.t for m in (self.odometry or self.epochs)]
        return float(ts[-1] - ts[0]) if ts else 0.0

    def drivable_map(self) -> DrivableMap | None:
        return self.drivable

    def odometry_bounds(self) -> dict[str, float]:
        return self.bounds

    def map_data(self) -> MapData:
        if self.drivable is None:
            raise SmartLocError(f"{self.name}: a smartLoc drive comes with no map (give a flat height)")
        return self.drivable.to_map_data([self.frame.lat, self.frame.lon, self.frame.h])

    def events(self) -> Iterator[tuple[float, str, Message]]:
        return merge_events(self.odometry, self.truth, self.epochs)


def read_smartloc(
    input_path: str | Path,
    truth_path: str | Path,
    *,
    earth_rotation: bool = True,
    bounds: dict[str, float] | None = None,
    flat_height: tuple[float, float] | None = None,
    margin_m: float = 300.0,
    duration_s: float | None = None,
) -> SmartLocRun:
    """Read a smartLoc input file and its ground truth. ``bounds``: the odometry error bounds
    (|Δv| ≤ dv_rel·|v| + dv_abs, |Δω| ≤ dw); by default 3.29 times the dataset's stated σ, as
    stated (not learned: the file's own claim). The run's ``region`` is the rough fixes' hull ±
    ``margin_m`` (the height too, or the plane's); ``flat_height`` (H, DH): a horizontal plane at
    H ± DH m in the local frame over that region stands in for a map. ``duration_s``: keep this
    many seconds from the start."""
    input_path, truth_path = Path(input_path), Path(truth_path)
    pr = _rows(input_path, "pseudorange3", 10)
    od = _rows(input_path, "odom3", 7)
    gt = _rows(truth_path, "point3", 4)
    if not pr.size or gt.shape[0] < 2:
        raise SmartLocError(
            f"{input_path}: no pseudorange3 lines, or {truth_path}: fewer than 2 point3 lines"
        )
    frame = LocalFrame(gt[0, 1:4])
    dropped: Counter[int] = Counter()
    per_system: Counter[str] = Counter()
    corrected: list[CorrectedEpoch] = []
    rx: Array | None = None
    unrotated = 0  # epochs without a rough fix yet to rotate from
    rough: list[Array] = []
    for t in np.unique(pr[:, 0]):
        if duration_s is not None and t > pr[0, 0] + duration_s:
            break
        rows = pr[pr[:, 0] == t]
        keep, prns = [], []
        for i, row in enumerate(rows):
            prn = prn_of(int(row[7]), int(row[6]))
            if prn is None:
                dropped[int(row[7])] += 1
                continue
            if prn in prns:
                raise SmartLocError(f"{input_path}: {prn} twice in the epoch at t = {t:g} s")
            keep.append(i)
            prns.append(prn)
        rows = rows[keep]
        per_system.update(p[0] for p in prns)
        ce = CorrectedEpoch(
            t=float(t),
            prns=prns,
            sat_ecef=rows[:, 3:6].copy(),
            rho=rows[:, 1].copy(),
            sigma=np.sqrt(np.maximum(rows[:, 2], 1e-6)),
            cn0=rows[:, 9].copy(),
            elevation=np.radians(rows[:, 8]),
            iono=np.zeros(len(prns)),
            tropo=np.zeros(len(prns)),
        )
        found = None
        if len(prns) >= 5:
            found = rough_fix(ce, rx if rx is not None else _above(ce.sat_ecef))
        rx = found if found is not None else rx  # else the last one: metres off, enough for τ
        if found is not None:
            rough.append(frame.to_enu(found))
        if earth_rotation and prns:
            if rx is not None:
                ce = with_earth_rotation(ce, rx)
            else:
                unrotated += 1
        corrected.append(ce)
    notes = []
    if unrotated:
        notes.append(f"{unrotated} epochs before the first rough fix: satellites not rotated")
    if dropped:
        what = ", ".join(f"{n} of system {s}" for s, n in sorted(dropped.items()))
        notes.append(f"pseudoranges of systems not read left out: {what}")
    stated = {
        "dv_rel": 0.0,
        "dv_abs": 3.29 * STATED_SPEED_SIGMA,
        "dw": 3.29 * STATED_YAW_RATE_SIGMA,
    }
    if bounds is None:
        notes.append("odometry bounds: 3.29 × the dataset's stated σ (0.05 m/s, 0.002 rad/s), not learned")
    t_end = corrected[-1].t if corrected else math.inf
    odometry = [Odometry(t=float(r[0]), speed=float(r[1]), yaw_rate=float(r[6])) for r in od if r[0] <= t_end]
    gt = gt[gt[:, 0] <= t_end + 1e-6] if duration_s is not None else gt
    region, drivable = _region(np.array(rough), margin_m, flat_height, input_path.stem)
    if drivable is not None:
        notes.append(
            f"no map: a horizontal plane at {flat_height[0]:g} ± {flat_height[1]:g} m over the rough fixes "
            f"± {margin_m:g} m stands in for the drivable space (it bounds the height only)"
        )
    return SmartLocRun(
        name=input_path.stem,
        frame=frame,
        corrected=corrected,
        epochs=[to_message(ce, frame) for ce in corrected],
        odometry=odometry,
        truth=_truth_messages(gt, frame),
        truth_ecef=gt[:, 1:4].copy(),
        bounds=dict(bounds or stated),
        notes=notes,
        sats_per_system=dict(sorted(per_system.items())),
        region=region,
        drivable=drivable,
    )


def _region(
    rough: Array, margin_m: float, flat_height: tuple[float, float] | None, stem: str
) -> tuple[Array | None, DrivableMap | None]:
    """The box holding the drive (the rough fixes within 2 km of their median, ± the margin) and the
    height plane over it."""
    if rough.size == 0:
        return None, None
    med = np.median(rough, axis=0)
    near = rough[np.linalg.norm(rough[:, :2] - med[:2], axis=1) < 2000.0]
    near = near if near.size else rough
    en = np.stack([near[:, :2].min(axis=0) - margin_m, near[:, :2].max(axis=0) + margin_m], axis=-1)
    if flat_height is None:  # reflected signals lift the rough fixes: their height gets the same margin
        return np.vstack([en, [[near[:, 2].min() - margin_m, near[:, 2].max() + margin_m]]]), None
    h, dh = flat_height
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", stem)
    plane = flat_map(h, dh, en, map_id=f"flat-{stem}"[:64])
    return np.vstack([en, [[h - dh, h + dh]]]), plane


def _above(sat_ecef: Array) -> Array:
    """A start for the least squares: on the Earth's surface under the satellites' mean direction."""
    m = sat_ecef.mean(axis=0)
    return m / np.linalg.norm(m) * 6.371e6


def _truth_messages(gt: Array, frame: LocalFrame) -> list[Truth]:
    """The truth in the local frame; the heading of the path (kept through stops), the speed."""
    enu = frame.to_enu(gt[:, 1:4])
    t = gt[:, 0]
    de, dn = np.gradient(enu[:, 0], t), np.gradient(enu[:, 1], t)
    speed = np.hypot(de, dn)
    heading = np.arctan2(dn, de)
    moving = speed > 0.5
    last = heading[np.argmax(moving)] if moving.any() else 0.0
    out = []
    for i in range(t.size):
        if moving[i]:
            last = heading[i]
        out.append(
            Truth(t=float(t[i]), e=float(enu[i, 0]), n=float(enu[i, 1]), u=float(enu[i, 2]), heading=last,
                  speed=float(speed[i]))
        )  # fmt: skip
    return out


def earth_rotation_check(run: SmartLocRun, raw: SmartLocRun) -> dict[str, float]:
    """Horizontal error (m) of a weighted least-squares fix per epoch (one clock per system) against
    the truth, with the satellites as ``run`` has them and as ``raw`` (read without the correction)
    has them: median and 95th percentile of each."""
    truth_t = np.array([m.t for m in run.truth])
    out: dict[str, float] = {}
    for label, r in (("corrected", run), ("uncorrected", raw)):
        errs = []
        x0 = None
        for ce in r.corrected:
            x0 = x0 if x0 is not None else _above(ce.sat_ecef)
            pos = rough_fix(ce, x0) if len(ce.prns) >= 5 else None
            if pos is None:
                continue
            x0 = pos
            i = int(np.argmin(np.abs(truth_t - ce.t)))
            if abs(truth_t[i] - ce.t) > 1e-3:
                continue
            e = run.frame.to_enu(pos) - run.frame.to_enu(run.truth_ecef[i])
            errs.append(math.hypot(e[0], e[1]))
        a = np.array(errs)
        out[f"{label}_median_m"] = float(np.median(a)) if a.size else math.nan
        out[f"{label}_p95_m"] = float(np.percentile(a, 95)) if a.size else math.nan
        out[f"{label}_epochs"] = int(a.size)
    return out
