"""The ``setloc`` command line: one program, one subcommand per job."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote

from shared.protocol import keys
from shared.protocol.config import ConfigError, load_config
from shared.protocol.messages import PoseDomain, RoadMatch, ServiceStatus, to_jsonable
from shared.transport.bus import Bus, BusError, stop_event
from shared.transport.service import ServiceConfig, setup_logging


def _base_config(args: argparse.Namespace) -> ServiceConfig:
    sets = list(getattr(args, "set", []) or [])
    if getattr(args, "vehicle", None):
        sets.append(f"vehicle={json.dumps(args.vehicle)}")
    return load_config(ServiceConfig, None, sets)


def cmd_up(args: argparse.Namespace) -> int:
    from deploy.launcher import up
    from shared.gnss.error_model import ErrorModel, ErrorModelError, model_path

    if args.error_model:  # every process with an error_model key reads it from the environment
        try:
            path = model_path(args.error_model).resolve()
            ErrorModel.load(path)
        except ErrorModelError as err:
            print(f"setloc up: {err}", file=sys.stderr)
            return 2
        os.environ["SETLOC_ERROR_MODEL"] = json.dumps(str(path))
    return up(
        args.stack,
        args.vehicle,
        args.run_dir,
        args.duration,
        args.ready_timeout,
        args.quiet,
        record=args.record,
        scenario=args.scenario,
        vehicles=args.vehicles,
        pose_gap_s=args.pose_gap,
    )


def cmd_router(args: argparse.Namespace) -> int:
    from deploy.router import router_config, run_router

    base = _base_config(args)
    setup_logging(f"router/{args.instance}", base.log_level, base.log_format)
    try:
        run_router(router_config(base.bus, args.listen, args.connect), args.instance, stop_event())
    except BusError as err:
        logging.getLogger("setloc.router").error("%s", err)
        return 2
    return 0


def cmd_certs(args: argparse.Namespace) -> int:
    from deploy.certs import ROLES, make_certs

    out = Path(args.out)
    if (out / "ca.key").exists() and not args.force:
        print(f"setloc certs: {out} already holds a CA (--force makes a new one)", file=sys.stderr)
        return 2
    roles = args.role or list(ROLES)
    try:
        make_certs(out, args.router_name, roles, days=args.days)
    except ValueError as err:
        print(f"setloc certs: {err}", file=sys.stderr)
        return 2
    names = ", ".join(args.router_name)
    print(f"wrote the CA, the router's certificate ({names}) and {', '.join(roles)} to {out}")
    print(f"give every process SETLOC_BUS__TLS_DIR={out.resolve()}; keep ca.key off the hosts")
    return 0


def _print_pose(key: str, pose: PoseDomain) -> None:
    print(
        f"{key}  t={pose.t:.3f}  mode={pose.mode}  source={pose.source}  R={pose.R:.3g}  "
        f"age={pose.age_s:.2f}s  boxes={pose.boxes.shape[0]}"
    )
    if pose.point is not None:
        e, n, psi = pose.point
        print(f"  point  e={e:.2f} m  n={n:.2f} m  heading={psi:.4f} rad")
    if pose.hull is not None:
        h = pose.hull
        print(f"  hull   e∈[{h[0]:.2f}, {h[1]:.2f}]  n∈[{h[2]:.2f}, {h[3]:.2f}]  ψ∈[{h[4]:.4f}, {h[5]:.4f}]")
    if pose.pl is not None:
        pl = pose.pl
        print(
            f"  PL     horizontal {pl.horizontal:.2f} m  along {pl.along:.2f} m  cross {pl.cross:.2f} m  "
            f"heading {pl.heading:.4f} rad"
        )


def cmd_pose(args: argparse.Namespace) -> int:
    base = _base_config(args)
    key = keys.stream(base.vehicle, "pose")
    selector = key if args.at is None else f"{key}?t={quote(repr(args.at))}"
    logging.basicConfig(level=logging.WARNING)
    try:
        with Bus(base.bus) as bus:
            replies = bus.get(selector, PoseDomain, timeout=args.timeout, wait=True)
            road = _road_at(bus, base.vehicle, replies[0][1].t) if replies else None
    except BusError as err:
        print(f"setloc pose: {err}", file=sys.stderr)
        return 1
    if not replies:
        print(
            f"setloc pose: no pose service answered on {key} within {args.timeout:g} s "
            f"(is the stack running? see 'setloc up')",
            file=sys.stderr,
        )
        return 1
    for k, pose in replies:
        if args.json:
            extra = {"road": to_jsonable(road)} if road is not None else {}
            print(json.dumps({"key": k, **to_jsonable(pose), **extra}))
        else:
            _print_pose(k, pose)
            if road is not None:
                _print_road(road)
    return 0


def _road_at(bus: Bus, vehicle: str, t: float) -> RoadMatch | None:
    """The integrity monitor's road match of the pose at ``t``; None without a map with road segments,
    when none answers, or when it has not judged that pose (a query is asked again once, 0.2 s later)."""
    key = keys.stream(vehicle, "road")
    for attempt in range(2):
        try:
            replies = bus.get(f"{key}?t={quote(repr(t))}", RoadMatch, timeout=2.0)
        except BusError:  # not in its buffer, or no match yet: the pose is printed without it
            return None
        if replies and abs(replies[0][1].t - t) < 1e-6:
            return replies[0][1]
        if attempt == 0:
            time.sleep(0.2)
    return None


def _print_road(m: RoadMatch) -> None:
    from deploy.watch import road_text

    print(f"  road   {road_text(m)}")


def cmd_watch(args: argparse.Namespace) -> int:
    from deploy.watch import watch

    base = _base_config(args)
    logging.basicConfig(level=logging.WARNING)
    with Bus(base.bus) as bus:
        return watch(bus, None if args.fleet else base.vehicle, args.duration, args.once)


def cmd_view(args: argparse.Namespace) -> int:
    from deploy.view import ViewError, serve
    from deploy.view_access import AccessError, check_token

    base = _base_config(args)
    logging.basicConfig(level=logging.WARNING)
    if args.max_boxes < 1:
        print("setloc view: --max-boxes must be at least 1", file=sys.stderr)
        return 2
    try:
        token = check_token(args.host, args.token or os.environ.get("SETLOC_VIEW_TOKEN"))
    except AccessError as err:
        print(f"setloc view: {err}", file=sys.stderr)
        return 2
    try:
        with Bus(base.bus) as bus:
            return serve(
                bus,
                None if args.fleet else base.vehicle,
                host=args.host,
                port=args.port,
                http_port=args.http_port,
                max_boxes=args.max_boxes,
                heading_scale=max(args.heading_scale, 0.0),
                duration_s=args.duration,
                token=token,
            )
    except (BusError, ViewError) as err:
        print(f"setloc view: {err}", file=sys.stderr)
        return 1


def cmd_foxglove(args: argparse.Namespace) -> int:
    from deploy.foxglove_export import RECORD_MAX_BOXES, export_run
    from shared.protocol.runlog import RunLogError

    if args.max_boxes is not None and args.max_boxes < 1:
        print("setloc foxglove: --max-boxes must be at least 1", file=sys.stderr)
        return 2
    try:
        path, counts = export_run(
            args.run_dir,
            max_boxes=args.max_boxes or RECORD_MAX_BOXES,
            heading_scale=max(args.heading_scale, 0.0),
            progress=lambda i, n: print(f"  {i}/{n} messages", flush=True),
        )
    except RunLogError as err:
        print(f"setloc foxglove: {err}", file=sys.stderr)
        return 1
    for topic, n in counts.items():
        print(f"  {topic:<40} {n}")
    print(f"wrote {path}: open it in Foxglove (Open local file), with deploy/foxglove/setloc-layout.json")
    return 0


def _fleet_list(text: str) -> list[str]:
    """Vehicle ids, comma-separated, each with an optional ``=SCENARIO`` of its own."""
    entries = [v.strip() for v in text.split(",") if v.strip()]
    if not entries:
        raise argparse.ArgumentTypeError("give at least one vehicle id")
    for entry in entries:
        vehicle, _, scenario = entry.partition("=")
        try:
            keys.check_vehicle(vehicle)
        except keys.InvalidKey as err:
            raise argparse.ArgumentTypeError(str(err)) from None
        if "=" in entry and not scenario:
            raise argparse.ArgumentTypeError(f"{entry!r}: give a scenario after '=' (or leave '=' out)")
    return entries


def _q_list(text: str) -> list[int]:
    try:
        qs = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"--q takes integers separated by commas, not {text!r}") from None
    if not qs or min(qs) < 0:
        raise argparse.ArgumentTypeError("--q needs at least one q ≥ 0")
    return qs


def cmd_eval(args: argparse.Namespace) -> int:
    if args.live_run:
        return _eval_live_run(args)

    from pydantic import ValidationError

    from deploy.evaluate import EvalError, EvalSettings, SelfEvaluation, check_out, evaluate
    from deploy.report import ReportError, table_markdown, write_report
    from shared.estimators.cpf import CpfConfig
    from shared.estimators.horizon import LEARNED_MODEL, RobustConfig
    from shared.protocol.config import explain
    from shared.protocol.runlog import RunLogError
    from sim_feeder.faults import FaultError
    from sim_feeder.scenario import ScenarioError, load_scenario

    replay = None
    name = args.scenario
    smartloc = None
    measured: list[Path] = []
    try:  # clear errors before any process starts
        if args.smartloc:
            if args.obs:
                raise ValueError("--smartloc or --obs, not both")
            if not args.truth:
                raise ValueError("--smartloc needs --truth (the drive's ground-truth file)")
            for f in (args.smartloc, args.truth):
                if not Path(f).is_file():
                    raise ValueError(f"{f} does not exist")
            if not args.no_map and args.flat_height is None:
                raise ValueError("no map of this drive: give --flat-height H DH (or --no-map: fixes only)")
            smartloc = (Path(args.smartloc), Path(args.truth))
            measured = list(smartloc)
            name = Path(args.smartloc).stem
        elif args.obs:
            replay = _replay_settings(args).settings()
            name = Path(args.obs).stem
            measured = [Path(f) for f in (args.obs, args.truth) if f]
        else:
            load_scenario(args.scenario)
        model_path = _error_model_path(args.error_model, real=bool(measured))
        rate_path = _rate_model_path(args.rate_model, model_path)
        if args.flat_height is not None and not args.flat_height[1] > 0:
            raise ValueError("--flat-height H DH: the margin DH must be positive")
        CpfConfig(particles=args.particles)
        for q in args.q:
            RobustConfig(R=args.risk, q=q, budget_s=args.budget)
        faults = _fault_plan(args)
    except (ScenarioError, ValueError) as err:
        if isinstance(err, ValidationError):
            err = explain(err)
        print(f"setloc eval: {err}", file=sys.stderr)
        return 2
    settings = EvalSettings(
        scenario=name,
        replay=replay,
        smartloc=smartloc,
        flat_height=tuple(args.flat_height) if args.flat_height is not None else None,
        error_model=model_path,
        rate_model=rate_path,
        measured_files=measured,
        allow_self_eval=args.allow_self_eval,
        no_prior_fixes=args.no_prior_fixes,
        wls=args.wls,
        foxglove=not args.no_foxglove,
        measurement_risk=args.measurement_risk,
        pose_prior=not args.no_pose_prior,
        density=args.density if args.density is not None else LEARNED_MODEL["density"] if model_path else 2.0,
        no_map=bool(measured) and args.no_map,
        reference_tolerance_m=args.reference_tolerance if args.reference_ecef else 0.0,
        cn0_mask=args.cn0_mask,
        faults=faults,
        out=Path(args.out),
        qs=args.q,
        cpf=args.cpf,
        duration_s=args.duration,
        round_every_s=args.round_every,
        budget_s=args.budget,
        fix_budget_s=args.fix_budget,
        workers=args.workers,
        round_latency_s=args.round_latency,
        fix_latency_s=args.fix_latency,
        R=args.risk,
        particles=args.particles,
        jobs=args.jobs,
    )
    try:
        check_out(settings.out)
    except FileExistsError as err:
        print(f"setloc eval: {err}", file=sys.stderr)
        return 2
    print(f"setloc eval: {name} → {settings.out}: {', '.join(settings.variants())}")
    try:
        evaluate(settings, show_progress=not args.quiet)
        summary = write_report(settings.out, alert_limit=args.alert_limit)
    except (SelfEvaluation, ScenarioError, FaultError) as err:  # refused before anything is written
        print(f"setloc eval: {err}", file=sys.stderr)
        return 2
    except (EvalError, ReportError, RunLogError) as err:
        print(f"setloc eval: {err}", file=sys.stderr)
        return 1
    print(table_markdown(summary))
    print(f"report: {settings.out / 'report.md'} (summary.json, {len(summary['figures'])} figures)")
    return 0


def _fault_plan(args: argparse.Namespace):  # -> FaultPlan | None
    """``--fault-bias`` and ``--fault-outage`` as a plan (the range errors at the positioner's mask);
    ValueError saying which option is wrong."""
    from sim_feeder.faults import FaultPlan, Outage, RangeBias

    biases, outages = [], []
    for vals in args.fault_bias:
        if len(vals) not in (3, 4):
            raise ValueError(f"--fault-bias START DURATION METRES [PRN], not {' '.join(vals)}")
        try:
            start, duration, metres = (float(v) for v in vals[:3])
        except ValueError:
            raise ValueError(
                f"--fault-bias START DURATION METRES [PRN]: numbers, not {' '.join(vals[:3])}"
            ) from None
        biases.append(
            RangeBias(
                start_s=start, duration_s=duration, metres=metres, prn=vals[3] if len(vals) == 4 else None,
                cn0_mask=args.cn0_mask,
            )
        )  # fmt: skip
    for vals in args.fault_outage:
        try:
            start, duration = (float(v) for v in vals)
        except ValueError:
            raise ValueError(f"--fault-outage START DURATION: numbers, not {' '.join(vals)}") from None
        outages.append(Outage(start_s=start, duration_s=duration))
    plan = FaultPlan(biases=biases, outages=outages)
    return plan or None


class _InOrder(argparse.Action):
    """Keeps the source options of ``setloc calibrate`` in their command-line order (a new source
    starts at each --obs or --smartloc)."""

    def __call__(self, parser, namespace, values, option_string=None):
        seq = getattr(namespace, "ordered", None) or []
        seq.append((self.dest, values))
        namespace.ordered = seq


def _calibration_sources(ordered: list[tuple[str, Any]]):  # -> list[CalibrationSource]
    from deploy.calibrate import CalibrationSource

    out: list[CalibrationSource] = []
    for dest, value in ordered:
        if dest in ("obs", "smartloc"):
            out.append(CalibrationSource(kind="rinex" if dest == "obs" else "smartloc"))
            setattr(out[-1], dest, Path(value))
            continue
        if not out:
            raise ValueError(f"--{dest.replace('_', '-')} before any --obs or --smartloc")
        src = out[-1]
        if dest == "nav":
            src.nav.append(Path(value))
        elif dest == "truth":
            src.truth = Path(value)
        elif dest == "reference_ecef":
            src.reference_ecef = tuple(value)
        elif dest == "systems":
            src.systems = tuple(x.strip().upper() for x in value.split(",") if x.strip())
    if not out:
        raise ValueError("give at least one source: --obs F --nav F… --truth F, or --smartloc F --truth F")
    return out


def _risk_or_auto(text: str) -> float | tuple[float, ...] | None:
    """A probability, 'auto' (None), or several (``0.01,0.002``: the fix intersects their fixes)."""
    if text == "auto":
        return None
    try:
        ps = tuple(float(x) for x in text.split(","))
    except ValueError:
        msg = f"a probability, several (p1,p2,…) or 'auto', not {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not all(0 < p < 1 for p in ps):
        raise argparse.ArgumentTypeError(f"probabilities in (0, 1), not {text!r}")
    return ps[0] if len(ps) == 1 else ps


def _float_list(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"numbers separated by commas, not {text!r}") from None


def cmd_calibrate(args: argparse.Namespace) -> int:
    from deploy.calibrate import calibrate, overbound_figure

    out = Path(args.out)
    try:
        sources = _calibration_sources(getattr(args, "ordered", None) or [])
        for s in sources:
            s.check()
        if any(not 0 < p < 1 for p in args.risks):
            raise ValueError("--risks are probabilities in (0, 1)")
        if out.exists() and not args.force:
            raise ValueError(f"{out} exists: choose another --out or give --force")
    except ValueError as err:
        print(f"setloc calibrate: {err}", file=sys.stderr)
        return 2
    try:
        model, residuals = calibrate(
            sources, args.risks, args.cn0_edges, args.elevation_edges, args.confidence, args.margin
        )
    except Exception as err:  # a recording that cannot be read: say which, no traceback
        print(f"setloc calibrate: {err}", file=sys.stderr)
        return 1
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    fig = overbound_figure(model, residuals, out.with_suffix(".png"))
    pooled = [b for b in model.bins if b.system == "*"]
    print(f"{len(residuals)} residuals, {len(model.bins)} bins ({len(pooled)} pooled)")
    for b in pooled:
        at = {p: b.at(p) for p in (0.1, 0.01)}
        txt = ", ".join(f"p={p:g}: [{v[0]:.1f}, {v[1]:.1f}] m" for p, v in at.items() if v) or "too few"
        print(
            f"  C/N0 [{b.cn0[0]:g}, {b.cn0[1]:g}) el [{b.elevation[0]:g}, {b.elevation[1]:g}) n={b.n}: {txt}"
        )
    if model.odometry is not None:
        o = model.odometry
        print(f"odometry: dv_rel {o.dv_rel:g}, dv_abs {o.dv_abs:g} m/s, dw {o.dw:g} rad/s")
    print(f"model: {out} (overbounding plot {fig})")
    return 0


def _rate_model_path(value: str | None, model: Path | None) -> Path | None:
    """``--rate-model``: a model file (or shipped name) holding range-rate bounds; it needs an error
    model beside it (the ranges' bounds)."""
    from shared.gnss.error_model import ErrorModel, model_path

    if value is None:
        return None
    if model is None:
        raise ValueError("--rate-model needs an error model for the ranges (--error-model)")
    path = model_path(value).resolve()
    if not ErrorModel.load(path).rates:
        raise ValueError(
            f"--rate-model {value}: the model has no range-rate bounds (no Doppler in its sources)"
        )
    return path


def _error_model_path(value: str | None, real: bool) -> Path | None:
    """``--error-model``: a file, ``default`` (the shipped model) or ``sigma`` (Eq. 6 with the stated σ,
    no learned model). Unset: the shipped model for real data, ``sigma`` for the simulator (whose
    errors are drawn within those σ-bounds)."""
    from shared.gnss.error_model import ErrorModel, model_path

    if value is None:
        value = "default" if real else "sigma"
    if value == "sigma":
        return None
    path = model_path(value)
    ErrorModel.load(path)  # a clear error now rather than in every estimator process
    return path


def _replay_settings(args: argparse.Namespace, evaluating: bool = True):  # -> ReceiverSource
    """Receiver files and their options (``setloc eval --obs`` and ``setloc replay``), checked; an
    evaluation needs a truth and, for a moving receiver, odometry."""

    from sim_feeder.receiver import ReceiverSource

    for f in [args.obs, *(args.nav or []), args.truth, args.map, args.odometry]:
        if f and not Path(f).exists():
            raise ValueError(f"{f} does not exist")
    if not args.nav:
        raise ValueError("--obs needs at least one --nav file (broadcast ephemeris)")
    if args.odometry_from_truth and not args.truth:
        raise ValueError("--odometry-from-truth needs --truth")
    if args.odometry and args.odometry_from_truth:
        raise ValueError("--odometry FILE or --odometry-from-truth, not both")
    if args.odometry and not args.odometry_bounds:
        raise ValueError("--odometry FILE needs --odometry-bounds DV_REL DV_ABS DW")
    has_odometry = bool(args.odometry or args.odometry_from_truth)
    if evaluating and not getattr(args, "no_map", False) and not has_odometry:
        raise ValueError(
            "a moving receiver needs odometry: --odometry-from-truth (or --no-map for a static station)"
        )
    if evaluating and not args.truth and not args.reference_ecef:
        raise ValueError("give the ground truth: --truth FILE or --reference-ecef X Y Z")
    flat = None
    if args.flat_height is not None:
        h, dh = args.flat_height
        if not dh > 0:
            raise ValueError("--flat-height H DH: the margin DH must be positive")
        flat = (h, dh)
    systems = tuple(x.strip().upper() for x in args.systems.split(",") if x.strip())
    if not systems or set(systems) - {"G", "C"}:
        raise ValueError("--systems takes G, C or G,C")
    return ReceiverSource(
        obs=args.obs,
        nav=list(args.nav),
        truth=args.truth,
        reference_ecef=tuple(args.reference_ecef) if args.reference_ecef else None,
        odometry_from_truth=args.odometry_from_truth,
        map_file=args.map,
        flat_height=flat,
        systems=systems,
        duration_s=getattr(args, "duration", None),
        odometry_file=args.odometry,
        odometry_bounds=dict(zip(("dv_rel", "dv_abs", "dw"), args.odometry_bounds, strict=True))
        if args.odometry_bounds
        else None,
    )


def cmd_replay(args: argparse.Namespace) -> int:
    """Real receiver files (RINEX, or a smartLoc drive) as the simulator's streams: on the bus (a
    feeder process with the files as its ``receiver`` or ``smartloc`` key), or into a recording."""
    from shared.gnss.rinex import RinexError
    from sim_feeder.feeder import SimFeeder, SmartLocSource, record_offline
    from sim_feeder.receiver import ReplayError, build_replay
    from sim_feeder.smartloc import SmartLocError

    try:
        if args.smartloc:
            if not args.truth:
                raise ValueError("--smartloc needs --truth (the drive's ground-truth file)")
            for f in (args.smartloc, args.truth):
                if not Path(f).is_file():
                    raise ValueError(f"{f} does not exist")
            key, src = (
                "smartloc",
                SmartLocSource(
                    input=args.smartloc,
                    truth=args.truth,
                    flat_height=tuple(args.flat_height) if args.flat_height else None,
                    duration_s=args.duration,
                ),
            )
        else:
            key, src = "receiver", _replay_settings(args, evaluating=False)
    except ValueError as err:
        print(f"setloc replay: {err}", file=sys.stderr)
        return 2
    if args.offline:
        if not args.record:
            print("setloc replay: --offline needs --record FILE", file=sys.stderr)
            return 2
        try:
            run = src.run() if key == "smartloc" else build_replay(src.settings())
        except (ReplayError, RinexError, SmartLocError) as err:
            print(f"setloc replay: {err}", file=sys.stderr)
            return 2
        for note in run.notes:
            print(f"note: {note}")
        vehicle = args.vehicle or _base_config(args).vehicle
        n = record_offline(run, args.record, keys.check_vehicle(vehicle))
        print(f"recorded {n} messages ({run.duration_s:.0f} s, {len(run.epochs)} epochs) to {args.record}")
        return 0
    argv = [x for s in args.set for x in ("--set", s)]
    for k, v in src.model_dump(exclude_none=True).items():  # one TOML value per key
        argv += ["--set", f"{key}.{k}={json.dumps(list(v) if isinstance(v, tuple) else v)}"]
    argv += ["--set", f"speed={args.speed}"]
    if args.vehicle:
        argv += ["--vehicle", args.vehicle]
    if args.record:
        argv += ["--set", f"record={json.dumps(args.record)}"]
    return SimFeeder.main(argv)


def _replay_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("real receiver files (instead of a scenario)")
    g.add_argument("--obs", help="RINEX observation file (2.x or 3.x)")
    g.add_argument("--nav", action="append", help="RINEX navigation file (GPS, BeiDou); repeat for several")
    g.add_argument("--truth", help="ground truth CSV: GPS week, time of week, latitude, longitude, height")
    g.add_argument("--reference-ecef", type=float, nargs=3, metavar=("X", "Y", "Z"), help="a static point")
    g.add_argument("--reference-tolerance", type=float, default=3.0, help="how well it is known (m)")
    g.add_argument("--odometry-from-truth", action="store_true", help="synthetic odometry from the truth")
    g.add_argument("--odometry", help="odometry CSV: time of week (s), speed (m/s), yaw rate (rad/s)")
    g.add_argument(
        "--odometry-bounds",
        type=float,
        nargs=3,
        metavar=("DV_REL", "DV_ABS", "DW"),
        help="the odometry file's error bounds: |Δv| ≤ DV_REL·|v| + DV_ABS, |Δω| ≤ DW",
    )
    g.add_argument("--map", help="drivable-space mesh (PLY/OBJ/GLB) in the truth's local ENU frame")
    g.add_argument(
        "--flat-height",
        type=float,
        nargs=2,
        metavar=("H", "DH"),
        help="no map: a horizontal plane at H ± DH m (local frame) stands in (weaker)",
    )
    g.add_argument("--systems", default="G", help="constellations: G, C or G,C (default G)")
    g.add_argument("--cn0-mask", type=float, default=35.0, help="dB-Hz: weaker signals are not used")


def cmd_report(args: argparse.Namespace) -> int:
    from deploy.report import ReportError, table_markdown, write_report
    from shared.protocol.runlog import RunLogError

    try:
        summary = write_report(args.run_dir, alert_limit=args.alert_limit, figures=not args.no_figures)
    except (ReportError, RunLogError) as err:
        print(f"setloc report: {err}", file=sys.stderr)
        return 1
    print(table_markdown(summary))
    print(f"report: {args.run_dir}/report.md (summary.json, {len(summary['figures'])} figures)")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    base = _base_config(args)
    scope = args.scope or base.vehicle
    selector = f"{keys.ROOT}/{scope}/status/**"
    try:
        with Bus(base.bus) as bus:
            replies = bus.get(selector, ServiceStatus, timeout=args.timeout, wait=True)
    except BusError as err:
        print(f"setloc status: {err}", file=sys.stderr)
        return 1
    if not replies:
        print(f"setloc status: no process answered on {selector} within {args.timeout:g} s", file=sys.stderr)
        return 1
    for k, st in sorted(replies, key=lambda r: r[0]):
        if args.json:
            print(json.dumps({"key": k, **to_jsonable(st)}))
        else:
            c = st.counters
            print(
                f"{st.service}/{st.instance}  pid {st.pid}  up {st.uptime_s:.0f}s  in {c.get('in', 0)}  "
                f"out {c.get('out', 0)}  dropped {c.get('dropped', 0)}  errors {c.get('errors', 0)}"
            )
    return 0


def _load_run(args: argparse.Namespace):
    from sim_feeder.generate import simulate
    from sim_feeder.scenario import load_scenario

    scn = load_scenario(args.scenario)
    if getattr(args, "duration", None) is not None:
        scn.route.duration_s = args.duration
    return simulate(scn)


def cmd_sim(args: argparse.Namespace) -> int:
    from sim_feeder.feeder import SimFeeder, histogram_text, record_offline
    from sim_feeder.scenario import ScenarioError

    try:
        if args.offline or args.plot:
            if args.offline and not args.record:
                print("setloc sim: --offline needs --record FILE", file=sys.stderr)
                return 2
            run = _load_run(args)
            print(histogram_text(run))
            if args.plot:
                from sim_feeder.plot import plot_run

                print(f"plot: {plot_run(run, args.plot)}")
            if args.offline:
                vehicle = args.vehicle or _base_config(args).vehicle
                n = record_offline(run, args.record, keys.check_vehicle(vehicle))
                print(f"recorded {n} messages ({run.duration_s:.0f} s of data) to {args.record}")
            return 0
    except ScenarioError as err:
        print(f"setloc sim: {err}", file=sys.stderr)
        return 2
    argv = [x for s in args.set for x in ("--set", s)]
    argv += ["--set", f"scenario={json.dumps(args.scenario)}", "--set", f"speed={args.speed}"]
    if args.vehicle:
        argv += ["--vehicle", args.vehicle]
    if args.record:
        argv += ["--set", f"record={json.dumps(args.record)}"]
    if args.replay:
        argv += ["--set", f"replay={json.dumps(args.replay)}"]
    if args.duration is not None:
        argv += ["--set", f"duration_s={args.duration}"]
    return SimFeeder.main(argv)


def cmd_map_build(args: argparse.Namespace) -> int:
    """A map's files: drivable mesh and buildings (PLY), road segments (roads.json) and map.json,
    from a scenario's city or from an OpenStreetMap extract (``--osm``)."""
    from sim_feeder.city import build_city
    from sim_feeder.osm import OsmError
    from sim_feeder.scenario import CityConfig, ScenarioError, load_scenario

    try:
        if args.osm:
            kw: dict[str, Any] = {"osm": str(Path(args.osm).resolve()), "slope": args.slope}
            if args.bbox is not None:
                kw["osm_bbox"] = args.bbox
            if args.origin is not None:
                kw["origin"] = args.origin
            if args.building_height is not None:
                kw["building_height"] = args.building_height
            if not Path(args.osm).is_file():
                raise ScenarioError(f"{args.osm}: no such OSM file")
            cfg, seed, source = CityConfig(**kw), args.seed, {"osm": kw["osm"]}
        else:
            scn = load_scenario(args.scenario)
            cfg, seed, source = scn.city, scn.seed, {"scenario": scn.name}
        city = build_city(cfg, seed)
    except (ScenarioError, OsmError, ValueError) as err:
        print(f"setloc map build: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "drivable.ply").write_bytes(city.drivable_ply)
    (out / "buildings.ply").write_bytes(city.buildings_ply)
    roads = [s.model_dump() for s in city.published_segments]
    (out / "roads.json").write_text(json.dumps(roads) + "\n")
    net = city.network
    meta = {
        "map_id": city.map_id,
        **source,
        "origin": list(cfg.origin or []),
        "frame": "local ENU (m) at origin; the drivable mesh is at antenna height",
        "drivable": {"vertices": len(city.drivable.vertices), "faces": len(city.drivable.faces)},
        "buildings": len(city.footprints),
        "road_segments": len(roads),
        "bounds": city.drivable.bounds.tolist(),
    }
    if net is not None:
        meta["skipped"] = dict(net.skipped)
    (out / "map.json").write_text(json.dumps(meta, indent=2, ensure_ascii=False) + "\n")
    print(
        f"map {city.map_id}: {len(roads)} road segments, {len(city.footprints)} buildings → "
        f"{out / 'drivable.ply'}, {out / 'buildings.ply'}, {out / 'roads.json'}, {out / 'map.json'}"
    )
    for what, n in sorted(meta.get("skipped", {}).items()):
        print(f"  skipped: {what}: {n}")
    return 0


def _floats(count: int):
    def parse(text: str) -> list[float]:
        try:
            values = [float(x) for x in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: want {count} comma-separated numbers") from None
        if len(values) != count:
            raise argparse.ArgumentTypeError(f"{text!r}: want {count} comma-separated numbers")
        return values

    return parse


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (x > 0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, not {text}")
    return x


def _eval_live_run(args: argparse.Namespace) -> int:
    """``setloc eval --live-run DIR``: the recorded live run through the pipeline, compared, reported."""
    from deploy.evaluate import check_out
    from deploy.relive import AGREEMENT, replay_live
    from deploy.report import ReportError, table_markdown, write_report
    from shared.protocol.runlog import RunLogError

    out = Path(args.out)
    try:
        check_out(out)
        figures = replay_live(Path(args.live_run), out, args.round_latency)
        summary = write_report(out, alert_limit=args.alert_limit)
    except (FileExistsError, RunLogError, ReportError) as err:
        print(f"setloc eval: {err}", file=sys.stderr)
        return 2
    print(
        f"{figures['live_rounds']} live rounds, {figures['matched']} replayed from the same newest fix,"
        f" {figures['same_buffer']} with the same fixes in the horizon ({figures['same_buffer_share']:.1%})"
    )
    print(table_markdown(summary))
    print(f"agreement: {out / AGREEMENT}; report: {out / 'report.md'}")
    return 0


def _non_negative(text: str) -> float:
    x = 0.0 if text.strip() == "0" else None
    return x if x is not None else _positive(text)


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, not {n}")
    return n


ZENOH_CONFIG_HELP = (
    "Zenoh JSON5 configuration to start from (deploy/zenoh/); same as SETLOC_BUS__CONFIG_FILE, "
    "which the processes of 'setloc up' inherit"
)


def parser() -> argparse.ArgumentParser:
    from shared.gnss.error_model import DEFAULT_CN0_EDGES, DEFAULT_ELEVATION_EDGES, DEFAULT_RISKS

    p = argparse.ArgumentParser(prog="setloc", description="Guaranteed localization confidence domains.")
    sub = p.add_subparsers(dest="command", required=True)
    on_bus = argparse.ArgumentParser(add_help=False)
    on_bus.add_argument("--zenoh-config", metavar="FILE", help=ZENOH_CONFIG_HELP)

    up = sub.add_parser("up", help="run a stack of processes (default: the local stack)", parents=[on_bus])
    up.add_argument("--stack", default="local", help="stack name in deploy/stacks, or a stack file path")
    one_or_fleet = up.add_mutually_exclusive_group()
    one_or_fleet.add_argument("--vehicle", help="vehicle id (default: SETLOC_VEHICLE or car1)")
    one_or_fleet.add_argument(
        "--vehicles",
        type=_fleet_list,
        help="a fleet on one stack: vehicle ids, comma-separated (vehicle processes run once per vehicle); "
        "V=SCENARIO gives a vehicle a scenario of its own (default: --scenario, else the stack's)",
    )
    up.add_argument("--run-dir", help="run folder (default: runs/<date-time>)")
    up.add_argument("--duration", type=float, help="stop after this many seconds")
    up.add_argument("--ready-timeout", type=float, default=60.0, help="seconds each process has to come up")
    up.add_argument("--quiet", action="store_true", help="do not stream the processes' logs")
    up.add_argument(
        "--pose-gap",
        type=float,
        default=5.0,
        help="seconds without a pose (while the feeder runs) that make the run not healthy (default 5)",
    )
    up.add_argument(
        "--record", action="store_true", help="record the run into its folder (then: setloc report RUN_DIR)"
    )
    up.add_argument("--scenario", help="scenario for the stack's {scenario} (default: the stack's own)")
    up.add_argument(
        "--error-model",
        metavar="M",
        help="a learned error model (file or shipped name) for the positioner, horizon, predictor and CPF",
    )
    up.set_defaults(fn=cmd_up)

    router = sub.add_parser("router", help="run a Zenoh router (Python process)", parents=[on_bus])
    router.add_argument(
        "--listen", action="append", help="endpoint to listen on (default: the bus connect list)"
    )
    router.add_argument("--connect", action="append", help="other router to join")
    router.add_argument("--instance", default="0")
    router.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    router.set_defaults(fn=cmd_router)

    certs = sub.add_parser("certs", help="make a CA and the certificates of a TLS deployment")
    certs.add_argument("--out", required=True, help="folder to write (SETLOC_BUS__TLS_DIR of every process)")
    certs.add_argument(
        "--router-name",
        action="append",
        required=True,
        help="an address or host name clients dial the router at (repeat for several)",
    )
    certs.add_argument(
        "--role", action="append", help="roles to certify (default: sensor, estimator, worker, viewer)"
    )
    certs.add_argument("--days", type=int, default=365, help="validity (days)")
    certs.add_argument("--force", action="store_true", help="replace an existing CA")
    certs.set_defaults(fn=cmd_certs)

    pose = sub.add_parser("pose", help="ask the stack for a vehicle's pose domain", parents=[on_bus])
    pose.add_argument("--vehicle")
    pose.add_argument("--at", type=float, help="data time (s) to answer from the pose ring buffer")
    pose.add_argument("--timeout", type=float, default=2.0)
    pose.add_argument("--json", action="store_true", help="one JSON object per answer")
    pose.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    pose.set_defaults(fn=cmd_pose)

    sim = sub.add_parser(
        "sim", help="run the simulator: publish a scenario on the bus, record it, plot it", parents=[on_bus]
    )
    sim.add_argument("--scenario", default="paris-loop", help="built-in scenario name or TOML file")
    sim.add_argument("--speed", type=float, default=1.0, help="speed factor against real time")
    sim.add_argument("--duration", type=float, help="cut the scenario after this many seconds of data")
    sim.add_argument("--record", help="record what is published to this MCAP file")
    sim.add_argument(
        "--offline", action="store_true", help="no bus: generate the recording as fast as it goes"
    )
    sim.add_argument("--replay", help="publish a recording instead of simulating")
    sim.add_argument("--plot", help="write a PNG of the map, the route and a sky plot (no bus)")
    sim.add_argument("--vehicle")
    sim.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sim.set_defaults(fn=cmd_sim)

    mp = sub.add_parser("map", help="maps")
    msub = mp.add_subparsers(dest="map_command", required=True)
    build = msub.add_parser(
        "build",
        help="write a map's drivable mesh and buildings (PLY), road segments and map.json, from a "
        "scenario or an OpenStreetMap extract",
    )
    build.add_argument("--scenario", default="paris-loop")
    build.add_argument("--osm", help="an OpenStreetMap XML extract (.osm, .osm.bz2) instead of a scenario")
    build.add_argument(
        "--bbox", type=_floats(4), help="MIN_LON,MIN_LAT,MAX_LON,MAX_LAT (default: the file's bounds)"
    )
    build.add_argument(
        "--origin", type=_floats(3), help="LAT,LON,H of the frame (default: the bbox's centre)"
    )
    build.add_argument("--slope", type=_floats(2), default=[0.0, 0.0], help="terrain slope E,N (m/m; flat)")
    build.add_argument(
        "--building-height", type=_floats(2), help="LO,HI m drawn where OSM gives no height (12,40)"
    )
    build.add_argument("--seed", type=int, default=0, help="seed of the drawn building heights")
    build.add_argument("--out", default="runs/map")
    build.set_defaults(fn=cmd_map_build)

    wt = sub.add_parser(
        "watch", help="a live view of a vehicle: mode, protection levels, alarms, rates", parents=[on_bus]
    )
    one_or_all = wt.add_mutually_exclusive_group()
    one_or_all.add_argument("--vehicle")
    one_or_all.add_argument("--fleet", action="store_true", help="every vehicle of the stack, one line each")
    wt.add_argument("--duration", type=float, help="stop after this many seconds")
    wt.add_argument("--once", action="store_true", help="print one view after --duration (default 3 s)")
    wt.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    wt.set_defaults(fn=cmd_watch)

    vw = sub.add_parser(
        "view",
        help="a live view in Foxglove (WebSocket) and in the browser (a map page): domains, truth, alarms",
        parents=[on_bus],
    )
    one_or_fleet = vw.add_mutually_exclusive_group()
    one_or_fleet.add_argument("--vehicle", help="one vehicle (default: SETLOC_VEHICLE or car1)")
    one_or_fleet.add_argument("--fleet", action="store_true", help="every vehicle on the bus")
    vw.add_argument(
        "--host", default="127.0.0.1", help="address both servers listen on (beyond loopback: needs --token)"
    )
    vw.add_argument(
        "--token",
        help="the token every request of the page must carry (default: SETLOC_VIEW_TOKEN; auto: draw one);"
        " needed beyond loopback, where Foxglove stays on loopback",
    )
    vw.add_argument("--port", type=int, default=8765, help="Foxglove WebSocket port (0: any free one)")
    vw.add_argument("--http-port", type=int, default=8080, help="the browser page's port (0: any free one)")
    vw.add_argument("--max-boxes", type=int, default=300, help="boxes per domain drawn (more are merged)")
    vw.add_argument(
        "--heading-scale", type=float, default=5.0, help="Foxglove: a cube's height per radian (0: flat)"
    )
    vw.add_argument("--duration", type=float, help="stop after this many seconds")
    vw.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    vw.set_defaults(fn=cmd_view)

    fx = sub.add_parser("foxglove", help="write a run folder's foxglove.mcap (Foxglove's schemas)")
    fx.add_argument("run_dir", help="a run folder (setloc up --record, setloc eval)")
    fx.add_argument("--max-boxes", type=int, help="cubes per domain, more are merged outward (default 500)")
    fx.add_argument(
        "--heading-scale", type=float, default=5.0, help="a cube's height per radian of heading (0: flat)"
    )
    fx.set_defaults(fn=cmd_foxglove)

    ev = sub.add_parser("eval", help="run the estimators offline on a scenario and write the report")
    ev.add_argument("--scenario", default="paris-loop", help="built-in scenario name or TOML file")
    ev.add_argument("--q", type=_q_list, default=[0, 1], help="SMHF variants: tolerated wrong fixes (0,1)")
    ev.add_argument("--cpf", action="store_true", help="also run the constrained particle filter")
    ev.add_argument("--out", required=True, help="run folder to write")
    ev.add_argument(
        "--live-run",
        metavar="DIR",
        help="replay a recorded live run (setloc up --record) through the pipeline and compare its rounds",
    )
    ev.add_argument(
        "--duration", type=_positive, help="cut the scenario (the recording) after this many seconds of data"
    )
    ev.add_argument(
        "--round-every",
        type=_non_negative,
        default=0.0,
        help="data seconds between robust rounds (default 0: a round per fix, as live)",
    )
    ev.add_argument(
        "--workers",
        type=_count,
        default=0,
        help="solve the rounds on this many SIVIA worker processes over the bus (default 0: in-process)",
    )
    ev.add_argument(
        "--round-latency",
        type=_non_negative,
        help="stated delay (s) from a round's start to its result at the predictor (default: measured)",
    )
    ev.add_argument(
        "--fix-latency",
        type=_non_negative,
        help="stated delay (s) from an epoch to its fix at the horizon (default: measured)",
    )
    ev.add_argument("--budget", type=_positive, default=0.4, help="compute budget of a robust round (s)")
    ev.add_argument(
        "--fix-budget", type=_positive, help="compute budget of the positioner per epoch (s; default 0.3)"
    )
    ev.add_argument("--risk", type=float, default=1e-3, help="target pose risk R")
    ev.add_argument("--particles", type=int, default=3000, help="CPF particles")
    ev.add_argument("--jobs", type=_count, default=0, help="estimators run at once (default 0: one per core)")
    ev.add_argument("--alert-limit", type=_positive, default=10.0, help="alert limit (m) of the report")
    ev.add_argument("--quiet", action="store_true", help="no progress bars")
    ev.add_argument("--no-map", action="store_true", help="no map: the positioner's 4D problem (fixes only)")
    ev.add_argument("--smartloc", help="a smartLoc input file (with --truth: its ground-truth file)")
    ev.add_argument(
        "--error-model",
        metavar="F",
        help="pseudorange/odometry error model: a file from 'setloc calibrate', a shipped one (berlin = "
        "'default', hong-kong, geonet-3040, geonet-0759) or 'sigma' (Eq. 6 with the stated σ); default: "
        "'default' for real data, 'sigma' for the simulator",
    )
    ev.add_argument(
        "--rate-model",
        metavar="F",
        help="the range rates' (Doppler) bounds of this model (a file from 'setloc calibrate' on a "
        "recording with Doppler) instead of --error-model's: with them the SMHF spends a tenth of R on "
        "the heading the fixes' velocity domains give",
    )
    ev.add_argument(
        "--allow-self-eval",
        action="store_true",
        help="evaluate even when the model was learned from this data (marked loudly in the report)",
    )
    ev.add_argument(
        "--no-prior-fixes", action="store_true", help="also the positioner without the pose prior"
    )
    ev.add_argument(
        "--density",
        type=_positive,
        help="the position buffer's spacing ratio: a fix whose box scaled by it meets the last one's is "
        "not buffered (§V-A; default 2, the paper's, with the σ-bounds; 0.1 with a learned model, "
        "whose fixes are tens to hundreds of metres wide and would all meet)",
    )
    ev.add_argument(
        "--no-pose-prior",
        action="store_true",
        help="the SMHF's positioner solves each epoch in the map's region, not around the predicted pose",
    )
    ev.add_argument("--wls", action="store_true", help="also weighted least squares per epoch (baseline)")
    ev.add_argument(
        "--no-foxglove",
        action="store_true",
        help="do not write foxglove.mcap (the run in Foxglove's schemas)",
    )
    ev.add_argument(
        "--measurement-risk",
        type=_risk_or_auto,
        default=0.01,
        help="with an error model: the per-pseudorange risk of its bounds (default 0.01; 'auto': the "
        "largest of the model's that leaves enough satellites; several, p1,p2,…: the intersection of "
        "the fixes at each, each at the fix's risk over their count)",
    )
    ev.add_argument(
        "--fault-bias",
        nargs="+",
        action="append",
        default=[],
        metavar="ARG",
        help="inject a range error: START DURATION METRES [PRN] (s from the run's first epoch; without "
        "PRN the highest satellite used at START); repeatable",
    )
    ev.add_argument(
        "--fault-outage",
        nargs=2,
        action="append",
        default=[],
        metavar=("START", "DURATION"),
        help="inject an outage: no pseudorange from START for DURATION s; repeatable (the report gives "
        "the availability after the last one)",
    )
    _replay_options(ev)
    ev.set_defaults(fn=cmd_eval)

    cal = sub.add_parser(
        "calibrate",
        help="learn an error model (pseudorange and odometry bounds) from recordings with truth",
        description="sources: (--obs F --nav F… --truth F | --smartloc F --truth F)…, each option "
        "applying to the last --obs or --smartloc",
    )
    cal.add_argument("--out", required=True, help="the model file (TOML) to write; a PNG goes beside it")
    cal.add_argument("--force", action="store_true", help="replace an existing model file")
    cal.add_argument("--obs", action=_InOrder, help="a RINEX observation file (starts a source)")
    cal.add_argument("--nav", action=_InOrder, help="its navigation file (repeat for several)")
    cal.add_argument("--smartloc", action=_InOrder, help="a smartLoc input file (starts a source)")
    cal.add_argument("--truth", action=_InOrder, help="the source's ground truth file")
    cal.add_argument("--reference-ecef", action=_InOrder, type=float, nargs=3, metavar=("X", "Y", "Z"))
    cal.add_argument("--systems", action=_InOrder, help="RINEX constellations (default G,C)")
    cal.add_argument(
        "--risks", type=_float_list, default=list(DEFAULT_RISKS), help="per-measurement risks of the bounds"
    )
    cal.add_argument("--cn0-edges", type=_float_list, default=list(DEFAULT_CN0_EDGES), help="dB-Hz")
    cal.add_argument(
        "--elevation-edges", type=_float_list, default=list(DEFAULT_ELEVATION_EDGES), help="degrees"
    )
    cal.add_argument("--confidence", type=float, default=0.95, help="of the upper confidence limit")
    cal.add_argument("--margin", type=float, default=0.5, help="m added to each side of every bound")
    cal.set_defaults(fn=cmd_calibrate)

    rl = sub.add_parser(
        "replay", help="publish real receiver files (RINEX) as the simulator publishes", parents=[on_bus]
    )
    rl.add_argument("--speed", type=_positive, default=1.0, help="speed factor against real time")
    rl.add_argument("--duration", type=_positive, help="keep this many seconds from the start (of the truth)")
    rl.add_argument("--record", help="record what is published to this MCAP file")
    rl.add_argument("--offline", action="store_true", help="no bus: write the recording as fast as it goes")
    rl.add_argument("--vehicle")
    rl.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    _replay_options(rl)
    rl.add_argument("--smartloc", help="a smartLoc input file (with --truth) instead of RINEX")
    rl.set_defaults(fn=cmd_replay, no_map=False)

    rp = sub.add_parser("report", help="Table I, integrity figures and plots of a run folder")
    rp.add_argument("run_dir", help="a run folder from 'setloc eval' or 'setloc up --record'")
    rp.add_argument("--alert-limit", type=_positive, default=10.0, help="alert limit (m)")
    rp.add_argument("--no-figures", action="store_true", help="summary.json and report.md only")
    rp.set_defaults(fn=cmd_report)

    status = sub.add_parser(
        "status", help="counters of every process of a vehicle (or of the pool)", parents=[on_bus]
    )
    status.add_argument("--vehicle")
    status.add_argument("--scope", help="'pool' for the shared processes")
    status.add_argument("--timeout", type=float, default=2.0)
    status.add_argument("--json", action="store_true")
    status.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    status.set_defaults(fn=cmd_status)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if getattr(args, "zenoh_config", None):
        path = Path(args.zenoh_config)
        if not path.is_file():
            print(f"setloc {args.command}: --zenoh-config: no file {path}", file=sys.stderr)
            return 2
        os.environ["SETLOC_BUS__CONFIG_FILE"] = str(path.resolve())  # this process and its children
    try:
        return args.fn(args)
    except (ConfigError, keys.InvalidKey, BusError) as err:
        print(f"setloc {args.command}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
