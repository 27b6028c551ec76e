"""OpenStreetMap cities (sim_feeder.osm, sim_feeder.city): widths, lanes, junctions, one-way streets,
building heights and multipolygons on a small hand-written OSM file (tests/data/osm/crossing.osm:
Main Street west–east with width = 9 m, Cross Street south–north with lanes = 3, a one-way service
link, a footway, a tertiary road whose width cannot be read, four buildings)."""

from __future__ import annotations

import bz2
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely

from sim_feeder.city import build_city
from sim_feeder.generate import simulate
from sim_feeder.osm import LANE_WIDTH_M, LEVEL_HEIGHT_M, OsmError, parse_count, parse_length, read_osm
from sim_feeder.scenario import CityConfig, ScenarioError, load_scenario
from tests.conftest import ROOT

CROSSING = ROOT / "tests" / "data" / "osm" / "crossing.osm"


@pytest.fixture(scope="module")
def net():
    return read_osm(CROSSING)


def test_lengths_and_counts_are_read_with_their_units() -> None:
    assert parse_length("7") == 7.0
    assert parse_length("7.5 m") == 7.5
    assert parse_length("0.01 km") == pytest.approx(10.0)
    assert parse_length("24 ft") == pytest.approx(7.3152)
    assert parse_length("24'") == pytest.approx(7.3152)
    for bad in ("wide", "", "-3", "7 furlongs", None):
        assert parse_length(bad) is None
    assert parse_count("2") == 2 and parse_count("2;3") == 3
    assert parse_count("two") is None and parse_count("0") is None
    assert parse_count("inf") is None and parse_count("1e6", 32) is None  # a tagging error, not a road
    assert parse_length("inf") is None


def test_widths_come_from_width_then_lanes_then_the_highway(net) -> None:
    roads = {r.way_id: r for r in net.roads}
    assert roads[100].width_m == 9.0 and roads[100].lanes == 3  # width = 9 m; lanes from it
    assert roads[101].width_m == pytest.approx(3 * LANE_WIDTH_M) and roads[101].lanes == 3
    assert roads[102].width_m == 4.0 and roads[102].oneway  # service default, one way
    assert roads[104].width_m == 7.0  # "wide" cannot be read: the tertiary default, counted
    assert net.skipped["unreadable width"] == 1
    assert 103 not in roads and net.skipped["highway=footway (not drivable)"] == 1
    # the surface is the centre line buffered by half the width (flat part + round caps)
    main = roads[100]
    assert main.surface.area == pytest.approx(main.line.length * 9.0 + math.pi * 4.5**2, rel=0.01)


def test_coordinates_are_local_enu_at_the_bounds_centre(net) -> None:
    assert net.origin[:2] == pytest.approx((48.0, 11.0), abs=1e-6)
    # the file's nodes were placed 100 m and 80 m from the centre
    assert net.nodes[3] == pytest.approx((100.0, 0.0), abs=0.5)
    assert net.nodes[5] == pytest.approx((0.0, 80.0), abs=0.2)


def test_junctions_split_roads_into_segments_and_unite_their_surfaces(net) -> None:
    assert net.junctions() == {1, 2, 3, 4, 5}
    segs = {s.id: s for s in net.segments()}
    assert set(segs) == {"w100.0", "w100.1", "w101.0", "w101.1", "w102.0", "w104.0"}
    assert segs["w100.0"].name == "Main Street" and segs["w101.1"].lanes == 3
    assert segs["w102.0"].oneway and len(segs["w102.0"].centre) == 3
    fp = net.footprint()
    assert fp.geom_type == "Polygon"  # one drivable area: the roads meet
    # the crossing square (the wider road's half width around the junction) is drivable
    assert fp.covers(shapely.box(-4.5, -4.5, 4.5, 4.5))
    # the drivable footprint is the union of the segments' outlines: a point on it is on a segment
    segs_union = shapely.union_all([shapely.Polygon(s.outline) for s in segs.values()])
    assert segs_union.symmetric_difference(fp).area < 1e-9 * fp.area
    # and it covers every road's own surface but for the arcs' polygonal sagitta (< 1 cm)
    for r in net.roads:
        assert r.surface.difference(fp.buffer(0.01)).area < 1e-9
    # a segment's outline holds its centre line
    for s in segs.values():
        assert shapely.Polygon(s.outline).buffer(1e-6).covers(shapely.LineString(s.centre))


def test_shortest_paths_follow_one_way_streets(net) -> None:
    assert net.shortest_path(1, 5) == [1, 2, 5]
    assert net.shortest_path(1, 6) == [1, 2, 3, 6]  # not 1 → 2 → 5 → 6: against the one-way link
    assert net.shortest_path(6, 3) == [6, 5, 2, 3]  # 6 → 3 is against the one-way link
    net.check_path([3, 6, 5])
    with pytest.raises(OsmError, match="one way"):
        net.check_path([5, 6, 3])
    with pytest.raises(OsmError, match="not on a drivable road"):
        net.shortest_path(1, 7)  # the footway's node


