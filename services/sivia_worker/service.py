"""The SIVIA pool worker: a queryable ``setloc/*/sivia/job/<worker>`` and a liveliness token
``setloc/pool/alive/sivia_worker/<worker>``.

Each job is a chunk of a horizon round (:class:`~shared.protocol.messages.SiviaJob`): the worker rebuilds the
round's horizon contractor (Alg. 5–6) from the job, runs SIVIA on the chunk within the job's budget
and replies with every box, pending ones included (:class:`~shared.protocol.messages.SiviaResult`). The map
of a job is fetched by id (``setloc/map/<id>``) on a thread of its own the first time it is seen,
with its road contractor and raster, and kept; until it is ready, and for a job that waited past
its deadline, the chunk goes back whole at once (``status``), so a worker never falls behind its
queue. Jobs are solved one at a time; the kernels run on ``threads`` threads (1 by default: a pool
scales by processes).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict

import numba
import numpy as np
from pydantic import Field

from shared.estimators.horizon import HorizonProblem
from shared.map.drivable import DrivableMap, MapError
from shared.map.pose_road import pose_road
from shared.map.raster import RoadRaster
from shared.map.road import RoadContractor
from shared.protocol import keys
from shared.protocol.messages import MAX_BOXES, SiviaJob, SiviaResult, decode, encode
from shared.transport.bus import QueryRejected, Request
from shared.transport.map_source import fetch_map
from shared.transport.service import Service, ServiceConfig


class SiviaWorkerConfig(ServiceConfig):
    threads: int = Field(1, ge=1, le=64)
    map_timeout_s: float = Field(5.0, gt=0.0)
    maps_cached: int = Field(4, ge=1)
    map_retry_s: float = Field(30.0, gt=0.0)


class SiviaWorker(Service):
    """A SIVIA worker of the pool: solves horizon-round chunks within their deadline."""

    name = "sivia_worker"
    role = "worker"
    config_model = SiviaWorkerConfig
    pool = True

    def setup(self) -> None:
        cfg: SiviaWorkerConfig = self.config  # type: ignore[assignment]
        self.maps: OrderedDict[tuple[str, float | None], tuple[RoadContractor, RoadRaster | None]] = (
            OrderedDict()
        )
        self.maps_lock = threading.Lock()
        self.loading: set[tuple[str, float | None]] = set()
        self.map_errors: dict[tuple[str, float | None], tuple[float, str]] = {}
        self.bus.queryable(keys.sivia_job_queryable(cfg.instance), self._on_job)

    def warm_up(self) -> None:
        """Run one whole job (through the codec, on a one-facet map) before going alive, so that no
        real job pays for a compilation."""
        from shared.estimators.horizon_contractor import warm_up

        warm_up()
        tiny = DrivableMap(
            "warm-up", np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]), np.array([[0, 1, 2]])
        )
        road, raster = pose_road(tiny, 1.0)
        odo = np.column_stack([np.arange(21) * 0.05, np.ones(21), np.zeros(21)])
        fixes = np.array([[[0.0, 3.0], [0.0, 3.0]], [[0.5, 3.5], [0.0, 3.0]]])
        problem = HorizonProblem(
            1.0,
            odo,
            {"dv_rel": 0.01, "dv_abs": 0.03, "dw": 0.004},
            np.array([0.0, 1.0]),
            fixes,
            1,
            np.array([0.5, 0.5, 0.1]),
            raster_cell=1.0,
        )
        x0 = np.array([[[0.0, 5.0], [0.0, 5.0], [-3.2, 3.2]]])
        job = decode(encode(problem.job("warm-up", "warm-up", x0, 1.0, 100)), SiviaJob)
        HorizonProblem.from_job(job).solve(np.asarray(job.boxes).reshape(-1, 3, 2), road, raster, 1.0, 100)

    def _road(
        self, map_id: str | None, cell: float | None
    ) -> tuple[RoadContractor | None, RoadRaster | None] | None:
        """The road contractor (and raster) of a map, kept by id (LRU); None while it is loading.

        A map not seen before is fetched and prepared on a thread of its own, so that no job waits
        for it; a map that could not be fetched is an error for ``map_retry_s``, then tried again.
        """
        if map_id is None:
            return None, None
        key = (map_id, cell)
        with self.maps_lock:
            if key in self.maps:
                self.maps.move_to_end(key)
                return self.maps[key]
            failed = self.map_errors.get(key)
            if failed is not None and time.monotonic() - failed[0] < self.config.map_retry_s:
                raise QueryRejected(failed[1])
            if key not in self.loading:
                self.loading.add(key)
                threading.Thread(target=self._load, args=(key,), name=f"map-{map_id}", daemon=True).start()
        return None

    def _load(self, key: tuple[str, float | None]) -> None:
        cfg: SiviaWorkerConfig = self.config  # type: ignore[assignment]
        map_id, cell = key
        t0 = time.perf_counter()
        try:
            dmap = fetch_map(self.bus, map_id, cfg.map_timeout_s)
            road, raster = pose_road(dmap, cell)
            road.warm_up()
        except (MapError, ValueError) as err:
            self.counters.inc("map_errors")
            self.log.error("map %s: %s", map_id, err)
            with self.maps_lock:
                self.map_errors[key] = (time.monotonic(), str(err))
                self.loading.discard(key)
            return
        ready = time.perf_counter() - t0
        self.log.info("map %s: %d facets, ready in %.2f s", map_id, len(dmap.faces), ready)
        with self.maps_lock:
            self.maps[key] = (road, raster)
            self.map_errors.pop(key, None)
            self.loading.discard(key)
            while len(self.maps) > cfg.maps_cached:
                self.maps.popitem(last=False)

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

        def whole(status: str) -> SiviaResult:
            self.counters.inc(f"jobs_{status}")
            return SiviaResult(
                t=job.t, job_id=job.job_id, worker=self.config.instance, boxes=job.boxes, status=status
            )

        if job.deadline is not None and time.time() >= job.deadline:
            return whole("stale")  # it waited behind another job past its deadline
        try:
            problem = HorizonProblem.from_job(job)
            maps = self._road(job.map_id, job.raster_cell)
            if maps is None:
                return whole("map_loading")
            road, raster = maps
            left = job.budget_s - (time.perf_counter() - t0)
            if job.deadline is not None:
                left = min(left, job.deadline - time.time())
            if left <= 0.0:
                return whole("stale")
            boxes = np.asarray(job.boxes, dtype=float).reshape(-1, 3, 2)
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
