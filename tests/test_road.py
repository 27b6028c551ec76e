"""Road contractors: no point of any facet the true map can have is lost; tight against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.intervals import interval as iv
from shared.map.drivable import DrivableMap, MapError
from shared.map.road import RoadContractor, facet_contract, road_contract_numpy, road_contract_reference

seeds = st.integers(0, 2**32 - 1)


def random_facet(rng, vertical: bool = False) -> np.ndarray:
    tri = rng.uniform(-10, 10, (3, 3))
    if vertical:  # all three vertices above one line: a wall
        tri[:, :2] = tri[0, :2] + np.outer(rng.uniform(0, 1, 3), rng.normal(0, 5, 2))
    else:
        tri[:, 2] = 0.05 * tri[:, 0] - 0.03 * tri[:, 1] + rng.uniform(-0.5, 0.5, 3)
    return tri


def facet_points(rng, tri, delta, n: int) -> np.ndarray:
    """Points of facets whose vertices are within ±delta of ``tri`` (the true map may be any of them)."""
    true_tri = tri[None] + rng.uniform(-1, 1, (n, 3, 3)) * delta
    lam = rng.dirichlet([1, 1, 1], n)
    corner = rng.integers(0, 3, n // 10)
    lam[: n // 10] = np.eye(3)[corner]  # vertices themselves, the extreme points
    return np.einsum("nv,nvd->nd", lam, true_tri)


def one_map(tri: np.ndarray, delta: float) -> DrivableMap:
    return DrivableMap("t", tri.reshape(3, 3), np.array([[0, 1, 2]]), sigma_h=delta, sigma_v=delta, cell=4.0)


@settings(max_examples=80, deadline=None)
@given(seeds, st.booleans(), st.sampled_from([0.0, 0.05, 0.3]))
def test_facet_contract_never_loses_a_point(seed, vertical, delta):
    rng = np.random.default_rng(seed)
    tri = random_facet(rng, vertical)
    pts = facet_points(rng, tri, np.array([delta] * 3), 4000)
    dmap = one_map(tri, delta)
    kernel = RoadContractor(dmap)
    for _ in range(5):
        c = rng.uniform(-8, 8, 3)
        half = rng.uniform(0.1, 6, 3)
        box = np.stack([c - half, c + half], axis=-1)
        inside = pts[iv.box_contains(np.broadcast_to(box, (len(pts), 3, 2)), pts)]
        for out in (facet_contract(box, tri, dmap.delta), kernel(box[None])[0]):
            if inside.size:
                assert not iv.box_empty(out[None])[0], "a box holding facet points was emptied"
                assert iv.box_contains(np.broadcast_to(out, (len(inside), 3, 2)), inside).all()
            assert (out[:, 0] >= box[:, 0]).all() or iv.box_empty(out[None])[0]


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_facet_contract_is_tight_against_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    tri = random_facet(rng)
    c = rng.uniform(-5, 5, 3)
    box = np.stack([c - rng.uniform(1, 6, 3), c + rng.uniform(1, 6, 3)], axis=-1)
    # dense sampling of the stored facet (no uncertainty): the exact clipped polygon's bounding box
    lam = rng.dirichlet([1, 1, 1], 200_000)
    lam = np.vstack([lam, np.eye(3)])
    pts = lam @ tri
    pts = pts[iv.box_contains(np.broadcast_to(box, (len(pts), 3, 2)), pts)]
    out = facet_contract(box, tri, np.zeros(3))
    if pts.size == 0:
        return  # the sampled part may be empty while the facet still grazes the box
    brute_lo, brute_hi = pts.min(axis=0), pts.max(axis=0)
    assert (out[:, 0] <= brute_lo).all() and (brute_hi <= out[:, 1]).all()
    # ours is within the sampling resolution of the brute-force hull
    assert (brute_lo - out[:, 0] < 0.15).all() and (out[:, 1] - brute_hi < 0.15).all()


def test_vertex_uncertainty_is_honoured():
    tri = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    box = np.array([[-1.0, 1.0], [-1.0, 1.0], [0.02, 1.0]])  # 2 cm above the stored (flat) facet
    assert iv.box_empty(facet_contract(box, tri, np.zeros(3))[None])[0]
    out = facet_contract(box, tri, np.array([0.05, 0.05, 0.05]))  # a true vertex may be 5 cm higher
    assert not iv.box_empty(out[None])[0] and out[2, 0] == 0.02 and 0.05 <= out[2, 1] < 0.06
    # and 5 cm off the edge horizontally
    box = np.array([[-0.04, -0.01], [2.0, 3.0], [-1.0, 1.0]])
    assert iv.box_empty(facet_contract(box, tri, np.zeros(3))[None])[0]
    assert not iv.box_empty(facet_contract(box, tri, np.array([0.05, 0.05, 0.05]))[None])[0]


@pytest.fixture(scope="module")
def city_map():
    from sim_feeder.city import build_city
    from sim_feeder.scenario import load_scenario

    s = load_scenario("paris-short")
    city = build_city(s.city, s.seed)
    return city, DrivableMap.from_mesh(city.drivable, city.map_id)


def test_road_contract_kernel_matches_reference_on_the_city(city_map):
    _, dmap = city_map
    rng = np.random.default_rng(3)
    k = 150
    cen = np.column_stack([rng.uniform(-40, 380, k), rng.uniform(-40, 270, k), rng.uniform(0, 7, k)])
    half = np.column_stack([rng.uniform(0.5, 15, k), rng.uniform(0.5, 15, k), rng.uniform(0.2, 3, k)])
    boxes = np.stack([cen - half, cen + half], axis=-1)
    ref = road_contract_reference(boxes, dmap.tri, dmap.delta)
    out = RoadContractor(dmap)(boxes)
    vec = road_contract_numpy(boxes, dmap.tri, dmap.fbox, dmap.delta)
    e_ref, e_out = iv.box_empty(ref), iv.box_empty(out)
    assert (e_ref == e_out).all() and (iv.box_empty(vec) == e_out).all()
    assert np.allclose(ref[~e_ref], out[~e_out], atol=1e-8)
    assert vec[~e_out].tobytes() == out[~e_out].tobytes()  # numpy and numba: the same operations
    assert 0.2 < e_out.mean() < 0.95  # both kinds of boxes were tried


def test_road_contract_keeps_the_route_and_planar_version(city_map):
    from sim_feeder.route import drive
    from sim_feeder.scenario import load_scenario

    city, dmap = city_map
    tr = drive(load_scenario("paris-short"), city.height)
    k = np.arange(0, tr.t.size, 11)
    pts = np.column_stack([tr.e[k], tr.n[k], tr.u[k]])
    rng = np.random.default_rng(5)
    boxes = np.stack([pts - rng.uniform(0, 5, pts.shape), pts + rng.uniform(0, 5, pts.shape)], axis=-1)
    out = RoadContractor(dmap)(boxes)
    assert iv.box_contains(out, pts).all()
    assert (iv.box_width(out)[:, 2] < iv.box_width(boxes)[:, 2]).mean() > 0.9  # u is pinned to the road
    # planar (e, n, ψ) boxes: ψ untouched
    pose = np.concatenate([boxes[:, :2], np.tile([[-1.0, 1.0]], (len(boxes), 1, 1))], axis=1)
    out2 = RoadContractor(dmap, dims=(0, 1), planar=True)(pose)
    assert iv.box_contains(out2[:, :2], pts[:, :2]).all() and (out2[:, 2] == pose[:, 2]).all()
    # a box in the middle of a block is emptied
    block = np.array([[[40.0, 45.0], [40.0, 45.0], [-1.0, 1.0]]])
    assert iv.box_empty(RoadContractor(dmap, dims=(0, 1), planar=True)(block))[0]


def test_extract_facets_and_bad_maps(city_map, tmp_path):
    _, dmap = city_map
    box = np.array([[[-2.0, 2.0], [-2.0, 2.0], [-10.0, 10.0]]])
    ids = dmap.extract_facets(box)[0]
    assert ids.size > 0
    fb = dmap.fbox[ids]
    assert ((fb[:, 0, 0] <= 2.0) & (fb[:, 0, 1] >= -2.0)).all()
    # every facet that meets the box is found
    meet = (
        (dmap.fbox[:, 0, 0] <= 2)
        & (dmap.fbox[:, 0, 1] >= -2)
        & (dmap.fbox[:, 1, 0] <= 2)
        & (dmap.fbox[:, 1, 1] >= -2)
    )
    assert set(np.flatnonzero(meet)) == set(ids.tolist())
    with pytest.raises(MapError, match="does not exist"):
        DrivableMap.from_file(tmp_path / "none.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"garbage")
    with pytest.raises(MapError):
        DrivableMap.from_file(bad)
    with pytest.raises(MapError, match="no facet"):
        DrivableMap("x", np.zeros((3, 3)), np.zeros((0, 3), dtype=int))


CODAC_SCRIPT = r"""
import json, sys
from bench.lib.codac_pave import pack, unpack
cases = unpack(json.loads(sys.stdin.read()))
import codac as cd  # rounds upward from here on: inputs were read already, outputs leave as raw bytes
out = []
for tri, box in cases:
    tri_2d = cd.ConvexPolygon([[v[0], v[1]] for v in tri])
    poly = tri_2d & cd.ConvexPolygon(cd.IntervalVector([box[0], box[1]]))
    verts = poly.vertices()
    if len(verts) == 0 or poly.box().is_empty():
        out.append(None)
        continue
    b = poly.box()
    # u on the facet's plane at the clipped polygon's vertices (in intervals)
    (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = tri
    det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    us = []
    for v in verts:
        e, n = v[0], v[1]
        l1 = ((e - x0) * (y2 - y0) - (x2 - x0) * (n - y0)) / det
        l2 = ((x1 - x0) * (n - y0) - (e - x0) * (y1 - y0)) / det
        u = cd.Interval(z0) + l1 * (z1 - z0) + l2 * (z2 - z0)
        us.append(u)
    u_range = [min(u.lb() for u in us), max(u.ub() for u in us)]
    out.append([[b[0].lb(), b[0].ub()], [b[1].lb(), b[1].ub()], u_range])
sys.stdout.write(json.dumps(pack(out)))
"""


def test_facet_contract_against_codac_convex_polygons():
    import json
    import subprocess
    import sys

    from bench.lib.codac_pave import pack, unpack
    from tests.conftest import ROOT

    probe = subprocess.run([sys.executable, "-c", "import codac"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(
            "codac 2 is not installed (pip install -e '.[test]' installs it): no oracle to compare with"
        )
    rng = np.random.default_rng(11)
    cases, ours = [], []
    while len(cases) < 150:
        tri = random_facet(rng)
        c = rng.uniform(-8, 8, 2)
        half = rng.uniform(0.2, 6, 2)
        box = np.array([[c[0] - half[0], c[0] + half[0]], [c[1] - half[1], c[1] + half[1]], [-100.0, 100.0]])
        cases.append((tri.tolist(), box.tolist()))
        ours.append(facet_contract(box, tri, np.zeros(3)))
    res = subprocess.run(
        [sys.executable, "-c", CODAC_SCRIPT],
        input=json.dumps(pack(cases)),
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    theirs = unpack(json.loads(res.stdout))
    compared = 0
    for mine, ref in zip(ours, theirs, strict=True):
        if ref is None:
            # codac finds no intersection: ours may still keep a sliver within the rounding margin
            assert iv.box_empty(mine[None])[0] or (iv.box_width(mine[None])[0][:2] < 1e-6).any()
            continue
        ref = np.array(ref)
        assert not iv.box_empty(mine[None])[0]
        assert (mine[:, 0] <= ref[:, 0]).all() and (ref[:, 1] <= mine[:, 1]).all(), (
            "codac's hull is not inside ours"
        )
        assert (ref[:, 0] - mine[:, 0] < 1e-6).all() and (mine[:, 1] - ref[:, 1] < 1e-6).all()
        compared += 1
    assert compared > 50
