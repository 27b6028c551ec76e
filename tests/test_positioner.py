"""The positioner: fixes hold the truth within the risk r where the error model holds; faults are
flagged (inconsistent) or counted, never fatal; a prior makes 2 satellites enough; budgets hold."""

from __future__ import annotations

import collections
import math
import threading
import time

import msgpack
import numpy as np
import pytest

from shared.estimators.positioner import Positioner, PositionerConfig
from shared.map.drivable import DrivableMap
from shared.protocol import keys
from shared.protocol.messages import Fix, GnssEpoch, PoseDomain, ServiceStatus, encode
from shared.transport.bus import Bus
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario


def evaluate(run, pos: Positioner):
    """Per epoch: (fix, truth (e, n, u), all satellites in use are in line of sight)."""
    step = round(run.scenario.odometry.rate_hz / run.scenario.gnss.rate_hz)
    d = run.diagnostics
    out = []
    for i, ep in enumerate(run.epochs):
        k = i * step
        truth = np.array([run.track.e[k], run.track.n[k], run.track.u[k]])
        sel = (d.epoch == i) & (d.cn0 >= pos.config.cn0_mask)
        out.append((pos.on_epoch(ep, budget_s=5.0), truth, bool(d.los[sel].all())))
    return out


def in_fix(fix: Fix, truth: np.ndarray) -> bool:
    h = fix.hull.reshape(3, 2)
    b = fix.boxes.reshape(-1, 2, 2)
    in_hull = bool(((h[:, 0] <= truth) & (truth <= h[:, 1])).all())
    in_boxes = bool(((b[:, :, 0] <= truth[:2]) & (truth[:2] <= b[:, :, 1])).all(axis=1).any())
    return in_hull and in_boxes


def binomial_upper(n: int, r: float) -> float:
    """A generous upper bound on misses among n trials of risk r (mean + 4σ + 1)."""
    return n * r + 4.0 * math.sqrt(n * r * (1 - r)) + 1.0


@pytest.fixture(scope="module", params=["paris-short", "paris-loop"])
def evaluated(request):
    run = simulate(load_scenario(request.param))
    pos = Positioner(DrivableMap.from_mesh(run.city.drivable, run.city.map_id))
    pos.warm_up()
    return request.param, run, pos, evaluate(run, pos)


def test_fixes_hold_the_truth_within_the_risk(evaluated):
    name, _, pos, res = evaluated
    ok = [(f, t, clean) for f, t, clean in res if f.status == "ok"]
    clean = [(f, t) for f, t, c in ok if c]
    misses = sum(not in_fix(f, t) for f, t in clean)
    dirty = [(f, t) for f, t, c in ok if not c]
    dirty_miss = sum(not in_fix(f, t) for f, t in dirty)
    by_m = collections.defaultdict(collections.Counter)
    for f, _, _ in res:
        by_m[f.n_sats][f.status] += 1
    print(
        f"\n{name}: {len(res)} epochs; ok {len(ok)}; with every satellite in line of sight: {len(clean)}, "
        f"{misses} miss the truth (r = {pos.config.risk:.2e}); with an NLOS satellite in use: {len(dirty)}, "
        f"{dirty_miss} miss"
    )
    for m in sorted(by_m):
        c = by_m[m]
        print(
            f"  {m} satellites: {sum(c.values())} epochs, "
            f"availability {c['ok'] / sum(c.values()):.2f}, {dict(c)}"
        )
    assert len(clean) > 30
    assert misses <= binomial_upper(len(clean), pos.config.risk), "fixes miss the truth more than their risk"
    # all ok fixes, reflected signals included: the share missing the truth stays within r
    total_miss = misses + dirty_miss
    assert total_miss <= binomial_upper(len(ok), pos.config.risk), f"{total_miss} of {len(ok)} ok fixes miss"
    assert all(f.n_sats >= 3 for f, _, _ in ok)  # no prior: 3 satellites at least
    assert {f.status for f, _, _ in res} <= {"ok", "inconsistent", "insufficient", "timeout"}


def test_fix_sizes_and_compute_time_reported(evaluated):
    _, _, _, res = evaluated  # speed is bench/positioner.py's job; here: every fix reports its cost
    assert all(f.compute_ms > 0.0 for f, _, _ in res)
    ok = [f for f, _, _ in res if f.status == "ok"]
    assert all(0 < f.boxes.shape[0] <= 20000 for f in ok)
    assert all(f.hull is not None and f.hull.shape == (6,) for f in ok)


@pytest.fixture(scope="module")
def short():
    run = simulate(load_scenario("paris-short"))
    dm = DrivableMap.from_mesh(run.city.drivable, run.city.map_id)
    return run, dm


def _clean_epoch(run, m_min: int = 3, m_max: int = 99):
    d = run.diagnostics
    step = round(run.scenario.odometry.rate_hz / run.scenario.gnss.rate_hz)
    for i, ep in enumerate(run.epochs):
        sel = (d.epoch == i) & (d.cn0 >= 35.0)
        if m_min <= sel.sum() <= m_max and d.los[sel].all():
            k = i * step
            return i, ep, np.array([run.track.e[k], run.track.n[k], run.track.u[k]])
    raise LookupError("no such epoch")


