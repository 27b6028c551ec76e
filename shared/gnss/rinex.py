"""RINEX 2.x / 3.x observation and navigation files, read with georinex.

:func:`load_observations` gives, per epoch, the single-frequency code pseudorange and C/N0 of every
GPS and BeiDou satellite (the first observable present in a preference list per system);
:func:`load_navigation` the broadcast ephemeris per constellation and the Klobuchar coefficients.

georinex's RINEX 3 navigation reader turns a record into NaN when one of its numeric fields is
blank (spare fields, as some stations write them): such files are read through a copy whose blank
fields are zeros (the RINEX meaning of a blank spare field).
"""

from __future__ import annotations

import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.gnss.ephemeris import BDT_OFFSET, Ephemeris, ephemeris_from_georinex, gps_seconds

Array = np.ndarray

#: code observables by preference: GPS L1 C/A, BeiDou B1I (RINEX 3.02 calls it C1I, 3.03+ C2I)
CODES = {"G": ("C1C", "C1", "P1", "C1W"), "C": ("C2I", "C1I", "C2")}
CN0 = {"C1C": "S1C", "C1": "S1", "P1": "S1", "C1W": "S1W", "C2I": "S2I", "C1I": "S1I", "C2": "S2"}
#: the Doppler observable on the same signal as each code (Hz; positive when the satellite approaches)
DOPPLER = {"C1C": "D1C", "C1": "D1", "P1": "D1", "C1W": "D1W", "C2I": "D2I", "C1I": "D1I", "C2": "D2"}


class RinexError(ValueError):
    """A RINEX file that cannot be read or holds nothing usable."""


@dataclass
class ObservationEpoch:
    """The code measurements of one epoch: GPST ``t`` (s), satellite ids, pseudoranges (m), C/N0
    (dB-Hz, NaN where the file has none) and Doppler on the same signal (Hz, NaN where none)."""

    t: float
    prns: list[str]
    rho: Array
    cn0: Array
    doppler: Array | None = None


@dataclass
class Navigation:
    ephemeris: dict[str, Ephemeris]
    klobuchar: Array | None  # alpha0..3, beta0..3 (GPS broadcast), None when absent


def _georinex():
    try:
        import georinex
    except ImportError as exc:  # pragma: no cover (a dependency of the package)
        raise RinexError(f"reading RINEX needs georinex ({exc})") from None
    return georinex


def _load(path: Path, **kw):
    if not path.exists():
        raise RinexError(f"{path} does not exist")
    gr = _georinex()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return gr.load(path, **kw)
        except Exception as exc:
            raise RinexError(
                f"{path}: not a RINEX file georinex can read ({type(exc).__name__}: {exc})"
            ) from None


def _zero_blank_fields(src: Path, dst: Path) -> None:
    """Copy a RINEX 3 navigation file with each blank 19-character data field written as zero."""
    lines = src.read_text(errors="replace").splitlines()
    out, header = [], True
    for line in lines:
        if header:
            out.append(line)
            header = "END OF HEADER" not in line
            continue
        if line.startswith("    "):
            line = line.ljust(80)
            fields = [line[4 + 19 * i : 23 + 19 * i] for i in range(4)]
            line = "    " + "".join(f if f.strip() else " 0.000000000000D+00" for f in fields)
        out.append(line.rstrip())
    dst.write_text("\n".join(out) + "\n")


