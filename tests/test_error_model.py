"""Error models learned from data: the conservative rule, the model file, the lookup, the positioner
with learned bounds and a clock per system."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest

from shared.estimators.positioner import Positioner, PositionerConfig, choose_risk
from shared.gnss.error_model import (
    ErrorModel,
    ErrorModelError,
    PseudorangeBin,
    Residuals,
    exceedances_allowed,
    learn_bins,
    narrowest_bound,
    outliers_at_best_clock,
    run_residuals,
    smooth_clocks,
    upper_confidence_limit,
)
from shared.integrity.risk import pose_risk
from shared.protocol.messages import GnssEpoch, Satellite, Truth


def _binom_cdf(k: int, n: int, p: float) -> float:
    return float(mpmath.fsum(mpmath.binomial(n, j) * mpmath.mpf(p) ** j * (1 - mpmath.mpf(p)) ** (n - j)
                             for j in range(k + 1)))  # fmt: skip


@pytest.mark.parametrize(("k", "n"), [(0, 10), (0, 300), (3, 100), (25, 2000), (99, 100)])
def test_upper_confidence_limit_is_clopper_pearson(k, n):
    """Pr(Binomial(n, UCL) ≤ k) = 1 − confidence; for k = 0 the closed form 1 − (1 − c)^(1/n)."""
    u = upper_confidence_limit(k, n, 0.95)
    assert _binom_cdf(k, n, u) == pytest.approx(0.05, rel=1e-6)
    if k == 0:
        assert u == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)
    assert upper_confidence_limit(n, n) == 1.0


def test_exceedances_allowed_is_the_largest_count_under_the_risk():
    for n, p in [(300, 0.01), (2000, 0.01), (5000, 0.05), (50, 0.1)]:
        k = exceedances_allowed(n, p)
        assert k is not None and upper_confidence_limit(k, n) <= p < upper_confidence_limit(k + 1, n)
    # too few samples: even zero exceedances cannot vouch for the risk (n < ln 0.05 / ln 0.99 ≈ 298)
    assert exceedances_allowed(297, 0.01) is None
    assert exceedances_allowed(299, 0.01) == 0


def test_narrowest_bound_splits_the_exceedances_where_the_tail_is_long():
    rng = np.random.default_rng(1)
    v = np.concatenate([rng.uniform(-1, 1, 1000), rng.uniform(50, 100, 20)])  # a long positive tail
    lo, hi = narrowest_bound(v, 20)
    assert hi < 1.0 + 1e-9 and lo == pytest.approx(v.min())  # all 20 left out above
    assert ((v < lo) | (v > hi)).sum() == 20


def test_learned_bounds_hold_on_a_fresh_sample_of_known_quantiles():
    """A skewed sample (90 % N(0, 2²) + 10 % a reflection 10–100 m long): the bound at each risk
    leaves out at most that share of a fresh sample, and is not far wider than the true interval."""
    rng = np.random.default_rng(7)

    def draw(n):
        refl = rng.random(n) < 0.1
        return np.where(refl, rng.uniform(10, 100, n), rng.normal(0, 2, n))

    n = 20000
    res = Residuals(["G"] * n, np.full(n, 47.0), np.full(n, 50.0), draw(n))
    bins = learn_bins(res, risks=[0.2, 0.05, 0.01], margin_m=0.0)
    b = next(x for x in bins if x.system == "G" and x.holds(47.0, 50.0))
    fresh = draw(200000)
    for p in (0.2, 0.05, 0.01):
        lo, hi = b.at(p)
        out = ((fresh < lo) | (fresh > hi)).mean()
        assert out <= p, f"risk {p}: {out:.4f} of a fresh sample outside [{lo:.1f}, {hi:.1f}]"
        assert out >= 0.6 * p, f"risk {p}: far too wide ({out:.4f})"
    # at 0.2 the reflections are left out (a short interval around the normal part); at 0.01 most kept
    assert b.at(0.2)[1] < 10 and b.at(0.01)[1] > 90
    # a tiny bin gets no bound at 0.01
    tiny = learn_bins(Residuals(["G"] * 100, np.full(100, 47.0), np.full(100, 50.0), draw(100)), [0.01])
    assert all(x.at(0.01) is None for x in tiny)


def _model(**kw) -> ErrorModel:
    bins = [
        PseudorangeBin(system="G", cn0=(40, math.inf), elevation=(-math.inf, math.inf), n=5000,
                       risk=[0.05, 0.01], lower=[-3.0, -6.0], upper=[4.0, 30.0]),
        PseudorangeBin(system="*", cn0=(40, math.inf), elevation=(-math.inf, math.inf), n=9000,
                       risk=[0.05, 0.01], lower=[-4.0, -8.0], upper=[5.0, 40.0]),
        PseudorangeBin(system="*", cn0=(-math.inf, 40), elevation=(-math.inf, math.inf), n=400,
                       risk=[0.05], lower=[-10.0], upper=[80.0]),
    ]  # fmt: skip
    return ErrorModel(risks=[0.05, 0.01], bins=bins, **kw)


def test_model_file_round_trip_and_bad_files(tmp_path):
    m = _model()
    m.save(tmp_path / "m.toml")
    assert ErrorModel.load(tmp_path / "m.toml") == m
    with pytest.raises(ErrorModelError, match="no such file"):
        ErrorModel.load(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("risks = [")
    with pytest.raises(ErrorModelError, match="not TOML"):
        ErrorModel.load(tmp_path / "bad.toml")
    (tmp_path / "wrong.toml").write_text(m.to_toml().replace("upper = [4.0, 30.0]", "upper = [-9.0, 30.0]"))
    with pytest.raises(ErrorModelError, match="lower bound above"):
        ErrorModel.load(tmp_path / "wrong.toml")
    (tmp_path / "fmt.toml").write_text(m.to_toml().replace("setloc-error-model/1", "other/2"))
    with pytest.raises(ErrorModelError, match="format"):
        ErrorModel.load(tmp_path / "fmt.toml")


def test_bin_lookup_system_then_pooled_then_weaker_cell():
    m = _model()
    assert m.bin_for("G", 45, 60, 0.01).system == "G"
    assert m.bin_for("R", 45, 60, 0.01).system == "*"  # no GLONASS bin: the pooled one
    assert m.bin_for("R", 30, 60, 0.05).cn0 == (-math.inf, 40)
    assert m.bin_for("R", 30, 60, 0.01) is None  # too few residuals below 40 dB-Hz for 0.01, none weaker
    lo, hi = m.bounds(["G", "C", "R"], np.array([45.0, 45.0, 30.0]), np.array([60.0, 20.0, 60.0]), 0.01)
    assert lo[:2].tolist() == [-6.0, -8.0] and hi[:2].tolist() == [30.0, 40.0] and np.isnan(lo[2])


def test_choose_risk_takes_the_smallest_q_whose_binomial_tail_is_under_r():
    r = 4.8e-3
    p, q = choose_risk({0.05: 12}, r, need=4, q_max=8)
    assert p == 0.05 and pose_risk(12, q, 0.05) <= r < pose_risk(12, q - 1, 0.05)
    assert choose_risk({0.05: 5}, r, need=4, q_max=8) is None  # 5 − q < 4 + 1 for the q the tail needs
    assert choose_risk({0.01: 5}, 0.06, need=4, q_max=8) == (0.01, 0)  # no fault tolerated: 4 suffice
    assert choose_risk({0.2: 12, 0.01: 10}, r, need=4, q_max=8)[0] == 0.2  # the narrowest that fits


N_SATS = 12


def _epoch(x: np.ndarray, clocks: dict[str, float], errors: np.ndarray, cn0: float = 47.0) -> GnssEpoch:
    """Twelve satellites (six GPS, six GLONASS) around the sky, each pseudorange = range + its
    system's clock + its error."""
    sats = []
    for i in range(N_SATS):
        az, el = 2 * math.pi * i / N_SATS + 0.3, math.radians(25 + 50 * (i % 3) / 2)
        s = 2.2e7 * np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])
        prn = f"G{i + 1:02d}" if i % 2 == 0 else f"R{i + 1:02d}"
        rho = float(np.linalg.norm(s - x)) + clocks[prn[0]] + float(errors[i])
        sats.append(Satellite(prn=prn, pos=s.tolist(), rho=rho, sigma=1.0, cn0=cn0))
    return GnssEpoch(t=0.0, sats=sats)


