"""Faults injected into a run's epochs (``sim_feeder.faults``, ``setloc eval --fault-bias /
--fault-outage``): a range error lands on one satellite, in its window only; an outage empties the
epochs of its window; a fault outside the run is refused, saying why."""

from __future__ import annotations

import numpy as np
import pytest

from shared.protocol.messages import GnssEpoch, Satellite
from sim_feeder.faults import FaultError, FaultPlan, Outage, RangeBias, after, during_bias, inject_faults

R_ORBIT = 2.6e7


def _sat(prn: str, el_deg: float, cn0: float, rho: float) -> Satellite:
    el = np.radians(el_deg)
    pos = [R_ORBIT * np.cos(el), 0.0, R_ORBIT * np.sin(el)]
    return Satellite(prn=prn, pos=pos, rho=rho, sigma=3.0, cn0=cn0)


def _epochs(n: int = 50, dt: float = 0.2, t0: float = 1000.0) -> list[GnssEpoch]:
    return [
        GnssEpoch(
            t=t0 + k * dt,
            sats=[
                _sat("G01", 30.0, 45.0, 2.0e7 + k),
                _sat("G02", 80.0, 30.0, 2.1e7 + k),  # the highest, under the mask
                _sat("E11", 70.0, 42.0, 2.2e7 + k),  # the highest used
                _sat("C05", 10.0, 40.0, 2.3e7 + k),
            ],
        )
        for k in range(n)
    ]


def test_a_range_error_lands_on_the_highest_satellite_used_in_its_window_only():
    epochs = _epochs()
    plan = FaultPlan(biases=[RangeBias(start_s=2.0, duration_s=3.0, metres=250.0)])
    out, notes = inject_faults(epochs, plan)
    assert len(out) == len(epochs) and "E11" in notes[0] and "(15 epochs)" in notes[0]
    for ep, old in zip(out, epochs, strict=True):
        inside = 1002.0 <= ep.t < 1005.0
        for s, s0 in zip(ep.sats, old.sats, strict=True):
            assert s.rho - s0.rho == pytest.approx(250.0 if inside and s.prn == "E11" else 0.0)
    assert epochs[12].sats[2].rho == 2.2e7 + 12  # the given epochs are left as they were


def test_a_named_satellite_and_an_outage():
    epochs = _epochs()
    plan = FaultPlan(
        biases=[RangeBias(start_s=0.0, duration_s=1.0, metres=-40.0, prn="C05")],
        outages=[Outage(start_s=4.0, duration_s=2.0)],
    )
    out, notes = inject_faults(epochs, plan)
    assert out[0].sats[3].rho == pytest.approx(epochs[0].sats[3].rho - 40.0)
    empty = [ep.t for ep in out if not ep.sats]
    assert empty == [ep.t for ep in epochs if 1004.0 <= ep.t < 1006.0] and len(empty) == 10
    assert "no pseudorange from 4 s for 2 s (10 epochs)" in notes[1]
    t = np.array([ep.t for ep in epochs])
    assert after(t, 1000.0, plan).sum() == 20 and not after(t, 1000.0, plan)[:30].any()
    assert during_bias(t, 1000.0, plan).sum() == 5


@pytest.mark.parametrize(
    ("plan", "message"),
    [
        (FaultPlan(outages=[Outage(start_s=20.0, duration_s=5.0)]), "no epoch of the run in it"),
        (FaultPlan(biases=[RangeBias(start_s=1.0, duration_s=1.0, metres=9.0, prn="R07")]), "not tracked"),
        (
            FaultPlan(biases=[RangeBias(start_s=1.0, duration_s=1.0, metres=9.0, cn0_mask=50.0)]),
            "no satellite",
        ),
    ],
)
def test_a_fault_that_cannot_be_applied_is_refused(plan, message):
    with pytest.raises(FaultError, match=message):
        inject_faults(_epochs(), plan)
