"""Evaluation runs and the report (§VII-C, Table I, Figs. 16–24): ``setloc eval`` on paris-loop for
SMHF q = 0, q = 1 and the CPF; the SMHF consistency bound; the report's files; the run-log format
and the confidence-radius geometry."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy.evaluate import EvalSettings, evaluate
from deploy.report import ReportError, write_report
from shared.messages import Odometry
from shared.metrics import radius_in_box, radius_in_ellipse
from shared.risk import misses_allowed
from shared.runlog import RunLogError, RunWriter, read_run, write_info

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


def test_confidence_radius_along_the_error_vector():
    hull = np.array([[-2.0, 4.0], [-1.0, 3.0]])
    p = np.zeros(2)
    assert radius_in_box(p, hull, np.array([1.0, 0.0])) == pytest.approx(4.0)
    assert radius_in_box(p, hull, np.array([0.0, -1.0])) == pytest.approx(1.0)
    u = np.array([1.0, 1.0]) / math.sqrt(2)
    assert radius_in_box(p, hull, u) == pytest.approx(3.0 * math.sqrt(2))  # leaves through n = 3
    cov = np.diag([4.0, 1.0])
    assert radius_in_ellipse(cov, 3.0, np.array([1.0, 0.0])) == pytest.approx(6.0)
    assert radius_in_ellipse(cov, 3.0, np.array([0.0, 1.0])) == pytest.approx(3.0)


def test_run_log_round_trip_and_damage_is_counted(tmp_path):
    with RunWriter(tmp_path / "a.msgpack") as w:
        for k in range(5):
            w.write("setloc/car1/odom", Odometry(t=0.05 * k, speed=1.0, yaw_rate=0.0))
        w.write_payload("setloc/car1/odom", b"\x81\xa1x\x01", 1.0)  # valid msgpack, not an Odometry
    with (tmp_path / "a.msgpack").open("ab") as fh:
        fh.write(b"\x93\xcb")  # a truncated record
    write_info(tmp_path, kind="offline", vehicle="car1")
    run = read_run(tmp_path)
    assert len(run.stream("odom")) == 5
    assert run.skipped == 2 and run.first_skip
    with pytest.raises(RunLogError, match="no run log"):
        read_run(_empty(tmp_path))
    with pytest.raises(ReportError, match="truth"):
        write_report(tmp_path)


def _empty(tmp_path: Path) -> Path:
    d = tmp_path / "empty"
    d.mkdir()
    return d


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenario", "nowhere"], "nowhere"),
        (["--jobs", "-1"], "must be 0 or more"),
        (["--particles", "3"], "particles"),
        (["--q", "0,x"], "integers separated by commas"),
        (["--budget", "0"], "positive"),
    ],
)
def test_eval_rejects_bad_input(tmp_path, args, message):
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "eval", *args, "--out", str(tmp_path / "r")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert not (tmp_path / "r").exists()


def test_eval_never_overwrites_a_recording(tmp_path):
    rec = tmp_path / "rec"
    write_info(rec, kind="realtime", vehicle="car1")
    (rec / "bus.msgpack").write_bytes(b"kept")
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "eval", "--scenario", "paris-short", "--out", str(rec)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "choose another --out" in out.stderr
    assert (rec / "bus.msgpack").read_bytes() == b"kept"


def test_paris_loop_offline_table_one(tmp_path):
    """The paper's comparison on paris-loop: every SMHF variant consistent at its risk R (misses
    within the binomial bound) and available at every epoch after initialization; the CPF measured."""
    out = tmp_path / "paris-loop"
    # rounds every 6 s at a 0.2 s budget keep the suite short; the defaults are 2 s and 0.4 s
    evaluate(EvalSettings("paris-loop", out, qs=[0, 1], cpf=True, round_every_s=6.0, budget_s=0.2), False)
    summary = write_report(out)
    saved = json.loads((out / "summary.json").read_text())
    assert saved["scenario"] == "paris-loop" and saved["epochs"] > 16000 and saved["duration_s"] > 800
    print()
    for name in ("smhf_q0", "smhf_q1", "cpf"):
        f = saved[name]
        for key in (
            "hpe_mean_m",
            "hpe_median_m",
            "hpe_p95_m",
            "hpe_max_m",
            "consistency",
            "availability",
            "conf_radius_p95_m",
        ):
            assert isinstance(f[key], float), (name, key)
        print(
            f"{name}: HPE mean {f['hpe_mean_m']:.2f} median {f['hpe_median_m']:.2f} p95 {f['hpe_p95_m']:.2f} "
            f"max {f['hpe_max_m']:.2f} m; consistency {100 * f['consistency']:.2f} % "
            f"({f['misses']} misses of {f['epochs']}); availability {100 * f['availability']:.2f} %; "
            f"radius p95 {f['conf_radius_p95_m']:.2f} m"
        )
    for name in ("smhf_q0", "smhf_q1"):
        f = saved[name]
        assert f["availability"] == 1.0, f"{name} lost its domain after initialization"
        assert f["misses"] <= misses_allowed(f["epochs"], f["stated_risk"]), f"{name} misses exceed R"
        assert f["consistency"] >= 1 - f["stated_risk"] - f["miss_rate_upper99"]
        assert f["robust_rounds"] > 120
    assert 0.0 < saved["cpf"]["consistency"] < 1.0  # measured (the paper found 59 %)
    pos = saved["positioner"]
    assert 0.3 < pos["fix_availability"] < 1.0 and pos["fix_containment"] > 0.98
    assert pos["fix_box_width_median_m"] > 0
    report = (out / "report.md").read_text()
    assert "Table I" in report and "SMHF (q=0)" in report and "CPF" in report
    assert len(summary["figures"]) == 12
    for png in summary["figures"]:
        assert (out / png).read_bytes()[:8] == PNG, png
        assert f"]({png})" in report
