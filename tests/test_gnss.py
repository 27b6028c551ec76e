"""GNSS input from real receiver files (../shared/data): RINEX reading, broadcast orbits and clocks of
GPS and BeiDou (GEO included), corrections, and single-point positions at known stations."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from shared.ephemeris import is_beidou_geo
from shared.geodesy import LocalFrame, ecef_to_geodetic, geodetic_to_ecef
from shared.pseudorange import correct, single_point
from shared.rinex import RinexError, load_navigation, load_observations
from tests.conftest import SHARED_DATA

GNSS = SHARED_DATA / "gnss"
needs_data = pytest.mark.skipif(
    not GNSS.is_dir(), reason=f"the real GNSS recordings are not here ({GNSS} is absent)"
)
GEONET = {
    "0759": np.array([-3976219.5082, 3382372.5671, 3652512.9849]),
    "3040": np.array([-3978242.4348, 3382841.1715, 3649902.7667]),
}


def test_geodetic_round_trip():
    lat, lon, h = (
        np.array([22.3, -33.9, 89.0, 0.0]),
        np.array([114.2, 18.4, 10.0, -179.0]),
        np.array([5.0, 1500.0, -20.0, 0.0]),
    )
    back = ecef_to_geodetic(geodetic_to_ecef(lat, lon, h))
    assert np.allclose(back[0], lat, atol=1e-9) and np.allclose(back[1], lon, atol=1e-9)
    assert np.allclose(back[2], h, atol=1e-4)
    fr = LocalFrame.at_geodetic(22.3, 114.2, 5.0)
    p = np.array([[10.0, -20.0, 3.0], [1000.0, 500.0, -2.0]])
    assert np.allclose(fr.to_enu(fr.to_ecef(p)), p, atol=1e-6)


def _consecutive_differences(eph):
    """Position differences of consecutive records of one satellite at the midpoint of their toes."""
    rows = []
    for p in np.unique(eph.prn):
        idx = np.flatnonzero((eph.prn == p) & (eph.health == 0))
        idx = idx[np.argsort(eph.toe[idx])]
        for a, b in itertools.pairwise(idx):
            if 1800 <= eph.toe[b] - eph.toe[a] <= 2 * eph.fit_s:
                t = np.array([0.5 * (eph.toe[a] + eph.toe[b])])
                pa, _ = eph.orbit(np.array([a]), t)
                pb, _ = eph.orbit(np.array([b]), t)
                rows.append((str(p), float(np.linalg.norm(pa - pb))))
    return rows


@needs_data
@pytest.mark.parametrize(
    "nav", ["rtklib-gsi/07590920.05n", "hk-tst-drive/hksc1180.19n", "hk-tst-drive/hksc1180.19b"]
)
def test_orbits_agree_with_an_independent_ephemeris(nav):
    """Two broadcast ephemerides of a satellite, uploaded an hour or two apart, are two independent
    fits of its orbit: halfway between their reference times they agree to decimetres. A wrong
    formula (a GEO satellite's frame, the Earth-rotation term) would part them by kilometres."""
    navd = load_navigation(GNSS / nav)
    for eph in navd.ephemeris.values():
        rows = _consecutive_differences(eph)
        d = np.array([r[1] for r in rows])
        print(
            f"\n{nav} {eph.system}: {d.size} pairs, median {np.median(d):.2f} m, "
            f"90th pct {np.percentile(d, 90):.2f} m"
        )
        assert d.size > 50 and np.median(d) < 1.0 and np.percentile(d, 90) < 2.0
        geo = np.array([r[1] for r in rows if is_beidou_geo(r[0])])
        if eph.system == "C":
            assert geo.size > 20 and np.median(geo) < 1.0


@needs_data
def test_two_nav_files_of_one_broadcast_agree():
    a = load_navigation(GNSS / "rtklib-gsi/07590920.05n").ephemeris["G"]
    b = load_navigation(GNSS / "rtklib-gsi/30400920.05n").ephemeris["G"]
    common = sorted(set(a.prn) & set(b.prn))
    assert len(common) > 20
    for prn in common:
        t = float(a.toe[a.prn == prn][0])
        ka, kb = a.select(prn, t), b.select(prn, t)
        pa, _ = a.orbit(np.array([ka]), np.array([t]))
        pb, _ = b.orbit(np.array([kb]), np.array([t]))
        assert np.linalg.norm(pa - pb) < 1e-3


@needs_data
@pytest.mark.parametrize("station", sorted(GEONET))
def test_single_point_at_a_geonet_station(station):
    """Broadcast orbits and clocks, Klobuchar, Saastamoinen: the plain least-squares position lands
    about a metre from the station's known position (the data README's figure)."""
    d = GNSS / "rtklib-gsi"
    nav = load_navigation(d / f"{station}0920.05n")
    obs = load_observations(d / f"{station}0920.05o")
    ref = GEONET[station]
    assert obs.approx_position is not None and np.linalg.norm(obs.approx_position - ref) < 1.0
    err, res = [], []
    for ep in obs.epochs:
        ce = correct(ep, nav, ref)
        sol = single_point(ce, ref)
        assert sol is not None
        err.append(np.linalg.norm(sol[0] - ref))
        res.append(np.median(np.abs(sol[2])))
    err = np.array(err)
    print(f"\n{station}: {err.size} epochs, 3D error median {np.median(err):.2f} m, max {err.max():.2f} m")
    assert len(obs.epochs) == 120 and np.median(err) < 2.0 and err.max() < 6.0
    assert np.median(res) < 1.5


def test_missing_and_bad_rinex(tmp_path):
    with pytest.raises(RinexError, match="does not exist"):
        load_navigation(tmp_path / "none.05n")
    bad = tmp_path / "bad.05o"
    bad.write_text("this is not RINEX\n")
    with pytest.raises(RinexError):
        load_observations(bad)