def test_positioner_keeps_the_truth_with_learned_bounds_and_two_clocks():
    """Errors drawn inside the model's asymmetric bounds, an inter-system bias of 80 m: the fix of
    every draw holds the true position (the contractors lose no solution), each clock holds its system's."""
    m = _model()
    rng = np.random.default_rng(3)
    region = np.array([[-300.0, 300.0], [-300.0, 300.0], [-20.0, 20.0]])
    cfg = PositionerConfig(eps=(4.0, 4.0, 4.0, 4.0), clock_eps=1e9, measurement_risk=0.05, budget_s=5.0)
    pos = Positioner(None, cfg, region=region, error_model=m)
    widths = []
    for _ in range(6):
        x = np.array([rng.uniform(-200, 200), rng.uniform(-200, 200), rng.uniform(-10, 10)])
        gps = np.arange(N_SATS) % 2 == 0
        lo, hi = np.where(gps, -3.0, -4.0), np.where(gps, 4.0, 5.0)
        fix = pos.on_epoch(_epoch(x, {"G": 1200.0, "R": 1280.0}, rng.uniform(lo, hi)), budget_s=5.0)
        assert fix.status in ("ok", "timeout") and fix.hull is not None
        h = np.asarray(fix.hull).reshape(3, 2)
        assert ((h[:, 0] <= x) & (x <= h[:, 1])).all(), f"{x} outside {h}"
        assert set(pos.clock) == {"G", "R"}
        # each system's clock holds its own true value
        assert (
            pos.clock["G"].lo <= 1200.0 <= pos.clock["G"].hi
            and pos.clock["R"].lo <= 1280.0 <= pos.clock["R"].hi
        )
        widths.append(float(np.max(h[:2, 1] - h[:2, 0])))
    assert np.median(widths) < 150.0, widths  # the bounds (7–9 m wide) locate it
    assert pos.last_measurement_risk == 0.05 and pos.last_q >= 1  # q from the binomial rule


