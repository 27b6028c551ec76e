"""SIVIA: every feasible point is in the result, also when a time or box budget stops it."""

from __future__ import annotations

import numpy as np
import pytest

from bench.lib import gps_problem as gp
from shared.gnss.pseudorange_kernel import PseudorangeKernel
from shared.intervals import interval as iv
from shared.intervals.contractors import Chain, Linear, Pseudorange
from shared.intervals.sivia import DimensionFirst, LargestFirst, sivia


def covered(boxes: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """For each point, whether some box holds it."""
    out = np.zeros(pts.shape[0], dtype=bool)
    for i in range(0, pts.shape[0], 256):
        p = pts[i : i + 256]
        inside = ((boxes[None, :, :, 0] <= p[:, None]) & (p[:, None] <= boxes[None, :, :, 1])).all(-1)
        out[i : i + 256] = inside.any(axis=1)
    return out


@pytest.fixture(scope="module")
def problem():
    sats, rlo, rhi, plo, phi = gp.measurements()
    numpy_ctc = Chain([Pseudorange(sats, rlo, rhi), Linear(gp.PLANE_A, plo, phi)])
    kernel = PseudorangeKernel(sats, rlo, rhi, [(gp.PLANE_A, plo, phi)])
    return numpy_ctc, kernel, gp.feasible_points(3000)


def test_all_feasible_points_in_result(problem):
    numpy_ctc, kernel, pts = problem
    for ctc in (numpy_ctc, kernel):
        sp = sivia(gp.X0, ctc, 1.0)
        assert sp.stopped_by == "done" and not sp.timed_out and sp.n_pending == 0
        assert covered(sp.boxes, pts).all()
        assert covered(sp.boxes, np.array([[*gp.TRUTH, gp.CLOCK_BIAS_M]])).all()
        assert (iv.box_width(sp.boxes) < 1.0).all()
        hull = sp.hull
        assert hull is not None and (hull[:, 1] - hull[:, 0])[0] < 30.0
        assert sp.volume > 0.0 and sp.n_processed >= sp.boxes.shape[0]


def test_numpy_and_kernel_give_the_same_subpaving(problem):
    numpy_ctc, kernel, _ = problem
    a, b = sivia(gp.X0, numpy_ctc, 0.5, ratio=0.49), sivia(gp.X0, kernel, 0.5, ratio=0.49)
    assert a.boxes.shape == b.boxes.shape
    assert np.allclose(
        np.sort(a.boxes.reshape(a.boxes.shape[0], -1), axis=0),
        np.sort(b.boxes.reshape(b.boxes.shape[0], -1), axis=0),
        rtol=1e-12,
        atol=1e-9,
    )


def test_reproducible_bit_for_bit(problem):
    _, kernel, _ = problem
    a, b = sivia(gp.X0, kernel, 0.5), sivia(gp.X0, kernel, 0.5)
    assert a.boxes.tobytes() == b.boxes.tobytes()


def test_time_budget_keeps_pending_boxes_and_returns_in_time(problem):
    numpy_ctc, _, pts = problem
    budget = 0.15
    sp = sivia(gp.X0, numpy_ctc, 0.02, time_budget_s=budget)
    assert sp.stopped_by == "time" and sp.timed_out and sp.n_pending > 0
    assert sp.elapsed_s < budget + 0.5, f"budget {budget} s overshot: {sp.elapsed_s:.3f} s"
    assert covered(sp.boxes, pts).all(), "a stopped SIVIA lost a solution"
    assert sp.solution.shape[0] + sp.pending.shape[0] == sp.boxes.shape[0]


def test_box_budget(problem):
    _, kernel, pts = problem
    sp = sivia(gp.X0, kernel, 0.05, max_boxes=800)
    assert sp.stopped_by == "boxes" and sp.boxes.shape[0] <= 800
    assert covered(sp.boxes, pts).all()


def test_largest_first_explores_evenly(problem):
    _, kernel, _ = problem
    sp = sivia(gp.X0, kernel, 0.01, max_boxes=2000)
    # pending boxes of a stopped run are of similar size: the largest were always split first
    w = (iv.box_width(sp.pending) / 0.01).max(axis=1)
    assert w.max() <= 4.0 * np.median(w)


def test_inconsistent_constraints_give_empty():
    sats, rlo, rhi, _, _ = gp.measurements()
    ctc = PseudorangeKernel(sats, rlo + np.array([0, 0, 0, 500.0]), rhi + np.array([0, 0, 0, 500.0]))
    sp = sivia(gp.X0, ctc, 0.5)
    assert sp.empty and sp.hull is None and sp.volume == 0.0


def test_bisectors():
    boxes = np.array([[[0.0, 1.0], [0.0, 4.0], [0.0, 0.5]], [[0.0, 1.0], [0.0, 0.1], [0.0, 0.05]]])
    assert LargestFirst(np.array([1.0, 1.0, 0.01]))(boxes).tolist() == [2, 2]  # widths relative to ε
    assert LargestFirst(np.ones(3))(boxes).tolist() == [1, 0]
    heading_first = DimensionFirst(2, 0.1, LargestFirst(np.ones(3)))
    assert heading_first(boxes).tolist() == [2, 0]


def test_bad_arguments():
    with pytest.raises(ValueError):
        sivia(gp.X0, lambda b: b, 0.0)
    with pytest.raises(ValueError):
        sivia(gp.X0, lambda b: b, 1.0, ratio=1.0)
