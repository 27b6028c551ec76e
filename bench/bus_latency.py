"""Bus latency and throughput: setloc's typed PoseDomain messages vs raw Zenoh bytes of the same size.

Three processes on loopback, as in the local stack: a router (``setloc router``), a receiver (this
script with ``--role receiver``) and the sender (this process). Both flows run in the same run,
interleaved message by message, so that machine noise hits them alike:

- latency: one message of each flow every 50 ms (each flow at 20 Hz), stamped with CLOCK_MONOTONIC
  just before encoding (the stamp travels as the Zenoh attachment in both flows); the receiver takes
  the difference right after decoding and validating;
- throughput: a tight loop of puts (BLOCK congestion control, lossless), counted at the receiver.

Typed = ``encode`` + ``put`` on one side, ``decode`` (msgpack + pydantic validation) on the other.
The overhead is typed minus raw. Targets: overhead ≤ 100 µs at p50, ≥ 5,000 PoseDomain messages/s.

    python bench/bus_latency.py [--n 300] [--burst 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.protocol.messages import PoseDomain, ProtectionLevels, decode, encode
from shared.transport.bus import Bus, BusConfig

RAW_KEY, TYPED_KEY, STATS_KEY = "bench/raw", "bench/typed", "bench/stats"
TARGET_OVERHEAD_US = 100.0
TARGET_THROUGHPUT = 5000.0


def pose_message(k: int = 64) -> PoseDomain:
    rng = np.random.default_rng(1)
    lo = rng.normal(0, 50, (k, 3))
    b = np.stack([lo, lo + rng.uniform(0.1, 2.0, (k, 3))], axis=-1).reshape(k, 6)
    return PoseDomain(
        t=0.0,
        source="predictor",
        mode="predicting",
        boxes=b,
        hull=b[0],
        point=[1.0, 2.0, 0.3],
        pl=ProtectionLevels(horizontal=4.0, along=3.0, cross=2.0, heading=0.1),
        R=1e-3,
        age_s=0.4,
    )


# ----------------------------------------------------------------------------------------------------
# receiver process


def receiver(endpoint: str) -> int:
    lat: dict[str, list[int]] = {"raw": [], "typed": []}
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    count = {"raw": 0, "typed": 0}
    lock = threading.Lock()
    stop = threading.Event()

    def note(flow: str, sent_ns: int) -> None:
        now = time.monotonic_ns()
        with lock:
            count[flow] += 1
            first.setdefault(flow, now)
            last[flow] = now
            if sent_ns:
                lat[flow].append(now - sent_ns)

    with Bus(BusConfig(connect=[endpoint])) as bus:

        def on_raw(sample) -> None:
            sample.payload.to_bytes()
            note("raw", int.from_bytes(sample.attachment.to_bytes(), "little"))

        def on_typed(sample) -> None:
            decode(sample.payload.to_bytes(), PoseDomain)
            note("typed", int.from_bytes(sample.attachment.to_bytes(), "little"))

        bus.session.declare_subscriber(RAW_KEY, on_raw)
        bus.session.declare_subscriber(TYPED_KEY, on_typed)

        def stats(query) -> None:
            params = dict(query.parameters)
            with query, lock:
                doc = {"count": dict(count), "first": dict(first), "last": dict(last), "lat": lat}
                query.reply(STATS_KEY, json.dumps(doc).encode())
                if params.get("reset") == "1":
                    for flow in count:
                        count[flow] = 0
                        lat[flow] = []
                    first.clear()
                    last.clear()
                if params.get("stop") == "1":
                    stop.set()

        bus.session.declare_queryable(STATS_KEY, stats)
        bus.token("setloc/pool/alive/bench_receiver/0")
        stop.wait(600)
    return 0


# ----------------------------------------------------------------------------------------------------
# sender (the bench itself)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _stats(bus: Bus, **params: str) -> dict:
    q = "&".join(f"{k}={v}" for k, v in params.items())
    replies = bus.get_raw(f"{STATS_KEY}?{q}", timeout=10, wait=True)
    if not replies or not replies[0][2]:
        raise RuntimeError(f"the receiver did not answer: {replies}")
    return json.loads(replies[0][1])


def run(n: int, burst: int) -> dict:
    endpoint = free_endpoint()
    env = dict(os.environ, SETLOC_BUS__CONNECT=endpoint, PYTHONUNBUFFERED="1")
    root = Path(__file__).resolve().parents[1]
    router = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "router"],
        cwd=root,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    recv = subprocess.Popen(
        [sys.executable, __file__, "--role", "receiver", "--endpoint", endpoint], cwd=root, env=env
    )
    try:
        with Bus(BusConfig(connect=[endpoint])) as bus:
            if not bus.wait_alive("setloc/pool/alive/bench_receiver/0", timeout=30):
                raise RuntimeError("the receiver did not come up")
            import zenoh

            raw_pub = bus.session.declare_publisher(RAW_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
            typed_pub = bus.publisher(TYPED_KEY, PoseDomain, block=True)
            while not (raw_pub.matching_status.matching and typed_pub.matching):
                time.sleep(0.01)
            msg = pose_message()
            size = len(encode(msg))
            pad = bytes(size)

            def put_raw() -> None:
                raw_pub.put(pad, attachment=time.monotonic_ns().to_bytes(8, "little"))

            def put_typed() -> None:
                typed_pub.put(msg, attachment=time.monotonic_ns().to_bytes(8, "little"))

            # warm-up, then latency at 20 Hz per flow, interleaved
            for _ in range(20):
                put_raw()
                put_typed()
                time.sleep(0.01)
            time.sleep(0.3)
            lat = {}
            for rate, count in ((20, n), (200, n)):
                _stats(bus, reset="1")
                period = 0.5 / rate  # the two flows alternate, each at `rate`
                t_next = time.monotonic()
                for i in range(2 * count):
                    (put_raw if i % 2 == 0 else put_typed)()
                    t_next += period
                    time.sleep(max(0.0, t_next - time.monotonic()))
                time.sleep(0.5)
                lat[rate] = _stats(bus, reset="1")

            # throughput: raw burst, then typed burst, each counted at the receiver
            thr = {}
            for flow, put in (("raw", put_raw), ("typed", put_typed)):
                t0 = time.monotonic()
                for _ in range(burst):
                    put()
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:
                    st = _stats(bus)
                    if st["count"][flow] >= burst:
                        break
                    time.sleep(0.1)
                st = _stats(bus, reset="1")
                got = st["count"][flow]
                span = (st["last"][flow] - st["first"][flow]) / 1e9 if got > 1 else float("nan")
                thr[flow] = {"received": got, "rate": got / max(span, 1e-9), "send_s": time.monotonic() - t0}
            _stats(bus, stop="1")
    finally:
        for p in (recv, router):
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
    pct = {}
    for rate, doc in lat.items():
        for flow in ("raw", "typed"):
            us = np.array(doc["lat"][flow]) / 1e3
            pct[f"{flow}_p50_us_{rate}hz"] = float(np.percentile(us, 50))
            pct[f"{flow}_p99_us_{rate}hz"] = float(np.percentile(us, 99))

    # in-process codec cost for reference (no bus)
    t0 = time.perf_counter()
    reps = 2000
    for _ in range(reps):
        decode(encode(msg), PoseDomain)
    codec_us = (time.perf_counter() - t0) / reps * 1e6

    return {
        "payload_bytes": size,
        **pct,
        "codec_us_in_process": codec_us,
        "raw_throughput_msg_s": thr["raw"]["rate"],
        "typed_throughput_msg_s": thr["typed"]["rate"],
        "raw_received": thr["raw"]["received"],
        "typed_received": thr["typed"]["received"],
        "burst": burst,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", choices=["sender", "receiver"], default="sender")
    ap.add_argument("--endpoint")
    ap.add_argument("--n", type=int, default=300, help="latency samples per flow (at 20 Hz)")
    ap.add_argument("--burst", type=int, default=20000, help="messages per throughput burst")
    args = ap.parse_args()
    if args.role == "receiver":
        return receiver(args.endpoint)

    from rich.console import Console
    from rich.table import Table

    r = run(args.n, args.burst)
    overhead = r["typed_p50_us_20hz"] - r["raw_p50_us_20hz"]
    overhead_fast = r["typed_p50_us_200hz"] - r["raw_p50_us_200hz"]
    table = Table(title=f"bus latency and throughput, PoseDomain with 64 boxes ({r['payload_bytes']} B)")
    for col in ("figure", "raw Zenoh bytes", "setloc typed", "typed − raw", "typed / raw"):
        table.add_column(col, justify="right")
    rows = []
    for rate in (20, 200):
        for q in ("p50", "p99"):
            rows.append(
                (f"one-way {q} at {rate} Hz", r[f"raw_{q}_us_{rate}hz"], r[f"typed_{q}_us_{rate}hz"], "µs")
            )
    rows.append(("throughput", r["raw_throughput_msg_s"], r["typed_throughput_msg_s"], "msg/s"))
    for name, a, b, unit in rows:
        table.add_row(name, f"{a:,.0f} {unit}", f"{b:,.0f} {unit}", f"{b - a:+,.0f} {unit}", f"{b / a:.2f}")
    Console(width=150).print(table)
    print(
        f"codec + validation overhead at p50: {overhead:.0f} µs at 20 Hz, {overhead_fast:.0f} µs at 200 Hz; "
        f"in-process encode+decode in a tight loop: {r['codec_us_in_process']:.0f} µs. "
        f"Lossless bursts: {r['raw_received']}/{r['burst']} raw, {r['typed_received']}/{r['burst']} typed."
    )
    met = overhead <= TARGET_OVERHEAD_US and r["typed_throughput_msg_s"] >= TARGET_THROUGHPUT
    figures = {
        "bench": "bus_latency",
        "overhead_p50_us": round(overhead, 1),
        "overhead_p50_us_200hz": round(overhead_fast, 1),
        "codec_us_in_process": round(r["codec_us_in_process"], 1),
        **{k: round(v, 1) for k, v in r.items() if k.endswith("hz")},
        "raw_throughput_msg_s": round(r["raw_throughput_msg_s"]),
        "typed_throughput_msg_s": round(r["typed_throughput_msg_s"]),
        "throughput_ratio": round(r["typed_throughput_msg_s"] / r["raw_throughput_msg_s"], 3),
        "targets": {
            "overhead_p50_us_max": TARGET_OVERHEAD_US,
            "typed_throughput_msg_s_min": TARGET_THROUGHPUT,
        },
        "met": bool(met),
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
