"""Does ``setloc view`` keep up with a fleet: 4 vehicles publishing 20 Hz pose domains on this host?

Four pose publishers (``tests/procs/poser.py``: a robust domain of ``--boxes`` boxes and its truth,
20 Hz each, on their own processes) feed one ``setloc view --fleet``; for ``--duration`` seconds a
Foxglove WebSocket client subscribes to the four domain channels and a headless Chromium page draws
all four vehicles. A plain Zenoh subscriber on the same keys runs beside, as the reference of what
receiving the streams alone costs.

Figures: Foxglove SceneUpdates delivered per second per vehicle; frames the page drew per second per
vehicle and the latency from a pose's arrival at ``setloc view`` to the page's draw of it (the page
measures it; the bus hop before is ~1 ms, ``bench/bus_latency.py``); CPU of ``setloc view`` in % of
one core, and as a ratio to the plain subscriber's.

Targets: ≥ 19 SceneUpdates/s and ≥ 18 drawn frames/s per vehicle, draw latency p99 ≤ 100 ms,
``setloc view`` under half a core.

    python bench/view.py [--duration 30] [--boxes 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.launcher import terminate  # noqa: E402
from tests.chromium import Chromium, find_chromium  # noqa: E402
from tests.conftest import free_port  # noqa: E402
from tests.foxglove_ws import FoxgloveClient  # noqa: E402

VEHICLES = ["car1", "car2", "car3", "car4"]
PLAIN = """
import json, os, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"'); c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("connect/endpoints", json.dumps([os.environ["SETLOC_BUS__CONNECT"]]))
c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
c.insert_json5("transport/link/rx/max_message_size", str(32 << 20))
n = [0]
def on(s): n[0] += len(s.payload.to_bytes()) > 0
s = zenoh.open(c)
subs = [s.declare_subscriber(k, on) for k in ("setloc/*/pose", "setloc/*/truth")]
time.sleep(float(sys.argv[1]))
for x in subs: x.undeclare()
print(n[0], flush=True)
s.close()
"""


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument(
        "--boxes", type=int, default=1000, help="boxes per published domain (drawn merged to 300)"
    )
    args = ap.parse_args()
    console = Console()
    if find_chromium() is None:
        console.print("no chromium on PATH (Debian: apt-get install chromium, or make chromium)")
        print(json.dumps({"bench": "view", "skipped": "no chromium", "met": False}))
        return 1
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("SETLOC_")},
        "SETLOC_BUS__CONNECT": f"tcp/127.0.0.1:{free_port()}",
        "PYTHONUNBUFFERED": "1",
    }
    py = sys.executable
    procs: list[subprocess.Popen] = []

    def start(*argv: str, **kw) -> subprocess.Popen:
        p = subprocess.Popen([py, *argv], cwd=ROOT, env=env, **kw)
        procs.append(p)
        return p

    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    try:
        start("-m", "deploy.cli", "router", **quiet)
        time.sleep(2.0)
        life = str(args.duration + 40)
        for v in VEHICLES:
            start("tests/procs/poser.py", "--vehicle", v, "--set", f"boxes={args.boxes}",
                  "--set", f"exit_after_s={life}", **quiet)  # fmt: skip
        view = start("-m", "deploy.cli", "view", "--fleet", "--port", "0", "--http-port", "0",
                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
        http = fox = None
        while http is None or fox is None:
            line = view.stdout.readline().decode()
            if not line:
                raise RuntimeError("setloc view exited before serving")
            if m := re.search(r"http://127\.0\.0\.1:(\d+)/", line):
                http = int(m.group(1))
            if m := re.search(r"ws://127\.0\.0\.1:(\d+)", line):
                fox = int(m.group(1))
        topics = [f"/setloc/{v}/domain" for v in VEHICLES]
        client = FoxgloveClient(f"ws://127.0.0.1:{fox}")
        if not client.wait_channels(set(topics), timeout=30):
            raise RuntimeError(f"setloc view advertised only {sorted(client.channels)}")
        client.subscribe(topics)
        with Chromium(1200, 800) as browser:
            browser.open(f"http://127.0.0.1:{http}/")
            time.sleep(5.0)  # warm-up: the page loads, the first frames come
            plain = start("-c", PLAIN, str(args.duration), stdout=subprocess.PIPE)
            client.receive(1.0)  # what the server queued before: not the rate it holds
            c0, p0, t0 = cpu_s(view.pid), cpu_s(plain.pid), time.monotonic()
            got = client.receive(args.duration)
            c1, p1, wall = cpu_s(view.pid), cpu_s(plain.pid), time.monotonic() - t0
            time.sleep(2.5)  # the page's last report
            import urllib.request

            with urllib.request.urlopen(f"http://127.0.0.1:{http}/stats.json", timeout=10) as r:
                stats = json.load(r)
        client.close()
        plain.wait(timeout=30)
    finally:
        terminate(procs)
    per_vehicle = {t.split("/")[2]: 0 for t in topics}
    for _, topic, _, _ in got:
        per_vehicle[topic.split("/")[2]] += 1
    fox_rate = {v: n / wall for v, n in per_vehicle.items()}
    (page,) = stats["pages"].values()
    drawn = page["fps"] / len(VEHICLES)
    cpu_view, cpu_plain = (c1 - c0) / wall * 100, (p1 - p0) / wall * 100
    table = Table(
        title=f"setloc view: {len(VEHICLES)} vehicles × 20 Hz poses of {args.boxes} boxes, {wall:.0f} s"
    )
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("target", justify="right")
    table.add_row("Foxglove SceneUpdates /s per vehicle (min)", f"{min(fox_rate.values()):.1f}", "≥ 19")
    table.add_row("page frames drawn /s per vehicle", f"{drawn:.1f}", "≥ 18")
    table.add_row("pose arrival → draw p50 (ms)", f"{page['latency_ms_p50']:.1f}", "")
    table.add_row("pose arrival → draw p99 (ms)", f"{page['latency_ms_p99']:.1f}", "≤ 100")
    table.add_row("conversion per message p50 / p99 (ms)",
                  f"{stats['convert_ms_p50']:.2f} / {stats['convert_ms_p99']:.2f}", "")  # fmt: skip
    table.add_row("messages coalesced (newest kept)", str(stats["coalesced"]), "")
    table.add_row("setloc view CPU (% of one core)", f"{cpu_view:.1f}", "< 50")
    table.add_row("plain subscriber CPU (% of one core)", f"{cpu_plain:.1f}", "reference")
    table.add_row("setloc view / plain subscriber", f"{cpu_view / max(cpu_plain, 0.1):.1f}×", "")
    console.print(table)
    met = (
        min(fox_rate.values()) >= 19.0
        and drawn >= 18.0
        and page["latency_ms_p99"] <= 100.0
        and cpu_view < 50.0
    )
    print(
        json.dumps(
            {
                "bench": "view",
                "vehicles": len(VEHICLES),
                "boxes": args.boxes,
                "duration_s": round(wall, 1),
                "foxglove_updates_per_s_min": round(min(fox_rate.values()), 2),
                "page_frames_per_s_per_vehicle": round(drawn, 2),
                "draw_latency_ms_p50": round(page["latency_ms_p50"], 1),
                "draw_latency_ms_p99": round(page["latency_ms_p99"], 1),
                "view_cpu_pct": round(cpu_view, 1),
                "plain_subscriber_cpu_pct": round(cpu_plain, 1),
                "targets": {
                    "foxglove_updates_per_s_min": ">= 19",
                    "page_frames_per_s_per_vehicle": ">= 18",
                    "draw_latency_ms_p99": "<= 100",
                    "view_cpu_pct": "< 50",
                },
                "met": met,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
