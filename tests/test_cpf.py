"""The constrained particle filter (§II-C, Alg. 1): its map likelihood, its GPS solver, and the filter
on a simulated run (it tracks; its ±3.29σ bounds carry no guarantee, so only the tracking is tested)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from shared.estimators.cpf import (
    ConstrainedParticleFilter,
    CpfConfig,
    MapAltitude,
    RoadLikelihood,
)
from shared.estimators.pipeline import cpf_stream
from shared.gnss.pseudorange import least_squares
from shared.map.drivable import DrivableMap


def strip_map(height: float = 2.0) -> DrivableMap:
    """A 100 m × 10 m road at a constant height, two triangles."""
    v = np.array([[0, 0, height], [100, 0, height], [100, 10, height], [0, 10, height]], float)
    return DrivableMap.from_mesh(trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False), "strip")


def test_trapezoidal_map_likelihood():
    road = RoadLikelihood(strip_map(), taper_m=0.5, cell=0.05)
    e = np.array([50.0, 50.0, 50.0, 50.0, 50.0, -3.0])
    n = np.array([5.0, 9.9, 10.25, 10.6, 30.0, 5.0])
    like = road(e, n)
    assert like[0] == 1.0 and like[1] == 1.0  # on the road
    assert 0.3 < like[2] < 0.7  # a quarter metre off: about half
    assert like[3] == 0.0 and like[4] == 0.0 and like[5] == 0.0  # farther than the taper


def test_map_altitude_and_least_squares_recover_the_position():
    dmap = strip_map(height=2.0)
    alt = MapAltitude(dmap)
    assert alt(50.0, 5.0) == pytest.approx(2.0)
    truth, clock = np.array([40.0, 4.0, 2.0]), 1234.5
    rng = np.random.default_rng(1)
    sats = []
    for az, el in ((0.3, 0.9), (2.2, 0.5), (4.0, 0.7)):  # three satellites: the altitude makes four
        u = np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])
        sats.append(truth + 2.2e7 * u)
    sats = np.array(sats)
    rho = np.linalg.norm(sats - truth, axis=1) + clock + rng.normal(0, 0.01, 3)
    x, cov = least_squares(sats, rho, np.full(3, 1.0), np.zeros(3), altitude=alt, sigma_alt=0.5)
    assert np.linalg.norm(x[:2] - truth[:2]) < 0.5
    assert x[3] == pytest.approx(clock, abs=1.0)
    assert cov.shape == (4, 4) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_cpf_tracks_paris_short(offline_run):
    run, _ = offline_run("paris-short")
    poses = [p for _, p in cpf_stream(run, CpfConfig(particles=1000))]
    assert len(poses) == len(run.odometry)
    tr = run.track
    err = [
        math.hypot(p.point[0] - tr.e[k], p.point[1] - tr.n[k])
        for k, p in enumerate(poses)
        if p.mode != "initializing"
    ]
    assert len(err) > 0.5 * len(poses), "the filter never started"
    later = np.array(err[len(err) // 2 :])  # once the first (reflected) fixes are behind it
    print(f"\nCPF on paris-short: HPE median {np.median(later):.2f} m, max {later.max():.2f} m (second half)")
    assert np.median(later) < 5.0
    p = poses[-1]
    cov = p.cov.reshape(3, 3)
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) >= -1e-9)
    box = p.boxes.reshape(3, 2)
    sd = np.sqrt(np.diag(cov))
    assert np.allclose(box[:, 1] - box[:, 0], 2 * 3.29 * sd)
    assert pytest.approx(math.exp(-0.5 * 3.29**2)) == p.R  # the horizontal 3.29σ ellipse


def test_cpf_restarts_when_every_particle_dies():
    dmap = strip_map()
    cpf = ConstrainedParticleFilter(
        {"dv_rel": 0.01, "dv_abs": 0.03, "dw": 0.004}, dmap, CpfConfig(particles=200)
    )
    from shared.protocol.messages import Odometry

    cpf._start(0.0, np.array([50.0, 5.0]), np.eye(2), frozenset({"G01"}))
    assert cpf.on_odometry(Odometry(t=0.0, speed=0.0, yaw_rate=0.0)).mode == "robust"
    cpf.x[:, 1] = 50.0  # all off the road: their weights go to zero
    pose = cpf.on_odometry(Odometry(t=0.05, speed=0.0, yaw_rate=0.0))
    assert pose.mode == "initializing" and cpf.counts["lost"] == 1
