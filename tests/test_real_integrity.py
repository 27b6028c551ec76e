"""Integrity on real streets, leave-one-drive-out (the slower suite of ``make test-real``): each drive
evaluated with an error model learned on the *other* data — the Hong Kong drive with the model of the
Berlin drive (the shipped default), the Berlin drive with the model of the Hong Kong drive, each
GEONET station with the other's. The domains must hold the truth within their risk."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from shared.integrity.risk import misses_allowed
from tests.conftest import ROOT, SHARED_DATA

GNSS = SHARED_DATA / "gnss"
pytestmark = [
    pytest.mark.realdata,
    pytest.mark.skipif(not GNSS.is_dir(), reason=f"the real GNSS recordings are not here ({GNSS} is absent)"),
]
HK = GNSS / "hk-tst-drive"
BERLIN = GNSS / "berlin-potsdamer-platz"
GEONET = GNSS / "rtklib-gsi"
STATIONS = {
    "0759": ("-3976219.5082", "3382372.5671", "3652512.9849"),
    "3040": ("-3978242.4348", "3382841.1715", "3649902.7667"),
}


def run_cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def _eval(out: Path, *args: str) -> dict:
    res = run_cli("eval", *args, "--out", str(out), "--quiet")
    if res.returncode != 0:
        pytest.fail(f"setloc eval failed ({res.returncode}):\n{res.stderr}")
    print(f"\n{res.stdout}")
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def hong_kong(tmp_path_factory) -> dict:
    """Two minutes of the Hong Kong drive (GPS + BeiDou, odometry from the truth, a height plane),
    the SMHF (q = 1), the CPF and least squares with the Berlin model."""
    return _eval(
        tmp_path_factory.mktemp("hk"),
        "--obs", str(HK / "COM3_190428_124409.obs"), "--nav", str(HK / "hksc1180.19n"),
        "--nav", str(HK / "hksc1180.19b"), "--systems", "G,C", "--truth", str(HK / "groundTruth_TST.csv"),
        "--odometry-from-truth", "--flat-height", "3", "6", "--duration", "120", "--q", "1", "--cpf", "--wls",
    )  # fmt: skip


@pytest.fixture(scope="module")
def berlin(tmp_path_factory) -> dict:
    """Two minutes of the Berlin drive (GPS + GLONASS, its own wheel speed and yaw rate, a height
    plane), the SMHF (q = 1) and the fixes without the pose prior, with the Hong Kong model."""
    return _eval(
        tmp_path_factory.mktemp("berlin"),
        "--smartloc", str(BERLIN / "Berlin_Potsdamer_Platz_Input.txt"),
        "--truth", str(BERLIN / "Berlin_Potsdamer_Platz_GT.txt"), "--flat-height", "0", "5",
        "--duration", "120", "--q", "1", "--error-model", "hong-kong", "--no-prior-fixes",
    )  # fmt: skip


@pytest.fixture(scope="module")
def hong_kong_rates(tmp_path_factory) -> dict:
    """The same two minutes of the Hong Kong drive, with the range rates' bounds learned on the Hong
    Kong static point (the other recording with Doppler): the heading from the rates."""
    static = GNSS / "hk-tst-static"
    if not static.is_dir():
        pytest.skip(f"the Hong Kong static recording is not here ({static} is absent)")
    out = tmp_path_factory.mktemp("hk-rates")
    res = run_cli(
        "calibrate", "--obs", str(static / "2020_06_03_TST_03.obs"), "--nav", str(static / "hksc155d.20n"),
        "--nav", str(static / "hksc155d.20b"), "--truth", str(static / "groundTruth_TST.csv"),
        "--out", str(out / "hk-static.toml"),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    return _eval(
        out / "run",
        "--obs", str(HK / "COM3_190428_124409.obs"), "--nav", str(HK / "hksc1180.19n"),
        "--nav", str(HK / "hksc1180.19b"), "--systems", "G,C", "--truth", str(HK / "groundTruth_TST.csv"),
        "--odometry-from-truth", "--flat-height", "3", "6", "--duration", "120", "--q", "1",
        "--rate-model", str(out / "hk-static.toml"),
    )  # fmt: skip


def test_the_heading_from_the_range_rates_narrows_and_keeps_the_truth(hong_kong, hong_kong_rates):
    """A tenth of R spent on the heading the Doppler gives: the domains still hold the truth within
    R, and they are narrower than without (on these two minutes 233 → 177 m radius mean)."""
    assert hong_kong_rates["error_model"]["rate_model"] == "hk-static.toml"
    f, base = hong_kong_rates["smhf_q1"], hong_kong["smhf_q1"]
    assert f["availability"] == 1.0 and f["stated_risk"] <= 1e-3 * (1 + 1e-9)
    _within(f["misses"], f["epochs"], 1e-3)
    print(f"radius mean {base['conf_radius_mean_m']:.0f} → {f['conf_radius_mean_m']:.0f} m")
    assert f["conf_radius_mean_m"] < base["conf_radius_mean_m"]


def _within(misses: int, n: int, risk: float) -> None:
    allowed = misses_allowed(n, risk)
    assert misses <= allowed, f"{misses} misses of {n}, {allowed} allowed at risk {risk:.3g}"


@pytest.mark.parametrize("drive", ["hong_kong", "berlin"])
def test_smhf_domains_hold_the_truth_within_their_risk(drive, request):
    s = request.getfixturevalue(drive)
    assert s["self_evaluation"] is False
    f = s["smhf_q1"]
    assert f["epochs"] >= 200, f"the SMHF did not start early enough ({f['epochs']} epochs)"
    assert f["availability"] == 1.0, "a domain lost after initialisation"
    _within(f["misses"], f["epochs"], 1e-3)


@pytest.mark.parametrize("drive", ["hong_kong", "berlin"])
def test_fixes_hold_the_truth_within_their_risk(drive, request):
    s = request.getfixturevalue(drive)
    for key in ("positioner", "positioner_noprior"):
        p = s.get(key)
        if p is None:
            continue
        n = round(p["fix_availability"] * p["epochs"])
        assert n >= 30, f"{key}: only {n} fixes"
        _within(p["fix_misses"], n, p["risk"])


def test_the_baselines_run_beside_the_smhf(hong_kong):
    for name in ("cpf", "wls"):
        assert hong_kong[name]["epochs"] > 0 and hong_kong[name]["hpe_median_m"] > 0


@pytest.mark.parametrize(("station", "model"), [("0759", "geonet-3040"), ("3040", "geonet-0759")])
def test_geonet_station_with_the_other_station_model(station, model, tmp_path):
    """Open sky, the map-less positioner (4D, ± 50 m about the reference), the bounds learned at the
    other station: every epoch a domain, containment within the binomial bound, boxes far smaller
    than the σ-model's (~36 m)."""
    s = _eval(
        tmp_path / station,
        "--obs", str(GEONET / f"{station}0920.05o"), "--nav", str(GEONET / f"{station}0920.05n"),
        "--reference-ecef", *STATIONS[station], "--no-map", "--q", "0", "--error-model", model,
    )  # fmt: skip
    p = s["positioner_q0"]
    assert p["fix_availability"] == 1.0
    _within(p["fix_misses"], p["epochs"], p["risk"])
    assert p["fix_box_width_median_m"] < 36.0


