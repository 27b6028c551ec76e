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
from shared.integrity.metrics import radius_in_box, radius_in_ellipse
from shared.integrity.risk import misses_allowed
from shared.protocol.messages import Odometry
from shared.protocol.runlog import RunLogError, RunWriter, read_run, write_info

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
        (["--measurement-risk", "0.01,x"], "several (p1,p2,…)"),
        (["--measurement-risk", "0.01,1.5"], "probabilities in (0, 1)"),
        (["--fault-bias", "10", "5"], "--fault-bias START DURATION METRES [PRN]"),
        (["--fault-bias", "10", "x", "250"], "numbers, not 10 x 250"),
        (["--fault-bias", "10", "5", "250", "gps12"], "prn"),
        (["--fault-outage", "10", "0"], "duration_s"),
        (
            ["--scenario", "paris-short", "--duration", "20", "--fault-outage", "30", "5"],
            "no epoch of the run",
        ),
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


@pytest.mark.slow
@pytest.mark.timing  # (its two estimators at once take both cores)
def test_paris_loop_offline_table_one(tmp_path):
    """The paper's comparison on paris-loop: every SMHF variant consistent at its risk R (misses
    within the binomial bound), available at every epoch after initialization, its rounds on their
    schedule, its errors within its confidence radius; the CPF tighter, and inconsistent."""
    out = tmp_path / "paris-loop"
    # rounds every 6 s keep the suite short (the default: a round per fix). Table I is the algorithm's,
    # not the machine's: budgets no round or fix reaches, latencies stated (an idle run's, as live), so
    # that the figures are the same under any load (what less compute costs: bench/budget.py)
    every = 6.0
    # (its foxglove.mcap, 34 s here, is left out: tests/test_foxglove.py checks one of a shorter eval)
    evaluate(
        EvalSettings(
            "paris-loop",
            out,
            qs=[0, 1],
            cpf=True,
            round_every_s=every,
            budget_s=5.0,
            fix_budget_s=5.0,
            round_latency_s=0.2,
            fix_latency_s=0.05,
            foxglove=False,
        ),
        False,
    )
    summary = write_report(out)
    assert not (out / "foxglove.mcap").exists()  # foxglove=False is honoured
    saved = json.loads((out / "summary.json").read_text())
    assert saved["scenario"] == "paris-loop" and saved["duration_s"] > 800
    # a pose for every odometry sample (20 Hz) from every estimator (seen: 847.65 s, 16954 samples)
    assert saved["epochs"] == round(20 * saved["duration_s"]) + 1
    print()
    for name in ("smhf_q0", "smhf_q1", "cpf"):
        f = saved[name]
        print(
            f"{name}: HPE mean {f['hpe_mean_m']:.2f} median {f['hpe_median_m']:.2f} p95 {f['hpe_p95_m']:.2f} "
            f"max {f['hpe_max_m']:.2f} m; consistency {100 * f['consistency']:.2f} % "
            f"({f['misses']} misses of {f['epochs']}); availability {100 * f['availability']:.2f} %; "
            f"radius p95 {f['conf_radius_p95_m']:.2f} m; from epoch {f['epochs_before_start']}"
        )
        assert f["epochs"] + f["epochs_before_start"] == saved["epochs"], name
        assert f["epochs_before_start"] < 20 * 40, f"{name} started after 40 s"
        assert 0 < f["hpe_median_m"] <= f["hpe_p95_m"] <= f["hpe_max_m"], name
        assert f["hpe_mean_m"] <= f["hpe_max_m"], name
    # the SMHF (seen, q = 0 / 1: HPE mean 1.00 / 0.99 m, p95 2.3 / 2.2 m, max 5.6 / 6.3 m; radius p95
    # 16.2 / 16.7 m; no miss)
    for name in ("smhf_q0", "smhf_q1"):
        f = saved[name]
        assert f["stated_risk"] == pytest.approx(1e-3), name
        assert f["availability"] == 1.0, f"{name} lost its domain after initialization"
        assert f["misses"] <= misses_allowed(f["epochs"], f["stated_risk"]), f"{name} misses exceed R"
        assert f["consistency"] >= 1 - f["stated_risk"] - f["miss_rate_upper99"]
        # the truth in every domain makes every error at most its radius, so in mean and percentile too
        if f["misses"] == 0:
            assert f["hpe_p95_m"] <= f["conf_radius_p95_m"] and f["hpe_mean_m"] <= f["conf_radius_mean_m"]
        assert f["hpe_mean_m"] < 2.0 and f["hpe_p95_m"] < 5.0 and f["hpe_max_m"] < 15.0, name
        assert f["rounds_timed_out"] == 0, f"{name}: a round cut by a budget meant to be out of reach"
        assert f["conf_radius_p95_m"] < 25.0, name
        # a round at most every `every` s of data once started, each on a fix: nearly as many as fit
        running_s = saved["duration_s"] - f["epochs_before_start"] / 20
        most = running_s / every + 2 + f["rounds_empty"]  # an empty round gives no domain: it may come first
        assert 0.9 * running_s / every <= f["robust_rounds"] <= most, name
    # the CPF, seeded (seen: consistency 80.8 %, 3190 misses, 95 allowed; HPE mean 2.5 m; radius p95
    # 6.8 m): its k·σ ellipse, tighter than the SMHF's domain, misses the truth far more often than
    # its stated risk allows (the paper found 59 % consistency)
    cpf = saved["cpf"]
    assert 0.5 < cpf["consistency"] < 0.95 and cpf["misses"] > cpf["misses_allowed_at_risk"]
    assert cpf["availability"] > 0.99 and cpf["hpe_mean_m"] < 4.0 and cpf["hpe_median_m"] < 3.0
    assert cpf["conf_radius_p95_m"] < min(saved[q]["conf_radius_p95_m"] for q in ("smhf_q0", "smhf_q1"))
    # the positioner (seen: a domain at 71 % of 1696 epochs, 1 miss, width 14.8 m)
    pos = saved["positioner"]
    with_domain = round(pos["fix_availability"] * pos["epochs"])
    assert abs(pos["epochs"] - 2 * saved["duration_s"]) <= 1 and 0.5 < pos["fix_availability"] < 1.0
    assert pos["fix_misses"] <= misses_allowed(with_domain, pos["risk"]), "positioner misses exceed r"
    assert 2.0 < pos["fix_box_width_median_m"] < 30.0
    report = (out / "report.md").read_text()
    assert "Table I" in report and "SMHF (q=0)" in report and "CPF" in report
    assert len(summary["figures"]) == 12
    for png in summary["figures"]:
        assert (out / png).read_bytes()[:8] == PNG, png
        assert f"]({png})" in report


