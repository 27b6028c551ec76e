"""A compromised client inside the security model: a vehicle's stack over mutual TLS, through the
router with access control (``deploy/zenoh/router-tls.json5``), and ``tests/procs/hostile.py``
holding a certificate of the deployment's CA with the ``estimator`` role (the role granted the most
keys: an authenticated client gone bad). The router drops what the role may not send; what it may
(poses, fixes, job queries, fake tokens it may hold) reaches the stack. Each process's resident
memory is sampled through the attack; the predictor's poses are checked against the truth.

Used by ``tests/multihost/test_security.py`` (a minute) and ``bench/hostile_tls.py`` (ten).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deploy.certs import make_certs
from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.messages import PoseDomain, Truth
from shared.transport.bus import Bus, BusConfig
from tests.conftest import ROOT, free_port

ZENOH = ROOT / "deploy" / "zenoh"
V = "car1"
#: the processes under attack, with the key of the liveliness token each announces
STACK = {
    "sivia_worker": keys.alive(keys.POOL, "sivia_worker", "w1"),
    "positioner": keys.alive(V, "positioner", "0"),
    "horizon": keys.alive(V, "horizon", "0"),
    "predictor": keys.alive(V, "predictor", "0"),
    "integrity": keys.alive(V, "integrity", "0"),
}


def rss_mb(pid: int) -> float:
    """A process's resident memory (MB), NaN when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


@dataclass
class Attack:
    """What an attack left: RSS samples per process (seconds into the attack, MB), the predictor's
    poses with a claim and those of them that missed the truth, what the hostile client sent, and
    which processes were still running at the end."""

    duration_s: float
    rss: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    poses: int = 0
    claimed: int = 0
    misses: list[float] = field(default_factory=list)
    sent: dict[str, int] = field(default_factory=dict)
    alive: dict[str, bool] = field(default_factory=dict)

    def halfway(self, service: str) -> float:
        """The RSS (MB) sampled nearest the middle of the attack."""
        return min(self.rss[service], key=lambda x: abs(x[0] - 0.5 * self.duration_s))[1]

    def growth(self, service: str) -> tuple[float, float]:
        """RSS growth (MB) over the first half of the attack and over the second."""
        s, mid = self.rss[service], self.halfway(service)
        return mid - s[0][1], s[-1][1] - mid

    def plateau(self, service: str) -> float:
        """The largest RSS (MB) over the last quarter of the attack."""
        return max(mb for at, mb in self.rss[service] if at >= 0.75 * self.duration_s)


