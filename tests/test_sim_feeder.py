"""The feeder process over a real Zenoh session: publish, record, replay exactly, serve the map."""

from __future__ import annotations

import hashlib
import io
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import trimesh

from shared.protocol import keys
from shared.protocol.messages import MapData, encode
from shared.transport.bus import Bus
from sim_feeder.generate import simulate
from sim_feeder.record import RecordingError, read_recording
from sim_feeder.scenario import load_scenario
from tests.conftest import ROOT


def _collect(bus: Bus, vehicle: str):
    got, lock = [], threading.Lock()

    def on(msg, key):
        with lock:
            got.append((time.monotonic(), key, msg))

    for stream in ("odom", "truth", "gnss/epoch"):
        bus.subscribe(keys.stream(vehicle, stream), keys.STREAMS[stream], on)
    return got, lock


def _wait_exit(proc, timeout=60) -> str:
    out, _ = proc.communicate(timeout=timeout)
    return out.decode(errors="replace")


def _short(seconds: float):
    scn = load_scenario("paris-short")
    scn.route.duration_s = seconds
    return simulate(scn)


def test_record_offline_then_replay_exactly(bus: Bus, router, procs, tmp_path: Path):
    rec = tmp_path / "short.mcap"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "sim",
            "--scenario",
            "paris-short",
            "--duration",
            "8",
            "--offline",
            "--record",
            str(rec),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert "satellites in use" in res.stdout and "recorded" in res.stdout
    recorded = list(read_recording(rec))
    # the recording holds exactly the generated stream
    run = _short(8.0)
    assert [encode(m) for _, _, m in recorded] == [encode(m) for _, _, m in run.events()]
    assert {k for _, k, _ in recorded} == {"setloc/car1/odom", "setloc/car1/truth", "setloc/car1/gnss/epoch"}

    got, lock = _collect(bus, "car1")
    speed = 4.0
    again = tmp_path / "replayed.mcap"
    feeder = procs.start(
        "-m",
        "sim_feeder",
        "--set",
        f'replay="{rec}"',
        "--set",
        f"speed={speed}",
        "--set",
        "wait_subscribers_s=20",
        "--set",
        f'record="{again}"',
    )
    out = _wait_exit(feeder)
    assert feeder.returncode == 0, out
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and len(got) < len(recorded):
        time.sleep(0.05)
    with lock:
        arrived = list(got)
    # the replay publishes the same messages in the same order (its own recording says so) ...
    replayed = list(read_recording(again))
    assert [(k, encode(m)) for _, k, m in replayed] == [(k, encode(m)) for _, k, m in recorded]
    # ... and a subscriber receives all of them, in order on each key
    assert len(arrived) == len(recorded)
    for key in {k for _, k, _ in recorded}:
        assert [encode(m) for _, k, m in arrived if k == key] == [
            encode(m) for _, k, m in recorded if k == key
        ]
    # same relative timing, scaled by the speed factor
    t_rec = (np.array([t for t, _, _ in replayed]) - replayed[0][0]) / 1e9
    t_src = (np.array([t for t, _, _ in recorded]) - recorded[0][0]) / 1e9 / speed
    lag = t_rec - t_src
    assert abs(lag[-1]) < 0.25 and np.percentile(np.abs(lag - np.median(lag)), 95) < 0.05
    odo_src = np.array([m.t for _, k, m in recorded if k.endswith("/odom")]) / speed
    odo_got = np.array([t for t, k, _ in arrived if k.endswith("/odom")])
    d = (odo_got - odo_got[0]) - (odo_src - odo_src[0])
    assert np.percentile(np.abs(d - np.median(d)), 95) < 0.05


def test_publish_record_and_serve_the_map(bus: Bus, router, procs, tmp_path: Path):
    rec = tmp_path / "live.mcap"
    got, lock = _collect(bus, "car2")
    feeder = procs.start(
        "-m",
        "sim_feeder",
        "--vehicle",
        "car2",
        "--set",
        'scenario="paris-short"',
        "--set",
        "duration_s=4",
        "--set",
        "speed=2",
        "--set",
        f'record="{rec}"',
        "--set",
        "wait_subscribers_s=20",
        "--set",
        "exit_when_done=false",
    )
    assert bus.wait_alive(keys.alive("car2", "sim_feeder", "0"), timeout=60)
    run = _short(4.0)
    map_key = keys.map_key(run.city.map_id)
    replies = bus.get(map_key, MapData, timeout=10, wait=True)
    assert len(replies) == 1
    m = replies[0][1]
    assert m.map_id == run.city.map_id
    assert hashlib.sha256(m.drivable_ply + b"|" + m.buildings_ply).hexdigest()[:16] == m.map_id
    mesh = trimesh.load(io.BytesIO(m.drivable_ply), file_type="ply")
    assert len(mesh.faces) == len(run.city.drivable.faces)
    expected = [(keys.stream("car2", s), encode(msg)) for _, s, msg in run.events()]
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(got) < len(expected):
        time.sleep(0.1)
    with lock:
        received = [(k, encode(msg)) for _, k, msg in got]
    assert len(received) == len(expected)
    for key in {k for k, _ in expected}:
        assert [b for k, b in received if k == key] == [b for k, b in expected if k == key]
    procs.stop(feeder)
    assert feeder.returncode == 0
    assert [(k, encode(msg)) for _, k, msg in read_recording(rec)] == expected


def test_bad_recording_is_a_clear_error(tmp_path: Path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    try:
        list(read_recording(bad))
        raise AssertionError("expected RecordingError")
    except RecordingError as err:
        assert "not a readable MCAP" in str(err)
    res = subprocess.run(
        [sys.executable, "-m", "sim_feeder", "--set", f'replay="{bad}"'],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode != 0 and "not a readable MCAP" in res.stderr


def test_plot_writes_a_png(tmp_path: Path):
    png = tmp_path / "sim.png"
    res = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "sim", "--scenario", "paris-short", "--plot", str(png)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000


def test_map_build(tmp_path: Path):
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "map",
            "build",
            "--scenario",
            "paris-short",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    mesh = trimesh.load(tmp_path / "drivable.ply")
    assert len(mesh.faces) > 100 and (tmp_path / "buildings.ply").exists()
    assert '"map_id"' in (tmp_path / "map.json").read_text()


def test_a_feeder_that_ends_the_run_leaves_it_healthy(tmp_path: Path, endpoint: str):
    stack = tmp_path / "stack.toml"
    stack.write_text(f"""
[[process]]
name = "router"
cmd = ["python", "-m", "deploy.cli", "router"]
ready = "setloc/pool/alive/router/0"

[[process]]
name = "sim_feeder"
cmd = ["python", "-m", "sim_feeder", "--set", "duration_s=3", "--set", "speed=3",
       "--set", 'record="{tmp_path}/run.mcap"']
ends_run = true
""")
    res = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "up", "--stack", str(stack), "--run-dir", str(tmp_path / "run")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout
    assert "sim_feeder finished: the run is complete" in res.stdout and "run was healthy" in res.stdout
    assert len(list(read_recording(tmp_path / "run.mcap"))) > 100