def load_navigation(*paths: str | Path) -> Navigation:
    """GPS and BeiDou ephemeris of one or more navigation files, merged per constellation."""
    ephs: dict[str, list[Ephemeris]] = {}
    klob = None
    for p in paths:
        path = Path(p)
        nav = _load(path)
        if nav.attrs.get("version", 2) >= 3 and _all_nan(nav):
            with tempfile.TemporaryDirectory() as tmp:
                fixed = Path(tmp) / path.name
                _zero_blank_fields(path, fixed)
                nav = _load(fixed)
        for system, eph in ephemeris_from_georinex(nav).items():
            ephs.setdefault(system, []).append(eph)
        for key in ("ionospheric_corr_GPS", "ion_alpha"):
            if key in nav.attrs and klob is None:
                v = np.asarray(nav.attrs[key], dtype=float).ravel()
                if v.size == 8:
                    klob = v
        if klob is None and "ion_alpha" in nav.attrs and "ion_beta" in nav.attrs:
            klob = np.concatenate([nav.attrs["ion_alpha"], nav.attrs["ion_beta"]]).astype(float)
    merged = {s: _merge(v) for s, v in ephs.items()}
    if not any(e.prn.size for e in merged.values()):
        raise RinexError(f"no GPS or BeiDou ephemeris in {', '.join(map(str, paths))}")
    return Navigation(merged, klob)


def _all_nan(nav) -> bool:
    return "sqrtA" in nav and not np.isfinite(np.asarray(nav["sqrtA"].values, dtype=float)).any()


def _merge(parts: list[Ephemeris]) -> Ephemeris:
    if len(parts) == 1:
        return parts[0]
    base = parts[0]
    kw = {}
    for name in Ephemeris.__dataclass_fields__:
        vals = [getattr(p, name) for p in parts]
        kw[name] = np.concatenate(vals) if isinstance(vals[0], np.ndarray) else vals[0]
    kw["system"], kw["fit_s"] = base.system, base.fit_s
    return Ephemeris(**kw)


@dataclass
class Observations:
    epochs: list[ObservationEpoch]
    approx_position: Array | None  # the header's APPROX POSITION XYZ (ECEF m), None when absent


def load_observations(path: str | Path, systems: tuple[str, ...] = ("G", "C")) -> Observations:
    """Code pseudorange, C/N0 and Doppler of each GPS/BeiDou satellite of each epoch, in time order."""
    path = Path(path)
    obs = _load(path, use=set(systems))
    if "sv" not in obs.dims or obs.sizes.get("time", 0) == 0:
        raise RinexError(f"{path}: no observation of {', '.join(systems)}")
    t = gps_seconds(obs.time.values)
    if str(obs.attrs.get("time_system", "GPS")).upper().startswith("BDT"):
        t = t + BDT_OFFSET
    svs = np.asarray(obs.sv.values).astype(str)
    rho = np.full((t.size, svs.size), np.nan)
    cn0 = np.full((t.size, svs.size), np.nan)
    dop = np.full((t.size, svs.size), np.nan)
    for system in systems:
        cols = np.flatnonzero(np.char.startswith(svs, system))
        for code in CODES.get(system, ()):
            if code not in obs:
                continue
            vals = np.asarray(obs[code].values, dtype=float)[:, cols]
            take = np.isnan(rho[:, cols]) & np.isfinite(vals)
            sub = rho[:, cols]
            sub[take] = vals[take]
            rho[:, cols] = sub
            if CN0.get(code) in obs:
                s = np.asarray(obs[CN0[code]].values, dtype=float)[:, cols]
                c = cn0[:, cols]
                c[take] = s[take]
                cn0[:, cols] = c
            if DOPPLER.get(code) in obs:
                f = np.asarray(obs[DOPPLER[code]].values, dtype=float)[:, cols]
                d = dop[:, cols]
                d[take] = f[take]
                dop[:, cols] = d
    epochs = []
    for i in range(t.size):
        ok = np.isfinite(rho[i]) & (rho[i] > 1e7)
        if ok.any():
            epochs.append(ObservationEpoch(float(t[i]), list(svs[ok]), rho[i, ok], cn0[i, ok], dop[i, ok]))
    if not epochs:
        raise RinexError(f"{path}: no code pseudorange ({', '.join(c for s in systems for c in CODES[s])})")
    pos = obs.attrs.get("position")
    pos = np.asarray(pos, dtype=float) if pos is not None and np.linalg.norm(pos) > 1e6 else None
    return Observations(epochs, pos)
