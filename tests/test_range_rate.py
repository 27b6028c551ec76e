"""Range rates from the Doppler: satellite velocities, the receiver's Doppler read from RINEX, the
residuals against a truth (shared/gnss/range_rate.py)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.gnss.ephemeris import C, satellite_motion, satellites_at_reception
from shared.gnss.geodesy import LocalFrame, geodetic_to_ecef
from shared.gnss.pseudorange import correct, to_message
from shared.gnss.range_rate import heading_mask, rate_constraints, rate_residuals, velocity_domain
from shared.gnss.rinex import load_navigation, load_observations
from shared.protocol.messages import GnssEpoch, Satellite, Truth, decode, encode
from tests.conftest import SHARED_DATA

STATIC = SHARED_DATA / "gnss" / "hk-tst-static"
needs_data = pytest.mark.skipif(
    not STATIC.is_dir(), reason=f"the Hong Kong static recording is not here ({STATIC} is absent)"
)
#: the static point's truth (the data README)
HK_STATIC = (22.299915404, 114.177707462, 4.89)


def _synthetic_drive(extra: dict[int, float] | None = None):
    """Six satellites moving in straight lines, a receiver driving east at 10 m/s, its clock drifting
    at 80 m/s; the range rates exact but for ``extra`` (satellite index → error, m/s) at epoch 5."""
    s0 = np.array([[2e7, 0, 1.2e7], [-1.5e7, 1e7, 1.8e7], [0, -2e7, 1.5e7], [1e7, 1.5e7, 1.6e7],
                   [-1e7, -1.2e7, 1.9e7], [1.8e7, -0.6e7, 1.1e7]])  # fmt: skip
    vs = np.array([[0, 3000, 500], [2500, 0, -900], [-1000, 800, 2600], [300, -3100, 0],
                   [1500, 1500, 1500], [-2800, -400, 900]], dtype=float)  # fmt: skip
    v = np.array([10.0, 0.0, 0.0])
    epochs, truth = [], []
    for k in range(11):
        t = float(k)
        x = v * t
        sats = []
        for i in range(6):
            pos = s0[i] + vs[i] * t
            u = (pos - x) / np.linalg.norm(pos - x)
            rate = float((vs[i] - v) @ u) + 80.0 + (extra or {}).get(i, 0.0) * (k == 5)
            sats.append(Satellite(prn=f"G{i + 1:02d}", pos=list(pos), rho=float(np.linalg.norm(pos - x)),
                                  sigma=1.0, cn0=45.0, rate=rate, vel=list(vs[i])))  # fmt: skip
        epochs.append(GnssEpoch(t=t, sats=sats))
    for j in range(-10, 111):  # the truth at 10 Hz
        t = j / 10
        truth.append(Truth(t=t, e=10.0 * t, n=0.0, u=0.0, heading=0.0, speed=10.0))
    return epochs, truth


def test_rate_residuals_of_a_synthetic_drive_are_its_errors():
    """Exact range rates of a moving receiver leave residuals of zero (the truth's velocity from its
    positions, the drift from the epoch's satellites); a 3 m/s error on one satellite shows as it."""
    epochs, truth = _synthetic_drive()
    res = rate_residuals(epochs, truth)
    assert len(res) == 66 and np.abs(res.value).max() < 1e-6
    epochs, truth = _synthetic_drive({2: 3.0})
    res = rate_residuals(epochs, truth)
    at5 = res.value[res.t == 5.0]
    assert at5[2] == pytest.approx(3.0, abs=1e-6)
    assert np.abs(np.delete(at5, 2)).max() < 1e-6


def test_a_range_rate_needs_the_satellites_velocity():
    with pytest.raises(ValueError, match="velocity"):
        Satellite(prn="G01", pos=[1.0, 2.0, 3.0], rho=2e7, sigma=1.0, cn0=40.0, rate=-120.0)
    sat = Satellite(prn="G01", pos=[1.0, 2.0, 3.0], rho=2e7, sigma=1.0, cn0=40.0, rate=-120.0, vel=[1, 2, 3])
    back = decode(encode(GnssEpoch(t=1.0, sats=[sat])), GnssEpoch)
    assert back.sats[0].rate == -120.0 and back.sats[0].vel == [1.0, 2.0, 3.0]


@needs_data
def test_satellite_velocity_is_the_derivative_of_its_position():
    """The velocity of :func:`satellite_motion` is the rate of the positions
    :func:`satellites_at_reception` gives a second apart (same frame, same emission-time rule)."""
    nav = load_navigation(STATIC / "hksc155d.20n")
    eph = nav.ephemeris["G"]
    rx = geodetic_to_ecef(*HK_STATIC)
    t = float(eph.toe[0]) + 600.0
    prns = [str(p) for p in np.unique(eph.prn[np.abs(eph.toe - t) < 3600.0])][:8]
    rho = np.full(len(prns), 2.2e7)
    vel, drift = satellite_motion(eph, prns, t, rho, rx)
    after, _, _ = satellites_at_reception(eph, prns, t + 0.5, rho, rx)
    before, _, _ = satellites_at_reception(eph, prns, t - 0.5, rho, rx)
    speed = np.linalg.norm(vel, axis=1)
    assert np.all((speed > 1000.0) & (speed < 4500.0))  # a GPS orbit, in the rotating frame
    assert np.abs(vel - (after - before)).max() < 0.05
    assert np.all(np.abs(drift * C) < 10.0)  # a satellite clock drifts by less than metres a second


@needs_data
def test_a_static_receivers_range_rates_fit_its_motion():
    """At the Hong Kong static point (velocity zero) the Doppler of the strong satellites, with the
    satellites' motion and clock drift removed, leaves residuals of decimetres a second: the sign,
    the wavelengths (GPS L1, BeiDou B1I) and the satellites' velocities are right (any of them wrong
    leaves hundreds of m/s)."""
    obs = load_observations(STATIC / "2020_06_03_TST_03.obs")
    nav = load_navigation(STATIC / "hksc155d.20n", STATIC / "hksc155d.20b")
    rx = geodetic_to_ecef(*HK_STATIC)
    frame = LocalFrame(rx)
    epochs = [to_message(correct(ep, nav, rx), frame) for ep in obs.epochs[:60]]
    with_rate = [s for ep in epochs for s in ep.sats if s.rate is not None]
    assert len(with_rate) > 300 and {s.prn[0] for s in with_rate} == {"G", "C"}
    truth = [Truth(t=ep.t, e=0.0, n=0.0, u=0.0, heading=0.0) for ep in (epochs[0], epochs[-1])]
    res = rate_residuals(epochs, truth)
    strong = res.cn0 >= 40.0
    assert strong.sum() > 200
    assert np.percentile(np.abs(res.value[strong]), 95) < 0.5


def _random_epoch(rng, q: int, v: np.ndarray | None = None):
    """Satellites above a receiver in a box, its velocity (``v``, else random) and drift, range rates
    with errors inside their bounds but for ``q`` of them (gross errors); their constraints."""
    m = int(rng.integers(6, 12))
    x_box = np.array([[-150.0, 120.0], [-80.0, 200.0], [0.0, 6.0]])
    x = np.array([rng.uniform(*x_box[d]) for d in range(3)])
    az, el = rng.uniform(0, 2 * np.pi, m), rng.uniform(np.radians(10), np.radians(85), m)
    dirs = np.c_[np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)]
    pos = x + 2.2e7 * dirs
    vel = rng.normal(0.0, 2000.0, (m, 3))
    if v is None:
        v = np.r_[rng.uniform(-20, 20, 2), rng.uniform(-0.9, 0.9)]
    drift = rng.uniform(-300, 300)
    lower, upper = -rng.uniform(0.1, 0.4, m), rng.uniform(0.1, 0.4, m)
    err = rng.uniform(lower, upper)
    err[rng.choice(m, q, replace=False)] = rng.choice([-1, 1], q) * rng.uniform(5, 50, q)
    u = (pos - x) / np.linalg.norm(pos - x, axis=1)[:, None]
    rate = ((vel - v) * u).sum(axis=1) + drift + err
    return rate_constraints(pos, vel, rate, lower, upper, x_box), v


