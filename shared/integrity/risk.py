"""Integrity risk (PAPER §VI): pseudorange bounds for a position risk, and the pose risk bound.

- Eq. (6): with ``m`` independent pseudoranges, a position box misses the truth with risk
  ``r = 1 − (1 − r_ρ)^m``, so each pseudorange gets ``r_ρ = 1 − (1 − r)^(1/m)``, and its interval is
  ``ρ ± α·σ`` with ``α = −Φ⁻¹(r_ρ / 2)``.
- Eq. (12): with ``o`` buffered position boxes each of risk ``r`` and at most ``q`` of them tolerated
  wrong, the pose domain misses the truth with risk ``R ≤ 1 − Σ_{i=o−q}^{o} C(o, i)(1−r)^i r^(o−i)``.
"""

from __future__ import annotations

import math
from statistics import NormalDist

_N = NormalDist()


def _check_risk(x: float, name: str) -> float:
    if not (isinstance(x, int | float) and 0.0 < x < 1.0):
        raise ValueError(f"{name} must be a probability in (0, 1), got {x!r}")
    return float(x)


def pseudorange_risk(r: float, m: int) -> float:
    """Per-pseudorange risk ``r_ρ = 1 − (1 − r)^(1/m)`` of Eq. (6) for position risk ``r``, ``m`` sats."""
    _check_risk(r, "r")
    if m < 1:
        raise ValueError(f"m must be >= 1, got {m}")
    # 1 − exp(log1p(−r)/m), accurate for small r
    return -math.expm1(math.log1p(-r) / m)


def pseudorange_alpha(r: float, m: int) -> float:
    """``α = −Φ⁻¹(r_ρ / 2)``: each pseudorange interval is ``ρ ± α·σ`` (Eq. 6)."""
    return -_N.inv_cdf(pseudorange_risk(r, m) / 2.0)


def pose_risk(o: int, q: int, r: float) -> float:
    """Bound ``R`` of Eq. (12): risk of the pose domain from ``o`` boxes of risk ``r``, ``q`` tolerated.

    Computed as the binomial tail ``Pr(N_wrong > q) = Σ_{j=q+1}^{o} C(o, j) r^j (1−r)^(o−j)``, which
    equals Eq. (12) and keeps its precision when ``R`` is small.
    """
    _check_risk(r, "r")
    if o < 1 or not 0 <= q < o:
        raise ValueError(f"need o >= 1 and 0 <= q < o, got o={o}, q={q}")
    return math.fsum(math.comb(o, j) * r**j * (1.0 - r) ** (o - j) for j in range(q + 1, o + 1))


def position_risk_for(R: float, o: int, q: int) -> float:
    """The position risk ``r`` such that ``pose_risk(o, q, r) == R`` (Eq. 12 inverted numerically).

    ``pose_risk`` increases with ``r``; the root is found by bisection on ``log r`` to full precision.
    """
    _check_risk(R, "R")
    if o < 1 or not 0 <= q < o:
        raise ValueError(f"need o >= 1 and 0 <= q < o, got o={o}, q={q}")
    lo, hi = math.log(1e-300), math.log(1.0 - 1e-16)
    if pose_risk(o, q, math.exp(hi)) < R:
        raise ValueError(f"no position risk reaches R={R} with o={o}, q={q}")
    for _ in range(200):
        m = 0.5 * (lo + hi)
        if pose_risk(o, q, math.exp(m)) < R:
            lo = m
        else:
            hi = m
        if hi - lo < 1e-15:
            break
    return math.exp(lo)


def misses_allowed(n: int, risk: float, alpha: float = 0.01) -> int:
    """The most misses out of ``n`` trials that a miss rate ≤ ``risk`` still explains at level ``alpha``:
    the smallest ``m`` with ``Pr(Binomial(n, risk) > m) < alpha`` (a one-sided binomial test)."""
    _check_risk(risk, "risk")
    _check_risk(alpha, "alpha")
    tail = 1.0  # Pr(X > m), starting with m = -1
    for m in range(n + 1):
        tail -= math.comb(n, m) * risk**m * (1.0 - risk) ** (n - m)
        if tail < alpha:
            return m
    return n