def test_a_faked_nlos_bias_is_flagged_or_counted_never_a_crash(short):
    run, dm = short
    _, ep, truth = _clean_epoch(run, 3)
    sats = [s.model_copy() for s in ep.sats]
    strong = [s for s in sats if s.cn0 >= 35.0]
    strong[0].rho += 45.0  # a reflected signal: +45 m
    bad = GnssEpoch(t=ep.t, sats=sats)
    fix = Positioner(dm).on_epoch(bad, budget_s=5.0)
    assert fix.status in ("ok", "inconsistent")
    if fix.status == "ok":
        assert not in_fix(fix, truth) or fix.n_sats > 3  # a wrong fix: the horizon's q-relaxation handles it
    good = Positioner(dm).on_epoch(ep, budget_s=5.0)
    assert good.status == "ok" and in_fix(good, truth)


def test_two_satellites_suffice_on_a_known_road(short):
    run, dm = short
    _, ep, truth = _clean_epoch(run, 2, 2)
    pos = Positioner(dm)
    assert pos.on_epoch(ep).status == "insufficient"
    box = np.array([truth[0] - 15, truth[0] + 15, truth[1] - 15, truth[1] + 15, -3.1416, 3.1416])
    pos.on_pose(PoseDomain(t=ep.t - 0.5, source="test", mode="robust", boxes=box[None], hull=box, R=1e-3))
    fix = pos.on_epoch(ep, budget_s=5.0)
    assert fix.status == "ok" and fix.n_sats == 2 and in_fix(fix, truth)


def test_budget_gives_a_coarser_valid_fix(short):
    run, dm = short
    _, ep, truth = _clean_epoch(run, 3)
    pos = Positioner(dm, PositionerConfig(eps=(0.05, 0.05, 0.05, 0.1)))
    pos.warm_up()
    t0 = time.perf_counter()
    fix = pos.on_epoch(ep, budget_s=0.05)
    took = time.perf_counter() - t0
    assert fix.status == "timeout" and in_fix(fix, truth)
    assert took < 0.05 + 0.5


def test_no_satellite_is_insufficient(short):
    _, dm = short
    fix = Positioner(dm).on_epoch(GnssEpoch(t=1.0, sats=[]))
    assert fix.status == "insufficient" and fix.boxes.shape == (0, 4) and fix.hull is None


def test_service_over_zenoh(bus: Bus, router, procs, short, wait_for):
    run, _ = short
    proc = procs.start("-m", "services.positioner", "--vehicle", "car5", "--set", 'scenario="paris-short"')
    assert bus.wait_alive(keys.alive("car5", "positioner", "0"), timeout=90), procs.stop(proc)
    fixes, lock = [], threading.Lock()

    def on_fix(f, _k):
        with lock:
            fixes.append(f)

    bus.subscribe(keys.stream("car5", "fix"), Fix, on_fix)
    pub = bus.publisher(keys.stream("car5", "gnss/epoch"), GnssEpoch, block=True)
    assert pub.wait_matching(10)
    epochs = run.epochs[:12]
    for ep in epochs:
        pub.put(ep)
        time.sleep(0.05)
    raw = msgpack.unpackb(encode(epochs[0]))
    pub.put_raw(msgpack.packb(dict(raw, v=7)))
    pub.put_raw(b"\x00garbage")
    assert wait_for(lambda: len(fixes) >= len(epochs), timeout=30)
    with lock:
        assert [f.t for f in fixes[: len(epochs)]] == [e.t for e in epochs]
        assert {f.status for f in fixes} <= {"ok", "inconsistent", "insufficient", "timeout"}

    def status() -> ServiceStatus:
        [(_, st)] = bus.get(keys.status("car5", "positioner", "0"), ServiceStatus, timeout=5, wait=True)
        return st

    assert wait_for(lambda: status().counters["dropped"] >= 2, timeout=20)
    st = status()
    assert st.counters["dropped"] == 2 and st.counters["out"] >= len(epochs) and st.counters["errors"] == 0
    assert proc.poll() is None


def test_the_en_projections_merge_as_numpy_unique_does():
    """_merge_en keeps each distinct (e, n) box once, in np.unique's order (it replaces np.unique)."""
    from shared.estimators.positioner import _merge_en

    rng = np.random.default_rng(3)
    boxes = np.round(rng.uniform(-5, 5, size=(400, 2, 2)) * 2) / 2
    boxes = np.concatenate([boxes, boxes[::3], -0.0 * boxes[:5] + boxes[:5]])
    expected = np.unique(boxes.reshape(len(boxes), -1), axis=0).reshape(-1, 2, 2)
    assert np.array_equal(_merge_en(boxes), expected)
    assert _merge_en(boxes[:1]).shape == (1, 2, 2) and _merge_en(boxes[:0]).shape == (0, 2, 2)