def run_attack(
    workdir: Path,
    minutes: float,
    scenario: str = "paris-loop",
    sample_s: float = 30.0,
    rate: float = 100.0,
    say: Callable[[str], None] = print,
) -> Attack:
    """Start the router, a worker and the vehicle's stack over TLS on ``scenario``, wait for a robust
    pose, attack for ``minutes`` sampling RSS every ``sample_s``; stop everything."""
    workdir.mkdir(parents=True, exist_ok=True)
    certs = make_certs(
        workdir / "certs", ["localhost", "127.0.0.1"], ["sensor", "estimator", "worker", "viewer"]
    )
    ep = f"tls/127.0.0.1:{free_port()}"
    base = {k: v for k, v in os.environ.items() if not k.startswith("SETLOC_")}
    env = dict(base, SETLOC_BUS__TLS_DIR=str(certs), PYTHONUNBUFFERED="1")
    client = dict(env, SETLOC_BUS__CONNECT=ep, SETLOC_BUS__CONFIG_FILE=str(ZENOH / "client-tls.json5"))
    procs: dict[str, subprocess.Popen] = {}
    logs = contextlib.ExitStack()  # each process's log file, closed once they have all stopped
    scn = f'scenario="{scenario}"'

    def start(name: str, argv: list[str], e: dict[str, str], out=None) -> subprocess.Popen:
        log = logs.enter_context(open(workdir / f"{name}.log", "wb"))  # noqa: SIM115 (the ExitStack closes it)
        procs[name] = subprocess.Popen(
            [sys.executable, *argv], cwd=ROOT, env=e, stdout=out or log, stderr=log
        )
        return procs[name]

    seen: list[tuple[float, PoseDomain]] = []
    truth: dict[float, Truth] = {}
    lock = threading.Lock()

    def on_pose(p: PoseDomain, _k: str) -> None:
        with lock:
            seen.append((time.monotonic(), p))

    def on_truth(m: Truth, _k: str) -> None:
        with lock:
            truth[m.t] = m

    viewer = None
    try:
        start(
            "router",
            ["-m", "deploy.cli", "router", "--zenoh-config", str(ZENOH / "router-tls.json5"), "--listen", ep],
            env,
        )
        # the viewer drops the hostile poses too: counted, not logged here
        quiet = logging.getLogger("setloc.hostile_tls.viewer")
        quiet.setLevel(logging.ERROR)
        viewer = Bus(
            BusConfig(
                config_file=str(ZENOH / "client-tls.json5"),
                connect=[ep],
                tls_dir=str(certs),
                tls_role="viewer",
            ),
            logger=quiet,
        )
        if not viewer.wait_alive(keys.alive(keys.POOL, "router", "0"), timeout=30):
            raise RuntimeError(f"the TLS router did not come up (see {workdir / 'router.log'})")
        viewer.subscribe(keys.stream(V, "pose"), PoseDomain, on_pose)
        viewer.subscribe(keys.stream(V, "truth"), Truth, on_truth)
        for name, alive in STACK.items():
            argv = ["-m", f"services.{name}"]
            argv += ["--instance", "w1"] if name == "sivia_worker" else ["--vehicle", V, "--set", scn]
            start(name, argv, client)
            if not viewer.wait_alive(alive, timeout=180):
                raise RuntimeError(f"{name} did not come up over TLS (see {workdir / (name + '.log')})")
        start(
            "feeder",
            ["-m", "sim_feeder", "--vehicle", V, "--set", scn, "--set", "wait_subscribers_s=5"],
            client,
        )
        say("stack up over TLS; waiting for a robust pose …")
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any(p.mode == "robust" for _, p in list(seen)):
            time.sleep(0.2)
        duration = 60.0 * minutes
        attack = Attack(duration_s=duration)
        hostile_env = dict(client, SETLOC_BUS__TLS_ROLE="estimator")
        t0 = time.monotonic()
        hostile = start(
            "hostile",
            ["-m", "tests.procs.hostile", "--vehicle", V, "--duration", str(duration), "--rate", str(rate)],
            hostile_env,
            out=subprocess.PIPE,
        )
        watched = [s for s in STACK if s != "sivia_worker"] + ["sivia_worker", "router", "feeder"]
        attack.rss = {s: [] for s in watched}
        next_sample = t0
        while hostile.poll() is None and time.monotonic() < t0 + duration + 60:
            now = time.monotonic()
            if now >= next_sample:
                for s in watched:
                    attack.rss[s].append((now - t0, rss_mb(procs[s].pid)))
                done = (now - t0) / duration
                say(
                    f"attack {min(done, 1.0):4.0%}: "
                    + ", ".join(f"{s} {attack.rss[s][-1][1]:.0f} MB" for s in watched)
                )
                next_sample += sample_s
            time.sleep(0.2)
        t1 = time.monotonic()
        for s in watched:
            attack.rss[s].append((t1 - t0, rss_mb(procs[s].pid)))
        out, _ = hostile.communicate(timeout=30)
        lines = out.decode(errors="replace").strip().splitlines()
        attack.sent = json.loads(lines[-1])["sent"] if lines else {}
        attack.alive = {s: procs[s].poll() is None for s in watched}
        time.sleep(1.0)  # the poses of the attack's last moments
        with lock:
            inside = [p for at, p in seen if t0 <= at <= t1 and p.source == "predictor"]
            truths = dict(truth)
        attack.poses = len(inside)
        claimed = [p for p in inside if p.mode != "initializing" and p.t in truths]
        attack.claimed = len(claimed)
        for p in claimed:
            tr = truths[p.t]
            if not pose_contains(p.boxes, np.array([tr.e, tr.n, tr.heading])):
                attack.misses.append(p.t)
        return attack
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        logs.close()
        if viewer is not None:
            with contextlib.suppress(Exception):
                viewer.close()
