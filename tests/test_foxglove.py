"""foxglove.mcap: a run folder in Foxglove's well-known schemas, read back with the ``mcap`` reader
and Foxglove's protobuf schema package; the merged cubes hold every published box."""

from __future__ import annotations

import json

import numpy as np
import pytest
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from deploy.foxglove_export import FOXGLOVE_FILE, export_run
from deploy.scene import merge_boxes
from shared.gnss.geodesy import LocalFrame, ecef_to_geodetic
from shared.protocol import keys
from shared.protocol.messages import Fix, Integrity, PoseDomain, ProtectionLevels, Truth
from shared.protocol.runlog import RunWriter, write_info, write_map
from sim_feeder.provider import map_data
from tests.conftest import setloc_cli

V = "car1"


def _boxes(rng: np.random.Generator, k: int, e: float, n: float) -> np.ndarray:
    lo = np.stack([e + rng.uniform(-8, 6, k), n + rng.uniform(-8, 6, k), rng.uniform(-0.3, 0.2, k)], axis=1)
    hi = lo + rng.uniform(0.1, 2.0, (k, 3)) * np.array([1, 1, 0.1])
    return np.stack([lo, hi], axis=2).reshape(k, 6)


def _run_folder(tmp_path, n: int = 40, big_at: int = 5):
    """A recorded run: poses (one of 2,500 boxes), robust rounds, truth, integrity, fixes, the map."""
    rng = np.random.default_rng(3)
    folder = tmp_path / "run"
    folder.mkdir()
    write_info(folder, kind="realtime", vehicle=V, scenario="paris-short")
    write_map(folder, map_data("paris-short"))
    poses = []
    with RunWriter(folder / "bus.msgpack") as w:
        for i in range(n):
            t = 10.0 + 0.05 * i
            e, n_ = 100.0 + i, 50.0
            truth = Truth(t=t, e=e + 0.5, n=n_ - 0.3, u=0.0, heading=0.05)
            boxes = _boxes(rng, 2500 if i == big_at else 30, e, n_)
            pl = ProtectionLevels(horizontal=9.0, along=6.0, cross=5.0, heading=0.2)
            pose = PoseDomain(
                t=t, source="predictor", mode="robust", boxes=boxes, point=[e, n_, 0.0], pl=pl, R=1e-3
            )
            poses.append(pose)
            w.write(keys.stream(V, "truth"), truth, 1000.0 + t)
            w.write(keys.stream(V, "pose"), pose, 1000.0 + t + 0.002)
            integ = Integrity(
                t=t, R=1e-3, pl=pl, alert_limit=10.0, available=True, stale=False, alarms=["no_fix"]
            )
            w.write(keys.stream(V, "integrity"), integ, 1000.0 + t + 0.003)
            if i % 10 == 0:
                robust = PoseDomain(t=t, source="horizon", mode="robust", boxes=boxes[:20], R=1e-3)
                w.write(keys.stream(V, "pose/robust"), robust, 1000.0 + t + 0.3)
                fix = Fix(
                    t=t,
                    status="ok",
                    n_sats=3,
                    prns=["G01", "G05", "G12"],
                    risk=1e-3,
                    boxes=boxes[:3, :4],
                )
                w.write(keys.stream(V, "fix"), fix, 1000.0 + t + 0.1)
    return folder, poses


def _read(path):
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        channels = {
            c.topic: (summary.schemas[c.schema_id].name, c.message_encoding)
            for c in summary.channels.values()
        }
        msgs: dict[str, list] = {}
        for _schema, channel, message in reader.iter_messages():
            msgs.setdefault(channel.topic, []).append((message.log_time, message.data))
    return channels, msgs


