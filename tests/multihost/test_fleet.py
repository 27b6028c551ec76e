"""A fleet on one stack: three vehicles, one worker pool; no vehicle starves another's deadline, and
``setloc watch --fleet`` lists them all."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from shared.intervals.interval import pose_contains
from shared.protocol.runlog import read_run
from tests.conftest import ROOT, free_port
from tests.multihost.conftest import clean_env

pytestmark = pytest.mark.multihost
FLEET = ["car1", "car2", "car3"]
BUDGET_MS = 400.0


def test_three_vehicles_share_one_pool_fairly(tmp_path):
    env = clean_env(SETLOC_BUS__CONNECT=f"tcp/127.0.0.1:{free_port()}")
    run_dir = tmp_path / "fleet"
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "up",
            "--stack",
            "fleet",
            "--vehicles",
            ",".join(FLEET),
            "--record",  # not --quiet: a late round's own account (the horizon's warning) is in the output
            "--run-dir",
            str(run_dir),
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    assert up.stdout is not None
    for line in up.stdout:
        lines.append(line)
        if "stack is up" in line:
            break
    assert "stack is up" in "".join(lines), "".join(lines)
    view = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "watch", "--fleet", "--once", "--duration", "25"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=90,
    )
    rest, _ = up.communicate(timeout=240)
    out = "".join(lines) + rest
    assert up.returncode == 0, out[-20000:]
    assert view.returncode == 0, view.stderr
    for v in FLEET:
        assert v in view.stdout, f"setloc watch --fleet does not list {v}:\n{view.stdout}"
    assert "fleet of 3 vehicle(s)" in view.stdout and "w1, w2" in view.stdout, view.stdout

    served, counts = {}, {}
    for v in FLEET:
        run = read_run(run_dir / v)
        assert run.info["vehicle"] == v and run.skipped == 0
        rounds = [p for _, p in run.stream("pose/robust")]
        truth = {round(m.t, 3): m for _, m in run.stream("truth")}
        assert rounds, f"{v}: no robust round"
        late = [  # generous; which round, and how it ran, for the finding
            (i, round(p.t, 2), round(p.compute_ms), p.timed_out, p.workers_used, p.workers_lost)
            for i, p in enumerate(rounds)
            if p.compute_ms > BUDGET_MS * 1.25 + 30.0
        ]
        told = [  # where each late round's time went, CPU time beside wall time (starved or computing)
            line
            for line in out.splitlines()
            if f"horizon@{v} " in line and any(f"round at t = {t:.2f} s" in line for _, t, *_ in late)
        ]
        assert not late, (
            f"{v}: rounds over their deadline (index, t, ms, cut, workers used, lost): {late}\n"
            + "\n".join(told)
        )
        for p in rounds:
            if p.boxes.shape[0]:
                tr = truth[round(p.t, 3)]
                assert pose_contains(p.boxes, np.array([tr.e, tr.n, tr.heading])), (
                    f"{v}: truth outside at {p.t}"
                )
        counts[v] = len(rounds)
        served[v] = sum(p.workers_used > 0 for p in rounds) / len(rounds)
    print("\n" + json.dumps({"rounds": counts, "served_by_pool": served}))
    # fair: every vehicle had its rounds, and the pool's help, in like measure
    assert min(counts.values()) >= 0.7 * max(counts.values()), counts
    assert min(served.values()) >= 0.5 * max(served.values()) and max(served.values()) > 0.3, served