def test_positioner_tolerates_reflections_up_to_its_q():
    """Two satellites reflected by +60 m (beyond their bound): with q from the binomial rule at
    p = 0.05 for twelve satellites (q = 3) the truth stays in the fix."""
    m = _model()
    cfg = PositionerConfig(eps=(4.0, 4.0, 4.0, 4.0), clock_eps=1e9, measurement_risk=0.05, budget_s=5.0)
    pos = Positioner(
        None, cfg, region=np.array([[-300.0, 300.0], [-300.0, 300.0], [-20.0, 20.0]]), error_model=m
    )
    x = np.array([40.0, -70.0, 3.0])
    errors = np.zeros(N_SATS)
    errors[[1, 4]] = 60.0
    fix = pos.on_epoch(_epoch(x, {"G": 500.0, "R": 520.0}, errors), budget_s=5.0)
    h = np.asarray(fix.hull).reshape(3, 2)
    assert pos.last_q == 3 and ((h[:, 0] <= x) & (x <= h[:, 1])).all()


def test_a_fix_at_several_risks_is_the_intersection_of_the_fixes_at_r_over_k():
    """``measurement_risks`` (k = 2 here): each risk's test at the fix's risk r / k, the fix the
    intersection — inside the fix each of them gives alone at r / k, the truth in all (errors drawn
    inside the narrower bounds), and each test's q the binomial rule's at r / k."""
    m = _model()
    r = 4.8e-3
    region = np.array([[-150.0, 150.0], [-150.0, 150.0], [-20.0, 20.0]])
    kw = dict(eps=(6.0, 6.0, 6.0, 6.0), clock_eps=1e9, budget_s=5.0, max_boxes=20000)
    both = Positioner(
        None, PositionerConfig(risk=r, measurement_risks=(0.05, 0.01), **kw), region=region, error_model=m
    )
    alone = {
        p: Positioner(
            None, PositionerConfig(risk=r / 2, measurement_risk=p, **kw), region=region, error_model=m
        )
        for p in (0.05, 0.01)
    }
    rng = np.random.default_rng(11)
    area = {"both": [], 0.05: [], 0.01: []}
    for _ in range(4):
        x = np.array([rng.uniform(-80, 80), rng.uniform(-80, 80), rng.uniform(-10, 10)])
        gps = np.arange(N_SATS) % 2 == 0
        errors = rng.uniform(np.where(gps, -3.0, -4.0), np.where(gps, 4.0, 5.0))
        errors[rng.integers(N_SATS)] = 25.0  # one reflection, inside the 0.01 bounds only
        ep = _epoch(x, {"G": 900.0, "R": 950.0}, errors)
        fix = both.on_epoch(ep, budget_s=5.0)
        assert fix.status == "ok" and fix.risk == r
        h = np.asarray(fix.hull).reshape(3, 2)
        assert ((h[:, 0] <= x) & (x <= h[:, 1])).all(), f"{x} outside {h}"
        area["both"].append(float(np.prod(h[:2, 1] - h[:2, 0])))
        for p, pos in alone.items():
            one = pos.on_epoch(ep, budget_s=5.0)
            assert one.status == "ok" and pos.last_measurement_risk == p
            assert (
                pose_risk(N_SATS, pos.last_q, p) <= r / 2 < pose_risk(N_SATS, pos.last_q - 1, p)
                or pos.last_q == 0
            )
            g = np.asarray(one.hull).reshape(3, 2)
            assert (g[:, 0] <= h[:, 0] + 1e-9).all() and (h[:, 1] <= g[:, 1] + 1e-9).all(), (p, g, h)
            area[p].append(float(np.prod(g[:2, 1] - g[:2, 0])))
    assert np.median(area["both"]) <= min(np.median(area[0.05]), np.median(area[0.01]))
    with pytest.raises(ValueError):
        PositionerConfig(measurement_risks=(0.0, 0.01))


