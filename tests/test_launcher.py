"""`setloc up`: start-up failures are named, crashes reported, Ctrl-C stops everything, no orphans."""

from __future__ import annotations

import glob
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT, setloc_cli

ROUTER = """
[[process]]
name = "router"
cmd = ["python", "-m", "deploy.cli", "router"]
ready = "setloc/pool/alive/router/0"
ready_timeout_s = 60  # its own: the tests' short --ready-timeout is for the process under test
"""


def _stack(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "stack.toml"
    path.write_text(ROUTER + body)
    return path


def _up(stack: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "up",
            "--stack",
            str(stack),
            "--run-dir",
            str(stack.parent / "run"),
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


def _pids_of(out: str) -> list[int]:
    pids = []
    for line in out.splitlines():
        if " is up (pid " in line:
            pids.append(int(line.rsplit("(pid ", 1)[1].rstrip(")")))
    return pids


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie still answers kill(0): look at its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except FileNotFoundError:
        return True


def test_process_dying_at_start_up_is_named(tmp_path: Path, endpoint: str) -> None:
    stack = _stack(
        tmp_path,
        """
[[process]]
name = "broken"
cmd = ["python", "-c", "import sys; print('cannot read my map file'); sys.exit(3)"]
""",
    )
    proc = _up(stack)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out
    assert "broken exited with code 3 during start-up" in out
    assert "cannot read my map file" in out
    assert _pids_of(out) and all(_gone(p) for p in _pids_of(out)), "the router was left running"


def test_process_never_alive_times_out(tmp_path: Path, endpoint: str) -> None:
    stack = _stack(
        tmp_path,
        """
[[process]]
name = "silent"
cmd = ["python", "-c", "import time; print('warming up forever', flush=True); time.sleep(60)"]
""",
    )
    proc = _up(stack, "--ready-timeout", "2")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out
    assert "silent did not announce liveliness on setloc/car1/alive/silent/0 within 2 s" in out
    assert "warming up forever" in out


def _wait_line(proc: subprocess.Popen[str], text: str, timeout: float = 60) -> str:
    seen = []
    deadline = time.monotonic() + timeout
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if text in line:
            return "".join(seen)
    raise AssertionError(f"never saw {text!r}:\n{''.join(seen)}")


def test_sigint_stops_everything_cleanly(tmp_path: Path, endpoint: str) -> None:
    stack = _stack(
        tmp_path,
        """
[[process]]
name = "recorder"
cmd = ["python", "-m", "services.recorder", "--set", "run_dir={run_dir}"]

[[process]]
name = "crasher"
cmd = ["python", "-m", "tests.procs.crasher", "--set", "crash_after_s=1000"]
""",
    )
    proc = _up(stack)
    head = _wait_line(proc, "stack is up")
    pids = _pids_of(head)
    assert len(pids) == 3
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=60)
    out = head + rest
    assert proc.returncode == 0, out
    assert "run was healthy" in out
    assert all(_gone(p) for p in pids), f"orphans left: {[p for p in pids if not _gone(p)]}"
    assert (tmp_path / "run" / "recording.json").exists()


def test_crash_is_reported_with_exit_code(tmp_path: Path, endpoint: str) -> None:
    stack = _stack(
        tmp_path,
        """
[[process]]
name = "crasher"
cmd = ["python", "-m", "tests.procs.crasher", "--set", "crash_after_s=0.5"]
""",
    )
    proc = _up(stack, "--duration", "30")
    out, _ = proc.communicate(timeout=90)
    assert proc.returncode == 1, out
    assert "crasher crashed with exit code 7" in out
    assert "run was NOT healthy" in out
    assert all(_gone(p) for p in _pids_of(out))


def test_restart_on_failure(tmp_path: Path, endpoint: str) -> None:
    marker = tmp_path / "crashed"
    stack = _stack(
        tmp_path,
        f"""
[[process]]
name = "crasher"
cmd = ["python", "-m", "tests.procs.crasher", "--set", "crash_after_s=0.3", "--set", "once_file={marker}"]
restart = "on-failure"
""",
    )
    proc = _up(stack, "--duration", "6")
    out, _ = proc.communicate(timeout=90)
    assert "crasher crashed with exit code 7" in out
    assert "restarting crasher (1/3)" in out
    assert proc.returncode == 0, out
    assert "restarts 1" in out


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('[[process]]\nname = "x"\n', "cmd"),
        ('[[process]]\nname = "router"\ncmd = ["true"]\n', "unique"),
        ("[[process]\n", "not valid TOML"),
    ],
)
def test_bad_stack_files(tmp_path: Path, body: str, message: str) -> None:
    stack = _stack(tmp_path, body)
    proc = _up(stack)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2 and message in out, out


def test_unknown_stack_name() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "up", "--stack", "nosuch"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert (
        proc.returncode == 2
        and "known stacks: compute-host, demo, fast-sensors, fleet, local, vehicle-host" in proc.stderr
    )


