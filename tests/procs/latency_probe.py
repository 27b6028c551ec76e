"""Test process: an independent measure of odometry → pose latency, with nothing of setloc's bus.

A plain Zenoh session (peer, connecting to ``SETLOC_BUS__CONNECT``) subscribes to
``setloc/<veh>/odom`` and ``setloc/<veh>/pose``, takes the arrival time first in each callback and
reads only the data time ``t`` of the msgpack map; a pose's latency is its arrival minus the
arrival of the odometry sample of the same data time, the samples of its first 2 s left out (as
every viewer leaves out its own start). After ``duration`` seconds it prints one JSON
line: ``{"n": …, "p50_ms": …, "p99_ms": …, "max_ms": …}``.

    python tests/procs/latency_probe.py VEHICLE DURATION_S
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

WARMUP_S = 2.0


def main(vehicle: str, duration: float) -> None:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    endpoint = os.environ.get("SETLOC_BUS__CONNECT", "tcp/127.0.0.1:7447")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("transport/link/rx/max_message_size", str(32 << 20))
    lock = threading.Lock()
    odom_at: dict[float, float] = {}
    latency: list[float] = []

    def on_odom(sample: zenoh.Sample) -> None:
        now = time.monotonic()
        t = msgpack.unpackb(sample.payload.to_bytes())["t"]
        if now - t_start < WARMUP_S:
            return
        with lock:
            odom_at[t] = now
            if len(odom_at) > 2000:
                del odom_at[next(iter(odom_at))]

    def on_pose(sample: zenoh.Sample) -> None:
        now = time.monotonic()
        t = msgpack.unpackb(sample.payload.to_bytes())["t"]
        with lock:
            if t in odom_at:
                latency.append(now - odom_at[t])

    session = zenoh.open(conf)
    t_start = time.monotonic()
    subs = [
        session.declare_subscriber(f"setloc/{vehicle}/odom", on_odom),
        session.declare_subscriber(f"setloc/{vehicle}/pose", on_pose),
    ]
    time.sleep(duration)
    for s in subs:
        s.undeclare()
    with lock:
        lat = np.array(latency) * 1e3
    session.close()
    out = {"n": int(lat.size)}
    if lat.size:
        out |= {
            "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)),
            "max_ms": float(lat.max()),
        }
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]))