def test_processes_take_the_model_for_their_odometry_bounds(tmp_path):
    """Every process's map source: stated bounds win, else the model's odometry, else the scenario's;
    the services say ``--error-model`` on their command line."""
    from services.horizon.service import HorizonService
    from shared.gnss.error_model import OdometryModel
    from shared.transport.map_source import MapSource

    m = _model(odometry=OdometryModel(dv_rel=0.02, dv_abs=0.3, dw=0.05))
    m.save(tmp_path / "m.toml")
    assert MapSource(error_model=str(tmp_path / "m.toml")).odometry_bounds() == {
        "dv_rel": 0.02,
        "dv_abs": 0.3,
        "dw": 0.05,
    }
    stated = {"dv_rel": 0.01, "dv_abs": 0.1, "dw": 0.01}
    assert MapSource(error_model=str(tmp_path / "m.toml"), bounds=stated).odometry_bounds() == stated
    assert MapSource(error_model="hong-kong").load_error_model().sources  # a shipped model by name
    with pytest.raises(ErrorModelError, match="nor a shipped model"):
        MapSource(error_model=str(tmp_path / "none.toml")).load_error_model()
    assert "--error-model" in HorizonService.arg_parser().format_help()


def test_up_checks_its_error_model_before_starting_anything(capsys, monkeypatch):
    from deploy.cli import main

    monkeypatch.delenv("SETLOC_ERROR_MODEL", raising=False)
    assert main(["up", "--stack", "local", "--error-model", "no-such-model", "--duration", "1"]) == 2
    assert "nor a shipped model" in capsys.readouterr().err


def test_the_clock_eliminating_test_never_empties_a_box_holding_a_solution():
    """Random problems (two clocks, intervals from errors of which up to q are gross): every box
    around a feasible (x, b_G, b_R) survives the test; boxes it empties hold no point where all but
    q of the pseudoranges fit one clock per system (checked on a sample of the box's points)."""
    from shared.gnss.pseudorange_kernel import QRelaxedClockTest

    rng = np.random.default_rng(11)
    for _trial in range(30):
        m, q = int(rng.integers(6, 12)), int(rng.integers(0, 3))
        x = rng.uniform(-100, 100, 3)
        clocks = np.array([rng.uniform(-1e3, 1e3), rng.uniform(-1e3, 1e3)])
        clock_of = np.array([i % 2 for i in range(m)])
        sats = rng.normal(size=(m, 3))
        sats[:, 2] = np.abs(sats[:, 2]) + 0.3
        sats = 2.2e7 * sats / np.linalg.norm(sats, axis=1, keepdims=True)
        err = rng.uniform(-5, 5, m)
        err[rng.choice(m, q, replace=False)] += rng.uniform(50, 200, q)  # q gross errors
        rho = np.linalg.norm(sats - x, axis=1) + clocks[clock_of] + err
        test = QRelaxedClockTest(sats, rho - 5.0, rho + 5.0, clock_of, q)
        half = rng.uniform(0.01, 30.0, (50, 3))
        shift = rng.uniform(-1, 1, (50, 3)) * half
        boxes = np.zeros((50, 5, 2))
        boxes[:, :3, 0], boxes[:, :3, 1] = x - half + shift, x + half + shift
        boxes[:, 3:, 0], boxes[:, 3:, 1] = clocks - 2e3, clocks + 2e3
        assert not (test(boxes)[:, 0, 0] > test(boxes)[:, 0, 1]).any(), "a box holding the solution emptied"
        far = boxes.copy()
        far[:, :3] += 3000.0  # 3 km away: no clock pair fits all but q there
        out = test(far)
        for k in np.flatnonzero(out[:, 0, 0] > out[:, 0, 1]):
            for p in rng.uniform(far[k, :3, 0], far[k, :3, 1], (20, 3)):
                b = rho - np.linalg.norm(sats - p, axis=1)  # each satellite's clock at p (± 5 m)
                left = 0
                for c in (0, 1):
                    v = b[clock_of == c]
                    left += v.size - max(((v >= u - 10.0) & (v <= u)).sum() for u in v)
                assert left > q, "an emptied box held a solution"


