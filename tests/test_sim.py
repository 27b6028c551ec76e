"""The simulator: determinism, Eq. (1), bounded odometry errors, Gaussian pseudoranges, NLOS where blocked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from shared.protocol.messages import encode
from sim_feeder.generate import simulate
from sim_feeder.scenario import ScenarioError, load_scenario


@pytest.fixture(scope="module")
def short():
    return simulate(load_scenario("paris-short"))


@pytest.fixture(scope="module")
def loop():
    return simulate(load_scenario("paris-loop"))


def _bytes(run) -> bytes:
    return b"".join(encode(m) for _, _, m in run.events())


def test_same_seed_same_bytes(short):
    again = simulate(load_scenario("paris-short"))
    assert again.city.map_id == short.city.map_id
    assert again.city.drivable_ply == short.city.drivable_ply
    assert _bytes(again) == _bytes(short)


def test_another_seed_changes_the_run(tmp_path: Path):
    f = tmp_path / "s.toml"
    f.write_text('extends = "paris-short"\nname = "other"\nseed = 7\n')
    other = simulate(load_scenario(f))
    assert _bytes(other) != _bytes(simulate(load_scenario("paris-short")))


def test_truth_in_drivable_space_and_obeys_eq1(loop):
    tr, city = loop.track, loop.city
    assert shapely.contains_xy(city.footprint, tr.e, tr.n).all(), "the truth left the streets"
    assert np.isfinite(tr.u).all(), "the truth left the drivable mesh"
    # u lies on the mesh: a vertical ray at (e, n) hits the mesh at u
    k = np.arange(0, tr.t.size, 97)
    assert np.allclose(city.height(tr.e[k], tr.n[k]), tr.u[k], atol=1e-6)
    ts = 1.0 / loop.scenario.odometry.rate_hz
    assert np.allclose(np.diff(tr.t), ts)
    # Eq. (1), exactly as the model is evaluated
    assert np.array_equal(tr.e[1:], tr.e[:-1] + ts * tr.v[:-1] * np.cos(tr.psi[:-1]))
    assert np.array_equal(tr.n[1:], tr.n[:-1] + ts * tr.v[:-1] * np.sin(tr.psi[:-1]))
    assert np.array_equal(tr.psi[1:], tr.psi[:-1] + ts * tr.w[:-1])
    # smooth yaw, bounded speed, laps and stops as configured
    rc = loop.scenario.route
    assert np.abs(np.diff(tr.w)).max() <= rc.max_yaw_accel * ts + 1e-12
    assert tr.v.max() <= rc.cruise_speed + 1e-9 and tr.v.min() >= 0.0
    stopped = tr.v == 0.0
    assert stopped.sum() * ts >= sum(d for _, d in rc.stops) * rc.laps - 1.0
    assert 800.0 < loop.duration_s < 1000.0, "paris-loop should last ~15 min"
    assert 1000.0 < tr.lap_length < 1200.0
    # the truth messages carry the same trajectory, heading wrapped to [-π, π)
    heads = np.array([m.heading for m in loop.truth])
    assert np.allclose(np.cos(heads), np.cos(tr.psi)) and (np.abs(heads) <= np.pi).all()


def test_odometry_errors_within_stated_bounds(loop):
    b = loop.scenario.odometry.bounds()
    v_meas = np.array([o.speed for o in loop.odometry])
    w_meas = np.array([o.yaw_rate for o in loop.odometry])
    tr = loop.track
    assert (np.abs(tr.v - v_meas) <= b["dv_rel"] * np.abs(v_meas) + b["dv_abs"] + 1e-12).all()
    assert (np.abs(tr.w - w_meas) <= b["dw"] + 1e-12).all()
    # and the bounds are not vacuous: errors reach a good part of them
    assert np.abs(tr.w - w_meas).max() > 0.5 * b["dw"]


def test_pseudoranges_follow_the_error_model(loop):
    d = loop.diagnostics
    # the published pseudorange is range + clock + white + Gauss-Markov + NLOS bias
    rows = []
    step = round(loop.scenario.odometry.rate_hz / loop.scenario.gnss.rate_hz)
    tr = loop.track
    for ep_i, ep in enumerate(loop.epochs):
        ant = np.array([tr.e[ep_i * step], tr.n[ep_i * step], tr.u[ep_i * step]])
        for s in ep.sats:
            rows.append((s.rho, float(np.linalg.norm(np.array(s.pos) - ant)), s.sigma))
    rows = np.array(rows)
    resid = rows[:, 0] - rows[:, 1] - d.clock - d.gm - d.nlos_bias
    assert np.allclose(resid, d.white, atol=1e-6)
    # the white part is Gaussian with its σ: standardized, mean 0 and variance 1 (fixed seed)
    z = d.white / d.white_sigma
    n = z.size
    assert n > 3000
    assert abs(z.mean()) < 4.0 / np.sqrt(n)
    assert abs(z.var() - 1.0) < 4.0 * np.sqrt(2.0 / n)
    assert abs((np.abs(z) < 1.0).mean() - 0.6827) < 0.03
    # the published σ covers the white and the correlated parts
    assert np.allclose(rows[:, 2] ** 2, d.white_sigma**2 + loop.scenario.gnss.gm_sigma_m**2)
    # the Gauss-Markov part has its stationary σ
    assert 0.7 < d.gm.std() / loop.scenario.gnss.gm_sigma_m < 1.3


def test_nlos_biases_only_where_the_ray_is_blocked(loop):
    d = loop.diagnostics
    assert ((d.nlos_bias > 0) == ~d.los).all()
    lo, hi = loop.scenario.gnss.nlos_bias_m
    assert ((d.nlos_bias[~d.los] >= lo) & (d.nlos_bias[~d.los] <= hi)).all()
    assert d.blocked_above_mask > (~d.los).sum() > 0  # some blocked signals are lost, some reflected
    # cast the rays again, independently, for a sample of published signals
    step = round(loop.scenario.odometry.rate_hz / loop.scenario.gnss.rate_hz)
    tr = loop.track
    idx = np.arange(0, d.los.size, 7)
    origins, dirs = [], []
    for i in idx:
        ep = loop.epochs[d.epoch[i]]
        k = d.epoch[i] * step
        ant = np.array([tr.e[k], tr.n[k], tr.u[k]])
        pos = np.array(ep.sats[int(np.sum(d.epoch[:i] == d.epoch[i]))].pos)
        v = pos - ant
        origins.append(ant + 0.05 * v / np.linalg.norm(v))
        dirs.append(v / np.linalg.norm(v))
    hit = loop.city.buildings.ray.intersects_any(np.array(origins), np.array(dirs))
    assert (hit == ~d.los[idx]).all()
    # reflected signals are weaker
    assert np.median(d.cn0[~d.los]) < np.median(d.cn0[d.los]) - 5.0


def test_paris_loop_is_as_hard_as_the_paper(loop):
    n = loop.sats_in_use()
    few = (n < 4).mean()
    very_few = (n <= 2).mean()
    print(f"paris-loop: {n.size} epochs, < 4 satellites in {100 * few:.0f}%, <= 2 in {100 * very_few:.0f}%")
    assert few > 0.7, "fewer than 4 satellites in most epochs (paper Fig. 14)"
    assert 0.35 < very_few < 0.65, "at most 2 satellites in about half of the epochs"


def test_scenario_errors_name_the_key(tmp_path: Path):
    f = tmp_path / "bad.toml"
    f.write_text('extends = "paris-short"\n[route]\nlapz = 2\n')
    with pytest.raises(ScenarioError, match=r"route.lapz: unknown key"):
        load_scenario(f)
    f.write_text('extends = "paris-short"\n[route]\nloop = [[0, 0], [1, 1], [0, 1]]\n')
    with pytest.raises(ScenarioError, match="not along one street"):
        load_scenario(f)
    builtin = (
        "paris-lap, paris-lap-fast, paris-loop, paris-odometry-gap, paris-offmap, paris-short, "
        "paris-tunnel, west-oakland"
    )
    with pytest.raises(ScenarioError, match=f"built-in: {builtin}"):
        load_scenario("nowhere")
    f.write_text("name = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(f)
