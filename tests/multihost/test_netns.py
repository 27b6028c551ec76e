"""Three hosts joined by routers (Linux network namespaces made here): the router's, the workers' and
the vehicle's. The pipeline runs across them; the workers' link is cut mid-round and restored."""

from __future__ import annotations

import itertools
import json
import time

import numpy as np
import pytest

from deploy.netns import Lab
from shared.intervals.interval import pose_contains
from shared.protocol import keys
from shared.protocol.runlog import read_run
from tests.multihost.conftest import ZENOH, HostProc, clean_env, stop_all

pytestmark = [pytest.mark.multihost, pytest.mark.usefixtures("netns")]
BUDGET_MS = 400.0  # the horizon's default round budget (robust.budget_s)
PORT = 7447


def remote_rounds(run_dir) -> int:
    """Rounds recorded so far that used a remote worker (the recording is read while it grows)."""
    if not (run_dir / "bus.msgpack").exists():
        return 0
    return sum(p.workers_used > 0 for _, p in read_run(run_dir).stream("pose/robust"))


def test_pipeline_across_three_hosts_survives_a_cut_link_to_the_workers(tmp_path, lab_procs):
    hosts = ["router", "workers", "vehicle"]
    with Lab(hosts, [("router", "workers"), ("router", "vehicle")]) as lab:
        client = ["--zenoh-config", str(ZENOH / "client.json5")]
        router = HostProc(
            lab,
            "router",
            ["-m", "deploy.cli", "router", "--zenoh-config", str(ZENOH / "router.json5")],
            clean_env(),
        )
        lab_procs.append(router)
        assert router.wait_line("listening on", 20), router.text()

        def env_for(host: str) -> dict[str, str]:
            return clean_env(SETLOC_BUS__CONNECT=f"tcp/{lab.addr('router', host)}:{PORT}")

        workers = HostProc(
            lab, "workers", ["-m", "deploy.cli", "up", "--stack", "compute-host", *client], env_for("workers")
        )
        lab_procs.append(workers)
        assert workers.wait_line("stack is up", 120), workers.text()
        run_dir = tmp_path / "run"
        vehicle = HostProc(
            lab,
            "vehicle",
            [
                "-m",
                "deploy.cli",
                "up",
                "--stack",
                "vehicle-host",
                "--record",
                "--run-dir",
                str(run_dir),
                # the vehicle's 20 Hz pose stream never waits on the workers' link: a gap of 2 s fails
                # the run (with the router's two default receive threads it stopped for ~8 s in 4 of 8
                # runs: deploy/router.py RX_THREADS)
                "--pose-gap",
                "2",
                *client,
            ],
            env_for("vehicle"),
        )
        lab_procs.append(vehicle)
        assert vehicle.wait_line("stack is up", 180), vehicle.text()
        deadline = time.monotonic() + 90
        while not remote_rounds(run_dir) >= 3:  # rounds on the remote workers (once their map is in)
            assert time.monotonic() < deadline and vehicle.proc.poll() is None, vehicle.text()
            time.sleep(1.0)
        t_cut = time.time()
        lab.cut("router", "workers")
        time.sleep(10.0)
        t_restore = time.time()
        lab.restore("router", "workers")
        assert vehicle.proc.wait(timeout=150) == 0, f"the vehicle's run was not healthy:\n{vehicle.text()}"
        stop_all(lab_procs)  # before the namespaces go
    workers_log = workers.text(200)

    run = read_run(run_dir)
    pose_at = [tw for tw, _ in run.stream("pose") if t_cut - 1.0 <= tw <= t_restore + 8.0]
    longest = max(b - a for a, b in itertools.pairwise(pose_at))
    print(f"\nlongest gap of the recorded pose stream around the cut: {longest:.2f} s")
    assert longest <= 0.5, f"the vehicle's poses stopped for {longest:.2f} s while the workers were cut off"
    modes = {m.mode for tw, m in run.stream("pose") if t_cut <= tw <= t_restore}
    print(f"pose modes during the cut: {sorted(modes)}")
    assert modes <= {"robust", "predicting", "degraded"}, modes
    rounds = run.stream("pose/robust")
    truth = {round(m.t, 3): m for _, m in run.stream("truth")}
    assert run.skipped == 0 and rounds, f"no robust round recorded ({run.first_skip})"
    before = [p for tw, p in rounds if tw < t_cut]
    cut = [p for tw, p in rounds if t_cut + 0.5 < tw < t_restore]
    after = [p for tw, p in rounds if tw > t_restore + 8.0]
    summary = {
        "rounds": len(rounds),
        "before": [len(before), sum(p.workers_used > 0 for p in before)],
        "cut": [len(cut), sum(p.workers_used > 0 for p in cut), sum(p.workers_lost for _, p in rounds)],
        "after": [len(after), sum(p.workers_used > 0 for p in after)],
        "compute_ms_max": max(p.compute_ms for _, p in rounds),
    }
    print("\n" + json.dumps(summary))
    assert any(p.workers_used > 0 for p in before), "the remote workers were never used"
    assert len(cut) >= 5, "no round while the link was cut"
    assert sum(p.workers_lost for _, p in rounds) >= 1, "the cut was not seen by the pool"
    # a worker that gave no reply is not waited for again while cut off (it answers no probe)
    assert sum(p.workers_lost > 0 for p in cut) <= 1, summary
    # while cut: the rounds go on in the vehicle's host and keep their deadline
    assert all(p.compute_ms <= BUDGET_MS * 1.25 + 30.0 for _, p in rounds), summary  # a generous margin
    assert sum(p.workers_used == 0 and not p.timed_out for p in cut) >= len(cut) // 2, summary
    assert any(p.workers_used > 0 for p in after), f"the workers were not used again:\n{workers_log}"
    status = [m for _, k, m in run.records if k == keys.status("car1", "horizon", "0")]
    assert status and status[-1].counters.get("workers_suspended", 0) >= 1, "no worker was suspended"
    for _, p in rounds:  # every domain holds the true pose
        if p.boxes.shape[0] == 0:
            continue
        tr = truth[round(p.t, 3)]
        assert pose_contains(p.boxes, np.array([tr.e, tr.n, tr.heading])), f"truth outside at t={p.t}"
    poses = [m for _, m in run.stream("pose") if m.mode != "initializing"]
    assert poses and all(
        pose_contains(
            m.boxes, np.array([truth[round(m.t, 3)].e, truth[round(m.t, 3)].n, truth[round(m.t, 3)].heading])
        )
        for m in poses
    ), "a predicted pose lost the truth"
