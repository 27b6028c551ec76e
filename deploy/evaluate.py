"""``setloc eval``: the estimators offline on a scenario, as fast as they go, into a run folder.

Each estimator — the set-membership horizon filter for every ``q`` asked, and the constrained
particle filter — runs in its own process over the same data and writes its messages to
``<out>/<estimator>.msgpack`` (the run-log format of the recorder); the truth goes to
``truth.msgpack``, the settings to ``run.json``. The SMHF is
:class:`~shared.estimators.pipeline.SmhfPipeline`, the live wiring and schedule on a simulated
clock: a round per fix (or per ``round_every_s``) with the live deadline, fixes and rounds reaching
the next stage after their measured (or a stated) latency. Rounds are solved in the estimator's
process, or with ``workers`` > 0 by that many SIVIA worker processes over a private router, as the
live pool does. Then :mod:`deploy.report` writes the report.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.protocol.runlog import RUN_INFO, write_info, write_map

DEFAULT_VEHICLE = "car1"
#: with range-rate bounds in the error model, this share of the SMHF's R is spent on the heading from
#: the fixes' velocity domains (the rest on the fixes: RobustConfig.heading_risk)
HEADING_SHARE = 0.1


@dataclass
class EvalSettings:
    """What one evaluation runs (the command line's options)."""

    scenario: str  # a scenario name; for a replay, its name (the observation file's stem)
    out: Path
    qs: list[int] = field(default_factory=lambda: [0, 1])
    cpf: bool = True
    duration_s: float | None = None
    round_every_s: float = 0.0  # 0: a round per fix, as live
    budget_s: float = 0.4
    fix_budget_s: float | None = None  # the positioner's budget per epoch (None: its configured one)
    fix_latency_s: float | None = None  # None: the positioner's measured compute time
    round_latency_s: float | None = None  # None: the round's measured compute time
    workers: int = 0  # SIVIA worker processes over the bus (0: rounds solved in-process)
    R: float = 1e-3
    o: int = 10
    particles: int = 3000
    jobs: int = 0  # 0: one per core
    vehicle: str = DEFAULT_VEHICLE
    replay: Any = None  # sim_feeder.receiver.ReplaySettings: real receiver files instead of a scenario
    no_map: bool = False  # a static station: the positioner's 4D problem only
    reference_tolerance_m: float = 0.0  # how well the reference position is known
    cn0_mask: float = 35.0  # dB-Hz: satellites under it are not used (positioner and CPF)
    smartloc: tuple[Path, Path] | None = None  # a smartLoc drive (input, truth) instead of a scenario
    flat_height: tuple[float, float] | None = None  # a smartLoc drive's height plane (H, DH)
    error_model: Path | None = None  # learned pseudorange (and odometry) bounds; None: Eq. 6 with σ
    rate_model: Path | None = None  # the range rates' bounds of this model instead of error_model's
    measured_files: list[Path] = field(default_factory=list)  # the run's measurement and truth files
    allow_self_eval: bool = False  # run even when the model was learned from them (marked loudly)
    no_prior_fixes: bool = False  # also the positioner without the pose prior (fix containment)
    wls: bool = False  # also weighted least squares per epoch (the baseline)
    foxglove: bool = True  # also foxglove.mcap (the run in Foxglove's schemas)
    pose_prior: bool = True  # the SMHF's positioner takes the predicted pose as its prior
    density: float = 2.0  # the position buffer's spacing ratio (§V-A; the paper's 2)
    # with a model: its per-pseudorange risk (None: the rule's; several: the intersection of their fixes)
    measurement_risk: float | tuple[float, ...] | None = 0.01
    faults: Any = None  # sim_feeder.faults.FaultPlan: faults injected into the run's epochs

    def model(self):  # -> ErrorModel | None
        """The error model; with ``rate_model``, its range rates' bounds (and its sources) added."""
        from shared.gnss.error_model import ErrorModel

        model = ErrorModel.load(self.error_model) if self.error_model is not None else None
        if model is not None and self.rate_model is not None:
            rates = ErrorModel.load(self.rate_model)
            model = model.model_copy(update={"rates": rates.rates, "sources": model.sources + rates.sources})
        return model

    def reused_files(self) -> list[str]:
        """The run's files the error model was learned from (by content: SHA-256)."""
        from shared.gnss.error_model import file_sha256

        model = self.model()
        if model is None:
            return []
        learned = model.source_hashes()
        return [f.name for f in self.measured_files if f.is_file() and file_sha256(f) in learned]

    def variants(self) -> list[str]:
        extra = (["positioner_noprior"] if self.no_prior_fixes else []) + (["wls"] if self.wls else [])
        if self.no_map:
            return [f"positioner_q{q}" for q in self.qs] + extra
        return [f"smhf_q{q}" for q in self.qs] + (["cpf"] if self.cpf else []) + extra


def _simulate(settings: EvalSettings):
    """The run to evaluate (a simulated scenario, a replay of receiver files, a smartLoc drive), with
    the settings' faults injected into its epochs (what was done in its notes)."""
    run = _build_run(settings)
    if settings.faults:
        from sim_feeder.faults import inject_faults

        run.epochs, notes = inject_faults(run.epochs, settings.faults)
        if hasattr(run, "notes"):
            run.notes.extend(notes)
        else:
            run.notes = notes
    return run


def _build_run(settings: EvalSettings):
    from sim_feeder.generate import simulate
    from sim_feeder.scenario import load_scenario

    if settings.smartloc is not None:
        from sim_feeder.smartloc import read_smartloc

        model = settings.model()
        odometry = model.odometry if model is not None else None
        run = read_smartloc(
            *settings.smartloc,
            flat_height=settings.flat_height,
            duration_s=settings.duration_s,
            bounds=odometry.bounds() if odometry is not None else None,
        )
        if odometry is not None:
            run.notes.append(f"odometry bounds of the error model: {odometry.bounds()} ({odometry.rule})")
        return run
    if settings.replay is not None:
        from sim_feeder.receiver import build_replay

        return build_replay(settings.replay)

    scn = load_scenario(settings.scenario)
    if settings.duration_s is not None:
        scn.route.duration_s = settings.duration_s
    return simulate(scn)


def _run_variant(
    settings: EvalSettings, name: str, reached: Any, threads: int, errors: Any, run: Any = None
) -> None:
    """One estimator over the scenario, in a child process; its messages to ``<name>.msgpack``."""
    pool: _Pool | None = None
    try:
        import numba

        from shared.estimators.cpf import CpfConfig
        from shared.estimators.pipeline import cpf_stream, wls_stream
        from shared.protocol import keys
        from shared.protocol.runlog import RunWriter

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
        pool = _Pool(settings)
        run = run if run is not None else _simulate(settings)
        first = _first_t(run)

        def progress(t: float) -> None:
            reached.value = t - first

        model = settings.model()
        if name.startswith("positioner_q"):
            q = int(name.removeprefix("positioner_q"))
            stream = _static_fixes(run, settings, q, progress, model)
        elif name == "positioner_noprior":
            stream = _fixes_without_prior(run, settings, progress, model)
        elif name == "wls":
            stream = wls_stream(run, settings.cn0_mask, progress=progress, error_model=model)
        elif name == "cpf":
            cpf_cfg = CpfConfig(particles=settings.particles, cn0_mask=settings.cn0_mask)
            stream = cpf_stream(run, cpf_cfg, progress=progress, error_model=model)
        else:
            q = int(name.removeprefix("smhf_q"))
            stream = _smhf(run, settings, q, progress, pool, model)
        with RunWriter(settings.out / f"{name}.msgpack") as w:
            for stream_name, msg in stream:
                w.write(keys.stream(settings.vehicle, stream_name), msg)
        reached.value = float("inf")
    except BaseException:
        errors.put((name, traceback.format_exc()))
        raise SystemExit(1) from None
    finally:
        if pool is not None:
            pool.close()  # an open Zenoh session would hold the process at exit


class _Pool:
    """The bus and the worker pool of one estimator process, opened on first use."""

    def __init__(self, settings: EvalSettings) -> None:
        self.settings, self.bus, self.pool = settings, None, None

    def solver(self, run, local):
        """The worker pool (the map served on the bus for its workers), or None: in-process rounds."""
        if not self.settings.workers:
            return None
        from shared.protocol import keys
        from shared.transport.bus import Bus, BusConfig
        from shared.transport.pool import WorkerPool

        self.bus = Bus(BusConfig.model_validate({"connect": [os.environ["SETLOC_BUS__CONNECT"]]}))
        data = run.map_data()
        self.bus.queryable(keys.map_key(data.map_id), lambda _req: data)
        self.pool = WorkerPool(self.bus, self.settings.vehicle, local)
        deadline = time.monotonic() + 60.0
        while len(self.pool.workers) < self.settings.workers:
            if time.monotonic() > deadline:
                raise EvalError(f"only {len(self.pool.workers)} of {self.settings.workers} workers came up")
            time.sleep(0.1)
        return self.pool

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        if self.bus is not None:
            self.bus.close()


def _positioner_config(settings: EvalSettings, model, horizon_q: int = 1, heading_risk: float = 0.0, **kw):
    """The positioner's settings: its risk for the horizon's (R − ``heading_risk``, o, q); with a
    learned model, its per-measurement risk and coarser boxes; with ``heading_risk``, the velocity
    domains at that risk."""
    from shared.estimators.positioner import PositionerConfig
    from shared.integrity.risk import position_risk_for

    extra = {}
    if model is not None:  # bounds metres to tens of metres wide: boxes of 4 m
        p = settings.measurement_risk
        extra = {"measurement_risks": p} if isinstance(p, tuple) else {"measurement_risk": p}
        kw.setdefault("eps", (4.0, 4.0, 4.0, 4.0))
    if settings.fix_budget_s is not None:
        kw.setdefault("budget_s", settings.fix_budget_s)
    if heading_risk > 0.0:
        kw.setdefault("velocity_risk", heading_risk)
    return PositionerConfig(
        risk=position_risk_for(settings.R - heading_risk, settings.o, horizon_q),
        cn0_mask=settings.cn0_mask,
        **extra,
        **kw,
    )


def _has_rates(run) -> bool:
    """Does any epoch of the run carry a range rate (a receiver's Doppler)?"""
    return any(s.rate is not None for ep in run.epochs for s in ep.sats)


def _smhf(run, settings: EvalSettings, q: int, progress, pool: _Pool, model=None):
    """The set-membership horizon filter for ``q``: the live pipeline over the run."""
    from shared.estimators.horizon import RobustConfig
    from shared.estimators.pipeline import Latency, SmhfPipeline

    cfg = RobustConfig(
        R=settings.R,
        o=settings.o,
        q=q,
        budget_s=settings.budget_s,
        round_every_s=settings.round_every_s,
        density=settings.density,
    )
    if model is not None:  # fixes tens to hundreds of metres wide: ε follows them (density is given)
        cfg = cfg.for_learned_model()
        if model.rates and _has_rates(
            run
        ):  # a tenth of R on the heading from the rates, the rest on the fixes
            cfg = cfg.model_copy(update={"heading_risk": HEADING_SHARE * settings.R})
    if run.drivable_map() is None:
        raise EvalError(f"{settings.scenario}: the SMHF needs a map or a height plane (--flat-height H DH)")
    pipe = SmhfPipeline(
        run.drivable_map(),
        run.odometry_bounds(),
        cfg,
        _positioner_config(settings, model, horizon_q=q, heading_risk=cfg.heading_risk),
        latency=Latency(settings.fix_latency_s, settings.round_latency_s),
        error_model=model,
        pose_prior=settings.pose_prior,
    )
    pipe.warm_up()
    pipe.solver = pool.solver(run, pipe.horizon.core.local_solver())
    return pipe.stream(run.events(), progress=progress)


@contextlib.contextmanager
def worker_pool(n: int, prefix: str = "eval") -> Iterator[str | None]:
    """``n`` SIVIA worker processes (``<prefix>0``, …) and a private router on a free loopback port,
    for the duration; the router's endpoint, which processes started meanwhile find in
    ``SETLOC_BUS__CONNECT``."""
    from deploy.launcher import terminate

    if n <= 0:
        yield None
        return
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    env = {**os.environ, "SETLOC_BUS__CONNECT": endpoint, "SETLOC_LOG_LEVEL": "WARNING"}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
    procs = [subprocess.Popen([sys.executable, "-m", "deploy.cli", "router"], **quiet)]
    procs += [
        subprocess.Popen(
            [sys.executable, "-m", "services.sivia_worker", "--instance", f"{prefix}{i}"], **quiet
        )
        for i in range(n)
    ]
    old = os.environ.get("SETLOC_BUS__CONNECT")
    os.environ["SETLOC_BUS__CONNECT"] = endpoint
    try:
        yield endpoint
    finally:
        if old is None:
            os.environ.pop("SETLOC_BUS__CONNECT", None)
        else:
            os.environ["SETLOC_BUS__CONNECT"] = old
        terminate(procs)


def _first_t(run) -> float:
    msgs = run.odometry or run.epochs
    return float(msgs[0].t) if msgs else 0.0


def _static_fixes(run, settings: EvalSettings, q: int, progress, model=None):
    """A receiver without a map: the positioner's 4D problem (e, n, u, b…) in the header or
    reference position ± 50 m (a static station) or the run's region (a drive), ``q`` pseudoranges
    tolerated (with a learned model q comes from the binomial rule instead); a ``fix`` per epoch,
    each from the region alone (no pose prior)."""
    import numpy as np

    from shared.estimators.positioner import Positioner

    region = getattr(run, "region", None)
    fine = (1.0, 1.0, 1.0, 4.0) if region is None else (4.0, 4.0, 4.0, 4.0)  # a station's ± 50 m: fine boxes
    cfg = _positioner_config(
        settings, model, q=q, max_boxes=20000, eps=fine if model else (2.0, 2.0, 2.0, 4.0)
    )
    if region is None:
        centre = run.approx_enu if getattr(run, "approx_enu", None) is not None else np.zeros(3)
        region = centre[:, None] + np.array([[-50.0, 50.0], [-50.0, 50.0], [-50.0, 50.0]])
    pos = Positioner(None, cfg, region=region, error_model=model)
    pos.warm_up()
    for ep in run.epochs:
        yield "fix", pos.on_epoch(ep, budget_s=1.0)
        progress(ep.t)


def _fixes_without_prior(run, settings: EvalSettings, progress, model=None):
    """The positioner on every epoch with the map's (the run's) region as its only prior, as the
    SMHF's positioner would be without the predicted pose: the fixes' containment with and without
    the prior, side by side in the report."""
    from shared.estimators.positioner import Positioner

    cfg = _positioner_config(
        settings, model, max_boxes=20000, **({} if model else {"eps": (2.0, 2.0, 2.0, 4.0)})
    )
    drivable = run.drivable_map()
    pos = Positioner(drivable, cfg, region=getattr(run, "region", None) if drivable is None else None,
                     error_model=model)  # fmt: skip
    pos.warm_up()
    for ep in run.epochs:
        pos.clock = {}
        yield "fix/noprior", pos.on_epoch(ep, budget_s=1.0)
        progress(ep.t)


def _faults_info(settings: EvalSettings, run) -> dict[str, Any] | None:
    """The injected faults as run.json holds them: the plan, the run's first epoch time (the plan's
    origin) and what was done."""
    if not settings.faults:
        return None
    notes = [n for n in getattr(run, "notes", []) if n.startswith("fault: ")]
    return {"plan": settings.faults.model_dump(), "t0": float(run.epochs[0].t), "notes": notes}


def _model_info(settings: EvalSettings) -> dict[str, Any]:
    """What run.json (and so the report) says of the error model: file, sources, self-evaluation."""
    model = settings.model()
    if model is None:
        return {"name": "sigma", "describe": "Eq. 6 bounds from the stated σ (no learned model)"}
    return {
        "name": settings.error_model.name if settings.error_model else None,
        "describe": model.describe(),
        "sources": [s.model_dump() for s in model.sources],
        "self_evaluation": bool(settings.reused_files()),
        "odometry": model.odometry.model_dump() if model.odometry is not None else None,
        "rate_model": settings.rate_model.name if settings.rate_model else None,
        "rate_bins": len(model.rates),
    }


class SelfEvaluation(ValueError):
    """An error model judged on the data it was learned from (refused unless allowed)."""


class EvalError(RuntimeError):
    """An evaluation that could not complete (an estimator failed: its traceback is in the message)."""


def check_out(out: Path) -> None:
    """Refuse a folder that holds anything but an earlier evaluation: nothing else is overwritten."""
    if not out.exists():
        return
    if not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    info = out / RUN_INFO
    kind = json.loads(info.read_text()).get("kind") if info.exists() else None
    if kind != "offline" and any(out.iterdir()):
        raise FileExistsError(
            f"{out} is not empty and not an earlier 'setloc eval' run folder "
            f"({'a ' + kind + ' run' if kind else 'no run.json'}): choose another --out"
        )


def evaluate(settings: EvalSettings, show_progress: bool = True) -> Path:
    """Run every variant (in parallel, ``jobs`` at a time), write the truth and run.json; the folder."""

    from shared.estimators.cpf import CpfConfig
    from shared.protocol import keys
    from shared.protocol.runlog import RunWriter

    out = settings.out
    check_out(out)
    reused = settings.reused_files()
    if reused and not settings.allow_self_eval:
        raise SelfEvaluation(
            f"the error model {settings.error_model} was learned from {', '.join(reused)}, the data "
            "evaluated here: an error model is judged on other data. Give a model learned elsewhere "
            "(--error-model F), or --allow-self-eval to run anyway (marked in report.md and summary.json)"
        )
    run = _simulate(settings)  # a scenario that cannot be built says so before anything is written
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.msgpack"):
        old.unlink()  # a re-run of an evaluation replaces its logs
    span = run.duration_s or 1.0
    with contextlib.suppress(ValueError):  # a run without a map (--no-map): its views draw no streets
        write_map(out, run.map_data())
    with RunWriter(out / "truth.msgpack") as w:
        for tr in run.truth:
            w.write(keys.stream(settings.vehicle, "truth"), tr)
    variants = settings.variants()
    jobs = settings.jobs or min(len(variants), os.cpu_count() or 1)
    if settings.workers:
        jobs = 1  # variants sharing the workers would queue behind each other's rounds
    threads = max(1, (os.cpu_count() or 1) // min(jobs, len(variants)))
    write_info(
        out,
        kind="offline",
        scenario=settings.scenario,
        vehicle=settings.vehicle,
        duration_s=run.duration_s,
        notes=getattr(run, "notes", []),
        reference_tolerance_m=settings.reference_tolerance_m,
        created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        estimators=variants,
        faults=_faults_info(settings, run),
        budget_s=settings.budget_s,
        error_model=_model_info(settings),
        cpf_k_sigma=CpfConfig().k_sigma,
        settings={
            "R": settings.R,
            "o": settings.o,
            "q": settings.qs,
            "round_every_s": settings.round_every_s,
            "fix_budget_s": settings.fix_budget_s,
            "fix_latency_s": settings.fix_latency_s,
            "round_latency_s": settings.round_latency_s,
            "workers": settings.workers,
            "cn0_mask": settings.cn0_mask,
            "measurement_risk": settings.measurement_risk if settings.error_model else None,
            "pose_prior": settings.pose_prior,
            "density": settings.density,
            "budget_s": settings.budget_s,
            "cpf_particles": settings.particles if settings.cpf else None,
            "jobs": jobs,
            "numba_threads_per_job": threads,
        },
    )
    with worker_pool(settings.workers):
        _run_all(settings, run, variants, jobs, threads, span, show_progress)
    if settings.foxglove:
        from deploy.foxglove_export import FOXGLOVE_FILE, export_run

        if show_progress:
            print(f"writing {out / FOXGLOVE_FILE}", flush=True)
        export_run(out)
    return out


def _run_all(
    settings: EvalSettings, run, variants: list[str], jobs: int, threads: int, span: float, show: bool
) -> None:
    """Every variant in its own process, ``jobs`` at a time, with progress bars."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    ctx = mp.get_context("spawn")
    errors = ctx.Queue()
    reached = {v: ctx.Value("d", 0.0) for v in variants}
    pending = list(variants)
    running: dict[str, Any] = {}
    failed: list[tuple[str, str]] = []
    with Progress(
        TextColumn("{task.description:<10}"),
        BarColumn(),
        TextColumn("{task.fields[state]}"),
        TimeElapsedColumn(),
        disable=not show,
    ) as bar:
        tasks = {v: bar.add_task(v, total=span, state="waiting") for v in variants}
        while pending or running:
            while pending and len(running) < jobs:
                v = pending.pop(0)
                # the run is handed over as it is: pickling paris-loop's (7 MB) takes 0.3 s and loading
                # it 0.5 s, simulating it again 11 s of a core per child
                p = ctx.Process(
                    target=_run_variant, args=(settings, v, reached[v], threads, errors, run), name=v
                )
                p.start()
                running[v] = p
            for v, p in list(running.items()):
                t = reached[v].value
                done = t == float("inf")
                bar.update(
                    tasks[v],
                    completed=span if done else t,
                    state="done" if done else f"t = {t:.0f} s",
                )
                if not p.is_alive():
                    p.join()
                    del running[v]
                    if p.exitcode != 0:
                        bar.update(tasks[v], state=f"FAILED ({p.exitcode})")
                        failed.append((v, f"exited with code {p.exitcode}"))
            time.sleep(0.2)
    tracebacks = {}
    while not errors.empty():
        name, tb = errors.get()
        tracebacks[name] = tb
    failed = [(n, tracebacks.get(n, why)) for n, why in failed]
    if failed:
        detail = "\n".join(f"--- {n}:\n{tb}" for n, tb in failed)
        raise EvalError(f"{len(failed)} estimator(s) failed:\n{detail}")
