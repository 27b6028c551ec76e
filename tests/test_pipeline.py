"""The one pipeline (shared.estimators.pipeline): the horizon's live schedule offline — a round per
fix, fixes that arrive during a round wait and only the newest starts one, results reach the
predictor their latency later — the typed Run, and the integrity rules shared by monitor and report.
The replay of a recorded live run is tested with the live stack (tests/test_stack_e2e.py)."""

from __future__ import annotations

import dataclasses

import numpy as np

from shared.estimators.horizon import RobustConfig
from shared.estimators.pipeline import Latency, Run, SmhfPipeline
from shared.estimators.predictor import protection_levels
from shared.integrity.monitor import (
    REGIONS,
    IntegrityMonitor,
    MonitorConfig,
    stanford_counts,
    stanford_region,
)
from shared.protocol.messages import PoseDomain, Truth
from sim_feeder.receiver import ReceiverRun


def rounds_of(run, fixes, cfg: RobustConfig, latency: Latency):
    """(stream, message) of the pipeline over the run, and the pipeline."""
    pipe = SmhfPipeline(run.drivable_map(), run.odometry_bounds(), cfg, latency=latency)
    pipe.horizon.warm_up()
    return list(pipe.stream(run.events(), fixes)), pipe


def test_simulated_and_real_runs_are_runs(offline_run):
    run, _ = offline_run("paris-short")
    assert isinstance(run, Run)
    fields = {f.name: [] for f in dataclasses.fields(ReceiverRun)}
    assert isinstance(ReceiverRun(**fields), Run)


def test_late_rounds_reach_the_predictor_late_and_pending_fixes_wait(offline_run):
    """A round that takes 1.2 s of data (more than two GNSS periods): its result comes after the
    poses of those 1.2 s; the fixes that arrived meanwhile are offered together and only the newest
    starts the next round (the others are counted as skipped)."""
    run, fixes = offline_run("paris-short")
    cfg = RobustConfig(q=1, budget_s=0.1)
    out, pipe = rounds_of(run, fixes, cfg, Latency(fix_s=0.0, round_s=1.2))
    last_pose_t = -np.inf
    robust = []
    for name, msg in out:
        if name == "pose":
            last_pose_t = msg.t
        elif name == "pose/robust":
            assert isinstance(msg, PoseDomain)
            if msg.t + 1.2 <= run.odometry[-1].t:  # (the last round's result comes after the run)
                assert last_pose_t >= msg.t + 1.2 - 0.05 - 1e-9, "a round reached the predictor too early"
            robust.append(msg)
    counts = pipe.horizon.counters.counts
    assert len(robust) > 10
    assert counts["rounds_skipped"] >= len(robust), counts  # ~2 fixes arrive during each round
    offered = sum(v for k, v in counts.items() if k.startswith("fix_"))
    assert offered == len(fixes), "a fix was never offered to the horizon"
    starts = np.array([p.t for p in robust])
    # (a round starts at the last odometry sample before its predecessor ended: up to 50 ms earlier;
    # one whose predecessor ends after the run's last sample starts after the run, at that sample's
    # time: with rounds cut under load its fixes make a round due there, seen 0.3 s after the one before)
    during = starts[:-1] + 1.2 <= run.odometry[-1].t
    gaps = np.diff(starts)[during]
    assert np.all(gaps >= 1.2 - 0.05 - 1e-9), ("a round started while another ran", starts)
    # every non-empty result reached the predictor for a past time (1.2 s late) and was caught up,
    # but the first (it starts the state) and the last (it comes after the run's last sample)
    pc = pipe.predictor.counts
    # and every pose was judged by the monitor, against the truth of its time
    integ = [m for n, m in out if n == "integrity"]
    poses = [m for n, m in out if n == "pose"]
    assert [i.t for i in integ] == [p.t for p in poses]
    judged = [i for i in integ if i.truth_inside is not None]
    assert len(judged) > 0.3 * len(poses) and all(i.truth_inside for i in judged)
    assert pc["catch_ups"] + pc["emptied"] == sum(p.boxes.shape[0] > 0 for p in robust) - 2, pc


