"""Faults injected into a run's GNSS epochs, to test the estimators on real data against known
failures: a range error on one satellite (a reflection the error model never saw), an outage of
every pseudorange (a tunnel, a receiver restart). The truth, the odometry and the other satellites
are left as they were; what was done is described in the run's notes and in ``run.json``.

Times are seconds from the run's first epoch. A range error is added to the pseudorange of one
satellite, the given one or the highest used (C/N0 at or above the mask) at the window's first
epoch with satellites: high satellites are the ones every fix trusts most."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.protocol.messages import GnssEpoch

PRN = Annotated[str, Field(pattern=r"^[A-Z][0-9]{2}$")]


class FaultError(ValueError):
    """A fault that cannot be applied to this run (outside it, or no satellite to bias)."""


class RangeBias(BaseModel):
    """``metres`` added to one satellite's pseudorange from ``start_s`` for ``duration_s``."""

    model_config = ConfigDict(extra="forbid")

    start_s: float = Field(ge=0.0)
    duration_s: float = Field(gt=0.0)
    metres: float
    prn: PRN | None = None  # None: the highest satellite used at the window's start
    cn0_mask: float = 35.0  # the satellites a fix uses (the positioner's default mask)


class Outage(BaseModel):
    """No pseudorange from ``start_s`` for ``duration_s``: the epochs come, empty."""

    model_config = ConfigDict(extra="forbid")

    start_s: float = Field(ge=0.0)
    duration_s: float = Field(gt=0.0)


class FaultPlan(BaseModel):
    model_config = ConfigDict(extra="forbid")

    biases: list[RangeBias] = Field(default_factory=list)
    outages: list[Outage] = Field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.biases or self.outages)

    def outage_end_s(self) -> float | None:
        """The end of the last outage (s from the run's first epoch), None without one."""
        return max((o.start_s + o.duration_s for o in self.outages), default=None)


def elevation_deg(pos: np.ndarray) -> np.ndarray:
    """Elevation (°) of satellites at local ENU positions ``pos`` (n, 3), seen from the frame's origin
    (a drive spans a few kilometres: 20,000 km away the angle changes by hundredths of a degree)."""
    return np.degrees(np.arcsin(pos[:, 2] / np.linalg.norm(pos, axis=1)))


def _window(epochs: list[GnssEpoch], t0: float, start_s: float, duration_s: float, what: str) -> list[int]:
    lo, hi = t0 + start_s, t0 + start_s + duration_s
    idx = [i for i, ep in enumerate(epochs) if lo <= ep.t < hi]
    if not idx:
        span = epochs[-1].t - t0
        raise FaultError(
            f"{what} at {start_s:g} s for {duration_s:g} s: no epoch of the run in it (it spans {span:.1f} s)"
        )
    return idx


def _biased_prn(epochs: list[GnssEpoch], idx: list[int], bias: RangeBias) -> str:
    if bias.prn is not None:
        if not any(s.prn == bias.prn for i in idx for s in epochs[i].sats):
            raise FaultError(f"range error on {bias.prn} at {bias.start_s:g} s: it is not tracked then")
        return bias.prn
    for i in idx:
        used = [s for s in epochs[i].sats if s.cn0 >= bias.cn0_mask]
        if used:
            el = elevation_deg(np.array([s.pos for s in used]))
            return used[int(np.argmax(el))].prn
    raise FaultError(
        f"range error at {bias.start_s:g} s: no satellite at ≥ {bias.cn0_mask:g} dB-Hz in its window"
    )


def inject_faults(epochs: list[GnssEpoch], plan: FaultPlan) -> tuple[list[GnssEpoch], list[str]]:
    """The epochs with ``plan``'s faults (new messages; the given ones untouched) and a line per fault
    saying what was done. Raises :class:`FaultError` for a fault outside the run."""
    if not epochs:
        raise FaultError("the run has no GNSS epoch to inject faults into")
    t0 = epochs[0].t
    out = list(epochs)
    notes = []
    for b in plan.biases:
        idx = _window(out, t0, b.start_s, b.duration_s, "range error")
        prn = _biased_prn(out, idx, b)
        hit = 0
        for i in idx:
            sats = [
                s.model_copy(update={"rho": s.rho + b.metres}) if s.prn == prn else s for s in out[i].sats
            ]
            hit += any(s.prn == prn for s in sats)
            out[i] = out[i].model_copy(update={"sats": sats})
        el = [float(elevation_deg(np.array([s.pos]))[0]) for i in idx for s in out[i].sats if s.prn == prn]
        notes.append(
            f"fault: {b.metres:+g} m on {prn} (elevation {min(el):.0f}–{max(el):.0f}°) from {b.start_s:g} s "
            f"for {b.duration_s:g} s ({hit} epochs)"
        )
    for o in plan.outages:
        idx = _window(out, t0, o.start_s, o.duration_s, "outage")
        for i in idx:
            out[i] = out[i].model_copy(update={"sats": []})
        notes.append(f"fault: no pseudorange from {o.start_s:g} s for {o.duration_s:g} s ({len(idx)} epochs)")
    return out, notes


def after(t: np.ndarray, t0: float, plan: FaultPlan) -> np.ndarray:
    """Which of the data times ``t`` come after the plan's last outage (all without one)."""
    end = plan.outage_end_s()
    return np.ones(t.shape, bool) if end is None else t >= t0 + end


def during_bias(t: np.ndarray, t0: float, plan: FaultPlan) -> np.ndarray:
    """Which of the data times ``t`` lie in a range error's window (half-open, as injected)."""
    out = np.zeros(t.shape, bool)
    for b in plan.biases:
        out |= (t >= t0 + b.start_s) & (t < t0 + b.start_s + b.duration_s)
    return out
