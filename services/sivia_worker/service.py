"""The SIVIA pool worker: a queryable ``setloc/*/sivia/job/<worker>`` and a liveliness token
``setloc/pool/alive/sivia_worker/<worker>``.

Each job is a chunk of a horizon round (:class:`~shared.messages.SiviaJob`): the worker rebuilds the
round's horizon contractor (Alg. 5–6) from the job, fetches the job's map by id once and caches it
(with its road contractor), runs SIVIA on the chunk within the job's budget and replies with every
box, pending ones included (:class:`~shared.messages.SiviaResult`). Jobs are solved one at a time;
the kernels run on ``threads`` threads (1 by default: a pool scales by processes).
"""

from __future__ import annotations

import time
from collections import OrderedDict

import numba
import numpy as np
from pydantic import Field

from shared import keys
from shared.bus import QueryRejected, Request
from shared.drivable import DrivableMap, MapError
from shared.map_source import fetch_map
from shared.messages import MAX_BOXES, SiviaJob, SiviaResult
from shared.raster import RoadRaster
from shared.road import RoadContractor
from shared.robust import HorizonProblem
from shared.service import Service, ServiceConfig


class SiviaWorkerConfig(ServiceConfig):
    threads: int = Field(1, ge=1, le=64)
    map_timeout_s: float = Field(5.0, gt=0.0)
    maps_cached: int = Field(4, ge=1)


class SiviaWorker(Service):
    """A SIVIA worker of the pool: solves horizon-round chunks within their deadline."""

    name = "sivia_worker"
    config_model = SiviaWorkerConfig
    pool = True

    def setup(self) -> None:
        cfg: SiviaWorkerConfig = self.config  # type: ignore[assignment]
        self.maps: OrderedDict[tuple[str, float | None], tuple[RoadContractor, RoadRaster | None]] = (
            OrderedDict()
        )
        self.bus.queryable(keys.sivia_job_queryable(cfg.instance), self._on_job)

    def warm_up(self) -> None:
        """Compile every kernel a job runs (the road ones on a one-facet map) before going alive."""
        from shared.horizon import warm_up

        warm_up()
        tiny = DrivableMap(
            "warm-up", np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]), np.array([[0, 1, 2]])
        )
        RoadContractor(tiny, dims=(0, 1), planar=True).warm_up()
        RoadRaster.from_map(tiny, 1.0).warm_up()

    def _road(
        self, map_id: str | None, cell: float | None
    ) -> tuple[RoadContractor | None, RoadRaster | None]:
        """The road contractor (and raster) of a map, fetched by id once and kept (LRU)."""
        if map_id is None:
            return None, None
        cfg: SiviaWorkerConfig = self.config  # type: ignore[assignment]
        key = (map_id, cell)
        if key not in self.maps:
            t0 = time.perf_counter()
            try:
                dmap = fetch_map(self.bus, map_id, cfg.map_timeout_s)
            except MapError as err:
                self.counters.inc("map_errors")
                raise QueryRejected(str(err)) from None
            road = RoadContractor(dmap, dims=(0, 1), planar=True)
            road.warm_up()
            raster = RoadRaster.from_map(dmap, cell) if cell else None
            self.maps[key] = (road, raster)
            self.log.info(
                "map %s: %d facets, ready in %.2f s", map_id, len(dmap.faces), time.perf_counter() - t0
            )
            while len(self.maps) > cfg.maps_cached:
                self.maps.popitem(last=False)
        self.maps.move_to_end(key)
        return self.maps[key]

    def _on_job(self, req: Request) -> SiviaResult:
        t0 = time.perf_counter()
        # numba's thread count is per calling thread: set it on the one that runs the jobs
        numba.set_num_threads(min(self.config.threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
        self.counters.inc("in")
        job = req.decode(SiviaJob)  # a MessageError is counted and answered by the bus
        scope, _ = keys.parse(req.key)
        if scope != job.vehicle:
            self.counters.inc("jobs_rejected")
            raise QueryRejected(f"job {job.job_id} is for {job.vehicle!r} but came on {req.key}")
        try:
            problem = HorizonProblem.from_job(job)
            road, raster = self._road(job.map_id, job.raster_cell)
            left = job.budget_s - (time.perf_counter() - t0)
            boxes = np.asarray(job.boxes, dtype=float).reshape(-1, 3, 2)
            if left <= 0.0:  # the map took the whole budget: the chunk goes back whole
                self.counters.inc("jobs_unprocessed")
                return SiviaResult(
                    t=job.t, job_id=job.job_id, worker=self.config.instance, boxes=job.boxes, timed_out=True
                )
            max_boxes = max(min(job.max_boxes, MAX_BOXES), boxes.shape[0])
            sp = problem.solve(boxes, road, raster, budget_s=left, max_boxes=max_boxes)
        except ValueError as err:  # an inconsistent job (fix times outside the odometry, q ≥ o, ...)
            self.counters.inc("jobs_rejected")
            raise QueryRejected(f"job {job.job_id}: {err}") from None
        elapsed = time.perf_counter() - t0
        self.counters.inc("out")
        self.counters.inc("jobs_timed_out" if sp.timed_out else "jobs_done")
        self.counters.timing("job", elapsed)
        return SiviaResult(
            t=job.t,
            job_id=job.job_id,
            worker=self.config.instance,
            boxes=sp.boxes.reshape(-1, 6),
            n_processed=sp.n_processed,
            n_pending=sp.n_pending,
            timed_out=sp.timed_out,
            compute_ms=elapsed * 1e3,
        )
