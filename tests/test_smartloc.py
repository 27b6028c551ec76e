"""smartLoc recordings (sim_feeder/smartloc.py): system codes, one clock per system, the vehicle's
own odometry, the truth; and the Earth-rotation correction checked against the truth on the Berlin
drive (../shared/data)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.estimators.pipeline import Run
from shared.gnss.ephemeris import C
from sim_feeder.smartloc import SmartLocError, earth_rotation_check, prn_of, read_smartloc
from tests.conftest import SHARED_DATA

BERLIN = SHARED_DATA / "gnss" / "berlin-potsdamer-platz"
RX = np.array([3785108.11, 899901.49, 5037234.46])  # the drive's first true position (ECEF, m)


def write_drive(tmp_path, clocks=(1200.0, -3400.0)):
    """Two epochs of six GPS, two GLONASS and one Galileo satellite around RX, pseudoranges exact
    for a GPS clock and a GLONASS clock (m) and satellite positions in the frame of reception (no
    Earth rotation), odometry and truth at both times."""
    rng = np.random.default_rng(1)
    lines = []
    for t in (0.0, 0.2):
        for k, (sys_, sid) in enumerate(
            [(1, i) for i in (2, 5, 12, 15, 24, 29)] + [(4, 301), (4, 320), (8, 11)]
        ):
            d = rng.normal(size=3)
            d[2] = abs(d[2]) + 0.3
            sat = RX + 2.2e7 * d / np.linalg.norm(d)
            rho = float(np.linalg.norm(sat - RX)) + (clocks[0] if sys_ == 1 else clocks[1])
            x, y, z = (float(v) for v in sat)
            lines.append(f"pseudorange3 {t} {rho!r} 4 {x!r} {y!r} {z!r} {sid} {sys_} {30 + k} {40 + k}")
        lines.append(f"odom3 {t} 5.5 0 0 0 0 -0.01 0.0025 0.0009 0.0009 4e-06 4e-06 4e-06")
    inp = tmp_path / "drive_Input.txt"
    inp.write_text("\n".join(lines) + "\n")
    gt = tmp_path / "drive_GT.txt"
    gt.write_text(
        "".join(f"point3 {t} {RX[0]} {RX[1] + 1.1 * t} {RX[2]} 0 0 0 0 0 0 0 0 0\n" for t in (0.0, 0.2))
    )
    return inp, gt


def test_systems_clocks_odometry_and_truth(tmp_path):
    inp, gt = write_drive(tmp_path)
    run = read_smartloc(inp, gt, earth_rotation=False)
    assert isinstance(run, Run) and run.drivable_map() is None
    assert [len(e.sats) for e in run.epochs] == [8, 8]
    assert {s.prn for s in run.epochs[0].sats} == {"G02", "G05", "G12", "G15", "G24", "G29", "R01", "R20"}
    assert run.sats_per_system == {"G": 12, "R": 4}
    assert any("2 of system 8" in n for n in run.notes), run.notes  # Galileo: left out, counted
    assert run.epochs[0].sats[0].sigma == pytest.approx(2.0) and run.epochs[0].sats[0].cn0 == 40.0
    assert [(o.t, o.speed, o.yaw_rate) for o in run.odometry] == [(0.0, 5.5, -0.01), (0.2, 5.5, -0.01)]
    assert run.truth[0].e == pytest.approx(0.0, abs=1e-6) and run.truth[1].speed > 0
    # one clock per system: the least squares with two clocks finds the position and both clocks
    from shared.gnss.pseudorange import single_point

    pos, clocks, res = single_point(run.corrected[0], RX + 50.0, systems=["G", "R"])
    assert np.linalg.norm(pos - RX) < 1e-3 and clocks == pytest.approx([1200.0, -3400.0], abs=1e-3)
    assert np.abs(res).max() < 1e-3
    # the Earth's rotation turns each satellite by ω·τ about the z axis, towards the west in the frame
    rot = read_smartloc(inp, gt, earth_rotation=True)
    moved = np.linalg.norm(rot.corrected[0].sat_ecef - run.corrected[0].sat_ecef, axis=1)
    tau = np.linalg.norm(run.corrected[0].sat_ecef - RX, axis=1) / C
    r_xy = np.linalg.norm(run.corrected[0].sat_ecef[:, :2], axis=1)
    assert moved == pytest.approx(7.2921151467e-5 * tau * r_xy, rel=1e-3)


def test_bad_files_are_named(tmp_path):
    with pytest.raises(SmartLocError, match="no such file"):
        read_smartloc(tmp_path / "nope.txt", tmp_path / "gt.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("pseudorange3 0 abc 4 1 2 3 5 1 30 40\n")
    with pytest.raises(SmartLocError, match="not a number"):
        read_smartloc(bad, bad)
    assert prn_of(8, 11) is None
    with pytest.raises(SmartLocError, match="not a PRN"):
        prn_of(1, 150)


@pytest.mark.skipif(not BERLIN.is_dir(), reason=f"the Berlin smartLoc drive is not here ({BERLIN})")
def test_berlin_drive_and_its_earth_rotation():
    """The whole drive reads as the data's README counts it, and rotating the satellites into the
    frame of reception brings a least-squares fix ~10 m closer to the truth (median)."""
    inp, gt = BERLIN / "Berlin_Potsdamer_Platz_Input.txt", BERLIN / "Berlin_Potsdamer_Platz_GT.txt"
    run = read_smartloc(inp, gt)
    raw = read_smartloc(inp, gt, earth_rotation=False)
    assert len(run.epochs) == 1372 and len(run.odometry) == 1372 and len(run.truth) == 1372
    assert run.sats_per_system == {"G": 11193, "R": 8845}
    assert 280.0 < run.duration_s < 285.0
    check = earth_rotation_check(run, raw)
    print(f"\nleast squares against the truth: {check}")
    assert check["corrected_epochs"] == check["uncorrected_epochs"] == 1372
    assert check["corrected_median_m"] < 30.0 < 35.0 < check["uncorrected_median_m"]
    assert check["corrected_p95_m"] < check["uncorrected_p95_m"]
