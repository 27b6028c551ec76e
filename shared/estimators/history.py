"""Data history of the robust pose estimator (PAPER §V-A, Fig. 8): the position buffer and the odometry
buffer it keeps alive.

Position buffer filling follows a spatial criterion, so that heading stays observable after a long
stop and position errors are less correlated:

1. a new box that meets the last buffered box is not added;
2. unless it is included in the last box and does not meet the penultimate one: then it replaces the
   last box (a smaller, more informative box must not be locked out by a large one);
3. or it is an independent fix (solved without the pose prior) and the last one is not, and it does
   not meet the penultimate one: then it replaces the last box too (a fix solved inside a pose
   domain counts only for that domain's lineage; an independent one counts for every round).

Intersections are tested on boxes scaled about their centres by the ``density`` ratio (2 in the
paper): a larger ratio spaces the stored positions further apart; and at least ``spacing`` metres
wide, so that fixes too sharp for the ratio to space them still lie that far apart: reflections
depend on where the antenna is (the same facade, the same error), and two fixes of one reflected
satellite a metre apart are one error counted twice, which the q-relaxation and Eq. 12 take for two
independent ones. The buffer holds at most ``o``
boxes, the oldest leaving first. Records carry their data time: a fix that arrives late is placed by
its time, under the same rules against its neighbours in time.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Array = np.ndarray
Action = Literal["appended", "replaced", "skipped", "inserted", "too_old"]


@dataclass(frozen=True)
class PositionRecord:
    """A buffered position: data time ``t``, its (e, n) box ``(2, 2)``, and whether it was solved
    inside a pose prior, of which lineage (``chain``)."""

    t: float
    box: Array
    prior: bool = False
    chain: float | None = None

    def counts_for(self, chain: float | None) -> bool:
        """Whether the fix is evidence in a round of lineage ``chain`` (None: a round from the fixes
        alone, which only independent fixes may start)."""
        return not self.prior or (chain is not None and self.chain == chain)


def _scaled(box: Array, ratio: float, spacing: float = 0.0) -> Array:
    c = 0.5 * (box[:, 0] + box[:, 1])
    h = np.maximum(0.5 * (box[:, 1] - box[:, 0]) * ratio, 0.5 * spacing)
    return np.stack([c - h, c + h], axis=-1)


def _meet(a: Array, b: Array) -> bool:
    return bool(((a[:, 0] <= b[:, 1]) & (b[:, 0] <= a[:, 1])).all())


def _inside(a: Array, b: Array) -> bool:
    return bool(((b[:, 0] <= a[:, 0]) & (a[:, 1] <= b[:, 1])).all())


@dataclass
class PositionBuffer:
    """At most ``o`` position boxes, filled by the spatial policy of §V-A (see the module docstring)."""

    o: int = 10
    density: float = 2.0
    spacing: float = 0.0
    records: list[PositionRecord] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.o < 1 or self.density <= 0 or self.spacing < 0:
            raise ValueError("need o >= 1, density > 0 and spacing >= 0")

    def __len__(self) -> int:
        return len(self.records)

    @property
    def times(self) -> Array:
        return np.array([r.t for r in self.records])

    @property
    def boxes(self) -> Array:
        """(n, 2, 2) boxes in time order."""
        return np.array([r.box for r in self.records]).reshape(-1, 2, 2)

    def _meets(self, a: PositionRecord, b: PositionRecord) -> bool:
        return _meet(_scaled(a.box, self.density, self.spacing), _scaled(b.box, self.density, self.spacing))

    def add(self, t: float, box: Array, prior: bool = False, chain: float | None = None) -> Action:
        """Offer one position box of data time ``t`` (solved inside a pose prior of lineage ``chain``
        when ``prior``); says what the buffer did with it."""
        rec = PositionRecord(float(t), np.asarray(box, dtype=float).reshape(2, 2).copy(), prior, chain)
        recs = self.records
        if not recs or rec.t > recs[-1].t:
            return self._add_newest(rec)
        if len(recs) >= self.o and rec.t < recs[0].t:
            return "too_old"
        i = bisect.bisect_left([r.t for r in recs], rec.t)
        if i < len(recs) and recs[i].t == rec.t:
            return "skipped"  # the same epoch twice
        before = recs[i - 1] if i > 0 else None
        after = recs[i] if i < len(recs) else None
        if (before is not None and self._meets(rec, before)) or (
            after is not None and self._meets(rec, after)
        ):
            return "skipped"
        recs.insert(i, rec)
        self._trim()
        return "inserted"

    def _add_newest(self, rec: PositionRecord) -> Action:
        recs = self.records
        if recs and self._meets(rec, recs[-1]):
            penultimate = recs[-2] if len(recs) >= 2 else None
            better = _inside(rec.box, recs[-1].box) or (recs[-1].prior and not rec.prior)
            if better and (penultimate is None or not self._meets(rec, penultimate)):
                recs[-1] = rec
                return "replaced"
            return "skipped"
        recs.append(rec)
        self._trim()
        return "appended"

    def _trim(self) -> None:
        while len(self.records) > self.o:
            self.records.pop(0)


@dataclass
class OdometryBuffer:
    """Odometry samples (t, speed, yaw rate) in time order, pruned to what the position buffer needs."""

    samples: list[tuple[float, float, float]] = field(default_factory=list)

    def add(self, t: float, speed: float, yaw_rate: float) -> bool:
        """Append a sample; a sample not newer than the last one is refused (False)."""
        if self.samples and t <= self.samples[-1][0]:
            return False
        self.samples.append((float(t), float(speed), float(yaw_rate)))
        return True

    def prune(self, t_min: float) -> None:
        """Drop samples no longer needed: keep the last one at or before ``t_min`` and all after it."""
        times = [s[0] for s in self.samples]
        i = bisect.bisect_right(times, t_min) - 1
        if i > 0:
            del self.samples[:i]

    def array(self) -> Array:
        """(n, 3) samples: t, speed, yaw rate."""
        return np.array(self.samples, dtype=float).reshape(-1, 3)