def test_recording_in_foxglove_schemas(tmp_path):
    folder, poses = _run_folder(tmp_path)
    out = setloc_cli("foxglove", str(folder))
    assert out.returncode == 0, out.stderr
    assert "/setloc/car1/domain" in out.stdout
    channels, msgs = _read(folder / FOXGLOVE_FILE)
    v = f"/setloc/{V}"
    expect = {
        "/setloc/map": "foxglove.SceneUpdate",
        f"{v}/domain": "foxglove.SceneUpdate",
        f"{v}/domain/robust": "foxglove.SceneUpdate",
        f"{v}/estimate": "foxglove.PoseInFrame",
        f"{v}/truth": "foxglove.PoseInFrame",
        f"{v}/location": "foxglove.LocationFix",
        f"{v}/truth/location": "foxglove.LocationFix",
        f"{v}/levels": "setloc.Levels",
        f"{v}/integrity": "setloc.Integrity",
        f"{v}/fix": "setloc.Fix",
    }
    for topic, schema in expect.items():
        assert channels[topic][0] == schema, (topic, channels[topic])
        assert channels[topic][1] == ("json" if schema.startswith("setloc.") else "protobuf")
    counts = {t: len(m) for t, m in msgs.items()}
    assert counts[f"{v}/domain"] == counts[f"{v}/truth"] == counts[f"{v}/levels"] == len(poses)
    assert counts[f"{v}/domain/robust"] == counts[f"{v}/fix"] == 4
    assert counts["/setloc/map"] == 1

    # the first domain's cubes are its boxes, one for one
    first = SceneUpdate.FromString(msgs[f"{v}/domain"][0][1])
    (entity,) = first.entities
    assert entity.frame_id == "enu" and entity.id == "predicted"
    cubes = np.array([[c.pose.position.x, c.pose.position.y, c.size.x, c.size.y] for c in entity.cubes])
    b = poses[0].boxes
    want = np.stack(
        [(b[:, 0] + b[:, 1]) / 2, (b[:, 2] + b[:, 3]) / 2, b[:, 1] - b[:, 0], b[:, 3] - b[:, 2]], 1
    )
    assert cubes.shape == want.shape and np.allclose(cubes, want)
    # the 2,500-box domain: merged to the recording's 500 cubes, every box inside one of them
    big = SceneUpdate.FromString(msgs[f"{v}/domain"][5][1]).entities[0].cubes
    assert len(big) <= 500
    c = np.array([[q.pose.position.x, q.pose.position.y, q.size.x / 2, q.size.y / 2] for q in big])
    lo, hi = c[:, :2] - c[:, 2:] - 1e-9, c[:, :2] + c[:, 2:] + 1e-9
    for box in poses[5].boxes:
        inside = (lo[:, 0] <= box[0]) & (box[1] <= hi[:, 0]) & (lo[:, 1] <= box[2]) & (box[3] <= hi[:, 1])
        assert inside.any(), box
    # the map: drivable space and buildings
    scene = SceneUpdate.FromString(msgs["/setloc/map"][0][1])
    map_id = map_data("paris-short").map_id
    assert {e.id for e in scene.entities} == {f"drivable/{map_id}", f"buildings/{map_id}"}
    assert all(len(e.triangles[0].points) % 3 == 0 and e.triangles[0].points for e in scene.entities)
    # WGS-84: the location is the point estimate through the map's origin
    fix = LocationFix.FromString(msgs[f"{v}/location"][0][1])
    origin = map_data("paris-short").origin
    lat, lon, _ = ecef_to_geodetic(LocalFrame.at_geodetic(*origin).to_ecef(np.array([100.0, 50.0, 0.0])))
    assert fix.latitude == pytest.approx(float(lat), abs=1e-9) and fix.longitude == pytest.approx(
        float(lon), abs=1e-9
    )
    pose = PoseInFrame.FromString(msgs[f"{v}/truth"][0][1])
    assert pose.pose.position.x == pytest.approx(100.5)
    # plottable levels: HPL and the true error, HPE = |point − truth|
    levels = json.loads(msgs[f"{v}/levels"][0][1])
    assert levels["hpl"] == 9.0 and levels["hpe"] == pytest.approx(np.hypot(0.5, 0.3))
    assert json.loads(msgs[f"{v}/integrity"][0][1])["alarms"] == ["no_fix"]
    assert json.loads(msgs[f"{v}/fix"][0][1])["prns"] == ["G01", "G05", "G12"]
    # a real-time run's timeline is its wall time: data time + (wall − data) at the first pose
    assert msgs[f"{v}/domain"][0][0] == pytest.approx((1000.0 + 10.0 + 0.002) * 1e9, abs=1e3)


def test_foxglove_command_errors(tmp_path):
    out = setloc_cli("foxglove", str(tmp_path / "nowhere"))
    assert out.returncode == 1 and "does not exist" in out.stderr
    out = setloc_cli("foxglove", str(tmp_path), "--max-boxes", "0")
    assert out.returncode == 2 and "at least 1" in out.stderr


def test_a_run_without_its_map_still_converts(tmp_path):
    folder, _ = _run_folder(tmp_path, n=5)
    (folder / "map.data").unlink()
    write_info(folder, scenario=None)
    _, counts = export_run(folder)
    assert counts["/setloc/car1/domain"] == 5 and "/setloc/map" not in counts
    assert "/setloc/car1/location" not in counts  # no origin: no WGS-84


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 3000), st.integers(1, 400), st.integers(0, 2**31))
def test_merged_boxes_hold_every_box(k, max_boxes, seed):
    rng = np.random.default_rng(seed)
    boxes = _boxes(rng, k, rng.uniform(-500, 500), rng.uniform(-500, 500)) * rng.uniform(0.01, 30)
    boxes = np.where(np.arange(6) % 2 == 0, np.minimum(boxes, boxes[:, [1, 0, 3, 2, 5, 4]]), boxes)
    boxes[:, 1::2] = np.maximum(boxes[:, 1::2], boxes[:, 0::2])
    merged = merge_boxes(boxes, max_boxes)
    assert merged.shape[0] <= max(max_boxes, 1) and merged.shape[1] == 6
    for box in boxes[rng.choice(k, min(k, 200), replace=False)]:
        inside = np.all((merged[:, 0::2] <= box[0::2]) & (box[1::2] <= merged[:, 1::2]), axis=1)
        assert inside.any()


def test_eval_writes_its_foxglove_recording(tmp_path):
    """``setloc eval``: each estimator's channels under its name, one domain per pose it logged."""
    out = tmp_path / "ev"
    res = setloc_cli("eval", "--scenario", "paris-short", "--q", "1", "--duration", "30", "--out", str(out))
    assert res.returncode == 0, res.stderr
    channels, msgs = _read(out / FOXGLOVE_FILE)
    from shared.protocol.runlog import read_run

    poses = read_run(out, {"pose"}).stream("pose")
    v = f"/setloc/{V}/smhf_q1"
    assert channels[f"{v}/domain"][0] == "foxglove.SceneUpdate" and len(msgs[f"{v}/domain"]) == len(poses)
    assert channels["/setloc/map"][0] == "foxglove.SceneUpdate" and len(msgs[f"/setloc/{V}/truth"]) > 0
    # offline: the timeline is the data time
    assert msgs[f"{v}/domain"][0][0] == round(poses[0][1].t * 1e9)
