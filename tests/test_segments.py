"""Road identification (shared/map/segments.py) and the raster's ``covers`` (shared/map/raster.py):
a box holding a point on a segment always names that segment (property test on paris-loop's and the
hand-written OSM crossing's segments); a grid city's segments are its streets; ``covers`` says yes only
for boxes on the drivable space."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.map.drivable import DrivableMap
from shared.map.raster import RoadRaster
from shared.map.segments import RoadNetwork
from shared.protocol.messages import PoseDomain
from sim_feeder.city import build_city
from sim_feeder.osm import read_osm
from sim_feeder.scenario import load_scenario
from tests.test_osm import CROSSING


@pytest.fixture(scope="module")
def paris():
    scn = load_scenario("paris-loop")
    return build_city(scn.city, scn.seed)


@pytest.fixture(scope="module")
def networks(paris):
    return {
        "paris": RoadNetwork.build(paris.segments),
        "crossing": RoadNetwork.build(read_osm(CROSSING).segments()),
    }


def points_on(net: RoadNetwork, rng: np.random.Generator, n: int) -> list[tuple[int, float, float]]:
    """(segment, e, n): points drawn on segments' surfaces, outlines included."""
    out = []
    while len(out) < n:
        i = int(rng.integers(len(net)))
        poly = net.outlines[i]
        x0, y0, x1, y1 = poly.bounds
        if rng.random() < 0.3:  # on the outline itself
            p = poly.exterior.interpolate(rng.random(), normalized=True)
            out.append((i, p.x, p.y))
            continue
        e, n_ = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if poly.covers(shapely.Point(e, n_)):
            out.append((i, e, n_))
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), which=st.sampled_from(["paris", "crossing"]), size=st.floats(0.0, 30.0))
def test_a_box_holding_a_point_of_a_segment_names_it(networks, seed, which, size):
    net = networks[which]
    rng = np.random.default_rng(seed)
    for i, e, n in points_on(net, rng, 20):
        lo = np.array([e, n]) - rng.uniform(0.0, size, 2)
        hi = np.array([e, n]) + rng.uniform(0.0, size, 2)
        if rng.random() < 0.3:  # a degenerate box: the point itself
            lo, hi = np.array([e, n]), np.array([e, n])
        box = np.array([[[lo[0], hi[0]], [lo[1], hi[1]], [-3.2, 3.2]]])
        assert i in net.touched(box), (which, i, e, n, box)
        assert i in net.under(e, n)


def test_a_grid_citys_segments_are_its_streets_and_its_footprint(paris):
    segs = {s.id: s for s in paris.segments}
    assert len(segs) == 5 * 5 + 4 * 6  # 5 streets e × 5 pieces, 4 streets n × 6 pieces
    union = shapely.union_all([shapely.Polygon(s.outline) for s in segs.values()])
    assert union.symmetric_difference(paris.footprint).area < 1e-6
    # a crossing belongs to the four segments that meet there
    net = RoadNetwork.build(paris.segments)
    e2, n1 = paris.config.grid_e[2], paris.config.grid_n[1]
    assert {net.segments[i].id for i in net.under(e2, n1)} == {"e2.1", "e2.2", "n1.2", "n1.3"}


def test_a_match_is_unique_on_a_street_and_says_when_the_domain_touches_nothing(networks):
    net = networks["paris"]
    mid = net.segments[[s.id for s in net.segments].index("e2.1")]
    (e0, n0), (_, n1) = mid.centre
    box = np.array([[e0 - 1.0, e0 + 1.0, (n0 + n1) / 2 - 1.0, (n0 + n1) / 2 + 1.0, 1.5, 1.6]])
    m = net.match(PoseDomain(t=1.0, source="predictor", mode="robust", boxes=box, R=1e-3))
    assert m.unique and m.segments == ["e2.1"] and m.R == 1e-3 and not m.off_map
    far = np.array([[5000.0, 5001.0, 5000.0, 5001.0, 0.0, 0.1]])
    m = net.match(PoseDomain(t=2.0, source="predictor", mode="degraded", boxes=far, R=1e-3))
    assert m.off_map and not m.segments
    m = net.match(PoseDomain(t=3.0, source="predictor", mode="initializing", boxes=np.zeros((0, 6)), R=1.0))
    assert m.R == 1.0 and not m.off_map and not m.segments


def test_covers_only_boxes_on_the_drivable_space(paris):
    raster = RoadRaster.from_map(DrivableMap.from_mesh(paris.drivable, paris.map_id))
    e2, n1 = paris.config.grid_e[2], paris.config.grid_n[1]
    inside = np.array([[[e2 - 3.0, e2 + 3.0], [n1 - 3.0, n1 + 3.0], [0.0, 0.1]]])
    assert raster.covers(inside)
    # a box reaching 5 m into a block (buildings, no road) is not covered
    block = np.array([[[e2 - 3.0, e2 + 30.0], [n1 + 10.0, n1 + 20.0], [0.0, 0.1]]])
    assert not raster.covers(block)
    assert not raster.covers(np.concatenate([inside, block]))
    assert not raster.covers(np.array([[[1e5, 1e5 + 1.0], [0.0, 1.0], [0.0, 0.1]]]))  # off the raster
    assert not raster.covers(np.zeros((0, 3, 2)))
