"""Sensor outages and a map fault through the one pipeline (the live schedule offline): a 60 s GNSS
outage (a tunnel, ``paris-tunnel``), a 10 s odometry gap (``paris-odometry-gap``) and a street missing
from the map (``paris-offmap``). During the tunnel the pose
degrades, its domain grows and keeps the truth, the alarms say why, and the rounds resume after it;
across the odometry gap the domain is carried by the vehicle's dynamics alone and keeps the truth.
Each prints its figures."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from shared.estimators.horizon import RobustConfig
from shared.estimators.pipeline import SmhfPipeline
from shared.estimators.positioner import PositionerConfig
from shared.intervals.interval import pose_contains
from sim_feeder.generate import simulate
from sim_feeder.scenario import load_scenario

pytestmark = pytest.mark.soak  # minutes of scenario through the estimators: make test-soak


def run_scenario(name: str):
    """The scenario through the pipeline: the run, the pipeline, its messages by stream."""
    run = simulate(load_scenario(name))
    cfg = RobustConfig()
    pipe = SmhfPipeline(
        run.drivable_map(), run.odometry_bounds(), cfg, positioner=PositionerConfig(risk=cfg.r)
    )
    pipe.warm_up()
    out: dict[str, list] = {}
    for stream, msg in pipe.stream(run.events()):
        out.setdefault(stream, []).append(msg)
    return run, pipe, out


def truth(run, t: float) -> np.ndarray:
    k = round(t * run.scenario.odometry.rate_hz)
    tr = run.track
    assert abs(tr.t[k] - t) < 1e-6
    return np.array([tr.e[k], tr.n[k], tr.psi[k]])


def hull_area(p) -> float:
    h = p.hull.reshape(3, 2)
    return float((h[0, 1] - h[0, 0]) * (h[1, 1] - h[1, 0]))


def test_a_tunnel_degrades_the_pose_which_keeps_the_truth_and_recovers():
    run, _pipe, out = run_scenario("paris-tunnel")
    (a, b) = run.scenario.gnss.outages[0]
    poses, rounds, integrity, fixes = (out[s] for s in ("pose", "pose/robust", "integrity", "fix"))
    assert all(f.status == "insufficient" for f in fixes if a <= f.t < b)
    claimed = [p for p in poses if p.mode != "initializing"]
    assert claimed and all(pose_contains(p.boxes, truth(run, p.t)) for p in claimed), "a miss"
    inside = [p for p in poses if a <= p.t < b]
    modes = [p.mode for p in inside]
    assert modes[0] in ("robust", "predicting") and modes[-1] == "degraded", set(modes)
    assert "robust" not in modes[60:], "a robust mode well into the outage"
    grown = hull_area(inside[-1]) / hull_area(inside[0])
    assert grown > 1.0, grown  # bounded by the streets and the horizon's fixes carried to now
    alarms = set().union(*(set(m.alarms) for m in integrity if a + 5.0 <= m.t < b))
    assert {"no_fix", "robust_stale"} <= alarms, alarms
    # rounds on the horizon's older fixes go on, and say how old their newest fix is
    assert all(r.age_s >= r.t - a - 0.6 for r in rounds if a + 1.0 <= r.t < b), "a round passes for fresh"
    back = min(r.t for r in rounds if r.t >= b and r.age_s < 0.6) - b
    assert back <= 3.0, back
    resumed = min(p.t for p in poses if p.t >= b and p.mode == "robust") - b
    print(
        f"\ntunnel {a:g}–{b:g} s: {len(claimed)} poses with a claim, 0 misses; hull area ×{grown:.1f} over "
        f"the outage (HPL {inside[0].pl.horizontal:.1f} → {inside[-1].pl.horizontal:.1f} m), modes "
        f"{sorted(set(modes))}; first round on a new fix {back:.1f} s after it, robust pose "
        f"{resumed:.1f} s after it"
    )


def test_the_domain_is_carried_across_an_odometry_gap():
    run, pipe, out = run_scenario("paris-odometry-gap")
    (a, b) = run.scenario.odometry.gaps[0]
    poses, rounds, integrity = (out[s] for s in ("pose", "pose/robust", "integrity"))
    assert not any(a <= p.t < b for p in poses), "a pose for a time without odometry"
    assert not any(a <= r.t < b for r in rounds), "a round for a time without odometry"
    before = [p for p in poses if p.t < a][-1]
    after = [p for p in poses if p.t >= b]
    # carried by the dynamics alone: a claim, wider than before the gap, of the same lineage
    assert after[0].mode == "degraded" and after[0].R == before.R and after[0].chain == before.chain
    assert after[0].pl.horizontal > before.pl.horizontal
    claimed = [p for p in poses if p.mode != "initializing"]
    assert all(pose_contains(p.boxes, truth(run, p.t)) for p in claimed), "a miss"
    # the rounds after the gap go on inside the carried domain, from fixes after it
    first = min((r for r in rounds if r.t >= b), key=lambda r: r.t)
    assert min(first.fix_t) >= b and first.chain == before.chain, (first.fix_t, first.chain)
    assert pipe.predictor.counts["gaps_carried"] == 1 and pipe.horizon.core.counts["odometry_gaps"] == 1
    assert pipe.horizon.core.counts["priors_adopted"] >= 1
    alarms = set().union(*(set(m.alarms) for m in integrity if b <= m.t < b + 5.0))
    assert "odometry_gap" in alarms, alarms
    resumed = min(p.t for p in after if p.mode == "robust") - b
    assert resumed <= 40.0, resumed  # ~9.5 s on an idle host; the fixes inside the wide domain cost more
    print(
        f"\nodometry gap {a:g}–{b:g} s: no pose and no round inside it; carried across it (HPL "
        f"{before.pl.horizontal:.1f} → {after[0].pl.horizontal:.1f} m, degraded, R {after[0].R:.0e}); "
        f"robust again {resumed:.1f} s after it (first round on {len(first.fix_t)} fixes, all after "
        f"the gap, lineage kept); {len(claimed)} poses with a claim, 0 misses"
    )


DETECT_S = 8.0  # stated: the alarm off_map comes within this of the truth leaving the map


def test_a_street_missing_from_the_map_is_detected_and_no_pose_claims_its_risk_elsewhere():
    from shared.integrity.risk import misses_allowed

    run, pipe, out = run_scenario("paris-offmap")
    mapped = shapely.union_all([shapely.Polygon(s.outline) for s in run.city.published_segments])
    tr = run.track
    on_map = shapely.contains_xy(mapped.buffer(0.05), tr.e, tr.n)
    k_leave = int(np.argmax(~on_map))
    k_back = k_leave + int(np.argmax(on_map[k_leave:]))
    t_leave, t_back = float(tr.t[k_leave]), float(tr.t[k_back])
    assert 0.0 < t_leave < t_back < tr.t[-1]
    integrity = out["integrity"]
    raised = [m.t for m in integrity if "off_map" in m.alarms]
    assert raised, "no off_map alarm"
    t_alarm = raised[0]
    assert t_leave <= t_alarm <= t_leave + DETECT_S, (t_leave, t_alarm)
    claims = [p for p in out["pose"] if p.mode != "initializing"]
    wrong = [p for p in claims if not pose_contains(p.boxes, truth(run, p.t))]
    assert all(t_leave <= p.t for p in wrong), "a miss before the truth left the map"
    after = [p for p in claims if p.t >= t_alarm]
    late = [p for p in wrong if p.t >= t_alarm]
    allowed = misses_allowed(len(after), max(p.R for p in after))
    assert len(late) <= allowed
    flagged = [p for p in out["pose"] if p.off_map]
    dr = [p for p in flagged if p.mode != "initializing"]  # dead reckoning without the map
    assert dr and all(p.mode == "degraded" and pose_contains(p.boxes, truth(run, p.t)) for p in dr)
    assert all(p.R == 1.0 for p in flagged if p.mode == "initializing")  # no claim: gave up, probation
    back = next(p.t for p in out["pose"] if p.t > flagged[-1].t and p.mode == "robust")
    cleared = next(m.t for m in integrity if m.t > back and "off_map" not in m.alarms)
    print(
        f"\nparis-offmap: the truth leaves the map at {t_leave:.2f} s, is back on it at {t_back:.2f} s; "
        f"off_map raised at {t_alarm:.2f} s ({t_alarm - t_leave:.2f} s later); {len(wrong)} poses "
        f"before it claimed R with the truth outside (the detection delay), {len(late)} after it of "
        f"{len(after)} (allowed {allowed}); dead reckoning without the map for {dr[-1].t - dr[0].t:.1f} s, "
        f"all {len(dr)} domains holding the truth; no claim from {dr[-1].t:.2f} s to {flagged[-1].t:.2f} s "
        f"(gave up, then a probation); robust again at {back:.2f} s, alarm cleared at {cleared:.2f} s; "
        f"predictor {pipe.predictor.counts}"
    )
