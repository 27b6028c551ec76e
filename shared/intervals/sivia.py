"""SIVIA, outer approximation only (PAPER Alg. 2), batched, largest box first, with budgets.

The pending boxes are processed in chunks, the largest first (by width relative to ε), so that a run
stopped early has explored the solution set evenly (§VII-B). Each chunk is contracted at once; empty
boxes are dropped, boxes narrower than ε in every component become solution boxes, the others are
bisected. A wall-clock budget and a box budget may stop the run: the result then holds the solution
boxes **and every pending box**, so a stopped SIVIA is coarser, never wrong, and it says so.
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from shared.intervals import interval as iv
from shared.intervals.contractors import Contractor

Array = np.ndarray
Bisector = Callable[[Array], Array]


class LargestFirst:
    """Bisect each box along its widest component relative to ε (the largest side when ε is scalar)."""

    def __init__(self, eps: Array) -> None:
        self.eps = np.asarray(eps, dtype=float)

    def __call__(self, boxes: Array) -> Array:
        return np.argmax(iv.box_width(boxes) / self.eps, axis=1)


class DimensionFirst:
    """Bisect along ``dim`` while it is wider than ``threshold``, then as ``then`` does.

    The paper's heading-first policy for pose problems (§V-C): ``DimensionFirst(2, …)`` on
    (e, n, ψ) boxes bisects ψ first, so that each contractor call starts from a narrow heading.
    """

    def __init__(self, dim: int, threshold: float, then: Bisector) -> None:
        self.dim, self.threshold, self.then = dim, threshold, then

    def __call__(self, boxes: Array) -> Array:
        dims = self.then(boxes)
        wide = iv.box_width(boxes)[:, self.dim] >= self.threshold
        return np.where(wide, self.dim, dims)


class _Pending:
    """Pending boxes in blocks, served largest first (by the block's largest width relative to ε).

    Blocks keep the per-chunk work proportional to the chunk, not to everything pending: a child
    block is never larger than its parents, so this is largest-box-first at block granularity.
    """

    def __init__(self, eps: Array) -> None:
        self.eps = eps
        self.heap: list[tuple[float, int, Array]] = []
        self.size = 0
        self._seq = 0

    def push(self, boxes: Array) -> None:
        if boxes.shape[0] == 0:
            return
        key = float((iv.box_width(boxes) / self.eps).max())
        heapq.heappush(self.heap, (-key, self._seq, boxes))
        self._seq += 1
        self.size += boxes.shape[0]

    def pop_largest(self, n: int) -> Array:
        taken: list[Array] = []
        got = 0
        while self.heap and got < n:
            key, seq, block = heapq.heappop(self.heap)
            need = n - got
            if block.shape[0] > need:
                heapq.heappush(self.heap, (key, seq, block[need:]))
                block = block[:need]
            taken.append(block)
            got += block.shape[0]
        self.size -= got
        return taken[0] if len(taken) == 1 else np.concatenate(taken)

    def drain(self) -> Array:
        blocks = [b for _, _, b in self.heap]
        self.heap, self.size = [], 0
        return np.concatenate(blocks) if blocks else np.empty((0, self.eps.size, 2))


@dataclass
class Subpaving:
    """Result of :func:`sivia`: an outer subpaving of the solution set.

    ``boxes[:n_solution]`` are solution boxes (narrower than ε or proven inside); the remaining
    ``n_pending`` rows are boxes left unprocessed when a budget stopped the run. Their union contains
    every solution in the initial domain.
    """

    boxes: Array
    n_solution: int
    n_pending: int
    n_processed: int
    stopped_by: Literal["done", "time", "boxes"]
    elapsed_s: float
    eps: Array = field(repr=False)

    @property
    def timed_out(self) -> bool:
        """True when a budget (time or boxes) stopped the run before ε was reached everywhere."""
        return self.stopped_by != "done"

    @property
    def converged(self) -> bool:
        """No box left pending: every box is a solution (narrower than ε, or proven inside), whether
        or not the result was merged afterwards. A converged result is what any longer budget would
        return; only then may its emptiness (or not) decide anything."""
        return self.n_pending == 0

    @property
    def empty(self) -> bool:
        return self.boxes.shape[0] == 0

    @property
    def hull(self) -> Array | None:
        """Hull ``(d, 2)`` of all boxes, None when the subpaving is empty."""
        return iv.box_hull(self.boxes) if not self.empty else None

    @property
    def volume(self) -> float:
        return float(iv.box_volume(self.boxes).sum()) if not self.empty else 0.0

    @property
    def solution(self) -> Array:
        return self.boxes[: self.n_solution]

    @property
    def pending(self) -> Array:
        return self.boxes[self.n_solution :]


def sivia(
    x0: Array,
    contractor: Contractor,
    eps: float | Array,
    *,
    bisector: Bisector | None = None,
    ratio: float = 0.5,
    time_budget_s: float | None = None,
    max_boxes: int | None = None,
    inside: Callable[[Array], Array] | None = None,
    chunk: int = 4096,
    max_steps: int | None = None,
) -> Subpaving:
    """Outer approximation of ``{x ∈ [x0] : constraints}`` (Alg. 2), batched and largest box first.

    ``x0`` is one box ``(d, 2)`` or several ``(k, d, 2)``; ``eps`` a width, scalar or per component;
    ``bisector`` chooses the component to split (default :class:`LargestFirst`), at
    ``lo + ratio·width``; ``inside(boxes)`` may flag boxes proven to lie inside the solution set
    (Alg. 2, line 5), which are kept without contraction. ``time_budget_s`` and ``max_boxes`` (the
    most boxes the result may hold) stop the run early, keeping every pending box; so does
    ``max_steps``, a budget in contractor calls (the same cut on every machine, for tests).
    """
    t0 = time.perf_counter()
    pending = iv.as_boxes(x0).copy()
    d = pending.shape[1]
    eps_a = np.broadcast_to(np.asarray(eps, dtype=float), (d,)).copy()
    if (eps_a <= 0).any():
        raise ValueError("eps must be > 0")
    if not 0.0 < ratio < 1.0:
        raise ValueError("ratio must be in (0, 1)")
    bisector = bisector or LargestFirst(eps_a)
    queue = _Pending(eps_a)
    queue.push(pending[~iv.box_empty(pending)])
    solutions: list[Array] = []
    n_sol = 0
    processed = 0
    stopped: Literal["done", "time", "boxes"] = "done"
    per_box_s = 0.0
    while queue.size:
        size = chunk
        if max_steps is not None and max_steps <= 0:
            stopped = "time"
            break
        if max_steps is not None:
            max_steps -= 1
        if time_budget_s is not None:
            left = time_budget_s - (time.perf_counter() - t0)
            if left <= 0.0:
                stopped = "time"
                break
            if per_box_s > 0.0:  # keep one chunk well inside what is left of the budget
                size = int(min(chunk, max(16, 0.25 * left / per_box_s)))
        if max_boxes is not None:
            room = max_boxes - n_sol - queue.size
            if room <= 0:
                stopped = "boxes"
                break
            size = min(size, room)
        batch = queue.pop_largest(size)
        tc = time.perf_counter()
        if inside is not None:
            ins = np.asarray(inside(batch), dtype=bool)
            if ins.any():
                solutions.append(batch[ins])
                n_sol += int(ins.sum())
                batch = batch[~ins]
        out = contractor(batch)
        processed += batch.shape[0]
        out = out[~iv.box_empty(out)]
        small = (iv.box_width(out) < eps_a).all(axis=1)
        if small.any():
            solutions.append(out[small])
            n_sol += int(small.sum())
        big = out[~small]
        if big.shape[0]:
            left_h, right_h = iv.bisect(big, bisector(big), ratio)
            queue.push(np.concatenate([left_h, right_h]))
        if batch.shape[0]:
            per_box_s = (time.perf_counter() - tc) / batch.shape[0]
    pending = queue.drain()
    parts = [*solutions, pending] if pending.shape[0] else solutions
    boxes = np.concatenate(parts) if parts else np.empty((0, d, 2))
    return Subpaving(
        boxes=boxes,
        n_solution=n_sol,
        n_pending=int(pending.shape[0]),
        n_processed=processed,
        stopped_by=stopped,
        elapsed_s=time.perf_counter() - t0,
        eps=eps_a,
    )
