"""`setloc pose` and `setloc status` against real processes."""

from __future__ import annotations

import json

from shared.protocol import keys
from shared.protocol.messages import PoseDomain
from shared.transport.bus import Bus
from tests.conftest import setloc_cli
from tests.samples import samples


def test_pose_says_plainly_when_nothing_answers(endpoint: str) -> None:
    res = setloc_cli("pose", "--vehicle", "ghost", "--timeout", "0.5")
    assert res.returncode == 1
    assert "no pose service answered on setloc/ghost/pose" in res.stderr


def test_pose_prints_human_and_json(bus: Bus, router) -> None:
    pose = samples()["pose"]
    asked = []

    def answer(req):
        asked.append(req.params)
        return pose

    bus.queryable(keys.stream("car7", "pose"), answer)
    res = setloc_cli("pose", "--vehicle", "car7", "--timeout", "5")
    assert res.returncode == 0, res.stderr
    assert "mode=predicting" in res.stdout and "PL     horizontal 4.50 m" in res.stdout
    res = setloc_cli("pose", "--vehicle", "car7", "--json", "--at", "100.25", "--timeout", "5")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["key"] == "setloc/car7/pose" and doc["mode"] == "predicting"
    assert PoseDomain.model_validate({k: v for k, v in doc.items() if k != "key"}) == pose
    assert asked[-1].get("t") == "100.25"


def test_pose_rejects_bad_vehicle(endpoint: str) -> None:
    res = setloc_cli("pose", "--vehicle", "pool")
    assert res.returncode == 2 and "reserved" in res.stderr


def test_status_lists_processes(bus: Bus, router, procs) -> None:
    procs.start("-m", "services.recorder", "--vehicle", "car8", "--set", 'run_dir="/tmp/setloc-test-status"')
    assert bus.wait_alive(keys.alive("car8", "recorder", "0"), timeout=30)
    res = setloc_cli("status", "--vehicle", "car8", "--timeout", "5")
    assert res.returncode == 0, res.stderr
    assert "recorder/0" in res.stdout and "dropped 0" in res.stdout
    res = setloc_cli("status", "--scope", "pool", "--timeout", "1")
    assert res.returncode == 1  # the router holds a token but has no status queryable
