"""Real processes over a real Zenoh session on loopback: router, echo service and recorder.

The test process publishes every message type; the echo process validates and republishes it, and
the round-tripped message must equal the original bit for bit. Malformed payloads are counted and
dropped by both receivers, which keep serving.
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import msgpack
import numpy as np

from shared.protocol import keys
from shared.protocol.messages import (
    MAX_BOXES,
    GnssEpoch,
    MessageError,
    PoseDomain,
    ServiceStatus,
    SiviaJob,
    SiviaResult,
    encode,
)
from shared.transport.bus import Bus, BusError
from tests.samples import boxes, samples


def _tampered(msg, **fields) -> bytes:
    obj = msgpack.unpackb(encode(msg))
    obj.update(fields)
    return msgpack.packb(obj, use_bin_type=True)


def _malformed() -> list[tuple[str, bytes]]:
    """(stream, payload) pairs that every receiver must drop."""
    s = samples()
    pose = s["pose"]
    inverted = pose.boxes.copy()
    inverted[0, 0], inverted[0, 1] = 5.0, -5.0
    sat = msgpack.unpackb(encode(s["gnss/epoch"]))["sats"][0]
    return [
        ("pose", b"\x93\x01\x02"),  # a msgpack array, not a map
        ("pose", b"\xc1 definitely not msgpack"),
        ("pose", _tampered(pose, R=math.nan)),
        ("pose", _tampered(pose, boxes=inverted.tobytes())),
        ("pose", _tampered(pose, boxes=boxes(MAX_BOXES + 1, 3).tobytes())),
        ("pose", _tampered(pose, v=99)),
        ("odom", _tampered(s["odom"], speed="fast")),
        ("gnss/epoch", _tampered(s["gnss/epoch"], sats=[dict(sat, prn=f"G{i:02d}") for i in range(65)])),
    ]


def _status(bus: Bus, scope: str, service: str) -> ServiceStatus:
    assert bus.wait_queryable(keys.status(scope, service, "0"), 10)
    replies = bus.get(keys.status(scope, service, "0"), ServiceStatus, timeout=5)
    assert len(replies) == 1, replies
    return replies[0][1]


def test_every_message_type_round_trips_between_processes(bus: Bus, router, procs, wait_for, tmp_path: Path):
    echo = procs.start("-m", "tests.procs.echo", "--vehicle", "a")
    recorder = procs.start("-m", "services.recorder", "--vehicle", "a", "--set", f'run_dir="{tmp_path}"')
    for name in ("echo", "recorder"):
        assert bus.wait_alive(keys.alive("a", name, "0"), timeout=30), f"{name} did not come up"

    got: dict[str, list] = {}
    lock = threading.Lock()

    def on_echo(msg, key: str) -> None:
        with lock:
            got.setdefault(keys.parse(key)[1], []).append(msg)

    bus.subscribe(keys.vehicle_streams("b"), keys.model_for_key, on_echo)
    sent = {k: v for k, v in samples().items() if k in keys.STREAMS}
    pubs = {k: bus.publisher(keys.stream("a", k), type(v), block=True) for k, v in sent.items()}
    for pub in pubs.values():
        assert pub.wait_matching(10)
    # the echo's publishers towards us must match too before anything is sent
    assert wait_for(lambda: len(bus.alive(keys.alive("a", "echo", "0"))) == 1)

    def all_back() -> bool:
        with lock:
            return all(got.get(k) for k in sent)

    # samples sent before every route is up may be lost: resend until each came back once
    for _ in range(50):
        for k, msg in sent.items():
            if not got.get(k):
                pubs[k].put(msg)
        if wait_for(all_back, timeout=0.2):
            break
    assert all_back(), f"missing echoes: {[k for k in sent if not got.get(k)]}"
    for k, msg in sent.items():
        assert got[k][0] == msg, k
        assert encode(got[k][0]) == encode(msg), k

    # the SIVIA job/result pair goes through a queryable
    job = samples()["sivia_job"]
    assert bus.wait_queryable(keys.sivia_job("a", "echo0"), 10)
    replies = bus.get(keys.sivia_job("a", "echo0"), SiviaResult, payload=job, timeout=5)
    assert len(replies) == 1
    result = replies[0][1]
    assert result.job_id == job.job_id and np.array_equal(result.boxes, job.boxes)
    # a malformed job is answered with an error and counted, not fatal
    try:
        bus.get(keys.sivia_job("a", "echo0"), SiviaResult, payload=b"\x01\x02", timeout=5)
        raise AssertionError("a malformed job was accepted")
    except BusError as err:
        assert "invalid SiviaJob" in str(err)

    before_echo = _status(bus, "a", "echo")
    before_rec = _status(bus, "a", "recorder")
    bad = _malformed()
    for stream, raw in bad:
        pubs[stream].put_raw(raw)
    expected_echo = before_echo.counters["dropped"] + len(bad)
    assert wait_for(lambda: _status(bus, "a", "echo").counters["dropped"] >= expected_echo, timeout=10)
    st_echo = _status(bus, "a", "echo")
    assert st_echo.counters["dropped"] == expected_echo
    assert st_echo.counters["errors"] == 0
    assert any("PoseDomain" in k for k in st_echo.drops) and any("GnssEpoch" in k for k in st_echo.drops)
    # the recorder also saw and dropped every malformed payload
    expected_rec = before_rec.counters["dropped"] + len(bad)
    assert wait_for(lambda: _status(bus, "a", "recorder").counters["dropped"] >= expected_rec, timeout=10)

    # both receivers keep serving after the bad input
    with lock:
        n_pose = len(got.get("pose", []))
    later = samples()["pose"].model_copy(update={"t": 555.0})
    assert isinstance(later, PoseDomain)
    for _ in range(20):
        pubs["pose"].put(later)
        if wait_for(lambda: len(got.get("pose", [])) > n_pose, timeout=0.2):
            break
    with lock:
        assert got["pose"][-1] == later
    assert echo.poll() is None and recorder.poll() is None

    procs.stop(recorder)
    summary = json.loads((tmp_path / "recording.json").read_text())
    assert summary["messages"]["setloc/a/pose"] >= 2
    assert sum(summary["dropped"].values()) >= len(bad)
    assert recorder.returncode == 0
    procs.stop(echo)
    assert echo.returncode == 0


def test_queryable_json_and_rejections(bus: Bus, router) -> None:
    pose = samples()["pose"]

    def answer(req):
        if req.params.get("t") == "bad":
            from shared.transport.bus import QueryRejected

            raise QueryRejected("t is not a number")
        return pose

    bus.queryable(keys.stream("q", "pose"), answer)
    with Bus(bus.config) as other:
        assert other.wait_queryable(keys.stream("q", "pose"), 10)
        [(key, got)] = other.get(keys.stream("q", "pose"), PoseDomain, timeout=5)
        assert key == "setloc/q/pose" and got == pose
        [(_, got_json)] = other.get(keys.stream("q", "pose") + "?format=json", PoseDomain, timeout=5)
        assert got_json == pose
        raw = other.get_raw(keys.stream("q", "pose") + "?format=json", timeout=5)
        assert json.loads(raw[0][1])["mode"] == "predicting"
        try:
            other.get(keys.stream("q", "pose") + "?t=bad", PoseDomain, timeout=5)
            raise AssertionError("expected an error reply")
        except BusError as err:
            assert "t is not a number" in str(err)
        assert other.get(keys.stream("nobody", "pose"), PoseDomain, timeout=1) == []


def test_callback_errors_are_counted_not_fatal(bus: Bus, router, wait_for) -> None:
    seen = []

    def flaky(msg, key):
        seen.append(msg)
        if len(seen) == 1:
            raise RuntimeError("boom")

    bus.subscribe(keys.stream("c", "odom"), samples()["odom"].__class__, flaky)
    with Bus(bus.config) as other:
        pub = other.publisher(keys.stream("c", "odom"), type(samples()["odom"]), block=True)
        assert pub.wait_matching(10)
        for _ in range(200):
            pub.put(samples()["odom"])
            if wait_for(lambda: len(seen) >= 2, timeout=0.05):
                break
    assert len(seen) >= 2
    assert bus.errors.total == 1


async def test_asyncio_bridge(bus: Bus, router) -> None:
    import asyncio

    queue = bus.aio_subscribe(keys.stream("d", "gnss/epoch"), GnssEpoch)
    epoch = samples()["gnss/epoch"]
    with Bus(bus.config) as other:
        pub = other.publisher(keys.stream("d", "gnss/epoch"), GnssEpoch, block=True)
        assert await asyncio.to_thread(pub.wait_matching, 10)
        msg = None
        for _ in range(100):
            pub.put(epoch)
            try:
                msg, key = await asyncio.wait_for(queue.get(), 0.1)
                break
            except TimeoutError:
                continue
        assert msg == epoch and key == "setloc/d/gnss/epoch"
        other.queryable(keys.stream("d", "pose"), lambda _r: samples()["pose"])
        assert await asyncio.to_thread(bus.wait_queryable, keys.stream("d", "pose"), 10)
        replies = await bus.aget(keys.stream("d", "pose"), PoseDomain, timeout=5)
        assert replies and replies[0][1] == samples()["pose"]


def test_wrong_payload_type_for_publisher(bus: Bus) -> None:
    pub = bus.publisher(keys.stream("e", "pose"), PoseDomain)
    try:
        pub.put(samples()["odom"])  # type: ignore[arg-type]
        raise AssertionError("expected TypeError")
    except TypeError as err:
        assert "PoseDomain" in str(err)
    try:
        SiviaJob.model_validate({})
    except Exception as err:  # pydantic's own error for in-process construction
        assert not isinstance(err, MessageError)
