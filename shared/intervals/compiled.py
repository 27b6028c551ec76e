"""Outward rounding in compiled (numba) kernels: the scalar counterparts of
:func:`shared.intervals.interval.down` and :func:`~shared.intervals.interval.up`.

Each kernel walks one box at a time with scalar interval arithmetic, rounding every bound outward
exactly as :mod:`shared.intervals.interval` does (``r ∓ (|r|·2⁻⁵² + 2⁻¹⁰⁷⁴)``), and runs the boxes of a
batch in parallel (``prange``). Kernels are compiled once and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numba
import numpy as np

from shared.intervals.interval import EPS_REL, FLOAT_MAX, TINY

Array = np.ndarray

# the bounds' constants of the numpy arithmetic, as compile-time constants of the kernels
EPS, TINY, MAX = EPS_REL, TINY, FLOAT_MAX


def kernel_array(a: Array, dtype: type = float) -> Array:
    """``a`` as a C-contiguous, writable array for a compiled kernel. Arrays decoded from a message
    are read-only views, and numba compiles (seconds, cold) a separate version for those."""
    return np.require(a, dtype=dtype, requirements=["C_CONTIGUOUS", "WRITEABLE"])


@numba.njit(cache=True, inline="always")
def dn(x: float) -> float:
    """Outward rounding of a lower bound in compiled code (see ``shared.intervals.interval.down``)."""
    r = x - (abs(x) * EPS + TINY)
    return r if r == r else MAX  # +inf (overflow) or NaN: see shared.intervals.interval.down


@numba.njit(cache=True, inline="always")
def up(x: float) -> float:
    """Outward rounding of an upper bound in compiled code (see ``shared.intervals.interval.up``)."""
    r = x + (abs(x) * EPS + TINY)
    return r if r == r else -MAX
