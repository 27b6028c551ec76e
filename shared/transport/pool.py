"""The SIVIA worker pool as seen from the horizon: a :data:`~shared.estimators.horizon.Solver` over
Zenoh (§VII-B).

One round: a short in-process SIVIA splits the initial domain into a frontier of chunks (the boxes
left after a few contractions, so that the chunks hold the work evenly); the chunks are grouped
into jobs, and one thread per live worker pulls the next job, sends it to its worker with what is
left of the deadline and collects the partial subpaving. Whatever misses the deadline comes back
whole: a job never sent, a worker that answers garbage, freezes or dies mid-round (Zenoh ends its
query at once with no reply). A failed job goes back to the queue, so that a live worker can take
it; the failed worker is not used again in this round and is counted lost. A worker that answers
a job unprocessed (its map still loading, or the job stale behind another) or with an error (a map
it cannot fetch, a job it rejects) is not lost, only left out of the round. Jobs nobody took are
solved in this process with what is left of the deadline. The union of every returned box is the
round's subpaving: coarser where work was lost, never wrong. With no live worker, or a budget too
short for a job's round trip (twice the reply margin), the round is solved in this process.

A worker that gave no reply (dead, frozen, or cut off by the network while its liveliness token
outlives the link's lease) is *suspended*: later rounds do not wait for it. A probe thread asks each
suspended worker's status queryable every ``probe_period_s``; the first answer (or its token
coming back after it vanished) puts it back into the pool.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from shared.estimators.horizon import HorizonProblem, LocalSolver, RoundResult
from shared.intervals import interval as iv
from shared.protocol import keys
from shared.protocol.messages import MAX_BOXES, SiviaResult
from shared.transport.bus import Bus, BusError, QueryTimeout

Array = np.ndarray
log = logging.getLogger("setloc.pool")
WORKER_TOKENS = keys.alive(keys.POOL, "sivia_worker", "x").rsplit("/", 1)[0] + "/*"


class WorkerPool:
    """Solve horizon rounds on the live SIVIA workers, in this process when there is none.

    ``chunks_per_worker`` jobs per live worker balance the load (a worker that finishes early takes
    the next job); ``reply_margin_s`` of each job's time is kept for the reply to travel back.
    """

    def __init__(
        self,
        bus: Bus,
        vehicle: str,
        local: LocalSolver,
        *,
        chunks_per_worker: int = 8,
        reply_margin_s: float = 0.03,
        max_workers: int = 64,
        probe_period_s: float = 0.5,
    ) -> None:
        self.bus, self.vehicle, self.local = bus, keys.check_vehicle(vehicle), local
        self.chunks_per_worker = chunks_per_worker
        self.reply_margin_s = reply_margin_s
        self.max_workers = max_workers
        self._live: set[str] = set()
        self._suspended: set[str] = set()
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.probe_period_s = probe_period_s
        self._seq = itertools.count()
        self._executor = ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="pool")
        self.counts = {
            "rounds": 0,
            "local_rounds": 0,
            "jobs": 0,
            "jobs_failed": 0,
            "workers_lost": 0,
            "workers_suspended": 0,
            "workers_resumed": 0,
        }
        bus.watch(WORKER_TOKENS, self._on_token)
        for key in bus.alive(WORKER_TOKENS, timeout=0.5):  # the watch's history comes asynchronously
            self._on_token(key, True)
        self._prober = threading.Thread(target=self._probe, name="pool-probe", daemon=True)
        self._prober.start()

    def _on_token(self, key: str, alive: bool) -> None:
        worker = key.rsplit("/", 1)[-1]
        with self._lock:
            known = worker in self._live
            if alive:
                self._live.add(worker)
            else:
                self._live.discard(worker)
            if known != alive:  # a worker that left and came back starts afresh
                self._suspended.discard(worker)
        if known != alive:
            log.info("worker %s %s", worker, "joined" if alive else "left")

    @property
    def workers(self) -> list[str]:
        """The live workers a round may use (suspended ones left out)."""
        with self._lock:
            return sorted(self._live - self._suspended)

    @property
    def suspended(self) -> list[str]:
        with self._lock:
            return sorted(self._suspended)

    def _suspend(self, workers: set[str]) -> None:
        with self._lock:
            new = (workers & self._live) - self._suspended
            self._suspended |= new
            self.counts["workers_suspended"] += len(new)
        for w in sorted(new):
            log.warning("worker %s gave no reply: suspended until it answers again", w)

    def _probe(self) -> None:
        """Ask each suspended worker's status queryable; one that answers is used again."""
        while not self._closed.wait(self.probe_period_s):
            for worker in self.suspended:
                key = keys.status(keys.POOL, "sivia_worker", worker)
                try:
                    replies = self.bus.get_raw(key, timeout=max(0.1, self.probe_period_s))
                    answered = any(ok for _, _, ok in replies)  # not a timeout's error reply
                except Exception:  # a closing session: the loop ends with it
                    answered = False
                if answered and not self._closed.is_set():
                    with self._lock:
                        resumed = worker in self._suspended
                        self._suspended.discard(worker)
                        self.counts["workers_resumed"] += int(resumed)
                    if resumed:
                        log.info("worker %s answers again: back in the pool", worker)

    def close(self) -> None:
        self._closed.set()
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._prober.join(timeout=2.0)

    def __call__(self, problem: HorizonProblem, x0: Array, budget_s: float) -> RoundResult:
        t0 = time.monotonic()
        deadline = t0 + budget_s
        x0 = iv.as_boxes(np.asarray(x0, dtype=float))
        x0 = x0[~iv.box_empty(x0)]
        if not x0.shape[0]:  # nothing to solve: empty, and proven so
            return RoundResult(x0, False, converged=True)
        workers = self.workers[: self.max_workers]
        self.counts["rounds"] += 1
        if not workers or budget_s <= 2.0 * self.reply_margin_s:
            # no worker, or no time for a job's round trip: the whole budget in this process
            self.counts["local_rounds"] += 1
            return self.local(problem, x0, budget_s)
        n_chunks = self.chunks_per_worker * len(workers)
        if problem.method == "slices":  # the chunks are heading slices: nothing to solve first
            done: list[Array] = []
            chunks = problem.split(x0, n_chunks)
            n_pre = n_pre_processed = 0
        else:  # the frontier: a few levels in this process, stopped at about n_chunks boxes
            pre = problem.solve(
                x0, self.local.road, self.local.raster, budget_s=0.25 * budget_s, max_boxes=4 * n_chunks
            )
            done, frontier, n_pre = [pre.solution], pre.pending, pre.n_solution
            n_pre_processed = pre.n_processed
            if frontier.shape[0] == 0:  # solved (or empty) already
                return RoundResult(pre.boxes, pre.timed_out, pre.n_processed, converged=pre.converged)
            order = np.argsort(-iv.box_max_width(frontier / np.asarray(problem.eps)[:, None]))
            frontier = frontier[order]
            n = min(n_chunks, frontier.shape[0])  # interleaved: each job gets large and small boxes alike
            chunks = [frontier[j::n] for j in range(n)]
        n_jobs = len(chunks)
        jobs: queue.SimpleQueue[Array] = queue.SimpleQueue()  # each job's boxes
        for chunk in chunks:
            jobs.put(chunk)
        # a SIVIA job's box cap keeps the union within a message; slices converge to few boxes, and
        # a cap would only merge a converged result (the union is merged below if need be)
        share = MAX_BOXES if problem.method == "slices" else max(16, (self.local.max_boxes - n_pre) // n_jobs)
        results: list[Array] = []
        used: set[str] = set()
        lost: set[str] = set()
        stats = {"processed": n_pre_processed, "timed_out": 0, "pending": 0}
        lock = threading.Lock()

        def run(worker: str) -> None:
            key = keys.sivia_job(self.vehicle, worker)
            while True:
                left = deadline - time.monotonic()
                try:
                    job = jobs.get_nowait()
                except queue.Empty:
                    return
                if left <= self.reply_margin_s:
                    jobs.put(job)
                    return
                job_id = f"{int(problem.t * 1000)}-{next(self._seq)}"
                msg = problem.job(job_id, self.vehicle, job, left - self.reply_margin_s, share)
                msg.deadline = time.time() + left - self.reply_margin_s
                reply: SiviaResult | None = None
                refused = False
                try:
                    replies = self.bus.get(key, SiviaResult, payload=msg, timeout=max(left - 0.01, 0.01))
                    reply = next((r for _, r in replies if r.job_id == job_id), None)
                except QueryTimeout:
                    pass  # no reply in time: lost, as a dead or cut-off worker
                except BusError as err:  # it answered, with an error: alive, only not for this job
                    refused = True
                    log.warning("worker %s refused job %s: %s", worker, job_id, err)
                with lock:
                    self.counts["jobs"] += 1
                    if refused:
                        self.counts["jobs_refused"] = self.counts.get("jobs_refused", 0) + 1
                    elif reply is None:
                        self.counts["jobs_failed"] += 1
                        lost.add(worker)
                    elif reply.status != "solved":
                        self.counts[f"jobs_{reply.status}"] = self.counts.get(f"jobs_{reply.status}", 0) + 1
                    else:
                        used.add(worker)
                        results.append(np.asarray(reply.boxes, dtype=float).reshape(-1, 3, 2))
                        stats["processed"] += reply.n_processed
                        stats["timed_out"] += int(reply.timed_out)
                        stats["pending"] += reply.n_pending
                if reply is None or reply.status != "solved":
                    # failed (lost), or not ready (a map loading, a backlog): another worker may take
                    # the job, or this process at the end; this worker sits the rest of the round out
                    jobs.put(job)
                    return

        futures = [self._executor.submit(run, w) for w in workers]
        for f in futures:
            f.result()
        rest = []
        while True:
            try:
                rest.append(jobs.get_nowait())
            except queue.Empty:
                break
        left_whole = []
        if rest:  # no worker took these: solve them here with what is left of the deadline
            left = deadline - time.monotonic() - self.reply_margin_s  # room for the union after it
            if left > 0.02:
                self.counts["jobs_local"] = self.counts.get("jobs_local", 0) + len(rest)
                res = self.local(problem, np.concatenate(rest), left)
                results.append(res.boxes)
                stats["processed"] += res.n_processed
                stats["timed_out"] += int(res.timed_out)
                stats["pending"] += int(not res.converged)
            else:
                left_whole = rest
        parts = [b for b in (*done, *results, *left_whole) if b.shape[0]]
        boxes = np.concatenate(parts) if parts else np.empty((0, 3, 2))
        boxes = boxes[~iv.box_empty(boxes)]
        boxes = iv.merge_boxes(boxes, MAX_BOXES)  # no more than a message may hold
        with lock:
            self.counts["workers_lost"] += len(lost)
        if lost:
            self._suspend(lost)
        return RoundResult(
            boxes,
            timed_out=bool(left_whole) or stats["timed_out"] > 0,
            n_processed=stats["processed"],
            workers_used=len(used),
            workers_lost=len(lost),
            # every job solved to the end (none left whole, none with boxes pending): what one process
            # with all the time would give, so that the round may decide on it
            converged=not left_whole and stats["pending"] == 0,
        )
