"""Real receiver files as a source (../shared/data): ``setloc replay`` offline and over a real bus,
and ``setloc eval`` on a static GEONET station and on the Hong Kong drive."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from shared.protocol import keys
from shared.protocol.messages import GnssEpoch, MapData, Odometry, Truth
from sim_feeder.record import read_recording
from tests.conftest import ROOT, SHARED_DATA

GNSS = SHARED_DATA / "gnss"
pytestmark = pytest.mark.skipif(
    not GNSS.is_dir(), reason=f"the real GNSS recordings are not here ({GNSS} is absent)"
)
DRIVE = GNSS / "hk-tst-drive"
DRIVE_ARGS = [
    "--obs", str(DRIVE / "COM3_190428_124409.obs"),
    "--nav", str(DRIVE / "hksc1180.19n"),
    "--truth", str(DRIVE / "groundTruth_TST.csv"),
    "--odometry-from-truth",
    "--flat-height", "3", "6",
]  # fmt: skip


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.realdata  # 80 s of real drives through the replay: with the other real-data tests
def test_replay_offline_states_its_odometry_and_map(tmp_path):
    out = run_cli(
        "replay", *DRIVE_ARGS, "--duration", "60", "--offline", "--record", str(tmp_path / "hk.mcap")
    )
    assert out.returncode == 0, out.stderr
    assert "odometry derived from the ground truth" in out.stdout and "stated bounds" in out.stdout
    assert "horizontal plane at 3 ± 6 m" in out.stdout
    by_stream: dict[str, list] = {}
    for _, key, msg in read_recording(tmp_path / "hk.mcap"):
        by_stream.setdefault(keys.parse(key)[1], []).append(msg)
    epochs, odo, truth = by_stream["gnss/epoch"], by_stream["odom"], by_stream["truth"]
    assert 55 <= len(epochs) <= 62 and len(odo) == len(truth) and len(odo) >= 10 * (len(epochs) - 2)
    assert all(isinstance(m, GnssEpoch) for m in epochs)
    assert all(isinstance(m, Odometry) for m in odo) and all(isinstance(m, Truth) for m in truth)
    assert np.median([len(e.sats) for e in epochs]) >= 4
    # the truth moves as the odometry says (within its bounds, over one second)
    t = np.array([m.t for m in truth])
    e = np.array([m.e for m in truth])
    n = np.array([m.n for m in truth])
    dist = np.sum(np.hypot(np.diff(e), np.diff(n)))
    odo_dist = sum(o.speed * 0.1 for o in odo[:-1])
    assert abs(dist - odo_dist) <= 0.0101 * odo_dist + 0.0303 * (t[-1] - t[0]) + 0.5


def test_replay_bad_input():
    out = run_cli("replay", "--obs", str(DRIVE / "nope.obs"), "--nav", str(DRIVE / "hksc1180.19n"))
    assert out.returncode == 2 and "does not exist" in out.stderr
    out = run_cli("replay", "--obs", str(DRIVE / "COM3_190428_124409.obs"))
    assert out.returncode == 2 and "--nav" in out.stderr
    out = run_cli("replay", *DRIVE_ARGS[:4], "--odometry-from-truth")
    assert out.returncode == 2 and "--truth" in out.stderr


def test_replay_publishes_on_the_bus(bus, router, procs, wait_for):
    got: dict[str, int] = {"gnss/epoch": 0, "odom": 0, "truth": 0}
    v = "hk1"

    def count(_msg, key):
        got[keys.parse(key)[1]] += 1

    for s, model in (("gnss/epoch", GnssEpoch), ("odom", Odometry), ("truth", Truth)):
        bus.subscribe(keys.stream(v, s), model, count)
    feeder = procs.start(
        "-m", "deploy.cli", "replay", *DRIVE_ARGS, "--duration", "40", "--speed", "20", "--vehicle", v,
        "--set", "wait_subscribers_s=5", "--set", "exit_when_done=false",
    )  # fmt: skip
    assert wait_for(lambda: got["odom"] > 50 or feeder.poll() is not None, timeout=120)
    assert feeder.poll() is None, procs.stop(feeder)
    replies = bus.get(keys.map_key("flat-COM3_190428_124409"), MapData, timeout=5, wait=True)
    assert replies and replies[0][1].vertex_sigma_v == 6.0
    assert wait_for(lambda: got["gnss/epoch"] >= 38, timeout=60), got
    assert got["truth"] == got["odom"] or wait_for(lambda: got["truth"] == got["odom"], timeout=5)


def test_eval_on_a_static_geonet_station(tmp_path):
    d = GNSS / "rtklib-gsi"
    out = run_cli(
        "eval", "--obs", str(d / "30400920.05o"), "--nav", str(d / "30400920.05n"),
        "--reference-ecef", "-3978242.4348", "3382841.1715", "3649902.7667", "--no-map", "--q", "0",
        "--out", str(tmp_path / "geo"), "--quiet",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    s = json.loads((tmp_path / "geo" / "summary.json").read_text())
    p = s["positioner_q0"]
    print(f"\n{out.stdout}")
    assert p["epochs"] == 120 and p["fix_availability"] == 1.0
    assert p["fix_misses"] <= p["misses_allowed_at_risk"]
    assert s["positioner"]["fix_containment"] == p["fix_containment"]


def test_odometry_file_and_its_bounds(tmp_path):
    from sim_feeder.receiver import ReplayError, read_odometry_csv

    f = tmp_path / "odo.csv"
    f.write_text("tow,speed,yaw\n46701.0,1.0,0.0\n46701.1,1.5,0.01\n")
    odo = read_odometry_csv(f, t_gps=2051 * 604800.0 + 46000.0, t0=2051 * 604800.0 + 46000.0)
    assert [o.t for o in odo] == pytest.approx([701.0, 701.1]) and odo[1].speed == 1.5
    f.write_text("46701.0,1.0,0.0\n46700.0,1.0,0.0\n")
    with pytest.raises(ReplayError, match="back in time"):
        read_odometry_csv(f, 0.0, 0.0)
    f.write_text("46701.0,1.0,0.0\nx,y,z\n")
    with pytest.raises(ReplayError, match="row 2"):
        read_odometry_csv(f, 0.0, 0.0)
    out = run_cli(
        "replay", *DRIVE_ARGS[:6], "--odometry", str(f), "--offline", "--record", str(tmp_path / "x")
    )
    assert out.returncode == 2 and "--odometry-bounds" in out.stderr
