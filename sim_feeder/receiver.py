"""A replay of real receiver files: RINEX observations and navigation, ground truth, odometry and a
map, turned into the streams the simulator publishes (``gnss/epoch``, ``odom``, ``truth``) and the map
it serves. :class:`ReceiverRun`, like :class:`sim_feeder.generate.SimRun`, is a
:class:`shared.estimators.pipeline.Run`, so ``setloc eval`` and the feeder run it like a scenario.

- Frame: local ENU at the first ground-truth point (or the reference, or the header's position).
- Odometry from the truth (``odometry_from_truth``) is **synthetic**: the truth, linearly
  interpolated at ``rate_hz``, is the path; its chord speeds and headings are the true speed and yaw
  rate, and the measured ones get a constant scale factor and gyro bias and uniform noise within the
  bounds stated by the same model as the simulator's (``OdometryConfig.bounds()``).
- Without a map, a horizontal plane at height H (m, in the local frame) with vertex uncertainty DH
  stands in for the drivable space: it bounds the height only — much weaker than a road map. Its
  extent is the single-point solutions' hull grown by ``plane_margin_m``.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict
from pydantic import Field as PydField

from shared.gnss.geodesy import LocalFrame, geodetic_to_ecef
from shared.gnss.pseudorange import PseudorangeConfig, correct, single_point, to_message
from shared.gnss.rinex import load_navigation, load_observations
from shared.map.drivable import DrivableMap
from shared.protocol.messages import GnssEpoch, MapData, Message, Odometry, Truth
from sim_feeder.route import TruthTrack
from sim_feeder.scenario import OdometryConfig
from sim_feeder.sensors import odometry_along, truth_messages

Array = np.ndarray


class ReplayError(ValueError):
    """Replay inputs that do not fit together (no overlap in time, no truth for odometry, …)."""


def read_truth_csv(path: str | Path) -> Array:
    """Ground truth CSV rows ``week, time of week (s), latitude, longitude (°), height (m)`` (n, 5);
    the time of week is the second column (a static file repeats it in the first)."""
    path = Path(path)
    if not path.exists():
        raise ReplayError(f"truth file {path} does not exist")
    rows = []
    for rec in csv.reader(io.StringIO(path.read_text(errors="replace"))):
        try:
            vals = [float(x) for x in rec[:5]]
        except ValueError:
            continue  # a header line
        if len(vals) == 5:
            rows.append(vals)
    if not rows:
        raise ReplayError(f"{path}: no row of 'GPS week, time of week, latitude, longitude, height'")
    return np.array(rows)


def unwrap_week(tow: Array) -> Array:
    """Times of week made continuous across a week rollover (604,799 → 0)."""
    tow = np.asarray(tow, dtype=float)
    jumps = np.concatenate([[0.0], np.cumsum(np.where(np.diff(tow) < -302400.0, 604800.0, 0.0))])
    return tow + jumps


def read_odometry_csv(path: Path, t_gps: float, t0: float) -> list[Odometry]:
    """Odometry CSV rows ``time of week (s), speed (m/s), yaw rate (rad/s)`` on the replay's time axis
    (the week of ``t_gps``, seconds since ``t0``), in time order; malformed rows are an error."""
    if not path.exists():
        raise ReplayError(f"odometry file {path} does not exist")
    week0 = math.floor(t_gps / 604800.0) * 604800.0
    rows: list[tuple[int, float, float, float]] = []
    for i, rec in enumerate(csv.reader(io.StringIO(path.read_text(errors="replace")))):
        try:
            tow, v, w = (float(x) for x in rec[:3])
        except ValueError:
            if i == 0:
                continue  # a header line
            raise ReplayError(f"{path}: row {i + 1} is not 'time of week, speed, yaw rate'") from None
        rows.append((i, tow, v, w))
    tows = unwrap_week(np.array([r[1] for r in rows])) if rows else np.zeros(0)
    if tows.size and t_gps - (week0 + tows[0]) > 302400.0:
        tows = tows + 604800.0  # it starts in the week after the observations'
    out: list[Odometry] = []
    for (i, _, v, w), tow in zip(rows, tows, strict=True):
        t = week0 + tow - t0
        if out and t <= out[-1].t:
            raise ReplayError(f"{path}: row {i + 1} goes back in time")
        out.append(Odometry(t=t, speed=v, yaw_rate=w))
    if len(out) < 2:
        raise ReplayError(f"{path}: fewer than two odometry rows")
    return out


@dataclass
class ReplaySettings:
    obs: Path
    nav: list[Path]
    truth: Path | None = None
    reference_ecef: Array | None = None
    odometry_from_truth: bool = False
    rate_hz: float = 10.0
    map_file: Path | None = None
    flat_height: tuple[float, float] | None = None  # (H, DH) in the local frame
    plane_margin_m: float = 300.0
    systems: tuple[str, ...] = ("G",)
    duration_s: float | None = None  # keep this many seconds from the start (of the truth, if later)
    odometry_file: Path | None = None  # CSV: time of week (s), speed (m/s), yaw rate (rad/s)
    odometry_bounds: dict[str, float] | None = None  # dv_rel, dv_abs (m/s), dw (rad/s)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    pseudorange: PseudorangeConfig = field(default_factory=PseudorangeConfig)
    seed: int = 7


class ReceiverSource(BaseModel):
    """The replay's inputs as a configuration (``setloc replay``, the feeder's ``receiver`` key)."""

    model_config = ConfigDict(extra="forbid")

    obs: str
    nav: list[str] = PydField(min_length=1)
    truth: str | None = None
    reference_ecef: tuple[float, float, float] | None = None
    odometry_from_truth: bool = False
    rate_hz: float = PydField(10.0, gt=0.0, le=200.0)
    map_file: str | None = None
    flat_height: tuple[float, float] | None = None
    systems: tuple[str, ...] = ("G",)
    duration_s: float | None = PydField(None, gt=0.0)
    odometry_file: str | None = None
    odometry_bounds: dict[str, float] | None = None

    def settings(self) -> ReplaySettings:
        return ReplaySettings(
            obs=Path(self.obs),
            nav=[Path(n) for n in self.nav],
            truth=Path(self.truth) if self.truth else None,
            reference_ecef=np.array(self.reference_ecef) if self.reference_ecef else None,
            odometry_from_truth=self.odometry_from_truth,
            rate_hz=self.rate_hz,
            map_file=Path(self.map_file) if self.map_file else None,
            flat_height=self.flat_height,
            systems=self.systems,
            duration_s=self.duration_s,
            odometry_file=Path(self.odometry_file) if self.odometry_file else None,
            odometry_bounds=self.odometry_bounds,
        )


@dataclass
class ReceiverRun:
    """Everything a replay publishes, on one data time axis (s since ``t0`` GPST)."""

    name: str
    frame: LocalFrame
    t0: float
    epochs: list[GnssEpoch]
    odometry: list[Odometry]
    truth: list[Truth]
    drivable: DrivableMap
    bounds: dict[str, float]
    notes: list[str]
    approx_enu: Array | None = None  # the observation header's position in the frame, when it has one

    @property
    def duration_s(self) -> float:
        ts = [m.t for m in (self.odometry or self.epochs)]
        return float(ts[-1] - ts[0]) if ts else 0.0

    def drivable_map(self) -> DrivableMap:
        return self.drivable

    def odometry_bounds(self) -> dict[str, float]:
        return self.bounds

    def map_data(self) -> MapData:
        return self.drivable.to_map_data([self.frame.lat, self.frame.lon, self.frame.h])

    def events(self) -> Iterator[tuple[float, str, Message]]:
        return merge_events(self.odometry, self.truth, self.epochs)


def merge_events(
    odometry: list[Odometry], truth: list[Truth], epochs: list[GnssEpoch]
) -> Iterator[tuple[float, str, Message]]:
    """(t, stream, message) in data order: odometry and truth at each sample, a GNSS epoch right
    after the last sample at or before its time (at equal times odometry, truth, then the epoch, as
    the simulator publishes them)."""
    order = {"odom": 0, "truth": 1, "gnss/epoch": 2}
    items: list[tuple[float, int, str, Message]] = [(m.t, order["odom"], "odom", m) for m in odometry]
    items += [(m.t, order["truth"], "truth", m) for m in truth]
    items += [(m.t, order["gnss/epoch"], "gnss/epoch", m) for m in epochs]
    items.sort(key=lambda x: (x[0], x[1]))
    for t, _, name, msg in items:
        yield t, name, msg


def _track_from_truth(t: Array, enu: Array, rate_hz: float) -> TruthTrack:
    """The truth polyline at ``rate_hz``: each sample's heading is its chord's, the yaw rate turns it
    to the next chord within one sample (Eq. 1 holds exactly along the polyline)."""
    ts = np.arange(t[0], t[-1] + 1e-9, 1.0 / rate_hz)
    e, n, u = (np.interp(ts, t, enu[:, i]) for i in range(3))
    de, dn = np.diff(e), np.diff(n)
    dt = np.diff(ts)
    v = np.append(np.hypot(de, dn) / dt, 0.0)
    theta = np.arctan2(dn, de)
    moving = v[:-1] > 0.05
    if moving.any():  # a stop keeps the heading it stopped with (the first one: the first motion's)
        first = theta[np.argmax(moving)]
        theta = np.where(moving, theta, np.nan)
        theta[0] = first if not moving[0] else theta[0]
        for k in range(1, theta.size):
            if not np.isfinite(theta[k]):
                theta[k] = theta[k - 1]
    else:
        theta = np.zeros_like(theta)
    psi = np.unwrap(np.append(theta, theta[-1]))
    w = np.append(np.diff(psi) / dt, 0.0)
    return TruthTrack(ts, e, n, u, psi, v, w, lap_length=float(np.sum(np.hypot(de, dn))))


def flat_map(h: float, dh: float, extent: Array, map_id: str = "flat") -> DrivableMap:
    """A horizontal plane at height ``h`` ± ``dh`` over the (e, n) box ``extent`` (2, 2)."""
    (e0, e1), (n0, n1) = extent
    v = np.array([[e0, n0, h], [e1, n0, h], [e1, n1, h], [e0, n1, h]], dtype=float)
    return DrivableMap(map_id, v, np.array([[0, 1, 2], [0, 2, 3]]), sigma_h=0.05, sigma_v=dh, cell=50.0)


def build_replay(s: ReplaySettings) -> ReceiverRun:
    """Read and correct the receiver files and assemble the streams of the replay."""
    nav = load_navigation(*s.nav)
    obs = load_observations(s.obs, systems=s.systems)
    notes: list[str] = []
    t_truth = truth_ecef = None
    if s.truth is not None:
        rows = read_truth_csv(s.truth)
        t_obs0 = obs.epochs[0].t
        t_truth = np.floor(t_obs0 / 604800.0) * 604800.0 + unwrap_week(rows[:, 1])  # the obs' week
        t_truth += np.round((t_obs0 - t_truth[0]) / 604800.0) * 604800.0
        truth_ecef = geodetic_to_ecef(rows[:, 2], rows[:, 3], rows[:, 4])
    if s.duration_s is not None:  # from the start of the truth (a drive's truth may start later)
        start = max(obs.epochs[0].t, float(t_truth[0]) if t_truth is not None else -math.inf)
        obs.epochs = [ep for ep in obs.epochs if ep.t <= start + s.duration_s]
        if not obs.epochs:
            raise ReplayError(f"no observation within {s.duration_s:g} s of the start")
    if s.reference_ecef is not None and truth_ecef is None:
        truth_ecef = np.asarray(s.reference_ecef, dtype=float).reshape(1, 3)
        t_truth = np.array([obs.epochs[0].t])
    if truth_ecef is not None:
        origin = truth_ecef[0]
    elif obs.approx_position is not None:
        origin = obs.approx_position
    else:
        raise ReplayError(
            "no frame origin: give --truth or --reference-ecef (the obs header has no position)"
        )
    frame = LocalFrame(origin)
    t0 = math.floor(obs.epochs[0].t)
    # epochs: corrected at the previous single-point solution (the origin at first)
    x = origin.copy()
    corrected, spp, isb = [], [], []
    for ep in obs.epochs:
        ce = correct(ep, nav, x, s.pseudorange)
        sol = single_point(ce, x, systems=[c for c in ("G", "C") if any(p[0] == c for p in ce.prns)])
        if sol is not None and np.linalg.norm(sol[0] - origin) < 1e5:
            x = sol[0]
            spp.append(frame.to_enu(x))
            if sol[1].size == 2:  # clocks in the order G, C: the receiver's inter-system bias b_C − b_G
                isb.append(float(sol[1][1] - sol[1][0]))
        corrected.append(ce)
    if len(set(s.systems)) > 1 and isb:
        # the positioner has one clock: BeiDou pseudoranges are brought to the GPS clock by the run's
        # median inter-system bias, their σ grown by its spread (a robust 1-σ)
        bias = float(np.median(isb))
        spread = 1.4826 * float(np.median(np.abs(np.array(isb) - bias)))
        for ce in corrected:
            bds = np.array([p.startswith("C") for p in ce.prns], dtype=bool)
            ce.rho[bds] -= bias
            ce.sigma[bds] = np.hypot(ce.sigma[bds], spread)
        notes.append(
            f"BeiDou brought to the GPS clock: inter-system bias {bias:.1f} m (spread {spread:.1f} m)"
        )
    epochs = [to_message(ce, frame, t=ce.t - t0) for ce in corrected]
    # truth and odometry
    truth: list[Truth] = []
    odometry: list[Odometry] = []
    bounds = s.odometry.bounds()
    if t_truth is not None and truth_ecef is not None:
        enu = frame.to_enu(truth_ecef)
        static = np.ptp(enu[:, 0]) + np.ptp(enu[:, 1]) < 1e-3
        if static:  # a fixed point: the truth for the whole observation span
            t_truth = np.array([obs.epochs[0].t, obs.epochs[-1].t])
            enu = enu[[0, 0]]
        keep = (t_truth >= obs.epochs[0].t - 1.0) & (t_truth <= obs.epochs[-1].t + 1.0)
        if keep.sum() < 2:
            raise ReplayError("the truth and the observations do not overlap in time")
        tt, enu = t_truth[keep] - t0, enu[keep]
        if static:
            zero = np.zeros_like(tt)
            track = TruthTrack(tt, enu[:, 0], enu[:, 1], enu[:, 2], zero, zero, zero, 0.0)
        else:
            track = _track_from_truth(tt, enu, s.rate_hz)
        truth = truth_messages(track)
        if s.odometry_from_truth:
            odometry = odometry_along(s.odometry, track, np.random.default_rng(s.seed))
            o = s.odometry
            notes.append(
                f"odometry derived from the ground truth at {s.rate_hz:g} Hz: speed scale error ≤ "
                f"{o.speed_scale_max:g}, speed noise ≤ {o.speed_noise_max:g} m/s, gyro bias ≤ "
                f"{o.gyro_bias_max:g} rad/s, gyro noise ≤ {o.gyro_noise_max:g} rad/s (uniform); stated "
                f"bounds dv_rel {bounds['dv_rel']:.4g}, dv_abs {bounds['dv_abs']:.4g} m/s, "
                f"dw {bounds['dw']:.4g} rad/s"
            )
            epochs = [ep for ep in epochs if odometry[0].t <= ep.t <= odometry[-1].t]
    elif s.odometry_from_truth:
        raise ReplayError("--odometry-from-truth needs --truth")
    if s.odometry_file is not None:
        if s.odometry_bounds is None:
            raise ReplayError("an odometry file needs its bounds (dv_rel, dv_abs, dw)")
        odometry = read_odometry_csv(s.odometry_file, obs.epochs[0].t, t0)
        bounds = dict(s.odometry_bounds)
        notes.append(f"odometry from {s.odometry_file} with the stated bounds {bounds}")
        epochs = [ep for ep in epochs if odometry[0].t <= ep.t <= odometry[-1].t]
    # the map
    if s.map_file is not None:
        drivable = DrivableMap.from_file(s.map_file)
        notes.append(f"map {s.map_file}")
    else:
        h, dh = s.flat_height if s.flat_height is not None else (0.0, 1e3)
        pts = np.array(spp) if spp else np.zeros((1, 3))
        ext = np.stack(
            [pts[:, :2].min(axis=0) - s.plane_margin_m, pts[:, :2].max(axis=0) + s.plane_margin_m], axis=-1
        )
        stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(s.obs).stem)  # a key chunk: no spaces, no slashes
        drivable = flat_map(h, dh, ext, map_id=f"flat-{stem}"[:64])
        notes.append(
            f"no map: a horizontal plane at {h:g} ± {dh:g} m over the single-point solutions ± "
            f"{s.plane_margin_m:g} m stands in for the drivable space (it bounds the height only)"
        )
    approx = frame.to_enu(obs.approx_position) if obs.approx_position is not None else None
    return ReceiverRun(
        Path(s.obs).stem, frame, float(t0), epochs, odometry, truth, drivable, bounds, notes, approx
    )