def test_the_command_line_takes_one_risk_auto_or_several():
    from deploy.cli import _risk_or_auto

    assert _risk_or_auto("0.01") == 0.01 and _risk_or_auto("auto") is None
    assert _risk_or_auto("0.01,0.002") == (0.01, 0.002)


def test_smooth_clocks_follow_the_drift_through_reflected_epochs_and_keep_the_jumps():
    """A clock drifting at 50 m/s with a 1 ms jump (~300 km), its epoch estimates off by up to 60 m
    in one epoch of five (the strong satellites reflected): the curve stays within 2 m of the
    clock everywhere, the jump included, also with every epoch recorded twice; too few epochs keep
    their own estimates."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 60.0, 1.0)
    clock = 1000.0 + 50.0 * t + np.where(t >= 30.0, 299_792.458, 0.0)
    est = clock + rng.normal(0.0, 0.3, t.size)
    bad = rng.random(t.size) < 0.2
    est[bad] += rng.uniform(20.0, 60.0, int(bad.sum()))
    curve = smooth_clocks(t, est)
    assert np.max(np.abs(curve - clock)) < 2.0
    assert np.max(np.abs(est - clock)) > 20.0
    few = np.array([0.0, 30.0, 60.0])  # 30 s apart: no epoch has company within 10 s
    assert np.array_equal(smooth_clocks(few, np.array([1.0, 2.0, 9.0])), [1.0, 2.0, 9.0])
    twice = np.repeat(t[:20], 2)  # every epoch twice (a repeated record): the same curve, no NaN
    curve2 = smooth_clocks(twice, np.repeat(est[:20], 2))
    assert np.all(np.isfinite(curve2)) and np.max(np.abs(curve2 - np.repeat(clock[:20], 2))) < 2.0


def test_run_residuals_take_the_smooth_clock_not_one_epochs_reflected_median():
    """Four satellites of one system, a drifting clock, in one epoch every strong satellite
    reflected by +40 m and the weak one clean: with that epoch's own median the clean satellite's
    residual would read −40 m; with the smooth clock it reads its true error (0), the reflected ones
    +40 m."""
    x = np.array([10.0, -5.0, 2.0])
    sats = np.array([[2e7, 0, 1.2e7], [-1.5e7, 1e7, 1.8e7], [0, -2e7, 1.5e7], [1e7, 1.5e7, 1.6e7]])
    epochs, truth = [], []
    for k in range(20):
        t = float(k)
        err = np.array([40.0, 40.0, 40.0, 0.0]) if k == 10 else np.zeros(4)
        sv = [
            Satellite(
                prn=f"G{i + 1:02d}", pos=[float(c) for c in s], sigma=1.0, cn0=47.0 if i < 3 else 30.0,
                rho=float(np.linalg.norm(s - x)) + 500.0 + 30.0 * t + err[i],
            )
            for i, s in enumerate(sats)
        ]  # fmt: skip
        epochs.append(GnssEpoch(t=t, sats=sv))
        truth.append(Truth(t=t, e=x[0], n=x[1], u=x[2], heading=0.0))
    res = run_residuals(epochs, truth)
    assert len(res) == 80
    at10 = res.value[40:44]
    assert np.allclose(at10, [40.0, 40.0, 40.0, 0.0], atol=1.0)
    assert np.allclose(np.delete(res.value, range(40, 44)), 0.0, atol=1e-3)


def test_outliers_at_best_clock_is_the_fewest_over_every_clock_shift():
    """Random epochs of two systems: the count equals a brute-force minimum over every interval end
    and a fine grid of clock shifts per system."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        m = int(rng.integers(2, 9))
        system = rng.choice(["G", "R"], m)
        value = rng.normal(0.0, 20.0, m) + np.where(system == "G", 5.0, -30.0)
        lower, upper = -rng.uniform(1.0, 15.0, m), rng.uniform(1.0, 40.0, m)
        best = 0
        for s in set(system):
            i = system == s
            a, b = value[i] - upper[i], value[i] - lower[i]  # the shifts each residual allows
            shifts = np.concatenate([a, b, np.linspace(a.min() - 1.0, b.max() + 1.0, 2001)])
            outside = [int(((c < a) | (c > b)).sum()) for c in shifts]
            best += min(outside)
        assert outliers_at_best_clock(value, lower, upper, system) == best
