"""The road raster (integral image) contractor: guaranteed (no drivable point lost, never tighter
than the exact facet contractor), empty off the road, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from shared.estimators.horizon_contractor import HorizonContractor
from shared.intervals import interval as iv
from shared.map.drivable import DrivableMap
from shared.map.raster import RoadRaster
from shared.map.road import RoadContractor
from sim_feeder.city import build_city
from sim_feeder.scenario import load_scenario


@pytest.fixture(scope="module")
def dmap():
    scn = load_scenario("paris-short")
    city = build_city(scn.city, scn.seed)
    return DrivableMap.from_mesh(city.drivable, city.map_id)


@pytest.fixture(scope="module")
def raster(dmap):
    r = RoadRaster.from_map(dmap, 0.5)
    r.warm_up()
    return r


def points_on_road(dmap, n, rng):
    f = rng.integers(0, dmap.faces.shape[0], n)
    w = rng.dirichlet(np.ones(3), n)
    return np.einsum("ki,kid->kd", w, dmap.tri[f, :, :2])


def test_no_point_of_the_road_is_lost(dmap, raster):
    rng = np.random.default_rng(0)
    pts = points_on_road(dmap, 4000, rng)
    half = rng.uniform(0.01, 8.0, (4000, 2))
    off = rng.uniform(-1, 1, (4000, 2)) * half
    boxes = np.zeros((4000, 3, 2))
    boxes[:, :2, 0], boxes[:, :2, 1] = pts - half + off, pts + half + off
    boxes[:, 2] = [-0.1, 0.1]
    out = raster(boxes)
    assert iv.box_contains(out[:, :2], pts).all()
    assert (out[:, 2] == boxes[:, 2]).all()  # the heading is not the raster's business


def test_never_tighter_than_the_exact_contractor(dmap, raster):
    rng = np.random.default_rng(1)
    lo_b, hi_b = dmap.bounds[:2, 0], dmap.bounds[:2, 1]
    c = rng.uniform(lo_b, hi_b, (3000, 2))
    h = rng.uniform(0.2, 20.0, (3000, 2))
    boxes = np.zeros((3000, 3, 2))
    boxes[:, :2, 0], boxes[:, :2, 1] = c - h, c + h
    boxes[:, 2] = [0.0, 1.0]
    exact = RoadContractor(dmap, dims=(0, 1), planar=True)(boxes)
    ras = raster(boxes)
    ok = ~iv.box_empty(exact)
    assert not iv.box_empty(ras[ok]).any(), "the raster emptied a box that meets the road"
    assert (ras[ok, :2, 0] <= exact[ok, :2, 0]).all() and (ras[ok, :2, 1] >= exact[ok, :2, 1]).all()
    # and it does contract: boxes far off the road go empty, partly covering ones shrink
    assert (
        iv.box_empty(ras).sum() > 0
        and (iv.box_width(ras[~iv.box_empty(ras)]) < iv.box_width(boxes[~iv.box_empty(ras)]) - 1e-9).any()
    )


def test_bad_cell(dmap):
    with pytest.raises(ValueError, match="positive"):
        RoadRaster.from_map(dmap, 0.0)
    with pytest.raises(ValueError, match="larger cell"):
        RoadRaster.from_map(dmap, 1e-3)


def test_horizon_with_the_raster_keeps_the_truth(dmap, raster):
    from sim_feeder.generate import simulate
    from tests.test_horizon import setup_round, x0_around

    run = simulate(load_scenario("paris-short"))
    odo, fix_t, boxes, truth, _ = setup_round(run, 1000)
    hc = HorizonContractor(odo, run.scenario.odometry.bounds(), fix_t, boxes, q=1, road=raster)
    rng = np.random.default_rng(2)
    lo = truth - rng.uniform(0, 1, (256, 3)) * [5.0, 5.0, 0.3]
    hi = truth + rng.uniform(0, 1, (256, 3)) * [5.0, 5.0, 0.3]
    out = hc(np.stack([lo, hi], axis=-1))
    assert iv.box_contains(out, np.broadcast_to(truth, (256, 3))).all()
    assert iv.box_hull(hc(x0_around(truth)[None])) is not None
