"""Real street networks (../shared/data/osm, OpenStreetMap, ODbL): the ``west-oakland`` scenario through
``setloc eval`` (q = 0 and 1: the truth in the domains with the stated risk, the segments under the
truth in the road matches), and the Bavarian village extract converted. Each prints its figures."""

from __future__ import annotations

import json

import pytest

from sim_feeder.osm import LEVEL_HEIGHT_M, read_osm
from tests.conftest import SHARED_DATA, setloc_cli

OSM = SHARED_DATA / "osm"
pytestmark = [
    pytest.mark.realdata,
    pytest.mark.skipif(
        not (OSM / "West-Oakland.osm.bz2").is_file(), reason=f"the OSM extracts are not here ({OSM})"
    ),
]


@pytest.fixture(autouse=True)
def osm_path(monkeypatch):
    monkeypatch.setenv("SETLOC_OSM_PATH", str(OSM))


def test_west_oakland_holds_the_truth_and_its_road_with_the_stated_risk(tmp_path):
    out = tmp_path / "run"
    proc = setloc_cli("eval", "--scenario", "west-oakland", "--q", "0,1", "--out", str(out), timeout=900)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    print(proc.stdout)
    for name in ("smhf_q0", "smhf_q1"):
        s, r = summary[name], summary["roads"][name]
        print(
            f"{name}: consistency {100 * s['consistency']:.2f} % over {s['epochs']} epochs "
            f"(misses {s['misses']}, allowed {s['misses_allowed_at_risk']} at R {s['stated_risk']:.3g}); "
            "radius mean / p95 "
            f"{s['conf_radius_mean_m']:.2f} / {s['conf_radius_p95_m']:.2f} m; road: unique "
            f"{100 * r['unique_share']:.1f} %, {r['segments_mean']:.2f} segments on average, the truth's in "
            f"the set {100 * r['true_in_set_share']:.2f} % "
            f"(misses {r['misses']}, allowed {r['misses_allowed_at_risk']})"
        )
        assert s["availability"] > 0.9 and s["misses"] <= s["misses_allowed_at_risk"]
        assert r["epochs_truth_on_map"] > 0.9 * r["epochs"] and r["misses"] <= r["misses_allowed_at_risk"]
        assert r["truth_off_map"] == 0 and r["flagged_off_map"] == 0
    assert summary["roads_segments"] == 31


def test_the_bavarian_village_converts_with_its_levels():
    net = read_osm(OSM / "planet_small.osm")
    levels = [b for b in net.buildings if b.height_m is not None]
    print(
        f"\nplanet_small.osm: {len(net.roads)} drivable ways, {len(net.segments())} segments, "
        f"{len(net.buildings)} buildings ({len(levels)} with building:levels), skipped {dict(net.skipped)}"
    )
    assert len(net.roads) == 12 and len(net.buildings) == 31
    assert levels and all(b.height_m % LEVEL_HEIGHT_M == 0 for b in levels)
    assert net.footprint().geom_type == "Polygon"  # one connected village network
    names = {r.name for r in net.roads}
    assert {"Goethestraße", "Haydnstraße", "Richard-Wagner-Straße"} <= names
