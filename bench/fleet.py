"""How many simulated vehicles one 2-core host serves in real time with every deadline met.

For N = 1, 2, ... the fleet stack (``setloc up --stack fleet --vehicles car1..carN --record``) runs
paris-short in real time: per vehicle a feeder, positioner, horizon, predictor, integrity monitor
and recorder, and one router and two SIVIA workers for all. Twice: with the workers on this host
(loopback), and with them on a second host — a Linux network namespace joined by a veth link (root
only; the same CPUs, so this measures what the network path costs, not more compute).

A vehicle meets its deadlines when, from its recording:

- every GNSS epoch has its fix, received within one GNSS period (500 ms) of the epoch;
- every robust round ends within its budget (400 ms, + 10 %), and no fix waits behind a round for
  the next (the horizon's ``rounds_skipped`` counter, from its last status);
- odometry → pose latency p99 ≤ one odometry period (50 ms).

N is served when every vehicle meets them. The bench stops at the first N that is not served (or at
``--max``). Targets: the local layout serves at least 2 vehicles; the second host's layout serves as
many as the local one, less one at most.

    python bench/fleet.py [--max 4] [--duration 40] [--no-netns]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.netns import Lab, unavailable  # noqa: E402
from deploy.report import latency_ms  # noqa: E402
from shared.protocol import keys  # noqa: E402
from shared.protocol.runlog import read_run  # noqa: E402

GNSS_PERIOD_MS = 500.0
ROUND_BUDGET_MS = 400.0
ODOM_PERIOD_MS = 50.0
PORT = 7447


def vehicle_figures(folder: Path) -> dict:
    """The deadline figures of one vehicle's recording."""
    run = read_run(folder)
    epochs = {m.t: tw for tw, m in run.stream("gnss/epoch")}
    fixes = {m.t: tw for tw, m in run.stream("fix")}
    fix_lat = np.array([(fixes[t] - tw) * 1e3 for t, tw in epochs.items() if t in fixes])
    rounds = [p for _, p in run.stream("pose/robust")]
    poses = run.stream("pose")
    lat = latency_ms(run, poses) or {"p99": float("inf")}
    horizon_key = keys.status(run.info["vehicle"], "horizon", "0")
    status = [m for _, k, m in run.records if k == horizon_key]
    skipped = status[-1].counters.get("rounds_skipped", 0) if status else None
    fig = {
        "epochs": len(epochs),
        "fixes_missing": len(epochs) - len(fix_lat),
        "fix_latency_max_ms": float(fix_lat.max()) if fix_lat.size else float("inf"),
        "rounds": len(rounds),
        "round_ms_max": max((p.compute_ms for p in rounds), default=float("inf")),
        "rounds_skipped": skipped,
        "rounds_with_pool": sum(p.workers_used > 0 for p in rounds),
        "pose_latency_p99_ms": lat["p99"],
    }
    fig["met"] = bool(
        fig["epochs"] > 0
        and fig["fixes_missing"] <= 1  # the last epoch may be cut by the end of the run
        and fig["fix_latency_max_ms"] <= GNSS_PERIOD_MS
        and fig["round_ms_max"] <= ROUND_BUDGET_MS * 1.1
        and fig["rounds"] > 0
        and skipped == 0
        and fig["pose_latency_p99_ms"] <= ODOM_PERIOD_MS
    )
    return fig


def stack_without_workers(tmp: Path) -> Path:
    """The fleet stack less its workers (they run on the other host)."""
    text = (ROOT / "deploy" / "stacks" / "fleet.toml").read_text()
    head, *blocks = text.split("[[process]]")
    kept = [
        b
        for b in blocks
        if not tomllib.loads("[[process]]" + b)["process"][0]["name"].startswith("sivia_worker")
    ]
    path = tmp / "fleet-vehicles.toml"
    path.write_text("[[process]]".join([head, *kept]))
    return path