def test_berlin_domains_hold_the_truth_through_injected_faults(tmp_path):
    """The Berlin drive with the Hong Kong model and two faults no model was learned from (as
    ``bench/real_integrity.py``'s faults case, on 150 s): +250 m on the highest satellite for 10 s, then
    30 s without a pseudorange. The SMHF's domains hold the truth through both (misses within the
    binomial bound at their risk), and come back after the outage in ≥ 95 % of its epochs."""
    s = _eval(
        tmp_path / "faults",
        "--smartloc", str(BERLIN / "Berlin_Potsdamer_Platz_Input.txt"),
        "--truth", str(BERLIN / "Berlin_Potsdamer_Platz_GT.txt"), "--flat-height", "0", "5",
        "--duration", "150", "--q", "1", "--error-model", "hong-kong",
        "--fault-bias", "30", "10", "250", "--fault-outage", "60", "30",
    )  # fmt: skip
    notes = s["faults"]["notes"]
    assert len(notes) == 2 and "+250 m on" in notes[0] and "no pseudorange from 60 s for 30 s" in notes[1]
    f, figs = s["smhf_q1"], s["faults"]["smhf_q1"]
    _within(f["misses"], f["epochs"], 1e-3)
    bias, back = figs["during_bias"], figs["after_outage"]
    assert bias["epochs"] > 0 and bias["availability"] == 1.0
    assert bias["misses"] <= bias["misses_allowed_at_risk"]
    assert back["epochs"] >= 200 and back["availability"] >= 0.95, back
    assert back["misses"] <= back["misses_allowed_at_risk"]
