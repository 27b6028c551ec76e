"""``setloc eval --live-run DIR``: a recorded live run replayed through the pipeline, and compared.

The live run's own odometry and fixes (as its recorder received them) go through
:class:`~shared.estimators.pipeline.SmhfPipeline` — the horizon's schedule and the predictor — each
fix arriving at the data time of the last odometry sample recorded before it, as it reached the
live horizon. The replay's rounds are written to ``<out>/smhf_q<q>.msgpack`` beside the live run's
truth, so that ``setloc report`` judges them; ``agreement.json`` compares each live robust round's
inputs (the fixes its horizon held, ``fix_t``) with the replay round started by the same newest fix.
The fixes the live positioner solved inside a pose carry that pose's lineage: the replay translates
it to its own lineage of the same rounds (:class:`Lineages`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from shared.estimators.horizon import RobustConfig
from shared.estimators.pipeline import Event, Latency, SmhfPipeline
from shared.protocol import keys
from shared.protocol.messages import Fix, Odometry, PoseDomain
from shared.protocol.runlog import RunLog, RunLogError, RunWriter, read_run, write_info
from shared.transport.map_source import scenario_provider

AGREEMENT = "agreement.json"


def live_events(run: RunLog, vehicle: str) -> tuple[list[Event], int]:
    """The recorded odometry and fixes in the order the recorder received them, each fix at the data
    time of the last odometry sample before it; and the number of fixes recorded before any odometry
    (no time to place them at: left out, and counted)."""
    odom, fix = keys.stream(vehicle, "odom"), keys.stream(vehicle, "fix")
    events: list[Event] = []
    now, early = -np.inf, 0
    for _tw, key, msg in run.records:
        if key == odom and isinstance(msg, Odometry):
            now = msg.t
            events.append((msg.t, "odom", msg))
        elif key == fix and isinstance(msg, Fix):
            if now == -np.inf:
                early += 1
            else:
                events.append((now, "fix", msg))
    return events, early


def newest(p: PoseDomain) -> float:
    """The newest fix a round saw (held, or dropped by it): what matches a live round to a replayed one."""
    return max(p.fix_t + p.dropped_t)


class Lineages:
    """The live lineages as the replay's: a fix the live positioner solved inside a pose of live
    lineage L counts, in the replay, for the replay's lineage of the round started by the same newest
    fix as L's rounds. (Lineages are named by the time their first round ran: a live round cut by its
    budget may start a new one where the replay's finished round goes on; without the translation
    every later fix of that lineage would be foreign to the replay, and its rounds would wait.)"""

    def __init__(self, live: list[PoseDomain]) -> None:
        self.live: dict[float, set[float]] = {}
        for p in live:
            if p.fix_t and p.chain is not None:
                self.live.setdefault(newest(p), set()).add(p.chain)
        self.to_replay: dict[float, float] = {}

    def on_replay_round(self, pose: PoseDomain) -> None:
        if pose.fix_t and pose.chain is not None:
            for chain in self.live.get(newest(pose), ()):
                self.to_replay[chain] = pose.chain

    def fix(self, fix: Fix) -> Fix:
        chain = self.to_replay.get(fix.chain) if fix.prior and fix.chain is not None else None
        return fix if chain is None else fix.model_copy(update={"chain": chain})

    def events(self, events: list[Event]) -> Iterator[Event]:
        """The events, each fix's lineage translated when it is taken (by then the replay rounds that
        name it have run)."""
        for t, name, msg in events:
            yield (t, name, self.fix(msg)) if isinstance(msg, Fix) else (t, name, msg)


def compare(live: list[PoseDomain], replay: list[PoseDomain]) -> dict[str, Any]:
    """Each live round against the replay round started by the same newest fix: matched, identical
    buffers (the same fix times), start-time differences."""
    by_newest = {newest(p): p for p in replay if p.fix_t}
    rounds = [p for p in live if p.fix_t]
    matched = [(p, by_newest[newest(p)]) for p in rounds if newest(p) in by_newest]
    same = [a for a, b in matched if a.fix_t == b.fix_t]
    dt = np.array([abs(a.t - b.t) for a, b in matched]) if matched else np.zeros(0)
    return {
        "live_rounds": len(rounds),
        "replay_rounds": sum(bool(p.fix_t) for p in replay),
        "matched": len(matched),
        "same_buffer": len(same),
        "same_buffer_share": len(same) / len(matched) if matched else 0.0,
        "matched_share": len(matched) / len(rounds) if rounds else 0.0,
        "start_dt_median_s": float(np.median(dt)) if dt.size else None,
        "start_dt_max_s": float(dt.max()) if dt.size else None,
        "first_differences": [
            {"t": a.t, "live": a.fix_t, "replay": b.fix_t} for a, b in matched if a.fix_t != b.fix_t
        ][:5],
    }


def replay_live(live_dir: Path, out: Path, round_latency_s: float | None = None) -> dict[str, Any]:
    """Replay the live run in ``live_dir`` into ``out``; the agreement figures (also in
    ``agreement.json``)."""
    run = read_run(live_dir, streams={"odom", "fix", "pose/robust", "truth"})
    vehicle = run.info.get("vehicle", "car1")
    scenario = run.info.get("scenario")
    if not scenario:
        raise RunLogError(f"{live_dir}: its run.json names no scenario (the map and odometry bounds)")
    live = [m for _, m in run.stream("pose/robust") if isinstance(m, PoseDomain)]
    if not live:
        raise RunLogError(f"{live_dir}: the run has no robust round to replay")
    q = next((p.q for p in live if p.q is not None), RobustConfig().q)
    budget = run.info.get("budget_s", RobustConfig().budget_s)
    provider = scenario_provider()
    cfg = RobustConfig(q=q, o=max(p.o or 0 for p in live) or RobustConfig().o, budget_s=budget)
    pipe = SmhfPipeline(
        provider.drivable_map(scenario),
        provider.odometry_bounds(scenario),
        cfg,
        latency=Latency(fix_s=0.0, round_s=round_latency_s),
    )
    pipe.warm_up()
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.msgpack"):
        old.unlink()
    events, early = live_events(run, vehicle)
    replay: list[PoseDomain] = []
    lineages = Lineages(live)
    with RunWriter(out / f"smhf_q{q}.msgpack") as w:
        for name, msg in pipe.stream(lineages.events(events)):
            if name == "fix":
                continue
            if name == "pose/robust":
                assert isinstance(msg, PoseDomain)
                replay.append(msg)
                lineages.on_replay_round(msg)
            w.write(keys.stream(vehicle, name), msg)
        for _, fix in run.stream("fix"):
            w.write(keys.stream(vehicle, "fix"), fix)
    with RunWriter(out / "truth.msgpack") as w:
        for _, tr in run.stream("truth"):
            w.write(keys.stream(vehicle, "truth"), tr)
    figures = {
        **compare(live, replay),
        "fixes_before_odometry": early,
        # the replay runs the stack's default R and budget (a recording does not say the live ones):
        # fixes made at another risk are counted here
        "risk_mismatches": pipe.horizon.counters.counts.get("alarm_risk_mismatch", 0),
    }
    write_info(
        out,
        kind="offline",
        scenario=scenario,
        vehicle=vehicle,
        replay_of=str(live_dir),
        created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        estimators=[f"smhf_q{q}"],
        budget_s=budget,
        settings={"q": [q], "o": cfg.o, "budget_s": budget, "round_latency_s": round_latency_s},
    )
    (out / AGREEMENT).write_text(json.dumps(figures, indent=2) + "\n")
    return figures
