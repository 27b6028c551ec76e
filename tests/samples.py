"""One valid example of every message type, for round-trip tests."""

from __future__ import annotations

import numpy as np

from shared.protocol.messages import (
    Fix,
    GnssEpoch,
    Integrity,
    MapData,
    Odometry,
    PoseDomain,
    ProtectionLevels,
    RoadMatch,
    RoadSegment,
    Satellite,
    ServiceStatus,
    SiviaJob,
    SiviaResult,
    Truth,
)


def boxes(k: int, d: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = rng.normal(0.0, 100.0, (k, d))
    hi = lo + rng.uniform(0.0, 5.0, (k, d))
    return np.stack([lo, hi], axis=-1).reshape(k, 2 * d)


def samples() -> dict[str, object]:
    pl = ProtectionLevels(horizontal=4.5, along=3.0, cross=2.0, heading=0.05)
    return {
        "gnss/epoch": GnssEpoch(
            t=100.5,
            sats=[
                Satellite(prn=f"G{i:02d}", pos=[1.0e7 * i, -2.0e7, 1.5e7], rho=2.2e7 + i, sigma=3.0, cn0=42.0)
                for i in range(1, 8)
            ],
        ),
        "odom": Odometry(t=100.55, speed=8.2, yaw_rate=-0.03),
        "truth": Truth(t=100.55, e=12.3, n=-40.1, u=1.5, heading=0.7, speed=8.2),
        "fix": Fix(
            t=100.5,
            status="ok",
            n_sats=3,
            prns=["G01", "G02", "G05"],
            risk=1e-4,
            hull=boxes(1, 3)[0],
            boxes=boxes(30, 2),
            compute_ms=12.5,
        ),
        "pose/robust": PoseDomain(
            t=100.0,
            source="horizon",
            mode="robust",
            boxes=boxes(64, 3),
            hull=boxes(1, 3, 1)[0],
            point=[1.0, 2.0, 0.5],
            pl=pl,
            R=1e-3,
            compute_ms=320.0,
            timed_out=True,
            o=10,
            q=1,
            workers_used=2,
            workers_lost=1,
        ),
        "pose": PoseDomain(
            t=100.55,
            source="predictor",
            mode="predicting",
            boxes=boxes(64, 3, 2),
            hull=boxes(1, 3, 3)[0],
            point=[1.0, 2.0, 0.5],
            pl=pl,
            R=1e-3,
            age_s=0.55,
        ),
        "cpf/pose": PoseDomain(t=100.55, source="cpf", mode="predicting", boxes=boxes(1, 3, 4), R=1e-3),
        "integrity": Integrity(
            t=100.55,
            R=1e-3,
            pl=pl,
            alert_limit=10.0,
            available=True,
            stale=False,
            alarms=["worker lost"],
            counters={"nominal": 10, "misleading": 0},
            true_error=1.2,
            truth_inside=True,
        ),
        "sivia_job": SiviaJob(
            t=100.0,
            job_id="r12-c3",
            vehicle="a",
            budget_s=0.4,
            eps=[0.5, 0.5, 0.035],
            max_boxes=20000,
            q=1,
            boxes=boxes(4, 3),
            fix_t=np.linspace(85.0, 99.0, 10),
            fixes=boxes(10, 2),
            odom=np.column_stack([np.linspace(85, 100, 301), np.full(301, 8.0), np.zeros(301)]),
            bounds={"dv_rel": 0.02, "dv_abs": 0.05, "dw": 0.005},
            map_id="m0123",
        ),
        "sivia_result": SiviaResult(
            t=100.0,
            job_id="r12-c3",
            worker="w1",
            boxes=boxes(12, 3),
            n_processed=40,
            n_pending=2,
            timed_out=True,
            compute_ms=400.0,
        ),
        "map": MapData(
            t=0.0,
            map_id="m0123",
            origin=[48.84, 2.39, 35.0],
            drivable_ply=b"ply\n\x00\x01",
            buildings_ply=b"",
            roads=[
                RoadSegment(
                    id="w12.0",
                    name="Goss Street",
                    lanes=2,
                    oneway=True,
                    width_m=6.0,
                    centre=[[0.0, 0.0], [10.0, 0.0]],
                    outline=[[0.0, -3.0], [10.0, -3.0], [10.0, 3.0], [0.0, 3.0], [0.0, -3.0]],
                )
            ],
        ),
        "road": RoadMatch(
            t=100.55,
            mode="robust",
            R=1e-3,
            segments=["w12.0", "w13.1"],
            names=["Goss Street", ""],
            lanes=[2, 1],
        ),
        "status": ServiceStatus(
            t=1.0,
            service="horizon",
            instance="0",
            vehicle="a",
            pid=42,
            uptime_s=3.0,
            counters={"in": 1, "out": 2},
            drops={"PoseDomain on x": 1},
            proc_ms={"round_p50": 200.0},
        ),
    }
