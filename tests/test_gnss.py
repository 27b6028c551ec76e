"""GNSS input from real receiver files (../shared/data): RINEX reading, broadcast orbits and clocks of
GPS and BeiDou (GEO included), corrections, and single-point positions at known stations."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from shared.gnss.ephemeris import is_beidou_geo
from shared.gnss.geodesy import LocalFrame, ecef_to_geodetic, geodetic_to_ecef
from shared.gnss.pseudorange import correct, single_point
from shared.gnss.rinex import RinexError, load_navigation, load_observations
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


def _station_fixes(obs, nav, frame, region, cfg, every=1):
    from shared.estimators.positioner import Positioner
    from shared.gnss.pseudorange import to_message

    pos = Positioner(None, cfg, region=region)
    pos.warm_up()
    x0 = frame.origin
    out = []
    for ep in obs.epochs[::every]:
        out.append(pos.on_epoch(to_message(correct(ep, nav, x0), frame)))
    return out


@pytest.mark.realdata  # the real stations' positioner checks run with the other real-data tests
@needs_data
@pytest.mark.parametrize("station", sorted(GEONET))
def test_positioner_without_a_map_at_a_geonet_station(station):
    """The 4D problem (e, n, u, b) with ≥ 4 satellites at the default position risk r: the share of
    epochs whose box misses the reference (known to ±3 m) stays within r and its binomial margin."""
    from shared.estimators.positioner import PositionerConfig
    from shared.integrity.risk import misses_allowed

    d = GNSS / "rtklib-gsi"
    nav = load_navigation(d / f"{station}0920.05n")
    obs = load_observations(d / f"{station}0920.05o")
    frame = LocalFrame(obs.approx_position)
    ref = frame.to_enu(GEONET[station])
    region = np.array([[-50.0, 50.0], [-50.0, 50.0], [-50.0, 50.0]])  # the header position ± 50 m
    cfg = PositionerConfig(eps=(2.0, 2.0, 2.0, 4.0), max_boxes=20000, budget_s=0.5)
    fixes = _station_fixes(obs, nav, frame, region, cfg)
    boxes = [np.asarray(f.hull).reshape(3, 2) for f in fixes if f.hull is not None]
    miss = sum(not (np.all(h[:, 0] - 3.0 <= ref) and np.all(ref <= h[:, 1] + 3.0)) for h in boxes)
    w = np.median([h[:, 1] - h[:, 0] for h in boxes], axis=0)
    print(
        f"\n{station}: {len(boxes)} boxes of {len(fixes)} epochs (r = {cfg.risk:.2g}); median size "
        f"e {w[0]:.1f} × n {w[1]:.1f} × u {w[2]:.1f} m; {miss} miss the reference "
        f"({100 * miss / len(boxes):.2f} %, allowed {misses_allowed(len(boxes), cfg.risk)})"
    )
    assert len(boxes) == len(fixes) == 120
    assert miss <= misses_allowed(len(boxes), cfg.risk)


@pytest.mark.realdata
@needs_data
def test_hong_kong_static_point_least_squares_positioner_and_q_relaxed():
    """A deep urban canyon with reflected signals: plain least squares is tens of metres off; the
    positioner (q = 0) flags most epochs inconsistent and misses the point in others; relaxing q
    pseudoranges keeps the point inside far more often, at the price of larger boxes."""
    from shared.estimators.positioner import PositionerConfig

    d = GNSS / "hk-tst-static"
    nav = load_navigation(d / "hksc155d.20n", d / "hksc155d.20b")
    obs = load_observations(d / "2020_06_03_TST_03.obs", systems=("G",))
    truth = geodetic_to_ecef(22.299915404, 114.177707462, 4.89)
    frame = LocalFrame(truth)
    x0 = obs.approx_position  # the header's, 1.7 m from the point: the region's centre, not the truth
    ls = []
    for ep in obs.epochs[::40]:
        sol = single_point(correct(ep, nav, x0), x0)
        if sol is not None:
            ls.append(np.hypot(*frame.to_enu(sol[0])[:2]))
    print(
        f"\nHong Kong static, GPS: least squares horizontal error median {np.median(ls):.1f} m, "
        f"max {np.max(ls):.1f} m"
    )
    assert np.median(ls) > 10.0  # the reflections are there
    region = frame.to_enu(x0)[:, None] + np.array([[-300.0, 300.0], [-300.0, 300.0], [-100.0, 100.0]])
    contain = {}
    for q in (0, 1, 2):
        cfg = PositionerConfig(q=q, eps=(2.0, 2.0, 2.0, 4.0), max_boxes=20000, budget_s=0.4, cn0_mask=0.0)
        fixes = _station_fixes(obs, nav, frame, region, cfg, every=40)
        hulls = [np.asarray(f.hull).reshape(3, 2) for f in fixes if f.hull is not None]
        inside = [bool(np.all(h[:2, 0] <= 0.0) and np.all(h[:2, 1] >= 0.0)) for h in hulls]
        width = [max(h[0, 1] - h[0, 0], h[1, 1] - h[1, 0]) for h in hulls]
        empty = sum(f.status == "inconsistent" for f in fixes)
        contain[q] = np.mean(inside) if inside else 0.0
        print(
            f"  positioner q = {q}: {len(hulls)} boxes of {len(fixes)} epochs ({empty} inconsistent), "
            f"truth inside {100 * contain[q]:.0f} %, "
            f"median width {np.median(width) if width else float('nan'):.0f} m"
        )
    assert contain[2] > contain[0] and contain[2] >= 0.9
