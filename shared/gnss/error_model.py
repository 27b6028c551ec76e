"""Pseudorange and odometry error bounds learned from recordings with ground truth (the error model).

The constant-risk bounds of Eq. (6), ``ρ ± α·σ``, assume errors that a stated σ describes; real urban
errors do not fit them (reflected signals only lengthen a range, by up to ~140 m). An
:class:`ErrorModel` replaces them with *learned, asymmetric* bounds: for each system and bin of
C/N0 and elevation, the interval ``[lower, upper]`` that the residual ``ρ − |x − s| − b`` stays in,
at each of a grid of per-measurement risks ``p``.

The conservative rule (stated in every model file): a bound at risk ``p`` leaves out ``k`` of the
bin's ``n`` calibration residuals, with ``k`` the largest count whose one-sided Clopper–Pearson upper
confidence limit (at ``confidence``) on the exceedance rate is ≤ ``p``; of the intervals leaving out
``k``, the narrowest; then widened by ``margin_m`` on each side. A bin with too few residuals for
``p`` (``n < ln(1 − confidence)/ln(1 − p)``) has no bound at ``p``. Bins are looked up for a
satellite's system, else in the pooled bins of every system (``system = "*"``), else in the nearest
pooled bin of lower C/N0 (then elevation) with a bound at the risk asked; a satellite with none is
not used.

The receiver clock ``b`` of the residuals is, per system, a smooth curve through the epochs' own
estimates: each epoch's is the median residual of the satellites with C/N0 ≥ 40 dB-Hz and elevation
≥ 25° (at least two; else the three strongest; only epochs with at least three satellites of the
system count); a receiver clock drifts smoothly between its jumps, so the curve is a robust local
line through them over ± 10 s, cut at the jumps (:func:`smooth_clocks`). One epoch's median is off
whenever its strong satellites are reflected; the curve is not, and the bounds it gives are ~20 %
narrower on both drives (mostly their negative side). Since the estimators search the clock, a bound
then means: at the true position there is a clock (that one) putting each pseudorange in its interval
with risk ``p``.

A model file (TOML) also records the files it was learned from (name and SHA-256), so that an
evaluation can refuse to judge a model on its own training data, and optionally the odometry's
bounds (``dv_rel``, ``dv_abs``, ``dw``) learned from the truth's derivatives.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.protocol.messages import GnssEpoch, Odometry, Truth

Array = np.ndarray
FORMAT = "setloc-error-model/1"
#: the shipped models (their sources say what each was learned from); the default is the Berlin drive's
MODELS = Path(__file__).parent / "models"
DEFAULT_MODEL = MODELS / "berlin.toml"


def shipped_models() -> list[str]:
    return sorted(p.stem for p in MODELS.glob("*.toml"))


def model_path(value: str) -> Path:
    """A model file, ``default`` or the name of a shipped model (``hong-kong``, ``geonet-3040``, …)."""
    if value == "default":
        return DEFAULT_MODEL
    if value in shipped_models():
        return MODELS / f"{value}.toml"
    path = Path(value)
    if not path.is_file():
        raise ErrorModelError(
            f"error model {value}: no such file, nor a shipped model ({', '.join(shipped_models())})"
        )
    return path


DEFAULT_RISKS = (0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 0.001)
DEFAULT_CN0_EDGES = (25.0, 30.0, 35.0, 40.0, 45.0)
DEFAULT_ELEVATION_EDGES = (30.0,)
CLOCK_RULE = (
    "per system, a robust local line (+-10 s, cut where a step departs from the median drift by > "
    "150 m) through each epoch's median residual of the satellites with C/N0 >= 40 dB-Hz and elevation "
    ">= 25 deg (at least two; else the three strongest); epochs with >= 3 satellites of the system; "
    "an epoch with fewer than 4 epochs in its window keeps its own median"
)
CLOCK_HALF_WINDOW_S = 10.0
CLOCK_JUMP_M = 150.0
CLOCK_MIN_EPOCHS = 4


class ErrorModelError(ValueError):
    """A model file that cannot be read, or calibration data that cannot make one."""


# -- the conservative rule ------------------------------------------------------------------------------
def _log_binom_coefficients(k: int, n: int) -> Array:
    """log C(n, j) for j = 0 … k."""
    lg = math.lgamma(n + 1)
    return np.array([lg - math.lgamma(j + 1) - math.lgamma(n - j + 1) for j in range(k + 1)])


def _log_binom_cdf(k: int, n: int, p: float, log_c: Array | None = None) -> float:
    """log Pr(Binomial(n, p) ≤ k) (``log_c``: :func:`_log_binom_coefficients` of (k, n), when known)."""
    if p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 0.0 if k >= n else -math.inf
    j = np.arange(k + 1)
    terms = (
        (_log_binom_coefficients(k, n) if log_c is None else log_c)
        + j * math.log(p)
        + (n - j) * math.log1p(-p)
    )
    top = float(terms.max())
    return top + math.log(float(np.exp(terms - top).sum()))


def upper_confidence_limit(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper–Pearson upper limit on a rate seen ``k`` times in ``n``: the ``p`` with
    ``Pr(Binomial(n, p) ≤ k) = 1 − confidence`` (1 when ``k ≥ n``)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n <= 0 or k >= n:
        return 1.0
    target = math.log1p(-confidence)
    log_c = _log_binom_coefficients(k, n)
    lo, hi = k / n, 1.0
    for _ in range(100):  # Pr(X ≤ k) decreases with p
        mid = 0.5 * (lo + hi)
        if _log_binom_cdf(k, n, mid, log_c) > target:
            lo = mid
        else:
            hi = mid
    return hi


def exceedances_allowed(n: int, risk: float, confidence: float = 0.95) -> int | None:
    """The most residuals out of ``n`` a bound at ``risk`` may leave out (its exceedance rate's upper
    confidence limit ≤ ``risk``), or None when even none is too many (too few samples)."""
    if upper_confidence_limit(0, n, confidence) > risk:
        return None
    lo, hi = 0, n - 1  # the largest k with ucl(k) ≤ risk; ucl increases with k
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if upper_confidence_limit(mid, n, confidence) <= risk:
            lo = mid
        else:
            hi = mid - 1
    return lo


def narrowest_bound(residuals: Array, k: int) -> tuple[float, float]:
    """The narrowest ``[lo, hi]`` holding all residuals but ``k`` of them (any split of the ``k``
    between the two tails)."""
    s = np.sort(np.asarray(residuals, dtype=float))
    n = s.size
    if k >= n:
        raise ValueError("cannot leave out every residual")
    j = np.arange(k + 1)  # j left out below, k − j above
    widths = s[n - 1 - (k - j)] - s[j]
    best = int(np.argmin(widths))
    return float(s[best]), float(s[n - 1 - (k - best)])


# -- the model ------------------------------------------------------------------------------------------
class Source(BaseModel):
    """A file the model was learned from."""

    model_config = ConfigDict(extra="forbid")
    name: str
    sha256: str
    kind: str = ""
    samples: int = 0


class PseudorangeBin(BaseModel):
    """The bounds of one system (``*``: every system) in one C/N0 × elevation cell."""

    model_config = ConfigDict(extra="forbid")
    system: str
    cn0: tuple[float, float]  # dB-Hz, [lo, hi)
    elevation: tuple[float, float]  # degrees, [lo, hi)
    n: int = Field(ge=0)
    risk: list[float] = Field(default_factory=list)  # the risks it has bounds at
    lower: list[float] = Field(default_factory=list)  # m
    upper: list[float] = Field(default_factory=list)  # m

    @model_validator(mode="after")
    def _aligned(self) -> PseudorangeBin:
        if not len(self.risk) == len(self.lower) == len(self.upper):
            raise ValueError(f"bin {self.system} {self.cn0}: risk, lower and upper differ in length")
        if any(lo > hi for lo, hi in zip(self.lower, self.upper, strict=True)):
            raise ValueError(f"bin {self.system} {self.cn0}: a lower bound above its upper bound")
        return self

    def holds(self, cn0: float, el_deg: float) -> bool:
        return self.cn0[0] <= cn0 < self.cn0[1] and self.elevation[0] <= el_deg < self.elevation[1]

    def at(self, risk: float) -> tuple[float, float] | None:
        for p, lo, hi in zip(self.risk, self.lower, self.upper, strict=True):
            if math.isclose(p, risk, rel_tol=1e-9):
                return lo, hi
        return None


class OdometryModel(BaseModel):
    """Odometry bounds |Δv| ≤ dv_rel·|v| + dv_abs, |Δω| ≤ dw, and how they were found."""

    model_config = ConfigDict(extra="forbid")
    dv_rel: float = Field(ge=0.0)
    dv_abs: float = Field(ge=0.0)
    dw: float = Field(ge=0.0)
    rule: str = ""
    samples: int = 0

    def bounds(self) -> dict[str, float]:
        return {"dv_rel": self.dv_rel, "dv_abs": self.dv_abs, "dw": self.dw}


class ErrorModel(BaseModel):
    """A learned error model (see the module docstring); ``load``/``save`` read and write its TOML."""

    model_config = ConfigDict(extra="forbid")
    format: str = FORMAT
    created: str = ""
    rule: str = ""
    clock: str = CLOCK_RULE
    confidence: float = Field(0.95, gt=0.0, lt=1.0)
    margin_m: float = Field(0.5, ge=0.0)
    risks: list[float]
    sources: list[Source] = Field(default_factory=list)
    bins: list[PseudorangeBin] = Field(default_factory=list)
    #: the bounds of the range rates (m/s, from the Doppler: :mod:`shared.gnss.range_rate`), by the same
    #: rule and bins; empty when no source had Doppler
    rates: list[PseudorangeBin] = Field(default_factory=list)
    odometry: OdometryModel | None = None

    @model_validator(mode="after")
    def _known_format(self) -> ErrorModel:
        if self.format != FORMAT:
            raise ValueError(f"format {self.format!r} is not {FORMAT!r}")
        if not self.risks or any(not 0.0 < p < 1.0 for p in self.risks):
            raise ValueError("risks must be probabilities in (0, 1)")
        return self

    # -- files -------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> ErrorModel:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ErrorModelError(f"error model {path}: no such file") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ErrorModelError(f"error model {path}: not TOML ({err})") from None
        try:
            return cls.model_validate(data)
        except ValidationError as err:
            first = err.errors()[0]
            where = ".".join(str(x) for x in first["loc"])
            raise ErrorModelError(f"error model {path}: {where}: {first['msg']}") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml())

    def to_toml(self) -> str:
        """The model as TOML (flat scalars and lists; no TOML writer needed for this shape)."""

        def val(v: object) -> str:
            if isinstance(v, str):
                return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, float):
                return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
            if isinstance(v, list | tuple):
                return "[" + ", ".join(val(x) for x in v) + "]"
            return str(v)

        lines = ["# setloc error model: learned pseudorange and odometry bounds (setloc calibrate)"]
        for k in ("format", "created", "rule", "clock", "confidence", "margin_m", "risks"):
            lines.append(f"{k} = {val(getattr(self, k))}")
        if self.odometry is not None:
            lines.append("\n[odometry]")
            lines += [f"{k} = {val(v)}" for k, v in self.odometry.model_dump().items()]
        for s in self.sources:
            lines.append("\n[[sources]]")
            lines += [f"{k} = {val(v)}" for k, v in s.model_dump().items()]
        for b in self.bins:
            lines.append("\n[[bins]]")
            lines += [f"{k} = {val(v)}" for k, v in b.model_dump().items()]
        for b in self.rates:
            lines.append("\n[[rates]]")
            lines += [f"{k} = {val(v)}" for k, v in b.model_dump().items()]
        return "\n".join(lines) + "\n"

    # -- use ---------------------------------------------------------------------------------------
    def source_hashes(self) -> set[str]:
        return {s.sha256 for s in self.sources}

    def describe(self) -> str:
        names = ", ".join(s.name for s in self.sources) or "no recorded source"
        return f"learned from {names}"

    def bin_for(
        self, system: str, cn0: float, el_deg: float, risk: float, rates: bool = False
    ) -> PseudorangeBin | None:
        """The bin holding (C/N0, elevation) with a bound at ``risk``: the system's, else the pooled
        one; where that cell has too few residuals for ``risk``, the nearest pooled cell of lower C/N0
        (then lower elevation) that has one — errors grow as C/N0 and elevation fall, so a weaker
        cell's bound is the conservative stand-in. ``rates``: among the range rates' bins."""
        bins = self.rates if rates else self.bins
        for want in (system, "*"):
            for b in bins:
                if b.system == want and b.holds(cn0, el_deg) and b.at(risk) is not None:
                    return b
        weaker = [
            b
            for b in bins
            if b.system == "*" and b.cn0[0] <= cn0 and b.elevation[0] <= el_deg and b.at(risk) is not None
        ]
        if not weaker:
            return None
        return max(weaker, key=lambda b: (b.cn0[0], b.elevation[0]))

    def bounds(
        self, systems: Sequence[str], cn0: Array, el_deg: Array, risk: float, rates: bool = False
    ) -> tuple[Array, Array]:
        """Lower and upper error bounds (m; m/s for ``rates``) per satellite at ``risk``; NaN where
        none exists."""
        lo = np.full(len(systems), np.nan)
        hi = np.full(len(systems), np.nan)
        for i, s in enumerate(systems):
            b = self.bin_for(s, float(cn0[i]), float(el_deg[i]), risk, rates)
            if b is not None:
                lo[i], hi[i] = b.at(risk)  # type: ignore[misc]
        return lo, hi


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# -- calibration ----------------------------------------------------------------------------------------
@dataclass
class Residuals:
    """Calibration residuals (m) with each one's system, C/N0 (dB-Hz), elevation (degrees) and
    epoch time (s; NaN where unknown)."""

    system: list[str]
    cn0: Array
    elevation: Array
    value: Array
    t: Array | None = None

    def __post_init__(self) -> None:
        if self.t is None:
            self.t = np.full(self.value.size, np.nan)

    @classmethod
    def concat(cls, parts: Iterable[Residuals]) -> Residuals:
        parts = list(parts)
        cat = lambda f: np.concatenate([getattr(p, f) for p in parts]) if parts else np.zeros(0)  # noqa: E731
        return cls([s for p in parts for s in p.system], cat("cn0"), cat("elevation"), cat("value"), cat("t"))

    def __len__(self) -> int:
        return int(self.value.size)


class TruthTable:
    """The true (e, n, u) of a run at any time (built once: the calibration asks at every epoch)."""

    def __init__(self, truth: Sequence[Truth]) -> None:
        self.t = np.array([m.t for m in truth])
        self.enu = np.array([[m.e, m.n, m.u] for m in truth]).reshape(-1, 3)
        self.static = self.t.size == 1 or bool(np.ptp(self.enu[:, 0]) + np.ptp(self.enu[:, 1]) < 1e-3)

    def at(self, t: float, tolerance_s: float = 0.05) -> Array | None:
        """The sample within ``tolerance_s``, or the linear interpolation between samples at most
        1.5 s apart; a static point holds over its span ± 1 s; None elsewhere."""
        ts = self.t
        if not ts.size:
            return None
        if self.static:
            return self.enu[0].copy() if ts[0] - 1.0 <= t <= ts[-1] + 1.0 else None
        i = int(np.searchsorted(ts, t))
        for j in (i - 1, i):
            if 0 <= j < ts.size and abs(ts[j] - t) <= tolerance_s:
                return self.enu[j].copy()
        if 0 < i < ts.size and ts[i] - ts[i - 1] <= 1.5:
            w = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
            return (1 - w) * self.enu[i - 1] + w * self.enu[i]
        return None


def _epoch_ranges(epoch: GnssEpoch, x: Array) -> tuple[Array, Array, Array, Array]:
    """Per satellite of one epoch at the true position ``x``: ``ρ − |x − s|``, elevation (°), C/N0
    and system."""
    pos = np.array([s.pos for s in epoch.sats]).reshape(-1, 3)
    d = pos - x
    r = np.linalg.norm(d, axis=1)
    raw = np.array([s.rho for s in epoch.sats]) - r
    el = np.degrees(np.arcsin(d[:, 2] / r)) if r.size else np.zeros(0)
    return raw, el, np.array([s.cn0 for s in epoch.sats]), np.array([s.prn[0] for s in epoch.sats])


def epoch_clocks(raw: Array, el: Array, cn0: Array, system: Array) -> dict[str, float]:
    """One epoch's own clock estimate per system (systems with ≥ 3 satellites): the median of
    ``raw`` over its satellites with C/N0 ≥ 40 dB-Hz and elevation ≥ 25° (at least two; else the
    three strongest)."""
    out = {}
    for sysname in sorted(set(system)):
        idx = np.flatnonzero(system == sysname)
        if idx.size < 3:
            continue
        ref = idx[(cn0[idx] >= 40.0) & (el[idx] >= 25.0)]
        if ref.size < 2:
            ref = idx[np.argsort(-cn0[idx])[:3]]
        out[str(sysname)] = float(np.median(raw[ref]))
    return out


def smooth_clocks(
    t: Array,
    b: Array,
    half_window_s: float = CLOCK_HALF_WINDOW_S,
    jump_m: float = CLOCK_JUMP_M,
    min_epochs: int = CLOCK_MIN_EPOCHS,
) -> Array:
    """A receiver clock's per-epoch estimates ``b`` (m, at increasing times ``t``) replaced by a
    robust local line through them: within ± ``half_window_s`` and the same segment between jumps
    (a step departing from the median drift by more than ``jump_m``), the Theil–Sen line (median of
    the pairwise slopes, then the median intercept: robust to reflected epochs up to half the
    window), taken at the epoch. An epoch with fewer than ``min_epochs`` estimates in its window
    keeps its own."""
    t = np.asarray(t, float)
    b = np.asarray(b, float)
    out = b.copy()
    if t.size < min_epochs:
        return out
    dt = np.diff(t)
    drift = float(np.median(np.diff(b) / np.maximum(dt, 1e-6)))
    segment = np.concatenate([[0], np.cumsum(np.abs(np.diff(b) - drift * dt) > jump_m)])
    for i in range(t.size):
        w = np.flatnonzero((segment == segment[i]) & (np.abs(t - t[i]) <= half_window_s))
        if w.size < min_epochs:
            continue
        x, y = t[w] - t[i], b[w]
        j, k = np.triu_indices(w.size, 1)
        apart = x[k] != x[j]  # two estimates at one time (a repeated epoch) give no slope
        if not apart.any():
            continue
        slope = float(np.median((y[k] - y[j])[apart] / (x[k] - x[j])[apart]))
        out[i] = float(np.median(y - slope * x))
    return out


def run_residuals(epochs: Sequence[GnssEpoch], truth: Sequence[Truth]) -> Residuals:
    """The residuals ``ρ − |x − s| − b`` of every epoch that has a true position ``x``, the clock
    ``b`` per system by :data:`CLOCK_RULE` (:func:`epoch_clocks`, then :func:`smooth_clocks`)."""
    table = TruthTable(truth)
    rows = []  # (t, raw, el, cn0, system, clocks) of each epoch with a truth and a clock
    for ep in epochs:
        x = table.at(ep.t)
        if x is None or not ep.sats:
            continue
        raw, el, cn0, system = _epoch_ranges(ep, x)
        clocks = epoch_clocks(raw, el, cn0, system)
        if clocks:
            rows.append((ep.t, raw, el, cn0, system, clocks))
    smoothed: dict[tuple[int, str], float] = {}
    for sysname in sorted({s for row in rows for s in row[5]}):
        at = sorted((i for i, row in enumerate(rows) if sysname in row[5]), key=lambda i: rows[i][0])
        curve = smooth_clocks(np.array([rows[i][0] for i in at]), np.array([rows[i][5][sysname] for i in at]))
        smoothed.update({(i, sysname): float(c) for i, c in zip(at, curve, strict=True)})
    parts = []
    for i, (t_ep, raw, el, cn0, system, clocks) in enumerate(rows):
        for sysname in clocks:
            idx = np.flatnonzero(system == sysname)
            value = raw[idx] - smoothed[(i, sysname)]
            parts.append(Residuals([sysname] * idx.size, cn0[idx], el[idx], value, np.full(idx.size, t_ep)))
    return Residuals.concat(parts)


def outliers_at_best_clock(value: Array, lower: Array, upper: Array, system: Sequence[str]) -> int:
    """The fewest of one epoch's residuals ``value`` left outside their bounds ``[lower, upper]`` by
    one clock shift per system — what the positioner's q-relaxed test needs at the true position,
    the clocks being free (Appendix A): a residual holds for shifts in ``[value − upper, value −
    lower]``, and the best shift of a system is where most of its intervals overlap."""
    system = np.asarray(system)
    left = 0
    for s in set(system.tolist()):
        i = np.flatnonzero(system == s)
        a, b = value[i] - upper[i], value[i] - lower[i]
        # the deepest overlap is reached at some interval's left end
        depth = ((a[None, :] <= a[:, None]) & (a[:, None] <= b[None, :])).sum(axis=1)
        left += int(i.size - depth.max())
    return left


def _edges(edges: Sequence[float]) -> list[tuple[float, float]]:
    e = [-math.inf, *sorted(edges), math.inf]
    return list(itertools.pairwise(e))


def learn_bins(
    res: Residuals,
    risks: Sequence[float] = DEFAULT_RISKS,
    cn0_edges: Sequence[float] = DEFAULT_CN0_EDGES,
    elevation_edges: Sequence[float] = DEFAULT_ELEVATION_EDGES,
    confidence: float = 0.95,
    margin_m: float = 0.5,
) -> list[PseudorangeBin]:
    """The bins of every system and the pooled ``*`` bins, by the conservative rule."""
    system = np.array(res.system)
    out = []
    for sysname in [*sorted(set(res.system)), "*"]:
        mine = np.ones(len(res), bool) if sysname == "*" else system == sysname
        for c0, c1 in _edges(cn0_edges):
            for e0, e1 in _edges(elevation_edges):
                sel = mine & (res.cn0 >= c0) & (res.cn0 < c1) & (res.elevation >= e0) & (res.elevation < e1)
                v = res.value[sel]
                b = PseudorangeBin(system=sysname, cn0=(c0, c1), elevation=(e0, e1), n=int(v.size))
                for p in sorted(risks, reverse=True):
                    k = exceedances_allowed(v.size, p, confidence) if v.size else None
                    if k is None:
                        continue
                    lo, hi = narrowest_bound(v, k)
                    b.risk.append(float(p))  # written to the millimetre, rounded outward
                    b.lower.append(math.floor((lo - margin_m) * 1e3) / 1e3)
                    b.upper.append(math.ceil((hi + margin_m) * 1e3) / 1e3)
                if b.n:
                    out.append(b)
    return out


def learn_odometry(
    odometry: Sequence[Odometry],
    truth: Sequence[Truth],
    half_window_s: float = 2.0,
    risk: float = 0.01,
    confidence: float = 0.95,
    factor: float = 1.2,
) -> OdometryModel | None:
    """Odometry bounds from the truth's derivatives: at each odometry sample, the true speed is the
    truth's path length over ±``half_window_s`` (two chords) and the true yaw rate the change of the
    chords' headings, against the odometry's means over the same spans (yaw rate: samples moving
    ≥ 2 m/s, where a heading exists). ``dv_rel`` is the median relative speed error's magnitude plus
    0.5 %; ``dv_abs`` and ``dw`` the remaining errors' bound at ``risk`` by the conservative rule
    (the truth's own jumps are among the errors left out), times ``factor``."""
    if len(odometry) < 2 or len(truth) < 2:
        return None
    h = half_window_s
    to = np.array([m.t for m in odometry])
    tt = np.array([m.t for m in truth])
    en = np.array([[m.e, m.n] for m in truth])
    ts = to[(to >= tt[0] + h) & (to <= tt[-1] - h) & (to >= to[0] + h) & (to <= to[-1] - h)]
    if ts.size < 10:
        return None

    def at(x: Array) -> Array:
        return np.stack([np.interp(x, tt, en[:, 0]), np.interp(x, tt, en[:, 1])], axis=-1)

    def mean_of(values: Array, a: Array, b: Array) -> Array:
        c = np.concatenate([[0.0], np.cumsum(values[:-1] * np.diff(to))])
        return (np.interp(b, to, c) - np.interp(a, to, c)) / (b - a)

    a, m, b = at(ts - h), at(ts), at(ts + h)
    v_true = (np.linalg.norm(m - a, axis=1) + np.linalg.norm(b - m, axis=1)) / (2 * h)
    h1 = np.arctan2((m - a)[:, 1], (m - a)[:, 0])
    h2 = np.arctan2((b - m)[:, 1], (b - m)[:, 0])
    w_true = ((h2 - h1 + math.pi) % (2 * math.pi) - math.pi) / h
    v_odo = mean_of(np.array([o.speed for o in odometry]), ts - h, ts + h)
    w_odo = mean_of(np.array([o.yaw_rate for o in odometry]), ts - h / 2, ts + h / 2)
    moving = v_true >= 2.0
    if moving.sum() < 10:
        return None
    dv = v_odo - v_true
    dv_rel = abs(float(np.median(dv[moving] / v_true[moving]))) + 0.005
    rest = np.abs(dv) - dv_rel * np.abs(v_odo)
    dw = np.abs(w_odo - w_true)[moving]

    def bound(x: Array) -> float:
        k = exceedances_allowed(x.size, risk, confidence)
        if k is None:
            return float(x.max())
        return float(np.sort(x)[x.size - 1 - k])

    return OdometryModel(
        dv_rel=round(dv_rel, 5),
        dv_abs=round(factor * max(bound(rest), 0.0) + 0.01, 4),
        dw=round(factor * bound(dw) + 1e-4, 5),
        rule=(
            f"truth derivatives over +-{h:g} s at each odometry sample (yaw rate: moving >= 2 m/s): dv_rel ="
            f" |median relative speed error| + 0.005; dv_abs, dw = {factor:g} x the bound at risk {risk:g}"
            f" (confidence {confidence:g}) of the remaining errors"
        ),
        samples=int(ts.size),
    )


def debiased_epoch(epoch: GnssEpoch, model: ErrorModel, risk: float = 0.05) -> GnssEpoch:
    """The epoch as a Gaussian estimator (weighted least squares, the CPF) sees it under the model:
    each pseudorange moved by its bound's centre at ``risk``, its σ the bound's half-width over
    ``Φ⁻¹(1 − risk/2)``; satellites without a bound at ``risk`` left out. Elevations are taken from
    the local frame's origin (the satellites are 20,000 km away: a few km change them little)."""
    from statistics import NormalDist

    if not epoch.sats:
        return epoch
    z = NormalDist().inv_cdf(1.0 - risk / 2.0)
    pos = np.array([s.pos for s in epoch.sats])
    el = np.degrees(np.arctan2(pos[:, 2], np.hypot(pos[:, 0], pos[:, 1])))
    lo, hi = model.bounds([s.prn[0] for s in epoch.sats], np.array([s.cn0 for s in epoch.sats]), el, risk)
    sats = [
        s.model_copy(
            update={"rho": s.rho - 0.5 * (lo[i] + hi[i]), "sigma": max(0.5 * (hi[i] - lo[i]) / z, 0.1)}
        )
        for i, s in enumerate(epoch.sats)
        if np.isfinite(lo[i])
    ]
    return epoch.model_copy(update={"sats": sats})
