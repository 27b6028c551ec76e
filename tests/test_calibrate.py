"""``setloc calibrate`` and the error model on real data: the model file, the refusal to judge a model
on its own training data, and a short Berlin run whose fixes hold the truth within their risk (these
two evaluations run in the slower suite, ``make test-real``)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from shared.gnss.error_model import MODELS, ErrorModel, file_sha256, shipped_models
from shared.integrity.risk import misses_allowed
from tests.conftest import ROOT, SHARED_DATA

BERLIN = SHARED_DATA / "gnss" / "berlin-potsdamer-platz"
INPUT, TRUTH = BERLIN / "Berlin_Potsdamer_Platz_Input.txt", BERLIN / "Berlin_Potsdamer_Platz_GT.txt"
pytestmark = pytest.mark.skipif(
    not INPUT.is_file(), reason=f"the Berlin smartLoc drive is not here ({BERLIN} is absent)"
)


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def berlin_model(tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "berlin.toml"
    res = run_cli("calibrate", "--smartloc", str(INPUT), "--truth", str(TRUTH), "--out", str(out))
    assert res.returncode == 0, res.stderr
    return out, res.stdout


@pytest.mark.realdata  # learning on the Berlin drive takes a minute: with the other real-data tests
def test_calibrate_writes_a_model_that_names_its_sources(berlin_model):
    path, stdout = berlin_model
    m = ErrorModel.load(path)
    assert {s.name: s.sha256 for s in m.sources} == {
        INPUT.name: file_sha256(INPUT),
        TRUTH.name: file_sha256(TRUTH),
    }
    assert "Clopper-Pearson" in m.rule and m.confidence == 0.95
    # both systems and the pooled bins; reflections make the bounds asymmetric (a long positive side)
    assert {b.system for b in m.bins} == {"G", "R", "*"}
    weak = m.bin_for("*", 32.0, 20.0, 0.01)
    assert weak is not None and weak.at(0.01)[1] > 3 * -weak.at(0.01)[0]
    # the odometry's bounds from the truth's derivatives, with their rule
    assert m.odometry is not None and 0 < m.odometry.dv_rel < 0.05 and 0 < m.odometry.dw < 0.5
    assert "truth derivatives" in m.odometry.rule
    assert path.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # the overbounding plot
    assert "residuals" in stdout and "model:" in stdout
    # the shipped default is this very model (learned from the same files)
    assert ErrorModel.load(MODELS / "berlin.toml").source_hashes() == m.source_hashes()


def test_calibrate_bad_input(tmp_path):
    res = run_cli("calibrate", "--out", str(tmp_path / "m.toml"))
    assert res.returncode == 2 and "at least one source" in res.stderr
    res = run_cli(
        "calibrate", "--smartloc", str(tmp_path / "none.txt"), "--truth", str(TRUTH), "--out", "x.toml"
    )
    assert res.returncode == 2 and "does not exist" in res.stderr
    res = run_cli("calibrate", "--truth", str(TRUTH), "--smartloc", str(INPUT), "--out", "x.toml")
    assert res.returncode == 2 and "before any --obs or --smartloc" in res.stderr
    (tmp_path / "m.toml").write_text("")
    res = run_cli(
        "calibrate", "--smartloc", str(INPUT), "--truth", str(TRUTH), "--out", str(tmp_path / "m.toml")
    )
    assert res.returncode == 2 and "--force" in res.stderr


@pytest.mark.realdata
def test_eval_refuses_a_model_learned_from_the_data_it_evaluates(berlin_model, tmp_path):
    path, _ = berlin_model
    args = [
        "eval",
        "--smartloc",
        str(INPUT),
        "--truth",
        str(TRUTH),
        "--no-map",
        "--q",
        "0",
        "--duration",
        "4",
    ]
    res = run_cli(*args, "--error-model", str(path), "--out", str(tmp_path / "a"), "--quiet")
    assert res.returncode == 2 and "learned from" in res.stderr and INPUT.name in res.stderr
    assert not (tmp_path / "a").exists()
    res = run_cli(*args, "--out", str(tmp_path / "b"), "--quiet")  # the shipped default is Berlin's too
    assert res.returncode == 2 and "learned from" in res.stderr
    # allowed, and then marked loudly
    res = run_cli(
        *args, "--error-model", str(path), "--allow-self-eval", "--out", str(tmp_path / "c"), "--quiet"
    )
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert s["self_evaluation"] is True and s["error_model"]["sources"]
    assert "SELF-EVALUATION" in (tmp_path / "c" / "report.md").read_text()


@pytest.mark.realdata
def test_a_short_berlin_run_holds_the_truth_with_a_model_learned_in_hong_kong(tmp_path):
    """A minute of the Berlin drive, GPS + GLONASS with a clock each, the shipped model learned
    on the Hong Kong drive (not on this data): the fixes without a map (each from the drive's region,
    q from the binomial rule) hold the true position at 1 − r within the binomial bound."""
    assert "hong-kong" in shipped_models()
    out = tmp_path / "b60"
    res = run_cli(
        "eval", "--smartloc", str(INPUT), "--truth", str(TRUTH), "--no-map", "--q", "0", "--duration", "60",
        "--error-model", "hong-kong", "--out", str(out), "--quiet",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    s = json.loads((out / "summary.json").read_text())
    p = s["positioner_q0"]
    n = round(p["fix_availability"] * p["epochs"])
    # 285 epochs at 5 Hz; a fix for about a fifth (seen: 60): the others have too few satellites with
    # a bound at p = 0.01 (the Hong Kong drive has few residuals above 40 dB-Hz) for two clocks
    assert p["epochs"] >= 280 and n >= 40, p
    assert p["fix_misses"] <= misses_allowed(n, p["risk"]), f"{p['fix_misses']} misses of {n}"
    assert s["self_evaluation"] is False and "COM3_190428_124409.obs" in s["error_model"]["describe"]
    assert "Error model: `hong-kong.toml`" in (out / "report.md").read_text()


def test_replay_records_a_smartloc_drive_as_a_scenario(tmp_path):
    """``setloc replay --smartloc``: the drive's epochs (GPS + GLONASS), its own odometry and the truth,
    in data order, as the simulator's streams."""
    from shared.protocol import keys
    from sim_feeder.record import read_recording

    rec = tmp_path / "b.mcap"
    res = run_cli("replay", "--smartloc", str(INPUT), "--truth", str(TRUTH), "--duration", "10",
                  "--offline", "--record", str(rec))  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "odometry bounds" in res.stdout and "recorded" in res.stdout
    streams: dict[str, list] = {}
    last = -1.0
    for t, key, msg in read_recording(rec):
        streams.setdefault(keys.parse(key)[1], []).append(msg)
        assert t >= last
        last = t
    assert {"gnss/epoch", "odom", "truth"} <= set(streams)
    assert len(streams["gnss/epoch"]) == len(streams["odom"]) >= 45  # 5 Hz for 10 s
    assert {s.prn[0] for e in streams["gnss/epoch"] for s in e.sats} == {"G", "R"}
    res = run_cli("replay", "--smartloc", str(INPUT), "--offline", "--record", str(rec))
    assert res.returncode == 2 and "--truth" in res.stderr
