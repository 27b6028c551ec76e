"""Test process: a buggy or hostile client on one vehicle's keys, for ``duration_s``.

On every data key of the vehicle it writes, in turn, random bytes, valid msgpack of another message
type, the right type with NaN, inverted boxes, 20,001 boxes, valid messages at t = 1e12, an hour
ahead and 1,000 s behind the vehicle's odometry time; a 10 MB payload once a second; puts on the
SIVIA job keys; it declares fake liveliness tokens (a horizon, a SIVIA worker) and, as that worker,
answers every job query with garbage. Prints one JSON line of what it sent, by kind.

    python -m tests.procs.hostile --vehicle car9 --duration 30 --rate 200
"""

from __future__ import annotations

import argparse
import json
import math
import threading
import time
from collections import Counter

import msgpack
import numpy as np

from shared.protocol import keys
from shared.protocol.config import load_config
from shared.protocol.messages import MAX_BOXES, Fix, GnssEpoch, Odometry, PoseDomain, Truth, encode
from shared.transport.bus import Bus
from shared.transport.service import ServiceConfig

STREAMS = ["odom", "gnss/epoch", "fix", "pose", "pose/robust", "truth", "integrity", "cpf/pose"]


def _tampered(msg, **fields) -> bytes:
    obj = msgpack.unpackb(encode(msg))
    obj.update(fields)
    return msgpack.packb(obj, use_bin_type=True)


def valid(stream: str, t: float):
    box = np.array([[0.0, 1.0, 0.0, 1.0, 0.0, 0.1]])
    return {
        "odom": Odometry(t=t, speed=30.0, yaw_rate=0.5),
        "gnss/epoch": GnssEpoch(t=t, sats=[]),
        "fix": Fix(t=t, status="ok", n_sats=4, risk=1e-4, hull=box[0], boxes=box[:, :4]),
        "truth": Truth(t=t, e=0.0, n=0.0, u=0.0, heading=0.0),
    }.get(stream, PoseDomain(t=t, source="horizon", mode="robust", boxes=box, R=1e-3))


def payloads(stream: str, now: float, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """(kind, payload) for one round on ``stream``."""
    msg = valid(stream, now)
    other = (
        Odometry(t=now, speed=1.0, yaw_rate=0.0)
        if stream != "odom"
        else Truth(t=now, e=0, n=0, u=0, heading=0)
    )
    out = [
        ("random", rng.bytes(int(rng.integers(1, 300)))),
        ("wrong type", encode(other)),
        ("nan t", _tampered(msg, t=math.nan)),
        ("t 1e12", encode(msg.model_copy(update={"t": 1e12}))),
        ("t +1 h", encode(msg.model_copy(update={"t": now + 3600.0}))),
        ("t -1000 s", encode(msg.model_copy(update={"t": now - 1000.0}))),
    ]
    if isinstance(msg, PoseDomain):
        inv = np.array([[5.0, -5.0, 0.0, 1.0, 0.0, 0.1]])
        many = np.tile(np.array([[0.0, 1.0, 0.0, 1.0, 0.0, 0.1]]), (MAX_BOXES + 1, 1))
        out += [
            ("lo > hi", _tampered(msg, boxes=inv.tobytes())),
            ("20001 boxes", _tampered(msg, boxes=many.tobytes())),
        ]
    if isinstance(msg, Odometry):
        out.append(("nan speed", _tampered(msg, speed=math.nan)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicle", default="car1")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=200.0, help="rounds of payloads per second, all keys")
    args = ap.parse_args()
    rng = np.random.default_rng(7)
    sent: Counter[str] = Counter()
    now = [0.0]
    with Bus(load_config(ServiceConfig).bus) as bus:  # the stack's router, from the environment
        bus.subscribe(keys.stream(args.vehicle, "odom"), Odometry, lambda m, _k: now.__setitem__(0, m.t))
        pubs = {s: bus.session.declare_publisher(keys.stream(args.vehicle, s)) for s in STREAMS}
        job = bus.session.declare_publisher(keys.sivia_job(args.vehicle, "evil"))
        tokens = [
            bus.token(keys.alive(args.vehicle, "horizon", "evil")),
            bus.token(keys.alive(keys.POOL, "sivia_worker", "evil")),
        ]

        def answer(query) -> None:
            with query:
                sent["job query answered with garbage"] += 1
                query.reply(query.key_expr, rng.bytes(64))

        fake_worker = bus.session.declare_queryable(keys.sivia_job_queryable("evil"), answer)
        big = b"\x00" * (10 * 1024 * 1024)
        end = time.monotonic() + args.duration
        next_big = time.monotonic()
        period = 1.0 / args.rate
        while time.monotonic() < end:
            t0 = time.monotonic()
            stream = STREAMS[int(rng.integers(len(STREAMS)))]
            for kind, payload in payloads(stream, now[0], rng):
                pubs[stream].put(payload)
                sent[kind] += 1
            job.put(rng.bytes(32))
            sent["job put"] += 1
            if t0 >= next_big:
                pubs["odom"].put(big)
                sent["10 MB"] += 1
                next_big = t0 + 1.0
            time.sleep(max(0.0, period - (time.monotonic() - t0)))
        del tokens, fake_worker
    print(json.dumps({"sent": dict(sent)}), flush=True)
    return 0


if __name__ == "__main__":
    threading.current_thread().name = "hostile"
    raise SystemExit(main())
