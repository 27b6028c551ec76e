"""Risk (Eq. 6, Eq. 12): checked against independent derivations, Monte Carlo and the paper's figures."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from shared.integrity.risk import pose_risk, position_risk_for, pseudorange_alpha, pseudorange_risk


def test_paper_figures():
    # §VII: R = 1e-3, o = 10. q = 0 → r = 1e-4; q = 1 → r = 4.8e-3
    assert position_risk_for(1e-3, 10, 0) == pytest.approx(1.0005e-4, rel=1e-3)
    assert position_risk_for(1e-3, 10, 1) == pytest.approx(4.8e-3, rel=0.01)
    # r = 1e-4, σ = 1 m: ±4.15 m with 3 satellites, ±3.89 m with one
    assert pseudorange_alpha(1e-4, 3) == pytest.approx(4.15, abs=0.005)
    assert pseudorange_alpha(1e-4, 1) == pytest.approx(3.89, abs=0.005)


@pytest.mark.parametrize("m", [1, 2, 4, 9, 30])
@pytest.mark.parametrize("r", [1e-6, 1e-4, 4.8e-3, 0.1])
def test_pseudorange_risk_recombines_to_r(r, m):
    rr = pseudorange_risk(r, m)
    # Eq. 6 forward: r = 1 − (1 − r_ρ)^m, evaluated in exact rationals
    back = 1 - (1 - Fraction(rr)) ** m
    assert float(back) == pytest.approx(r, rel=1e-9)
    # α·σ bounds: Pr(|N(0,1)| > α) = r_ρ, via erfc (independent of the inverse CDF used)
    assert math.erfc(pseudorange_alpha(r, m) / math.sqrt(2)) == pytest.approx(rr, rel=1e-9)


def test_alpha_by_monte_carlo():
    rng = np.random.default_rng(5)
    r, m = 0.05, 4
    alpha = pseudorange_alpha(r, m)
    err = rng.normal(0, 1, (400_000, m))
    miss = (np.abs(err) > alpha).any(axis=1).mean()  # a box misses when any pseudorange is out
    assert miss == pytest.approx(r, abs=4 * math.sqrt(r * (1 - r) / 400_000))


@pytest.mark.parametrize(("o", "q"), [(1, 0), (5, 0), (10, 0), (10, 1), (10, 3), (30, 2)])
@pytest.mark.parametrize("r", [1e-5, 1e-3, 0.05, 0.3])
def test_pose_risk_is_eq_12_by_direct_summation(o, q, r):
    rf = Fraction(r)
    eq12 = 1 - sum(math.comb(o, i) * (1 - rf) ** i * rf ** (o - i) for i in range(o - q, o + 1))
    assert pose_risk(o, q, r) == pytest.approx(float(eq12), rel=1e-10, abs=1e-300)


def test_pose_risk_by_monte_carlo():
    rng = np.random.default_rng(7)
    o, q, r = 10, 1, 0.05
    wrong = (rng.uniform(size=(500_000, o)) < r).sum(axis=1)
    mc = (wrong > q).mean()
    assert pose_risk(o, q, r) == pytest.approx(mc, abs=4 * math.sqrt(mc * (1 - mc) / 500_000))


@pytest.mark.parametrize("R", [1e-7, 1e-5, 1e-3, 0.01])
@pytest.mark.parametrize(("o", "q"), [(1, 0), (10, 0), (10, 1), (10, 2), (20, 5)])
def test_position_risk_for_inverts_pose_risk(R, o, q):
    r = position_risk_for(R, o, q)
    assert 0.0 < r < 1.0
    assert pose_risk(o, q, r) == pytest.approx(R, rel=1e-9)
    assert pose_risk(o, q, r * 1.01) > R  # monotonic: a larger r is riskier


def test_bad_input():
    for bad in (0.0, 1.0, -0.1, 2.0, float("nan")):
        with pytest.raises(ValueError):
            pseudorange_risk(bad, 3)
    with pytest.raises(ValueError):
        pseudorange_risk(0.1, 0)
    with pytest.raises(ValueError):
        pose_risk(10, 10, 0.1)
    with pytest.raises(ValueError):
        position_risk_for(1e-3, 3, -1)


def test_misses_allowed_is_a_one_sided_binomial_test():
    from shared.integrity.risk import misses_allowed

    # 100 rounds at R = 1e-3: one miss is explained (Pr(X ≥ 1) ≈ 9.5 %), two are not (≈ 0.47 %)
    assert misses_allowed(100, 1e-3) == 1
    assert misses_allowed(0, 1e-3) == 0
    assert misses_allowed(1000, 0.5) > 500
    with pytest.raises(ValueError):
        misses_allowed(10, 0.0)