@pytest.mark.parametrize("q", [0, 1, 2])
def test_the_velocity_domain_holds_the_true_velocity(q):
    """Random epochs with at most q rates outside their bounds: the true (ve, vn) lies in a box of
    the domain, which is far smaller than the search box."""
    rng = np.random.default_rng(100 + q)
    for _ in range(40):
        constraints, v = _random_epoch(rng, q)
        boxes = velocity_domain(constraints, q, v_up_max=1.0)
        inside = (boxes[:, :, 0] <= v[None, :2]) & (v[None, :2] <= boxes[:, :, 1])
        assert inside.all(axis=1).any(), "the velocity domain lost the truth"
        hull = np.array([boxes[:, :, 0].min(axis=0), boxes[:, :, 1].max(axis=0)]).T
        assert np.all(hull[:, 1] - hull[:, 0] < 100.0)


def test_rates_with_more_errors_than_q_allow_no_velocity():
    """Every rate tens of m/s off, each its own way: no velocity meets m − q of them at q = 0."""
    rng = np.random.default_rng(5)
    constraints, _ = _random_epoch(rng, 0)
    off = rng.choice([-40.0, 40.0], constraints.shape[0]) * (1 + np.arange(constraints.shape[0]))
    constraints[:, 3] += off[:, None]
    assert velocity_domain(constraints, 0).shape[0] == 0


