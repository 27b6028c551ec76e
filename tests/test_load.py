"""The guarantee under load: the demo's stack (``setloc up --stack demo --record``: positioner, two
SIVIA workers, horizon, predictor, CPF, integrity monitor, fed paris-lap at 2×) with two processes
busy-looping beside it on the two cores for the whole run, and both SIVIA workers stopped (SIGSTOP)
for 20 s in the middle of it. Rounds come late or cut: every recorded pose still holds the truth, a
``robust`` pose is never one of an old round, and the monitor says why (the rounds' alarms, the modes
that follow the rounds' age). Prints the modes, the rounds cut and late, and the alarms."""

from __future__ import annotations

import collections
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shared.estimators.predictor import PredictorConfig
from shared.intervals.interval import pose_contains
from shared.protocol.messages import Integrity, PoseDomain, Truth
from shared.protocol.runlog import read_run
from tests.conftest import SetlocUp

pytestmark = [pytest.mark.soak, pytest.mark.timeout(900)]
STOP_AT_S, STOP_FOR_S = 60.0, 20.0  # wall seconds after the stack is up; how long the workers stop


def busy() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def test_the_demo_stack_under_load_and_with_its_workers_stopped(tmp_path: Path, wait_for):
    run_dir = tmp_path / "run"
    loaders = [busy(), busy()]
    up = SetlocUp(
        *("--stack", "demo", "--record", "--run-dir", str(run_dir), "--quiet", "--ready-timeout", "300")
    )
    stopped_wall: tuple[float, float] | None = None
    try:
        assert wait_for(lambda: "stack is up" in up.output, timeout=360), up.output
        workers = [pid for name, pid in up.pids.items() if name.startswith("sivia_worker")]
        assert len(workers) == 2, up.pids
        time.sleep(STOP_AT_S)
        t_stop = time.time()
        for pid in workers:
            os.kill(pid, signal.SIGSTOP)
        time.sleep(STOP_FOR_S)
        for pid in workers:
            os.kill(pid, signal.SIGCONT)
        stopped_wall = (t_stop, time.time())
        assert up.proc.wait(timeout=600) == 0, "".join(up.lines[-40:])
    finally:
        for p in loaders:
            p.kill()
        if up.proc.poll() is None:
            up.proc.send_signal(signal.SIGINT)
            up.proc.wait(timeout=60)
    up.reader.join(timeout=5)
    out = up.output
    log = read_run(run_dir, streams={"pose", "pose/robust", "truth", "integrity"})
    truth = {round(m.t, 6): m for _, m in log.stream("truth") if isinstance(m, Truth)}
    poses = [(tw, m) for tw, m in log.stream("pose") if isinstance(m, PoseDomain)]
    rounds = [(tw, m) for tw, m in log.stream("pose/robust") if isinstance(m, PoseDomain)]
    integrity = [(tw, m) for tw, m in log.stream("integrity") if isinstance(m, Integrity)]
    assert len(poses) > 20 * 100 and len(rounds) > 100, (len(poses), len(rounds))
    # every recorded pose with a claim holds the truth
    claimed = [p for _, p in poses if p.mode != "initializing"]
    lost = [
        p.t
        for p in claimed
        if round(p.t, 6) in truth
        and not pose_contains(
            p.boxes.reshape(-1, 3, 2),
            np.array([truth[round(p.t, 6)].e, truth[round(p.t, 6)].n, truth[round(p.t, 6)].heading]),
        )
    ]
    assert len(claimed) > 0.5 * len(poses) and not lost, (
        f"{len(lost)} of {len(claimed)} claimed poses miss: {lost[:5]}"
    )
    # a robust pose is one of a fresh round: its newest fix at most robust_mode_s old
    fresh = PredictorConfig().robust_mode_s
    stale_robust = [p.t for p in claimed if p.mode == "robust" and p.age_s > fresh + 0.05]
    assert not stale_robust, stale_robust[:5]
    # the workers' stop: the rounds during it lose them (or run without them), and the monitor says so
    assert stopped_wall is not None
    a, b = stopped_wall
    # a stopped worker cannot answer: no round that began after the stop (recorded 1 s after it: a
    # round's budget and the recorder's lag) uses one until SIGCONT. They are lost by the first round
    # that asks them, or were suspended already (a worker too slow to answer under the load is
    # suspended until it answers the pool's probe again).
    during = [m for tw, m in rounds if a <= tw <= b]
    assert during, "no round while the workers were stopped"
    served = [(round(tw - a, 2), m.workers_used) for tw, m in rounds if a + 1.0 <= tw <= b and m.workers_used]
    assert not served, served
    # the monitor says so: the workers' heartbeats stop (gone), or the rounds lost them
    alarms = collections.Counter(x for tw, m in integrity if a <= tw <= b + 5.0 for x in m.alarms)
    assert any(x.startswith("gone:sivia_worker") or x == "workers_lost" for x in alarms), dict(alarms)
    # resumed, the workers answer the pool's probe and serve rounds again
    after = [m for tw, m in rounds if b < tw <= b + 15.0]
    assert not after or any(m.workers_used for m in after), [(m.workers_used, m.workers_lost) for m in after]
    modes = collections.Counter(p.mode for _, p in poses)
    cut = sum(m.timed_out for _, m in rounds)
    late = sum(m.compute_ms > 400.0 for _, m in rounds)
    print(
        f"\nunder load (2 busy loops), workers stopped for {STOP_FOR_S:.0f} s: {len(poses)} poses "
        f"({dict(modes)}), {len(claimed)} claimed, all holding the truth; {len(rounds)} rounds, {cut} cut, "
        f"{late} over 400 ms; while stopped: {len(during)} rounds, workers lost "
        f"{sum(m.workers_lost for m in during)}, alarms {dict(alarms)}; healthy: {'run was healthy' in out}"
    )
