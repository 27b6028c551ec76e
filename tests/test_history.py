"""Data history (§V-A): both buffer rules, the density ratio, out-of-order fixes, odometry pruning."""

from __future__ import annotations

import numpy as np
import pytest

from shared.estimators.history import OdometryBuffer, PositionBuffer


def box(e: float, n: float, h: float = 1.0) -> np.ndarray:
    return np.array([[e - h, e + h], [n - h, n + h]])


def test_rule_1_a_box_meeting_the_last_is_not_added():
    buf = PositionBuffer(o=10, density=1.0)
    assert buf.add(0.0, box(0, 0)) == "appended"
    assert buf.add(0.5, box(1.5, 0)) == "skipped"  # overlaps the last one
    assert buf.add(1.0, box(3, 0)) == "appended"
    assert len(buf) == 2 and buf.times.tolist() == [0.0, 1.0]


def test_rule_2_a_smaller_box_inside_the_last_replaces_it():
    buf = PositionBuffer(o=10, density=1.0)
    buf.add(0.0, box(0, 0))
    buf.add(1.0, box(10, 0, h=5.0))  # a large box
    assert buf.add(2.0, box(11, 0, h=1.0)) == "replaced"  # inside it, away from the penultimate
    assert buf.boxes[-1].tolist() == box(11, 0).tolist() and buf.times[-1] == 2.0
    # inside the last one but meeting the penultimate: skipped
    buf2 = PositionBuffer(o=10, density=1.0)
    buf2.add(0.0, box(0, 0))
    buf2.add(1.0, box(4, 0, h=3.5))
    assert buf2.add(2.0, box(1.5, 0, h=0.9)) == "skipped"


def test_density_ratio_spaces_positions():
    sparse, dense = PositionBuffer(o=100, density=2.0), PositionBuffer(o=100, density=1.0)
    for k in range(40):
        for b in (sparse, dense):
            b.add(float(k), box(2.5 * k, 0))  # 2.5 m apart, boxes ±1 m
    assert len(dense) == 40 and len(sparse) == 20  # ×2: a box meets its neighbour; every other one stays
    assert np.all(np.diff(sparse.boxes[:, 0, 0]) >= 5.0)


def test_oldest_leave_first():
    buf = PositionBuffer(o=3, density=1.0)
    for k in range(6):
        buf.add(float(k), box(5 * k, 0))
    assert buf.times.tolist() == [3.0, 4.0, 5.0]


def test_late_fixes_are_placed_by_their_time():
    buf = PositionBuffer(o=4, density=1.0)
    buf.add(0.0, box(0, 0))
    buf.add(2.0, box(10, 0))
    assert buf.add(1.0, box(5, 0)) == "inserted"
    assert buf.times.tolist() == [0.0, 1.0, 2.0]
    assert buf.add(1.5, box(9.5, 0)) == "skipped"  # meets its neighbour in time
    assert buf.add(1.0, box(5, 0)) == "skipped"  # the same epoch again
    buf.add(3.0, box(15, 0))
    assert buf.add(-1.0, box(-5, 0)) == "too_old"  # the buffer is full and it is older than all
    assert buf.times.tolist() == [0.0, 1.0, 2.0, 3.0]


def test_bad_parameters():
    with pytest.raises(ValueError):
        PositionBuffer(o=0)
    with pytest.raises(ValueError):
        PositionBuffer(density=0.0)


def test_odometry_buffer_prunes_to_the_oldest_fix():
    odo = OdometryBuffer()
    for k in range(100):
        assert odo.add(k * 0.05, 8.0, 0.01)
    assert not odo.add(1.0, 8.0, 0.0)  # not newer: refused
    odo.prune(2.02)
    a = odo.array()
    assert a[0, 0] == pytest.approx(2.0) and a[-1, 0] == pytest.approx(4.95)  # keeps the sample before t_min
