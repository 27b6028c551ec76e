"""Predictor latency across processes: odometry published here → pose received here, through a
router and the predictor process, at 20 Hz and at 200 Hz, with 16, 64 and 256 boxes; side by side,
interleaved message by message, a raw Zenoh echo through the same predictor process (its probe:
``setloc/<veh>/probe/ping`` → ``probe/pong``), so that the machine's scheduler noise, which sets the
raw tail, hits both flows alike.

The predictor is started once per box count, with ``predictor.max_boxes`` set to it, and seeded
with a robust domain of that many boxes around the true pose of paris-loop; the odometry is the
scenario's (its data times step 50 ms; at 200 Hz they are sent ten times faster than real time).

Targets with 64 boxes at 20 Hz: p50 ≤ 2 ms, and p99 no more than 2 ms above the raw echo's p99.

    python bench/predictor.py [--n20 400] [--n200 2000]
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

from shared.protocol import keys
from shared.protocol.messages import Odometry, PoseDomain
from shared.transport.bus import Bus, BusConfig
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
V = "bench"
TARGET_P50_MS = 2.0
TARGET_P99_OVER_RAW_MS = 2.0


def seed_domain(run, k: int, n: int) -> PoseDomain:
    """n boxes tiling ±1.5 m and ±0.1 rad around the true pose at sample k."""
    tr = run.track
    side = int(np.ceil(n ** (1 / 3)))
    de = np.linspace(-1.5, 1.5, side + 1)
    dp = np.linspace(-0.1, 0.1, side + 1)
    boxes = []
    for i in range(side):
        for j in range(side):
            for m in range(side):
                boxes.append(
                    [
                        tr.e[k] + de[i],
                        tr.e[k] + de[i + 1],
                        tr.n[k] + de[j],
                        tr.n[k] + de[j + 1],
                        tr.psi[k] + dp[m],
                        tr.psi[k] + dp[m + 1],
                    ]
                )
    b = np.array(boxes[:n]) if len(boxes) >= n else np.array(boxes)
    return PoseDomain(t=float(tr.t[k]), source="bench", mode="robust", boxes=b, R=1e-3, o=10, q=1)


def measure(bus: Bus, run, k0: int, n: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Send n odometry samples from k0 at rate_hz, each followed by a raw ping; latencies (s)."""
    lock = threading.Lock()
    sent_odo: dict[float, float] = {}
    sent_ping: dict[int, float] = {}
    got_pose: dict[float, float] = {}
    got_pong: dict[int, float] = {}
    sizes: list[int] = []

    def on_pose(p: PoseDomain, _k: str) -> None:
        now = time.perf_counter()
        with lock:
            got_pose.setdefault(p.t, now)
            sizes.append(p.boxes.shape[0])

    def on_pong(s) -> None:
        now = time.perf_counter()
        seq = int.from_bytes(s.payload.to_bytes()[:8], "little")
        with lock:
            got_pong[seq] = now

    sub = bus.subscribe(keys.stream(V, "pose"), PoseDomain, on_pose)
    psub = bus.session.declare_subscriber(f"{keys.ROOT}/{V}/probe/pong", on_pong)
    odo_pub = bus.publisher(keys.stream(V, "odom"), Odometry, block=True)
    ping = bus.session.declare_publisher(f"{keys.ROOT}/{V}/probe/ping")
    odo_pub.wait_matching(10)
    time.sleep(0.5)
    pad = bytes(300)  # about an odometry message's size
    period = 1.0 / rate_hz
    t_next = time.perf_counter()
    for i in range(n):
        odo = run.odometry[k0 + i]
        while time.perf_counter() < t_next:
            time.sleep(max(0.0, t_next - time.perf_counter() - 0.0005))
        sent_odo[odo.t] = time.perf_counter()
        odo_pub.put(odo)
        sent_ping[i] = time.perf_counter()
        ping.put(i.to_bytes(8, "little") + pad)
        t_next += period
    time.sleep(1.0)
    sub.undeclare()
    psub.undeclare()
    with lock:
        pose_lat = np.array([got_pose[t] - s for t, s in sent_odo.items() if t in got_pose])
        raw_lat = np.array([got_pong[i] - s for i, s in sent_ping.items() if i in got_pong])
        return pose_lat, raw_lat, list(sizes)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n20", type=int, default=400, help="samples at 20 Hz per box count")
    ap.add_argument("--n200", type=int, default=2000, help="samples at 200 Hz per box count")
    args = ap.parse_args()
    from rich.console import Console
    from rich.table import Table

    run = simulate(load_scenario("paris-loop"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, SETLOC_BUS__CONNECT=ep, SETLOC_LOG_LEVEL="WARNING")
    router = subprocess.Popen([sys.executable, "-m", "deploy.cli", "router"], cwd=ROOT, env=env)
    rows = []
    try:
        with Bus(BusConfig(connect=[ep])) as bus:
            bus.wait_alive(keys.alive(keys.POOL, "router", "0"), timeout=30)
            for n_boxes in (16, 64, 256):
                argv = [
                    sys.executable,
                    "-m",
                    "services.predictor",
                    "--vehicle",
                    V,
                    "--set",
                    'scenario="paris-short"',
                    "--set",
                    f"predictor.max_boxes={n_boxes}",
                    "--set",
                    "probe=true",
                    "--set",
                    "predictor.degraded_after_s=1e9",
                ]
                pred = subprocess.Popen(argv, cwd=ROOT, env=env)
                try:
                    bus.wait_alive(keys.alive(V, "predictor", "0"), timeout=120)
                    k0 = 100
                    rob = bus.publisher(keys.stream(V, "pose/robust"), PoseDomain, block=True)
                    rob.wait_matching(10)
                    odo_pub = bus.publisher(keys.stream(V, "odom"), Odometry, block=True)
                    odo_pub.wait_matching(10)
                    k = k0 + (16, 64, 256).index(n_boxes) * (args.n20 + args.n200 + 200)
                    odo_pub.put(run.odometry[k - 1])
                    time.sleep(0.2)
                    rob.put(seed_domain(run, k - 1, 4 * n_boxes))
                    time.sleep(0.5)
                    for rate, n in ((20.0, args.n20), (200.0, args.n200)):
                        pose_lat, raw_lat, sizes = measure(bus, run, k, n, rate)
                        k += n
                        rows.append((n_boxes, rate, pose_lat * 1e3, raw_lat * 1e3, n, sizes))
                finally:
                    pred.terminate()
                    pred.wait(timeout=20)
                    time.sleep(0.5)
    finally:
        router.terminate()
        router.wait(timeout=20)

    console = Console(width=150)
    t = Table(
        title="odometry → pose latency across processes (ms), with a raw Zenoh echo through the same process"
    )
    for col in (
        "boxes",
        "rate",
        "poses / sent",
        "boxes out p50",
        "pose p50",
        "pose p99",
        "pose max",
        "raw p50",
        "raw p99",
        "raw max",
        "p99 − raw p99",
    ):
        t.add_column(col, justify="right")
    figures = {}
    for n_boxes, rate, pl, rl, n, sizes in rows:
        t.add_row(
            str(n_boxes),
            f"{rate:.0f} Hz",
            f"{pl.size}/{n}",
            f"{np.median(sizes):.0f}" if sizes else "-",
            f"{np.percentile(pl, 50):.2f}",
            f"{np.percentile(pl, 99):.2f}",
            f"{pl.max():.1f}",
            f"{np.percentile(rl, 50):.2f}",
            f"{np.percentile(rl, 99):.2f}",
            f"{rl.max():.1f}",
            f"{np.percentile(pl, 99) - np.percentile(rl, 99):+.2f}",
        )
        tag = f"b{n_boxes}_{int(rate)}hz"
        figures[f"{tag}_p50_ms"] = round(float(np.percentile(pl, 50)), 3)
        figures[f"{tag}_p99_ms"] = round(float(np.percentile(pl, 99)), 3)
        figures[f"{tag}_raw_p99_ms"] = round(float(np.percentile(rl, 99)), 3)
        figures[f"{tag}_delivered"] = round(pl.size / n, 4)
    console.print(t)
    p50 = figures["b64_20hz_p50_ms"]
    over = figures["b64_20hz_p99_ms"] - figures["b64_20hz_raw_p99_ms"]
    met = p50 <= TARGET_P50_MS and over <= TARGET_P99_OVER_RAW_MS and figures["b64_20hz_delivered"] == 1.0
    print(
        json.dumps(
            {
                "bench": "predictor",
                **figures,
                "targets": {
                    "b64_20hz_p50_ms": TARGET_P50_MS,
                    "b64_20hz_p99_over_raw_ms": TARGET_P99_OVER_RAW_MS,
                },
                "met": bool(met),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
