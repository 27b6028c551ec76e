"""Tightly coupled GPS – 3D map positioning (PAPER §IV, Alg. 4, §VI-A): one position domain per epoch.

The estimator is a small state machine with explicit inputs, driven by the positioner service, by
``setloc eval`` offline and by tests alike:

- ``on_pose(pose)``: remembers the latest pose domain, the prior of the next epochs;
- ``on_epoch(epoch, budget_s)``: returns a :class:`shared.protocol.messages.Fix`.

For each epoch: satellites under the C/N0 mask are dropped; each pseudorange interval is
``ρ ± α·σ`` with α from Eq. (6) for the position risk ``r`` and the epoch's satellite count ``m``;
SIVIA on (e, n, u, b) contracts with C_road_gps — every pseudorange (Eq. 2, forward-backward) then
the road (Alg. 3) — iterated to a fixpoint, within a time budget.

Prior box: (e, n) from the latest pose domain inflated by ``speed_max`` × its age, else the map's
bounds; u from the map. The receiver clock bias b is propagated from the last fix with a bounded
drift (``clock_drift_max_mps`` × elapsed time, plus a margin): cheap and tight, and it lets two
satellites fix the position on a known road. When that prior yields no solution (a wrong previous
fix, a clock jump), the epoch is solved again with b bounded from the pseudoranges alone (each
``ρᵢ − |x − sᵢ|`` over the prior box), so a bad clock prior can cost time but never a wrong
``inconsistent``.

Real receivers: the state holds one receiver clock per system in view, (e, n, u, b_G, b_R, …): the
second clock is the first plus the inter-system bias, an interval state like the first (propagated
from the last fix with its own drift bound where the clock prior is on). With a learned
:class:`shared.gnss.error_model.ErrorModel` the pseudorange intervals are the model's asymmetric
bounds ``[ρ − upper, ρ − lower]`` at the per-measurement risk ``p`` (``measurement_risk``; None: the
largest of the model's that leaves enough satellites), and ``q`` (the pseudoranges tolerated wrong)
scales with the satellites: the smallest q whose binomial tail ``Pr(Binomial(m, p) > q)`` is ≤ the
fix's risk ``r`` (:func:`choose_risk`). That tail assumes independent errors; reflections off one
facade are not, which the evaluation measures. Boxes are then tested with the clocks eliminated
(:class:`~shared.gnss.pseudorange_kernel.QRelaxedClockTest`), the clocks are not narrowed from the
last fix (a real receiver's drift is not known), and a solution cut by the pose prior is solved
again in the whole region, so that the fix does not merely confirm the predicted pose.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.gnss.error_model import ErrorModel, debiased_epoch
from shared.gnss.pseudorange import epoch_least_squares
from shared.gnss.pseudorange_kernel import PseudorangeKernel, QRelaxedClockTest
from shared.gnss.range_rate import epoch_rates
from shared.integrity.risk import pose_risk, position_risk_for, pseudorange_alpha
from shared.intervals import interval as iv
from shared.intervals.contractors import Chain, Contractor, Fixpoint, QRelax
from shared.intervals.sivia import sivia
from shared.map.drivable import DrivableMap
from shared.map.road import RoadContractor
from shared.protocol.messages import Fix, GnssEpoch, PoseDomain

Array = np.ndarray


class PositionerConfig(BaseModel):
    """Settings of the tightly coupled positioner."""

    model_config = ConfigDict(extra="forbid")

    risk: float = Field(default_factory=lambda: position_risk_for(1e-3, 10, 1), gt=0.0, lt=1.0)
    cn0_mask: float = 35.0
    eps: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 2.0)  # e, n, u, b (m)
    budget_s: float = Field(0.3, gt=0.0)
    max_boxes: int = Field(4000, ge=16, le=20000)
    min_sats_without_prior: int = 3
    min_sats_with_prior: int = 2
    min_sats_without_map: int = 4  # (e, n, u, b): four unknowns and no surface to stand on
    q: int = Field(0, ge=0)  # pseudoranges that may be wrong (q-relaxed intersection, Alg. 5 over Eq. 2)
    speed_max: float = 20.0  # m/s, to inflate a pose prior for its age
    pose_prior_max_age_s: float = 5.0
    clock_drift_max_mps: float = 3.0
    # narrow each clock from the last fix by the drift bound; None: only without an error model (a
    # real receiver's clock may drift at tens of m/s and jump: its bound is not known)
    clock_prior: bool | None = None
    # solve again in the whole region when the solution touches the pose prior's edge (the prior cut
    # it: the fix would confirm the predicted pose); None: only with an error model
    prior_check: bool | None = None
    clock_margin_m: float = 5.0
    fixpoint_ratio: float = 0.05
    clock_per_system: bool = True  # one receiver clock per constellation in view (else one for all)
    # with an error model: the per-measurement risk of its bounds (None: the largest of the model's that
    # fits); 0.01 by default, the largest at which bounds learned on one drive held on another
    measurement_risk: float | None = Field(0.01, gt=0.0, lt=1.0)
    # with an error model: intersect the fixes at each of these per-measurement risks, each at the
    # fix's risk r / k (k of them: Bonferroni, see Positioner._test_at); None: one risk as above
    measurement_risks: tuple[Annotated[float, Field(gt=0.0, lt=1.0)], ...] | None = Field(None, min_length=1)
    q_max: int = Field(8, ge=0)  # with an error model: the most pseudoranges tolerated wrong
    # bisection width of the clocks (None: eps[3], or not bisected with an error model: its test
    # eliminates them)
    clock_eps: float | None = Field(None, gt=0.0)
    # also with a pose prior, solve an epoch with the satellites for it in the whole region (an
    # independent fix, which a restart of the horizon may use and a cut round may hedge with); about
    # ten times the work of a fix in the prior. False: the pose prior whenever there is one (such fixes
    # count only for the pose's lineage); the fixes are independent only when there is no pose
    independent_fixes: bool = False
    #: with an error model that bounds range rates (Doppler): the risk of each epoch's rates with their
    #: bounds (carried in the fix for the horizon's heading: :mod:`shared.gnss.range_rate`); 0: none
    velocity_risk: float = Field(0.0, ge=0.0, lt=1.0)


def choose_risk(m_at: dict[float, int], r: float, need: int, q_max: int) -> tuple[float, int] | None:
    """(p, q) for an epoch under an error model: ``m_at[p]`` satellites have a bound at per-measurement
    risk ``p``; q is the smallest with ``Pr(Binomial(m, p) > q) ≤ r`` (the q-relaxed fix's risk), and
    ``m − q ≥ need`` (``need + 1`` when q > 0: without a redundant satellite every subset of m − q fits
    some position, and the fix is the whole prior). The largest such ``p`` (the narrowest bounds)
    wins; None if none fits."""
    for p in sorted(m_at, reverse=True):
        m = m_at[p]
        for q in range(min(q_max, m - 1) + 1):
            if m - q < need + (q > 0):  # tolerating faults needs a redundant satellite
                break
            if pose_risk(m, q, p) <= r:
                return p, q
    return None


@dataclass
class _Test:
    """One q-relaxed pseudorange test of an epoch: the satellites ``sel`` (indices into the epoch's
    kept satellites), their intervals ``[lo, hi]`` and the number ``q`` that may be wrong."""

    sel: Array
    lo: Array
    hi: Array
    q: int
    p: float | None = None  # the per-measurement risk of the bounds (None: the σ-bounds of Eq. 6)


@dataclass
class _Clock:
    t: float
    lo: float
    hi: float
    chain: float | None = None  # the lineage of the fix it comes from (None: an independent fix)


class Positioner:
    """The positioning core (see the module docstring)."""

    def __init__(
        self,
        drivable: DrivableMap | None,
        config: PositionerConfig | None = None,
        region: Array | None = None,
        error_model: ErrorModel | None = None,
    ) -> None:
        """``drivable``: the map; or None, then ``region`` (3, 2), a box in (e, n, u) known to hold
        the antenna (a static station: its approximate position with a margin), is the prior and
        the problem is the 4D one of (e, n, u, b) with at least ``min_sats_without_map``."""
        if drivable is None and region is None:
            raise ValueError("without a map the positioner needs a region (e, n, u) that holds the antenna")
        self.map = drivable
        self.config = config or PositionerConfig()
        self.region = (
            np.asarray(region, dtype=float).reshape(3, 2) if region is not None else drivable.bounds  # type: ignore[union-attr]
        )
        self.road = RoadContractor(drivable, dims=(0, 1, 2)) if drivable is not None else None
        self.error_model = error_model
        prior = self.config.clock_prior
        self._clock_prior = (error_model is None) if prior is None else prior
        check = self.config.prior_check
        self._prior_check = (error_model is not None) if check is None else check
        self.prior_cut = 0  # epochs solved again without the pose prior (it cut the solution)
        self.pose: PoseDomain | None = None
        self.clock: dict[str, _Clock] = {}
        self.last_q = config.q if config else 0
        self.last_measurement_risk: float | None = None
        self.ls_x: Array | None = None  # the last least-squares position (e, n, u): the next one's start

    def reset(self) -> None:
        """Forget the pose prior, the receiver clocks and the last least-squares position: the data
        clock changed."""
        self.pose = None
        self.clock = {}
        self.ls_x = None

    def warm_up(self) -> None:
        """Compile the kernels (numba caches them on disk) before the first real epoch."""
        if self.road is not None:
            self.road.warm_up()
        from shared.gnss.pseudorange_kernel import warm_up

        warm_up()

    # -- inputs -----------------------------------------------------------------------------------------
    def on_pose(self, pose: PoseDomain) -> None:
        if pose.hull is not None and (self.pose is None or pose.t >= self.pose.t):
            self.pose = pose

    def _prior_en(self, t: float) -> tuple[Array, bool]:
        """(e, n) prior (2, 2) and whether it comes from a pose domain."""
        bounds = self.region
        p = self.pose
        if p is not None and p.hull is not None and 0.0 <= t - p.t <= self.config.pose_prior_max_age_s:
            grow = self.config.speed_max * (t - p.t) + 1.0
            h = p.hull.reshape(3, 2)[:2]
            en = np.stack([iv.down(h[:, 0] - grow), iv.up(h[:, 1] + grow)], axis=-1)
            lo, hi = np.maximum(en[:, 0], bounds[:2, 0]), np.minimum(en[:, 1], bounds[:2, 1])
            if (lo <= hi).all():
                return np.stack([lo, hi], axis=-1), True
        return bounds[:2].copy(), False

    @staticmethod
    def _clock_from_ranges(
        box: Array, sats: Array, rho_lo: Array, rho_hi: Array, q: int = 0
    ) -> tuple[float, float]:
        """Hull of b over the box: b ∈ ∩ᵢ ([ρᵢ] − |[x] − sᵢ|) (interval evaluation of Eq. 2); with
        q, the hull of the b in all but q of them: [(m − q)-th smallest lower bound, (q + 1)-th
        smallest upper bound]."""
        los, his = [], []
        for i in range(sats.shape[0]):
            d2 = (0.0, 0.0)
            for j in range(3):
                s = iv.sqr(*iv.sub(np.array(box[j, 0]), np.array(box[j, 1]), sats[i, j], sats[i, j]))
                d2 = iv.add(*d2, *s)
            dlo, dhi = iv.sqrt(*d2)
            blo, bhi = iv.sub(np.array(rho_lo[i]), np.array(rho_hi[i]), dlo, dhi)
            los.append(float(blo))
            his.append(float(bhi))
        m = len(los)
        return sorted(los)[m - q - 1], sorted(his)[q]

    def _intervals(
        self, used: list, sats: Array, centre: Array, need: int
    ) -> tuple[list, Array, list[_Test]] | None:
        """The satellites kept, their positions and the epoch's pseudorange tests: one test of
        ``ρ ± α·σ`` (Eq. 6) with the configured q, or the error model's bounds at the risk
        :func:`choose_risk` picks, or (``measurement_risks``) one test per risk
        (:meth:`_test_at`). ``need``: the satellites one clock needs; each further system kept
        needs one more. None: too few satellites for the risk."""
        cfg = self.config
        rho = np.array([s.rho for s in used])
        model = self.error_model
        if model is None:
            clocks = len({s.prn[0] for s in used}) if cfg.clock_per_system else 1
            if len(used) < cfg.q + max(need, 1) + clocks - 1:  # q may be wrong: the others must suffice
                return None
            half = pseudorange_alpha(cfg.risk, len(used)) * np.array([s.sigma for s in used])
            self.last_q, self.last_measurement_risk = cfg.q, None
            every = np.arange(len(used))
            return used, sats, [_Test(every, iv.down(rho - half), iv.up(rho + half), cfg.q)]
        d = sats - centre
        el = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
        cn0 = np.array([s.cn0 for s in used])
        systems = [s.prn[0] for s in used]

        def at(p: float, r: float) -> _Test | None:
            return self._test_at(p, r, systems, cn0, el, rho, need)

        if cfg.measurement_risks:  # one test per risk, each at r / k: their intersection
            risks = sorted(set(cfg.measurement_risks), reverse=True)
            tests = [t for p in risks if (t := at(p, cfg.risk / len(risks))) is not None]
        else:  # the narrowest bounds that leave enough satellites
            risks = [cfg.measurement_risk] if cfg.measurement_risk is not None else model.risks
            first = next((t for p in sorted(risks, reverse=True) if (t := at(p, cfg.risk)) is not None), None)
            tests = [first] if first is not None else []
        if not tests:
            return None
        self.last_q, self.last_measurement_risk = tests[0].q, tests[0].p
        kept = np.unique(np.concatenate([t.sel for t in tests]))
        for t in tests:  # indices into the satellites kept by any test
            t.sel = np.searchsorted(kept, t.sel)
        return [used[k] for k in kept], sats[kept], tests

    def _test_at(
        self, p: float, r: float, systems: list, cn0: Array, el: Array, rho: Array, need: int
    ) -> _Test | None:
        """The error model's test at per-measurement risk ``p`` for a fix of risk ``r``: the
        satellites with a bound at p, their intervals, and the q of :func:`choose_risk` (``sel``
        indexes the epoch's satellites). With ``measurement_risks`` (k of them, fixed before any
        data) each test has r / k: the fix, their intersection, misses the truth only if one of
        them does, with probability at most k · r / k = r (the union bound; no independence
        needed); a p for which the epoch has too few satellites is left out (that depends on the
        satellites' bins, not on their errors). None: too few satellites for the risk."""
        cfg, model = self.config, self.error_model
        assert model is not None
        lo, hi = model.bounds(systems, cn0, el, p)
        keep = np.flatnonzero(np.isfinite(lo))
        clocks = len({systems[k] for k in keep}) if cfg.clock_per_system else 1
        choice = choose_risk({p: keep.size}, r, max(need, 1) + max(clocks - 1, 0), cfg.q_max)
        if choice is None:
            return None
        # residual e = ρ − |x − s| − b ∈ [lo, hi]  ⇔  |x − s| + b ∈ [ρ − hi, ρ − lo]
        return _Test(keep, iv.down(rho[keep] - hi[keep]), iv.up(rho[keep] - lo[keep]), choice[1], p)

    def on_epoch(self, epoch: GnssEpoch, budget_s: float | None = None) -> Fix:
        """The position domain of one epoch (never raises on a valid epoch).

        With a recent pose the epoch is solved inside the pose prior, with the clock propagated from
        the last fix of the same lineage: a *conditional* fix (``prior``, ``chain`` = the pose's
        lineage), which the horizon counts only in rounds that descend from that pose — a fix solved
        inside a domain is no evidence for it. Without one (the start, a claim given up), or with
        ``independent_fixes`` and the satellites for it, the epoch is solved in the whole region from
        its own pseudoranges alone (no clock from an earlier fix): an *independent* fix, evidence for
        or against any pose domain."""
        t0 = time.perf_counter()
        cfg = self.config
        budget = cfg.budget_s if budget_s is None else budget_s
        used = [s for s in epoch.sats if s.cn0 >= cfg.cn0_mask]
        en, from_pose = self._prior_en(epoch.t)
        alone = cfg.min_sats_without_prior if self.road is not None else cfg.min_sats_without_map
        fix = None
        if from_pose and cfg.independent_fixes and len(used) >= alone:
            fix = self._solve(epoch, used, self.region[:2].copy(), False, t0, budget)
            if fix.status == "insufficient":
                fix = None  # else solved (or proven inconsistent) without the pose: nothing to add
        if fix is None:
            fix = self._solve(epoch, used, en, from_pose, t0, budget)
        update = {}
        point = self._least_squares(epoch)
        if point is not None:
            update["point"] = point
        rates = self._rates(epoch)
        if rates is not None:
            update["rates"], update["rates_q"] = rates
        return fix.model_copy(update=update) if update else fix

    def _rates(self, epoch: GnssEpoch) -> tuple[Array, int] | None:
        """The epoch's range rates with their bounds at ``velocity_risk`` (rows of ``Fix.rates``:
        position, velocity, rate, lower, upper) and the q of them tolerated wrong; None without rate
        bounds, rates or a (p, q) that fits. (p, q): among the model's risks, the fewest rates
        tolerated wrong (the binomial rule at ``velocity_risk``), then the largest p — a rule of the
        satellites' bins alone, fixed before their errors are seen. A wrong rate tolerated costs
        more than a wider bound: with three unknowns (ve, vn, drift) the union over the subsets that
        leave q out is wide, while the rates' bounds hardly widen from p = 0.01 to 0.001."""
        cfg, model = self.config, self.error_model
        if cfg.velocity_risk <= 0.0 or model is None or not model.rates:
            return None
        idx, pos, vel, rate, cn0 = epoch_rates(epoch)
        if not idx.size:
            return None
        d = pos - self.region.mean(axis=1)
        el = np.degrees(np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1)))
        systems = [epoch.sats[i].prn[0] for i in idx]
        best = None  # (q, −p, p, ok, lo, hi)
        for p in model.risks:
            lo, hi = model.bounds(systems, cn0, el, p, rates=True)
            ok = np.isfinite(lo) & (cn0 >= cfg.cn0_mask)
            chosen = choose_risk({p: int(ok.sum())}, cfg.velocity_risk, 3, cfg.q_max)
            if chosen is not None and (best is None or (chosen[1], -p) < best[:2]):
                best = (chosen[1], -p, p, ok, lo, hi)
        if best is None:
            return None
        q, _, _, ok, lo, hi = best
        return np.c_[pos[ok], vel[ok], rate[ok], lo[ok], hi[ok]], q

    def _least_squares(self, epoch: GnssEpoch) -> list[float] | None:
        """The epoch's weighted least-squares (e, n): the satellites of the mask, debiased and weighted
        by the error model where there is one (:func:`debiased_epoch`); None where it has no solution."""
        seen = debiased_epoch(epoch, self.error_model) if self.error_model is not None else epoch
        x0 = self.ls_x if self.ls_x is not None else self.region.mean(axis=1)
        sol = epoch_least_squares(seen, self.config.cn0_mask, x0)
        if sol is None:
            return None
        self.ls_x = sol[0][:3]
        return [float(sol[0][0]), float(sol[0][1])]

    def _solve(
        self, epoch: GnssEpoch, used: list, en: Array, from_pose: bool, t0: float, budget: float
    ) -> Fix:
        """One epoch in the (e, n) prior ``en`` (the pose's when ``from_pose``, else the region)."""
        cfg = self.config
        need = cfg.min_sats_with_prior if from_pose else cfg.min_sats_without_prior
        if self.road is None:
            need = max(need, cfg.min_sats_without_map)
        prns = [s.prn for s in used]
        chain = self.pose.chain if from_pose and self.pose is not None else None

        def fix(status: str, hull: Array | None = None, boxes: Array | None = None) -> Fix:
            return Fix(
                t=epoch.t,
                status=status,
                n_sats=len(prns),
                prns=prns,
                risk=cfg.risk,
                hull=None if hull is None else hull.reshape(-1),
                boxes=np.empty((0, 4)) if boxes is None else boxes,
                compute_ms=(time.perf_counter() - t0) * 1e3,
                prior=from_pose,
                chain=chain,
            )

        if not used:
            return fix("insufficient")
        box = np.concatenate([en, self.region[2:3]])
        picked = self._intervals(used, np.array([s.pos for s in used]), box.mean(axis=1), need)
        if picked is None:
            return fix("insufficient")
        used, sats, tests = picked
        rho_lo, rho_hi, q = tests[0].lo, tests[0].hi, tests[0].q  # (the only test without a model)
        prns = [s.prn for s in used]
        systems = sorted({p[0] for p in prns}) if cfg.clock_per_system else ["*"]
        clock_of = np.array([systems.index(p[0]) if cfg.clock_per_system else 0 for p in prns])
        m, k = len(used), len(systems)
        # each system's clock: the q-relaxed hull over the prior box, narrowed by its drift from the
        # last fix (a fix in the pose prior only, and only from a fix of the same lineage or an
        # independent one: the clock carries its fix's errors forward)
        wide, narrow = [], []
        for c, name in enumerate(systems):
            b = (-math.inf, math.inf)
            for test in tests:  # the clock each test allows over the box; all of them hold it
                own = np.flatnonzero(clock_of[test.sel] == c)
                if not own.size:
                    continue
                # all of them may be wrong (q ≥ their count): then any clock in the hull of their
                # intervals does as well as one outside it
                lo, hi = self._clock_from_ranges(
                    box, sats[test.sel[own]], test.lo[own], test.hi[own], min(test.q, own.size - 1)
                )
                b = (max(b[0], lo), min(b[1], hi))
            if not b[0] <= b[1]:
                self.clock = {}
                return fix("inconsistent")
            wide.append(b)
            last = self.clock.get(name) if self._clock_prior and from_pose else None
            nb = b
            if last is not None and epoch.t >= last.t and last.chain in (None, chain):
                g = cfg.clock_drift_max_mps * (epoch.t - last.t) + cfg.clock_margin_m
                lo, hi = max(last.lo - g, b[0]), min(last.hi + g, b[1])
                nb = (lo, hi) if lo <= hi else b
            narrow.append(nb)
        priors = [narrow] + ([wide] if narrow != wide else [])
        d = 3 + k
        if self.error_model is not None:  # wide, asymmetric bounds: test boxes with the clocks eliminated
            checks = [QRelaxedClockTest(sats[t.sel], t.lo, t.hi, clock_of[t.sel], t.q) for t in tests]
            ranges: Contractor = checks[0] if len(checks) == 1 else Chain(checks)
        elif q:
            ranges = QRelax(
                [
                    PseudorangeKernel(
                        sats[i : i + 1],
                        rho_lo[i : i + 1],
                        rho_hi[i : i + 1],
                        dims=(0, 1, 2, 3 + clock_of[i]),
                        d=d,
                    )
                    for i in range(m)
                ],
                q,
            )
        else:
            ranges = Chain(
                [
                    PseudorangeKernel(
                        sats[clock_of == c],
                        rho_lo[clock_of == c],
                        rho_hi[clock_of == c],
                        dims=(0, 1, 2, 3 + c),
                        d=d,
                    )
                    for c in range(k)
                ]
            )
        parts = [ranges] + ([self.road] if self.road is not None else [])
        ctc = Fixpoint(Chain(parts), ratio=cfg.fixpoint_ratio)
        clock_eps = cfg.clock_eps or (math.inf if self.error_model is not None else cfg.eps[3])
        eps = np.array([*cfg.eps[:3], *([clock_eps] * k)])
        sp = None
        for i, clocks in enumerate(priors):
            x0 = np.concatenate([box, np.array(clocks, dtype=float)])
            left = budget - (time.perf_counter() - t0)
            sp = sivia(x0, ctc, eps, time_budget_s=max(left, 1e-3), max_boxes=cfg.max_boxes)
            # the narrow clock holds only on a finished answer: empty (proven) or cut by the budget,
            # the wide clock follows (a cut answer cannot tell that the narrow one was right)
            if not sp.empty and (not sp.timed_out or i == len(priors) - 1):
                break
        assert sp is not None
        if (
            from_pose
            and self._prior_check
            and _cut_by(sp.hull if not sp.empty else None, en, self.region, eps)
        ):
            self.prior_cut += 1
            return self._solve(epoch, used, self.region[:2].copy(), False, t0, budget)
        if sp.empty:
            self.clock = {}
            return fix("inconsistent")
        hull = sp.hull
        self.clock = {
            name: _Clock(epoch.t, float(hull[3 + c, 0]), float(hull[3 + c, 1]), chain)
            for c, name in enumerate(systems)
        }
        en_boxes = _merge_en(sp.boxes[:, :2])
        return fix("timeout" if sp.timed_out else "ok", hull[:3], en_boxes.reshape(-1, 4))


def _cut_by(hull: Array | None, en: Array, region: Array, eps: Array) -> bool:
    """Whether a solution (hull) reaches an edge of the (e, n) prior that is not the region's edge
    (within ε), or is empty: then the prior may have cut solutions away."""
    if hull is None:
        return True
    for j in range(2):
        if en[j, 0] > region[j, 0] and hull[j, 0] <= en[j, 0] + eps[j]:
            return True
        if en[j, 1] < region[j, 1] and hull[j, 1] >= en[j, 1] - eps[j]:
            return True
    return False


def _merge_en(boxes: Array) -> Array:
    """The (e, n) projections of the solution boxes, duplicates removed (many boxes differ only in u, b)."""
    flat = np.ascontiguousarray(boxes.reshape(-1, 4))
    if flat.shape[0] < 2:
        return flat.reshape(-1, 2, 2)
    # rows sorted as np.unique(axis=0) sorts them, 5x faster than it on a few thousand rows
    rows = flat[np.lexsort(flat.T[::-1])]
    new = np.ones(rows.shape[0], dtype=bool)
    new[1:] = np.any(rows[1:] != rows[:-1], axis=1)
    return rows[new].reshape(-1, 2, 2)
