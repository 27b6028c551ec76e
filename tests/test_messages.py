"""Messages: every type round-trips bit for bit; every defect is rejected with MessageError."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.protocol.messages import (
    MAX_BOXES,
    MESSAGE_TYPES,
    Fix,
    GnssEpoch,
    MessageError,
    Odometry,
    PoseDomain,
    Satellite,
    SiviaJob,
    decode,
    decode_json,
    encode,
    encode_json,
)
from tests.samples import boxes, samples


@pytest.mark.parametrize("name", list(samples()))
def test_every_message_round_trips(name: str) -> None:
    msg = samples()[name]
    back = decode(encode(msg), type(msg))
    assert back == msg
    assert encode(back) == encode(msg)
    assert decode_json(encode_json(msg), type(msg)) == msg


def test_every_message_type_has_a_sample() -> None:
    assert {type(m).__name__ for m in samples().values()} == set(MESSAGE_TYPES)


def test_boxes_arrive_as_numpy_k_by_2d() -> None:
    pose = samples()["pose"]
    raw = msgpack.unpackb(encode(pose))
    assert isinstance(raw["boxes"], bytes) and len(raw["boxes"]) == 64 * 6 * 8
    back = decode(encode(pose), PoseDomain)
    assert back.boxes.dtype == np.float64 and back.boxes.shape == (64, 6)
    lo, hi = back.boxes.reshape(64, 3, 2)[..., 0], back.boxes.reshape(64, 3, 2)[..., 1]
    assert (lo <= hi).all()


def _tamper(msg, **fields) -> bytes:
    obj = msgpack.unpackb(encode(msg))
    obj.update(fields)
    return msgpack.packb(obj, use_bin_type=True)


def _reason(raw: bytes, model) -> str:
    with pytest.raises(MessageError) as info:
        decode(raw, model)
    assert info.value.kind == model.__name__
    return info.value.reason


def test_rejects_garbage_and_truncation() -> None:
    assert "msgpack" in _reason(b"\xc1\xff not msgpack", PoseDomain)
    assert "msgpack" in _reason(encode(samples()["pose"])[:-5], PoseDomain)
    assert "map" in _reason(msgpack.packb([1, 2, 3]), PoseDomain)


def test_a_pose_covariance_is_three_by_three() -> None:
    pose = PoseDomain(
        t=0.0, source="cpf", mode="robust", boxes=np.zeros((1, 6)), R=1e-3, cov=np.eye(3).ravel()
    )
    assert pose.cov.size == 9
    with pytest.raises(MessageError, match="9 of a 3×3"):
        decode(encode(pose.model_copy(update={"cov": np.ones(5)})), PoseDomain)


def test_rejects_non_finite() -> None:
    pose = samples()["pose"]
    assert "finite" in _reason(_tamper(pose, R=math.nan), PoseDomain)
    assert "finite" in _reason(_tamper(pose, t=math.inf), PoseDomain)
    b = pose.boxes.copy()
    b[3, 2] = math.nan
    assert "non-finite" in _reason(_tamper(pose, boxes=b.tobytes()), PoseDomain)


def test_rejects_inverted_bounds() -> None:
    pose = samples()["pose"]
    b = pose.boxes.copy()
    b[5, 0], b[5, 1] = b[5, 1] + 1.0, b[5, 0]
    assert "lower bound" in _reason(_tamper(pose, boxes=b.tobytes()), PoseDomain)
    with pytest.raises(ValueError, match="lower bound"):
        PoseDomain(t=0.0, source="x", mode="robust", boxes=b, R=0.1)


def test_a_fix_range_rates_are_bounded_per_satellite() -> None:
    """A fix's range rates: a row per satellite (at most 64), each lower bound at most its upper one;
    otherwise the fix is refused, not used with an inverted bound."""
    fix = samples()["fix"]
    rows = np.c_[
        np.full((8, 3), 2e7), np.full((8, 3), 3e3), np.full(8, -120.0), np.full(8, -0.2), np.full(8, 0.2)
    ]
    good = fix.model_copy(update={"rates": rows, "rates_q": 1})
    assert decode(encode(good), Fix).rates.shape == (8, 9)
    bad = rows.copy()
    bad[3, 7], bad[3, 8] = 0.3, -0.3
    assert "lower bound" in _reason(encode(fix.model_copy(update={"rates": bad})), Fix)
    many = np.repeat(rows, 9, axis=0)
    assert "at most 64" in _reason(encode(fix.model_copy(update={"rates": many})), Fix)


def test_rejects_oversized_lists() -> None:
    pose = samples()["pose"]
    assert "at most" in _reason(_tamper(pose, boxes=boxes(MAX_BOXES + 1, 3).tobytes()), PoseDomain)
    epoch = samples()["gnss/epoch"]
    sat = msgpack.unpackb(encode(epoch))["sats"][0]
    many = [dict(sat, prn=f"G{i % 100:02d}") for i in range(65)]
    assert "sats" in _reason(_tamper(epoch, sats=many), GnssEpoch)


def test_rejects_unknown_version_and_wrong_types() -> None:
    odo = samples()["odom"]
    assert "version 2" in _reason(_tamper(odo, v=2), Odometry)
    assert "version None" in _reason(msgpack.packb({"t": 1.0, "speed": 1.0, "yaw_rate": 0.0}), Odometry)
    assert "speed" in _reason(_tamper(odo, speed="fast"), Odometry)
    assert "speed" in _reason(_tamper(odo, speed=True), Odometry)
    assert "unit" in _reason(_tamper(odo, unit="m/s"), Odometry)  # unknown field
    assert "boxes" in _reason(_tamper(samples()["pose"], boxes=[1, 2, 3]), PoseDomain)
    assert "whole number" in _reason(_tamper(samples()["pose"], boxes=b"\0" * 40), PoseDomain)


def test_rejects_inconsistent_content() -> None:
    epoch = samples()["gnss/epoch"]
    obj = msgpack.unpackb(encode(epoch))
    obj["sats"][1]["prn"] = obj["sats"][0]["prn"]
    assert "twice" in _reason(msgpack.packb(obj), GnssEpoch)
    job = samples()["sivia_job"]
    assert "fix times" in _reason(_tamper(job, fix_t=np.zeros(3).tobytes()), SiviaJob)
    assert "sigma" in _reason(_tamper(epoch, sats=[dict(obj["sats"][0], sigma=0.0)]), GnssEpoch)


finite = st.floats(-1e9, 1e9, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    t=finite,
    lo=st.lists(st.tuples(finite, finite, finite), min_size=0, max_size=40),
    w=st.floats(0.0, 1e3),
    risk=st.floats(0.0, 1.0),
)
def test_pose_round_trip_property(t: float, lo: list, w: float, risk: float) -> None:
    arr = np.array(lo, dtype=float).reshape(-1, 3)
    b = np.stack([arr, arr + w], axis=-1).reshape(-1, 6)
    pose = PoseDomain(t=t, source="p", mode="robust", boxes=b, R=risk)
    back = decode(encode(pose), PoseDomain)
    assert back == pose and back.boxes.tobytes() == b.tobytes()


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_escape_as_other_errors(raw: bytes) -> None:
    for model in (PoseDomain, GnssEpoch, Odometry):
        with contextlib.suppress(MessageError):
            decode(raw, model)


def test_satellite_prn_format() -> None:
    with pytest.raises(ValueError):
        Satellite(prn="GPS5", pos=[0.0, 0.0, 0.0], rho=1.0, sigma=1.0, cn0=40.0)