def test_a_round_per_fix_or_per_stated_spacing(offline_run):
    run, fixes = offline_run("paris-short")
    every, _ = rounds_of(run, fixes, RobustConfig(q=1, budget_s=0.05), Latency(0.0, 0.0))
    spaced, _ = rounds_of(run, fixes, RobustConfig(q=1, budget_s=0.05, round_every_s=2.0), Latency(0.0, 0.0))
    per_fix = [m for n, m in every if n == "pose/robust"]
    per_2s = [m for n, m in spaced if n == "pose/robust"]
    usable = sum(f.status in ("ok", "timeout") for f in fixes)
    assert len(per_fix) >= 0.6 * usable  # a round for (nearly) every fix once the horizon is full
    # with no latency a round starts at the time of the fix that started it
    fix_times = {round(f.t, 6) for f in fixes}
    assert all(round(p.t, 6) in fix_times for p in per_fix)
    gaps = np.diff([p.t for p in per_2s])  # each at the time of the fix that started it
    assert gaps.size and np.all(gaps >= 2.0 - 1e-6) and np.median(gaps) < 3.0
    assert len(per_2s) < 0.35 * len(per_fix)


def test_stanford_regions_one_definition():
    """The monitor's per-epoch rule and the report's counts agree on every epoch, and misleading
    information is HPE > HPL whatever the alert limit."""
    rng = np.random.default_rng(3)
    hpe, hpl = rng.uniform(0, 20, 2000), rng.uniform(0, 20, 2000)
    al = 10.0
    counts = stanford_counts(hpe, hpl, al)
    per_epoch = [stanford_region(e, p, al) for e, p in zip(hpe, hpl, strict=True)]
    for region in REGIONS:
        assert counts[region] == per_epoch.count(region), region
    assert sum(counts[r] for r in REGIONS) == hpe.size
    assert counts["misleading_information"] == int(np.sum(hpe > hpl))
    assert stanford_region(12.0, 11.0, 10.0) == "unavailable_misleading"
    assert stanford_region(5.0, 4.0, 10.0) == "misleading"
    assert stanford_region(11.0, 4.0, 10.0) == "hazardously_misleading"
    assert stanford_region(3.0, 4.0, 10.0) == "nominal"
    assert stanford_region(3.0, 14.0, 10.0) == "unavailable"


def test_the_monitor_counts_as_the_report_does():
    """Poses judged by the integrity monitor (the live service's core) fall in the regions the
    report's counts give for the same errors and protection levels."""
    rng = np.random.default_rng(5)
    monitor = IntegrityMonitor(MonitorConfig(alert_limit_m=10.0))
    hpe, hpl = [], []
    for k in range(300):
        t = 0.05 * k
        half = rng.uniform(1.0, 12.0)  # the domain's half-width: HPL ≈ half·√2
        off = rng.uniform(-15.0, 15.0, 2)  # the truth's offset from the point estimate
        boxes = np.array([[[-half, half], [-half, half], [-0.1, 0.1]]])
        pose = PoseDomain(
            t=t, source="predictor", mode="robust", boxes=boxes.reshape(-1, 6), hull=boxes.reshape(-1),
            point=[0.0, 0.0, 0.0], pl=protection_levels(boxes, np.zeros(3)), R=1e-3,
        )  # fmt: skip
        monitor.on_truth(Truth(t=t, e=off[0], n=off[1], u=0.0, heading=0.0, speed=0.0))
        msg = monitor.judge(pose)
        assert msg.truth_inside == bool(np.all(np.abs(off) <= half))
        hpe.append(float(np.hypot(*off)))
        hpl.append(pose.pl.horizontal)
    expected = stanford_counts(np.array(hpe), np.array(hpl), 10.0)
    for name in (*REGIONS, "misleading_information"):
        assert monitor.counts[name] == expected[name], name
    assert monitor.counts["poses"] == 300 and monitor.counts["truth_outside"] > 0