def test_building_heights_from_height_then_levels_else_the_stated_range(net) -> None:
    b = {x.osm_id: x for x in net.buildings}
    assert b["w201"].height_m == 15.0
    assert b["w202"].height_m == 4 * LEVEL_HEIGHT_M
    assert b["w203"].height_m is None
    # a multipolygon with a courtyard, assembled by osmium: 50 × 50 m less 20 × 20 m, 24 ft
    assert b["r300"].height_m == pytest.approx(7.3152)
    assert b["r300"].footprint.area == pytest.approx(2100.0, rel=0.01)
    assert b["r300"].footprint.contains(shapely.Point(-60.0, -60.0))
    assert not b["r300"].footprint.contains(shapely.Point(-45.0, -45.0))
    cfg = CityConfig(osm=str(CROSSING), building_height=(30.0, 31.0), sidewalk=1.0)
    city = build_city(cfg, seed=1)
    tops = sorted({round(top, 1) for _, top in city.footprints})
    assert tops[:3] == [7.3, 12.0, 15.0] and len(tops) == 4 and 30.0 <= tops[3] <= 31.0
    # the tertiary road runs across the courtyard building: its footprint is cut in two there
    assert sum(abs(top - 7.3152) < 1e-6 for _, top in city.footprints) == 2
    # buildings keep the sidewalk off the carriageway
    for fp, _ in city.footprints:
        assert fp.distance(city.footprint) >= 1.0 - 1e-6


def test_bbox_cuts_roads_and_drops_buildings_outside(net) -> None:
    lat0, lon0 = 48.0, 11.0
    # keep east of e ≈ −30 m: Main Street's west node and the tertiary road go, buildings w202/r300 too
    bbox = (lon0 - 30.0 / (111_320.0 * math.cos(math.radians(lat0))), lat0 - 0.01, lon0 + 0.01, lat0 + 0.01)
    cut = read_osm(CROSSING, bbox=bbox)
    assert {r.way_id for r in cut.roads} == {100, 101, 102}
    assert 1 not in cut.nodes and cut.skipped["roads with fewer than 2 located nodes in the bbox"] == 1
    assert {b.osm_id for b in cut.buildings} == {"w201", "w203"}
    with pytest.raises(OsmError, match="min lon < max lon"):
        read_osm(CROSSING, bbox=(11.1, 48.0, 11.0, 48.1))


def test_unreadable_files_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(OsmError, match="no such OSM file"):
        read_osm(tmp_path / "nope.osm")
    bad = tmp_path / "bad.osm"
    bad.write_text("<osm><node id='1' lat='x'")
    with pytest.raises(OsmError, match="not readable as OSM"):
        read_osm(bad)
    empty = tmp_path / "paths.osm.bz2"
    text = CROSSING.read_text().replace('k="highway" v="secondary"', 'k="highway" v="footway"')
    text = text.replace('v="residential"', 'v="path"').replace('v="service"', 'v="path"')
    empty.write_bytes(bz2.compress(text.replace('v="tertiary"', 'v="path"').encode()))
    with pytest.raises(OsmError, match="no drivable road"):
        read_osm(empty)


def _scenario(tmp_path: Path, route: str, extra: str = "") -> Path:
    (tmp_path / "crossing.osm").write_bytes(CROSSING.read_bytes())
    path = tmp_path / "s.toml"
    path.write_text(
        f'name = "crossing"\nseed = 3\n[city]\nosm = "crossing.osm"\n{extra}\n[route]\n{route}\n'
        "laps = 1\ncruise_speed = 5.0\n[odometry]\nrate_hz = 10.0\n"
    )
    return path


def test_a_scenario_drives_an_osm_loop_on_the_drivable_space(tmp_path: Path) -> None:
    # around the block Main Street → the one-way link → Cross Street, found as shortest paths
    scn = load_scenario(_scenario(tmp_path, "osm_via = [2, 3, 5]"))
    assert Path(scn.city.osm).is_absolute() and scn.city.origin == pytest.approx([48.0, 11.0, 0.0], abs=1e-6)
    run = simulate(scn)
    tr = run.track
    assert tr.lap_length == pytest.approx(100 + 80 + 100 + 80, rel=0.05)  # 2 → 3 → 6 → 5 → 2, filleted
    assert shapely.contains_xy(run.city.footprint, tr.e, tr.n).all()
    assert np.isfinite(tr.u).all()
    msg = run.map_data()
    assert {s.id for s in msg.roads} == {s.id for s in run.city.segments}
    # the same loop given node by node
    same = simulate(load_scenario(_scenario(tmp_path, "osm_nodes = [2, 3, 6, 5]")))
    assert same.track.lap_length == pytest.approx(tr.lap_length, rel=1e-9)


def test_osm_scenarios_say_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="one way"):
        simulate(load_scenario(_scenario(tmp_path, "osm_nodes = [2, 5, 6, 3]")))
    with pytest.raises(ScenarioError, match="either a grid"):
        load_scenario(_scenario(tmp_path, "osm_via = [2, 3]", "grid_e = [0.0, 10.0]"))
    with pytest.raises(ScenarioError, match=r"route\.loop is for a grid"):
        load_scenario(_scenario(tmp_path, "loop = [[0, 0], [1, 0], [1, 1]]"))
    with pytest.raises(ScenarioError, match="SETLOC_OSM_PATH"):
        p = _scenario(tmp_path, "osm_via = [2, 3]")
        p.write_text(p.read_text().replace('"crossing.osm"', '"elsewhere.osm"'))
        load_scenario(p)


def test_map_build_writes_an_osm_citys_files(tmp_path: Path) -> None:
    out = tmp_path / "map"
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "map", "build", "--osm", str(CROSSING), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((out / "map.json").read_text())
    assert meta["road_segments"] == 6 and meta["buildings"] == 5  # the courtyard building is cut in two
    assert meta["skipped"] == {"highway=footway (not drivable)": 1, "unreadable width": 1}
    roads = json.loads((out / "roads.json").read_text())
    assert {r["id"] for r in roads} >= {"w100.0", "w101.1"}
    assert meta["map_id"] in proc.stdout and "skipped: unreadable width: 1" in proc.stdout
    assert (out / "drivable.ply").read_bytes().startswith(b"ply")
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "map",
            "build",
            "--osm",
            str(tmp_path / "x.osm"),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert bad.returncode == 2 and "no such OSM file" in bad.stderr
