"""Soak: the demo's stack (router, recorder, positioner, two SIVIA workers, horizon, predictor, CPF,
integrity monitor) on paris-loop looping in real time (``setloc up``, the feeder's ``loops``) for
``SETLOC_SOAK_S`` seconds (1,200 by default; ``.ci/run`` sets its own). The RSS of every process
flat after warm-up (growth < 10 %), no error counted, every pose with the truth inside, the
recording complete (what the recorder counted as received is what its log holds), the run healthy.
Prints the RSS of every process and the counts."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.messages import PoseDomain, ServiceStatus, Truth
from tests.conftest import ROOT, SetlocUp
from tests.test_hostile import rss_mb
from tests.test_stack_e2e import recording_counts

SOAK_S = float(os.environ.get("SETLOC_SOAK_S", "1200"))
pytestmark = [pytest.mark.soak, pytest.mark.timeout(SOAK_S + 600)]
WARM_S = min(180.0, 0.25 * SOAK_S)  # compilation, caches, the first rounds: then RSS must stay flat
V = "car1"


def test_the_stack_runs_for_its_soak_time(bus, endpoint, tmp_path: Path, wait_for):
    text = (ROOT / "deploy" / "stacks" / "demo.toml").read_text()
    assert '"speed=2"' in text
    stack = tmp_path / "soak.toml"
    stack.write_text(text.replace('"speed=2"', '"speed=1", "--set", "loops=3"'))
    run_dir = tmp_path / "run"
    lock = threading.Lock()
    truth: dict[float, Truth] = {}
    checked = [0, 0]  # poses with a claim, of them holding the truth

    def on_truth(m, _k):
        with lock:
            truth[m.t] = m

    def on_pose(p: PoseDomain, _k):
        if p.mode == "initializing":
            return
        with lock:
            tr = truth.get(p.t)
        if tr is not None:
            checked[0] += 1
            checked[1] += pose_contains(p.boxes, np.array([tr.e, tr.n, tr.heading]))

    bus.subscribe(keys.stream(V, "truth"), Truth, on_truth)
    bus.subscribe(keys.stream(V, "pose"), PoseDomain, on_pose)
    up = SetlocUp(
        *("--stack", str(stack), "--scenario", "paris-loop"),
        *("--record", "--run-dir", str(run_dir), "--duration", str(SOAK_S), "--quiet"),
    )
    lines, pids = up.lines, up.pids
    assert wait_for(lambda: "stack is up" in "".join(lines), timeout=180), "".join(lines)
    t0 = time.monotonic()
    rss: dict[str, list[tuple[float, float]]] = {n: [] for n in pids}
    statuses: dict[str, ServiceStatus] = {}
    while time.monotonic() - t0 < SOAK_S - 15.0 and up.proc.poll() is None:
        for name, pid in pids.items():
            rss[name].append((time.monotonic() - t0, rss_mb(pid)))
        time.sleep(min(30.0, max(1.0, SOAK_S - 15.0 - (time.monotonic() - t0))))
    for _, st in bus.get(f"{keys.ROOT}/{V}/status/**", ServiceStatus, timeout=5):
        statuses[st.service] = st
    for _, st in bus.get(f"{keys.ROOT}/{keys.POOL}/status/**", ServiceStatus, timeout=5):
        statuses[f"{st.service}_{st.instance}"] = st
    assert up.proc.wait(timeout=120) == 0, "".join(lines[-40:])
    up.reader.join(timeout=5)
    out = "".join(lines)
    assert "run was healthy" in out, out[-3000:]
    # memory flat after warm-up
    growth = {}
    for name, series in rss.items():
        after = [m for at, m in series if at >= WARM_S]
        if len(after) >= 2:
            growth[name] = after[-1] / after[0] - 1.0
    assert growth, rss
    for name, g in growth.items():
        assert g < 0.10, f"{name}: RSS grew {100 * g:.1f} % after warm-up: {rss[name]}"
    # no error counted anywhere
    assert {"positioner", "horizon", "predictor", "cpf", "integrity", "recorder"} <= set(statuses), statuses
    for name, st in statuses.items():
        assert st.counters.get("errors", 0) == 0, (name, st.counters)
    # every pose holds the truth
    assert checked[0] > 0.5 * 20 * SOAK_S and checked[1] == checked[0], checked
    # the recording is complete
    logged, counted = recording_counts(run_dir)
    assert logged == counted, (logged, counted)
    print(
        f"\nsoak {SOAK_S:.0f} s: healthy; {checked[0]} poses, all holding the truth; no error; recorder "
        f"{logged} messages = {counted} received; RSS after {WARM_S:.0f} s of warm-up → end: "
        + ", ".join(
            f"{n} {next(m for at, m in s if at >= WARM_S):.0f} → {s[-1][1]:.0f} MB ({100 * growth[n]:+.1f} %)"
            for n, s in rss.items()
            if n in growth
        )
    )
