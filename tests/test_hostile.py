"""A buggy or hostile client on every key of a running stack (paris-short in real time: feeder,
positioner, horizon, a SIVIA worker, predictor, integrity monitor), 30 s at a high rate: random
bytes, wrong types, NaN, inverted boxes, 20,001 boxes, 10 MB payloads, times far ahead and behind,
puts on the job keys, fake liveliness tokens and a fake worker answering garbage
(``tests/procs/hostile.py``). Every process stays up, counts what it dropped by kind, its memory
stays bounded, and the poses published meanwhile hold the truth. Prints the figures."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.messages import ServiceStatus
from tests.test_stack_e2e import Listener, V, start_stack

pytestmark = pytest.mark.soak  # a minute of the live stack under attack: make test-soak


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def test_a_hostile_client_on_every_key(bus, router, procs, wait_for):
    lis = Listener(bus)
    started = start_stack(procs, bus, "paris-short", speed=1.0)
    assert wait_for(lambda: any(p.mode == "robust" for _, p in list(lis.poses)), timeout=60)
    services = ["positioner", "horizon", "predictor", "integrity", "sivia_worker"]
    rss0 = {s: rss_mb(started[s].pid) for s in services}
    attack_from = time.monotonic()
    hostile = procs.start("-m", "tests.procs.hostile", "--vehicle", V, "--duration", "30", "--rate", "100")
    assert hostile.wait(timeout=90) == 0, procs.stop(hostile)
    attack_to = time.monotonic()
    sent = json.loads(hostile.stdout.read().decode().strip().splitlines()[-1])["sent"]
    rss1 = {s: rss_mb(started[s].pid) for s in services}
    for s in services:
        assert started[s].poll() is None, f"{s} died:\n{procs.stop(started[s])}"
    with lis.lock:
        # the predictor's (the hostile client also writes poses on the key, as another source)
        poses = [(at, p) for at, p in lis.poses if attack_from <= at <= attack_to and p.source == "predictor"]
        truth = dict(lis.truth)
    claimed = [p for _, p in poses if p.mode != "initializing" and p.t in truth]
    assert len(claimed) > 0.8 * 20 * (attack_to - attack_from), "poses stopped under the attack"
    for p in claimed:
        tr = truth[p.t]
        assert pose_contains(p.boxes, np.array([tr.e, tr.n, tr.heading])), f"truth outside at t = {p.t}"
    assert max(p.t for _, p in poses) < 1e6, "a pose at a hostile time"
    drops = {}
    for s in services:
        scope = keys.POOL if s == "sivia_worker" else V
        instance = "e2e" if s == "sivia_worker" else "0"
        [(_, st)] = bus.get(keys.status(scope, s, instance), ServiceStatus, timeout=5, wait=True)
        drops[s] = sum(st.drops.values())
        assert st.counters.get("errors", 0) == 0, (s, st.counters)
        if s in ("predictor", "horizon", "positioner", "integrity"):
            kinds = " ".join(st.drops)
            assert "clock future" in kinds and " on setloc/" in kinds, (s, st.drops)
    for s in services:
        assert rss1[s] < 1.5 * rss0[s] + 50.0, f"{s}: RSS {rss0[s]:.0f} → {rss1[s]:.0f} MB"
    print(
        f"\nhostile client, {attack_to - attack_from:.0f} s: sent {sum(sent.values())} messages "
        f"({', '.join(f'{k} {v}' for k, v in sorted(sent.items()))}); dropped "
        + ", ".join(f"{s} {n}" for s, n in drops.items())
        + f"; {len(claimed)} poses meanwhile, all holding the truth; RSS "
        + ", ".join(f"{s} {rss0[s]:.0f} → {rss1[s]:.0f} MB" for s in services)
    )