#: a recorder per vehicle, started with --record
RECORDER = """
[[process]]
name = "recorder"
cmd = ["python", "-m", "services.recorder", "--vehicle", "{vehicle}", "--set", "run_dir={run_dir}"]
record = true
"""


def test_a_fleet_runs_each_vehicle_process_once_per_vehicle(tmp_path: Path, endpoint: str) -> None:
    stack = _stack(
        tmp_path,
        RECORDER
        + """
[[process]]
name = "crasher"
cmd = ["python", "-m", "tests.procs.crasher", "--vehicle", "{vehicle}", "--set", "crash_after_s=1000"]
""",
    )
    proc = _up(stack, "--vehicles", "va,vb", "--record")
    head = _wait_line(proc, "stack is up")
    assert len(_pids_of(head)) == 5, head  # one router, a recorder and a crasher per vehicle
    for label in ("recorder@va", "recorder@vb", "crasher@va", "crasher@vb"):
        assert f"{label} is up" in head, head
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, head + out
    for v in ("va", "vb"):
        info = json.loads((tmp_path / "run" / v / "run.json").read_text())
        assert info["vehicle"] == v and info["kind"] == "realtime"
        assert (tmp_path / "run" / v / "recording.json").exists()


def test_each_vehicle_of_a_fleet_keeps_its_own_map(tmp_path: Path, endpoint: str) -> None:
    """Two vehicles on two scenarios (two maps served on setloc/map/*): each feeder runs its
    vehicle's scenario, and each recorder keeps its own vehicle's map, not the first to answer."""
    from shared.protocol.runlog import read_map
    from sim_feeder.provider import map_data

    stack = _stack(
        tmp_path,
        RECORDER
        + """
[[process]]
name = "sim_feeder"
cmd = ["python", "-m", "sim_feeder", "--vehicle", "{vehicle}", "--set", "scenario={scenario}",
       "--set", "duration_s=20", "--set", "speed=0.2"]
""",
    )
    scenarios = {"va": "paris-short", "vb": "paris-offmap"}
    ids = {v: map_data(sc).map_id for v, sc in scenarios.items()}
    assert len(set(ids.values())) == 2
    proc = _up(stack, "--vehicles", ",".join(f"{v}={sc}" for v, sc in scenarios.items()), "--record")
    head = _wait_line(proc, "stack is up", timeout=120)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not all((tmp_path / "run" / v / "map.data").exists() for v in ids):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    for v, sc in scenarios.items():
        info = json.loads((tmp_path / "run" / v / "run.json").read_text())
        assert info["scenario"] == sc, info
        kept = read_map(tmp_path / "run" / v)
        assert kept is not None and kept.map_id == ids[v], (v, kept and kept.map_id, head + out)


def test_a_fleet_names_each_vehicle_once() -> None:
    out = setloc_cli("up", "--stack", "local", "--vehicles", "a,b,a")
    assert out.returncode == 2 and "appears twice" in out.stderr
    out = setloc_cli("up", "--stack", "local", "--vehicles", "a,pool")
    assert out.returncode == 2 and "reserved" in out.stderr
    out = setloc_cli("up", "--stack", "local", "--vehicles", "a,b=")
    assert out.returncode == 2 and "give a scenario after '='" in out.stderr


def test_a_stopped_pose_stream_makes_the_run_not_healthy(tmp_path: Path, endpoint: str) -> None:
    """Every process up and clean, but no pose for 3 s while the feeder ran: not healthy, and said
    (a run whose feeder ends it cleanly is healthy: tests/test_sim_feeder.py)."""
    gap = '"--set", "silent_from_s=1.0", "--set", "silent_to_s=4.0", '
    stack = _stack(
        tmp_path,
        f"""
[[process]]
name = "poser"
cmd = ["python", "-m", "tests.procs.poser", {gap}"--set", "exit_after_s=5.0"]
ends_run = true
""",
    )
    proc = _up(stack, "--pose-gap", "1.5")
    out, _ = proc.communicate(timeout=90)
    assert proc.returncode == 1, out
    assert "pose stream of car1 stopped: no pose for" in out and "resumed after" in out, out
    assert "pose stream of car1 stopped 1 time(s), longest 3." in out and "run was NOT healthy" in out, out


def test_the_router_runs_enough_receive_threads_and_keeps_a_given_runtime(router, bus):
    """``setloc router`` runs RX_THREADS receive threads (a lost link's lingering close blocks one:
    Zenoh's two starved the other links), counted in the running router once a session has joined
    it; a runtime the environment already gives is kept."""
    from deploy.router import RX_THREADS, runtime_env

    assert RX_THREADS >= 4
    names = [Path(f).read_text().strip() for f in glob.glob(f"/proc/{router.pid}/task/*/comm")]
    assert sum(n.startswith("rx-") for n in names) >= RX_THREADS, sorted(names)
    mine = {"ZENOH_RUNTIME": "(rx: (worker_threads: 3))"}
    assert runtime_env(mine) == "(rx: (worker_threads: 3))"