def test_a_point_estimate_is_judged_against_the_wls_on_the_epochs_the_wls_has_an_answer():
    """``hpe_on_epochs_of``: at each WLS answer, the estimate in force (the latest at most 0.1 s
    before; the receiver's clock 3 ms off the odometry's, as on the Hong Kong drive); WLS epochs
    without one, or where it had no domain, left out."""
    from deploy.report import hpe_on_epochs_of
    from shared.integrity.metrics import Series

    def make(name, t, hpe):
        n = len(t)
        z, b = np.zeros(n), np.zeros(n, bool)
        return Series(name, np.array(t), z, b, b, np.array(hpe), np.zeros((n, 2)), np.zeros((n, 2)),
                      np.zeros((n, 2)), b, z, z, z)  # fmt: skip

    smhf = make("smhf_q1", [1.0000000001, 1.1, 2.0, 3.0, 4.0], [5.0, 100.0, 7.0, np.nan, 9.0])
    wls = make("wls", [1.003, 2.003, 3.003, 5.003], [4.0, 6.0, 8.0, 1.0])
    got = hpe_on_epochs_of(smhf, wls)
    assert got == {"same_epochs": 2, "hpe_median_same_epochs_m": 6.0, "wls_hpe_median_same_epochs_m": 5.0}
    none = hpe_on_epochs_of(smhf, make("wls", [7.0], [1.0]))
    assert none["same_epochs"] == 0 and none["hpe_median_same_epochs_m"] is None