@pytest.mark.parametrize("q", [0, 1])
def test_the_heading_mask_keeps_the_true_heading(q):
    """A vehicle at speed s with heading ψ, its rates within their bounds but for q: the heading
    slice holding ψ is kept (whatever the lever arm's sideways part within its bound); with q = 0 the
    slices 90° away are rejected."""
    rng = np.random.default_rng(30 + q)
    edges = np.radians(np.arange(-180.0, 181.0, 2.0))
    slices = np.c_[edges[:-1], edges[1:]]
    for _ in range(40):
        psi, s = rng.uniform(-np.pi, np.pi), rng.uniform(3.0, 15.0)
        side = rng.uniform(-0.2, 0.2, 2)
        v = np.r_[s * np.cos(psi) + side[0], s * np.sin(psi) + side[1], rng.uniform(-0.9, 0.9)]
        constraints, _ = _random_epoch(rng, q, v)
        mask = heading_mask(constraints, q, slices, s - 0.1, s + 0.1, lateral=0.2, v_up_max=1.0)
        assert mask[int(np.searchsorted(edges, psi) - 1)], "the heading mask lost the true heading"
        if q == 0:
            off = np.abs(np.remainder(slices.mean(axis=1) - psi + np.pi, 2 * np.pi) - np.pi)
            assert not mask[np.abs(off - np.pi / 2) < np.radians(5)].any()


def test_eval_refuses_a_rate_model_without_rates_or_without_a_model(tmp_path):
    """``--rate-model`` names a model with range-rate bounds, beside a model for the ranges: else a
    clear refusal before anything runs."""
    import subprocess
    import sys

    from tests.conftest import ROOT

    def run(*args: str):
        cmd = [
            sys.executable,
            "-m",
            "deploy.cli",
            "eval",
            "--scenario",
            "paris-short",
            "--duration",
            "5",
            *args,
        ]
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)

    res = run("--error-model", "berlin", "--rate-model", "berlin", "--out", str(tmp_path / "a"))
    assert res.returncode == 2 and "no range-rate bounds" in res.stderr
    res = run("--error-model", "sigma", "--rate-model", "berlin", "--out", str(tmp_path / "b"))
    assert res.returncode == 2 and "needs an error model" in res.stderr
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_model_keeps_its_range_rate_bounds_apart_from_the_ranges(tmp_path):
    """Rate bounds learned by the pseudoranges' rule are written as ``[[rates]]``, read back, and
    asked for with ``rates=True``; the ranges' bounds are not taken for them, nor the reverse."""
    from shared.gnss.error_model import ErrorModel, Residuals, learn_bins

    rng = np.random.default_rng(2)
    n = 4000
    rates = Residuals(["G"] * n, np.full(n, 42.0), np.full(n, 50.0), rng.normal(0, 0.05, n))
    ranges = Residuals(["G"] * n, np.full(n, 42.0), np.full(n, 50.0), rng.normal(0, 5.0, n))
    model = ErrorModel(
        risks=[0.05, 0.01],
        bins=learn_bins(ranges, (0.05, 0.01)),
        rates=learn_bins(rates, (0.05, 0.01), margin_m=0.05),
    )
    path = tmp_path / "m.toml"
    model.save(path)
    back = ErrorModel.load(path)
    assert back.rates == model.rates and back.bins == model.bins
    lo, hi = back.bounds(["G"], np.array([42.0]), np.array([50.0]), 0.01, rates=True)
    assert 0.1 < hi[0] - lo[0] < 0.5
    lo, hi = back.bounds(["G"], np.array([42.0]), np.array([50.0]), 0.01)
    assert hi[0] - lo[0] > 20.0
    assert np.isnan(
        ErrorModel(risks=[0.01], bins=model.bins).bounds(["G"], [42.0], [50.0], 0.01, rates=True)[0][0]
    )


def test_the_benchs_per_epoch_count_finds_the_one_wrong_rate():
    """``bench/range_rates.py``'s held-out check per epoch: exact rates need no rate left out; a
    3 m/s error on one satellite at one epoch makes that epoch (alone) need one, at the best velocity
    and with the velocity near the truth's alike."""
    from types import SimpleNamespace

    from bench.range_rates import epochs_at_best_velocity
    from shared.gnss.error_model import PseudorangeBin

    bins = [PseudorangeBin(system="*", cn0=(0.0, 99.0), elevation=(0.0, 90.0), n=1000, risk=[0.01],
                           lower=[-0.2], upper=[0.2])]  # fmt: skip
    epochs, truth = _synthetic_drive()
    clean = epochs_at_best_velocity(bins, SimpleNamespace(epochs=epochs, truth=truth))
    assert clean["epochs"] == 11 and clean["over_q"]["0"] == 0.0 and clean["over_q_near_truth"]["0"] == 0.0
    epochs, truth = _synthetic_drive({2: 3.0})
    one = epochs_at_best_velocity(bins, SimpleNamespace(epochs=epochs, truth=truth))
    for key in ("over_q", "over_q_near_truth"):
        assert one[key]["0"] == pytest.approx(1 / 11) and one[key]["1"] == 0.0
    assert 0.0 < one["binomial"]["0"] < 0.1