def run_fleet(n: int, duration: float, remote: bool, tmp: Path, console: Console) -> dict:
    vehicles = [f"car{i + 1}" for i in range(n)]
    run_dir = tmp / f"{'netns' if remote else 'local'}-{n}"
    base = {k: v for k, v in os.environ.items() if not k.startswith("SETLOC_")}
    base.update(PYTHONUNBUFFERED="1", SETLOC_DURATION_S=str(duration))
    up = [sys.executable, "-m", "deploy.cli", "up", "--vehicles", ",".join(vehicles), "--record", "--quiet"]
    up += ["--run-dir", str(run_dir), "--ready-timeout", "180"]
    t0 = time.monotonic()
    if not remote:
        env = dict(base, SETLOC_BUS__CONNECT=f"tcp/127.0.0.1:{PORT}")
        res = subprocess.run([*up, "--stack", "fleet"], cwd=ROOT, env=env, capture_output=True, text=True)
        code, out = res.returncode, res.stdout
    else:
        with Lab(["stack", "compute"], [("stack", "compute")]) as lab:
            addr = lab.addr("stack", "compute")
            env = dict(base, SETLOC_BUS__CONNECT=f"tcp/{addr}:{PORT}")
            workers = lab.popen(
                "compute",
                [
                    sys.executable,
                    "-m",
                    "deploy.cli",
                    "up",
                    "--stack",
                    "compute-host",
                    "--quiet",
                    "--zenoh-config",
                    str(ROOT / "deploy" / "zenoh" / "client.json5"),
                ],
                cwd=ROOT,
                env=dict(base, SETLOC_BUS__CONNECT=f"tcp/{addr}:{PORT}"),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            try:
                res = lab.popen(
                    "stack",
                    [*up, "--stack", str(stack_without_workers(tmp))],
                    cwd=ROOT,
                    env=env,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    text=True,
                )
                out, _ = res.communicate()
                code = res.returncode
            finally:
                workers.terminate()
                workers.wait(timeout=30)
    wall = time.monotonic() - t0
    if code != 0:
        console.print(
            f"[red]N={n}: the stack failed (exit {code})[/red]\n" + "\n".join(out.splitlines()[-20:])
        )
        return {"n": n, "met": False, "wall_s": wall, "failed": True, "vehicles": {}}
    figs = {v: vehicle_figures(run_dir / v) for v in vehicles}
    return {"n": n, "met": all(f["met"] for f in figs.values()), "wall_s": wall, "vehicles": figs}


def sweep(max_n: int, duration: float, remote: bool, tmp: Path, console: Console) -> list[dict]:
    results = []
    for n in range(1, max_n + 1):
        where = "a second host (netns)" if remote else "this host"
        console.print(f"fleet of {n} vehicle(s), workers on {where} …")
        res = run_fleet(n, duration, remote, tmp, console)
        results.append(res)
        if not res["met"]:
            break
    return results


def table(title: str, results: list[dict]) -> Table:
    t = Table(title=title)
    cols = ("N", "vehicle", "fix max ms", "fixes missing", "round max ms", "skipped", "pool rounds")
    for col in (*cols, "pose p99 ms", "met"):
        t.add_column(col, justify="right")
    for res in results:
        if res.get("failed"):
            t.add_row(str(res["n"]), "–", "the stack failed", *[""] * 6)
        for v, f in res["vehicles"].items():
            t.add_row(
                str(res["n"]),
                v,
                f"{f['fix_latency_max_ms']:.0f}",
                str(f["fixes_missing"]),
                f"{f['round_ms_max']:.0f}",
                "?" if f["rounds_skipped"] is None else str(f["rounds_skipped"]),
                f"{f['rounds_with_pool']}/{f['rounds']}",
                f"{f['pose_latency_p99_ms']:.1f}",
                "yes" if f["met"] else "NO",
            )
    return t


def served(results: list[dict]) -> int:
    return max((r["n"] for r in results if r["met"]), default=0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--max", type=int, default=4, help="largest fleet to try")
    ap.add_argument("--duration", type=float, default=40.0, help="seconds of data per run")
    ap.add_argument("--no-netns", action="store_true", help="only the local layout")
    args = ap.parse_args()
    console = Console()
    why_not = "skipped (--no-netns)" if args.no_netns else unavailable()
    with tempfile.TemporaryDirectory(prefix="setloc-fleet-") as d:
        tmp = Path(d)
        local = sweep(args.max, args.duration, False, tmp, console)
        console.print(table("workers on this host (loopback)", local))
        remote = [] if why_not else sweep(args.max, args.duration, True, tmp, console)
        if remote:
            console.print(table("workers on a second host (network namespace, veth)", remote))
        else:
            console.print(f"second host: {why_not}")
    n_local, n_remote = served(local), (served(remote) if remote else None)
    capped = {"local": n_local == args.max, "netns": n_remote == args.max}
    met = n_local >= 2 and (n_remote is None or n_remote >= n_local - 1)
    console.print(
        f"one 2-core host serves {n_local} vehicle(s) in real time with the workers local"
        + (f", {n_remote} with them on a second host" if n_remote is not None else "")
        + (" (the sweep stopped at --max)" if any(capped.values()) else "")
    )
    print(
        json.dumps(
            {
                "bench": "fleet",
                "vehicles_local": n_local,
                "vehicles_netns": n_remote,
                "stopped_at_max": capped,
                "duration_s": args.duration,
                "targets": {"vehicles_local": ">= 2", "vehicles_netns": ">= vehicles_local - 1"},
                "met": met,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
