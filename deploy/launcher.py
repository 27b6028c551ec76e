"""``setloc up``: start a stack of processes, wait until each is alive, stream their logs, stop cleanly.

A stack file (TOML, in ``deploy/stacks/`` or any path) lists processes in start order::

    [[process]]
    name = "recorder"                      # log prefix; also the service name in its liveliness key
    cmd = ["python", "-m", "services.recorder", "--set", "run_dir={run_dir}"]
    ready = "alive"             # wait for setloc/<veh>/alive/<name>/<instance>; or a key; or "none"
    restart = "no"                         # or "on-failure"
    max_restarts = 3
    ends_run = false                       # true: its clean exit ends the run (e.g. a feeder)
    record = false                         # true: started only when recording (setloc up --record)

A stack may name its ``scenario`` (top level); ``setloc up --scenario`` overrides it. ``python`` in
``cmd`` is this interpreter; ``{vehicle}``, ``{run_dir}``, ``{instance}`` and ``{scenario}`` are
substituted. Every process gets the launcher's environment plus ``SETLOC_VEHICLE``. With
``--record`` the run folder also gets ``run.json`` (stack, vehicle, scenario), which
``setloc report`` reads.

A fleet (``setloc up --vehicles car1,car2``) runs one copy of every process whose ``cmd`` names
``{vehicle}`` per vehicle (its log prefix ``name@vehicle``, its ``{run_dir}`` the run folder's
``<vehicle>/`` with its own ``run.json``), and one of every other process (the router, the worker
pool) for all of them. ``car2=paris-offmap`` gives a vehicle its own ``{scenario}`` (and so its own
map: its recorder keeps the one its feeder serves on ``setloc/<vehicle>/map``). The run is complete
when every ``ends_run`` process has exited cleanly.

Exit codes: 0 the run was healthy (every process started and stopped cleanly, and no vehicle's pose
stream stopped for more than ``pose_gap_s`` once it had begun, while its feeder still ran); 1 a process
crashed (or had to be killed) while running, or a pose stream stopped; 2 the stack could not start
(bad stack file, a process that exited or did not announce liveliness in time — named, with its last
log lines).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from shared.protocol import keys
from shared.protocol.config import explain, load_config
from shared.protocol.messages import PoseDomain
from shared.transport.bus import Bus, BusConfig, stop_event

STACKS_DIR = Path(__file__).with_name("stacks")


class ProcessSpec(BaseModel):
    """One process of a stack file."""

    model_config = ConfigDict(extra="forbid")

    name: str
    cmd: list[str] = Field(min_length=1)
    instance: str = "0"
    ready: str = "alive"
    restart: Literal["no", "on-failure"] = "no"
    ends_run: bool = False  # when this process exits with code 0, the run is complete: stop the stack
    max_restarts: int = Field(3, ge=0)
    stop_timeout_s: float = Field(5.0, gt=0)
    ready_timeout_s: float | None = Field(None, gt=0)  # its own start-up limit (None: `--ready-timeout`)
    record: bool = False  # a recording process: started only when the run is recorded

    @property
    def per_vehicle(self) -> bool:
        """One copy per vehicle of a fleet: the processes whose command names the vehicle."""
        return any("{vehicle}" in a for a in self.cmd)


class StackSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    description: str = ""
    scenario: str | None = None  # what {scenario} stands for in the commands
    process: list[ProcessSpec] = Field(min_length=1)


class StackError(RuntimeError):
    """A stack that cannot be loaded or started."""


def find_stack(name_or_path: str) -> Path:
    """A stack file by name (``deploy/stacks/<name>.toml``) or by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.exists():
            raise StackError(f"stack file {path} does not exist")
        return path
    candidate = STACKS_DIR / f"{name_or_path}.toml"
    if not candidate.exists():
        known = ", ".join(sorted(p.stem for p in STACKS_DIR.glob("*.toml")))
        raise StackError(f"unknown stack {name_or_path!r}; known stacks: {known}")
    return candidate


def load_stack(path: Path) -> StackSpec:
    try:
        spec = StackSpec.model_validate(tomllib.loads(path.read_text()))
    except tomllib.TOMLDecodeError as exc:
        raise StackError(f"{path}: not valid TOML: {exc}") from None
    except ValidationError as err:
        raise StackError(f"{path}: invalid stack file:\n{explain(err)}") from None
    names = [p.name for p in spec.process]
    if len(set(names)) != len(names):
        raise StackError(f"{path}: process names must be unique")
    return spec


def _die_with_parent() -> None:
    """In the child before exec: get SIGTERM if the launcher dies, so that no process is orphaned."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Child:
    spec: ProcessSpec
    argv: list[str]
    ready_key: str | None
    label: str
    vehicle: str
    proc: subprocess.Popen[bytes] | None = None
    tail: deque[str] = field(default_factory=lambda: deque(maxlen=40))
    restarts: int = 0
    state: str = "pending"
    exit_code: int | None = None
    reader: threading.Thread | None = None
    announced: threading.Event = field(default_factory=threading.Event)  # its ready token was seen
    watcher: object | None = None  # the liveliness subscriber that sets ``announced``


class Launcher:
    """Runs one stack (see the module docstring)."""

    def __init__(
        self,
        stack: StackSpec,
        vehicle: str,
        run_dir: Path,
        ready_timeout_s: float = 60.0,
        bus_config: BusConfig | None = None,
        quiet: bool = False,
        out: object = None,
        record: bool = False,
        scenario: str | None = None,
        fleet: list[str] | None = None,
        pose_gap_s: float = 5.0,
    ) -> None:
        self.stack = stack
        self.pose_gap_s = pose_gap_s
        self._pose_lock = threading.Lock()
        self._last_pose: dict[str, float] = {}  # vehicle → monotonic time of its last pose
        self._last_put: dict[str, float | None] = {}  # vehicle → its last pose's put time (HLC)
        self._pose_gaps: dict[str, list[float]] = {}  # vehicle → the gaps over pose_gap_s (s)
        self._stopped: set[str] = set()  # vehicles whose pose stream is stopped now
        self.is_fleet = fleet is not None
        # a fleet's entries are V or V=SCENARIO (a vehicle on a scenario, and so a map, of its own)
        entries = [e.partition("=") for e in (fleet or [vehicle])]
        self.fleet = [keys.check_vehicle(v) for v, _, _ in entries]
        self.vehicle = keys.check_vehicle(self.fleet[0] if fleet else vehicle)
        self.scenario = scenario or stack.scenario
        self.scenarios = {v: sc or self.scenario for v, _, sc in entries}
        if len(set(self.fleet)) != len(self.fleet):
            raise StackError(f"a vehicle appears twice in the fleet {','.join(self.fleet)}")
        self.run_dir = run_dir
        self.record = record
        self.ready_timeout_s = ready_timeout_s
        self.bus_config = bus_config or BusConfig()
        self.quiet = quiet
        self._out = out or sys.stdout
        self._print_lock = threading.Lock()
        self.children = [
            self._child(p, v)
            for p in stack.process
            if record or not p.record
            for v in (self.fleet if p.per_vehicle else [self.vehicle])
        ]
        self.env = dict(os.environ, SETLOC_VEHICLE=self.vehicle, PYTHONUNBUFFERED="1")
        self.width = max(len(c.label) for c in self.children)

    def vehicle_dir(self, vehicle: str) -> Path:
        """Run folder of one vehicle: the run folder itself, or its ``<vehicle>/`` in a fleet."""
        return self.run_dir / vehicle if self.is_fleet else self.run_dir

    def _child(self, spec: ProcessSpec, vehicle: str) -> Child:
        subst = {
            "vehicle": vehicle,
            "run_dir": str(self.vehicle_dir(vehicle) if spec.per_vehicle else self.run_dir),
            "instance": spec.instance,
            "scenario": (self.scenarios.get(vehicle) if spec.per_vehicle else self.scenario) or "",
        }
        if "{scenario}" in " ".join(spec.cmd) and not subst["scenario"]:
            raise StackError(f"{spec.name} needs a scenario: give --scenario or 'scenario' in the stack file")
        argv = [sys.executable if a == "python" else a.format(**subst) for a in spec.cmd]
        if spec.ready == "none":
            ready = None
        elif spec.ready == "alive":
            ready = keys.alive(vehicle, spec.name, spec.instance)
        else:
            ready = spec.ready.format(**subst)
        label = f"{spec.name}@{vehicle}" if spec.per_vehicle and self.is_fleet else spec.name
        return Child(spec, argv, ready, label, vehicle)

    # -- output -----------------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        with self._print_lock:
            print(f"{'setloc':>{self.width}} | {text}", file=self._out, flush=True)

    def _pump(self, child: Child) -> None:
        assert child.proc is not None and child.proc.stdout is not None
        for raw in child.proc.stdout:
            line = raw.decode(errors="replace").rstrip("\n")
            child.tail.append(line)
            if not self.quiet:
                with self._print_lock:
                    print(f"{child.label:>{self.width}} | {line}", file=self._out, flush=True)

    def _last_lines(self, child: Child, n: int = 15) -> str:
        if child.reader is not None:
            child.reader.join(timeout=1.0)
        lines = list(child.tail)[-n:]
        return "\n".join(f"    {line}" for line in lines) if lines else "    (no output)"

    # -- processes --------------------------------------------------------------------------------------
    def _watch_ready(self, bus: Bus, child: Child) -> None:
        """Follow ``child``'s ready token from before it starts: a process that announces itself and
        exits at once has started (its exit is a crash, said as one), even when a query would come
        too late to see its token."""
        if child.ready_key is None or child.watcher is not None:
            return

        def on_change(_key: str, alive: bool) -> None:
            if alive:
                child.announced.set()

        child.watcher = bus.watch(child.ready_key, on_change)

    def _spawn(self, child: Child) -> None:
        child.announced.clear()
        child.proc = subprocess.Popen(
            child.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=dict(self.env, SETLOC_VEHICLE=child.vehicle),
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops the others in order
            preexec_fn=_die_with_parent,
        )
        child.state = "starting"
        child.exit_code = None
        child.reader = threading.Thread(target=self._pump, args=(child,), daemon=True)
        child.reader.start()

    def _wait_ready(self, bus: Bus, child: Child, stop: threading.Event) -> None:
        assert child.proc is not None
        limit = child.spec.ready_timeout_s or self.ready_timeout_s
        deadline = time.monotonic() + limit
        while child.ready_key is not None:
            if child.announced.is_set():
                break
            if child.proc.poll() is not None:
                if child.announced.wait(1.0):  # it announced itself before exiting: its token may lag
                    break
                child.state, child.exit_code = "failed", child.proc.returncode
                raise StackError(
                    f"{child.label} exited with code {child.proc.returncode} during start-up; "
                    f"its last lines:\n{self._last_lines(child)}"
                )
            if child.announced.wait(0.25) or bus.alive(child.ready_key, timeout=0.5):
                break
            if stop.is_set():
                raise StackError("interrupted during start-up")
            if time.monotonic() > deadline:
                child.state = "failed"
                raise StackError(
                    f"{child.label} did not announce liveliness on {child.ready_key} within "
                    f"{limit:g} s; its last lines:\n{self._last_lines(child)}"
                )
            time.sleep(0.05)
        child.state = "running"
        self.say(f"{child.label} is up (pid {child.proc.pid})")

    def _stop_all(self) -> bool:
        """SIGTERM every live process (the last started first), SIGKILL it after its stop timeout.

        Returns True when every process stopped by itself with exit code 0.
        """
        clean = True
        for child in reversed(self.children):
            proc = child.proc
            if proc is None or proc.poll() is not None:
                continue
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=child.spec.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.say(f"{child.label} ignored SIGTERM for {child.spec.stop_timeout_s:g} s: killing it")
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                child.state = "killed"
                clean = False
            child.exit_code = proc.returncode
            if child.state != "killed":
                child.state = "stopped" if proc.returncode == 0 else "failed"
                if proc.returncode != 0:
                    clean = False
                    self.say(f"{child.label} exited with code {proc.returncode} on stop")
            if child.reader is not None:
                child.reader.join(timeout=1.0)
        return clean

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> int:
        """Start the stack, supervise it until ``stop`` (SIGINT/SIGTERM) or ``duration_s``; exit code."""
        stop = stop or stop_event()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.record:
            from shared.protocol.runlog import write_info

            for vehicle in self.fleet:
                write_info(
                    self.vehicle_dir(vehicle),
                    kind="realtime",
                    stack=self.stack.description,
                    vehicle=vehicle,
                    scenario=self.scenarios.get(vehicle),
                    started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                )
        healthy = True
        code = 0
        with Bus(self.bus_config) as bus:
            try:
                for child in self.children:
                    self.say(f"starting {child.label}: {' '.join(child.argv)}")
                    self._watch_ready(bus, child)
                    self._spawn(child)
                    self._wait_ready(bus, child, stop)
            except StackError as err:
                self.say(f"stack failed to start: {err}")
                self._stop_all()
                self._report()
                return 2
            self.say(f"stack is up ({len(self.children)} processes); Ctrl-C stops it")
            bus.subscribe(f"{keys.ROOT}/*/pose", PoseDomain, self._on_pose, published=True)
            t_end = time.monotonic() + duration_s if duration_s else None
            while not stop.is_set():
                if t_end is not None and time.monotonic() >= t_end:
                    self.say(f"duration of {duration_s:g} s reached")
                    break
                state = self._supervise(bus, stop)
                if state != "running":
                    healthy = state == "finished"
                    break
                self._watch_poses()
                stop.wait(0.1)
            self.say("stopping")
            if not self._stop_all():
                healthy = False
            now = time.monotonic()
            for v in sorted(self._stopped):  # still stopped when the run ended
                self._pose_gaps.setdefault(v, []).append(now - self._last_pose[v])
            if self._pose_gaps:
                healthy = False
                for v, gaps in sorted(self._pose_gaps.items()):
                    self.say(f"pose stream of {v} stopped {len(gaps)} time(s), longest {max(gaps):.1f} s")
        code = 0 if healthy else 1
        self._report()
        if self.record:
            self._export_foxglove()
        self.say("run was healthy" if healthy else "run was NOT healthy")
        return code

    def _export_foxglove(self) -> None:
        """Each recorded vehicle's run in Foxglove's schemas (``foxglove.mcap``); a failure is said,
        never fatal: the run logs are the recording."""
        from deploy.foxglove_export import export_run

        for vehicle in self.fleet:
            folder = self.vehicle_dir(vehicle)
            try:
                path, counts = export_run(folder)
            except Exception as exc:
                self.say(f"no Foxglove recording for {vehicle}: {type(exc).__name__}: {exc}")
                continue
            self.say(f"Foxglove recording: {path} ({sum(counts.values())} messages, {len(counts)} channels)")

    def _on_pose(self, pose: PoseDomain, key: str, now: float, put: float | None) -> None:
        """A pose arrived (``now``, monotonic) that its publisher put at ``put`` (HLC wall time). A
        stop is seen in arrival time; its length is measured between the puts, when both have one,
        so that a late delivery (a loaded host) does not shorten or lengthen it."""
        vehicle = keys.parse(key)[0]
        with self._pose_lock:
            last, last_put = self._last_pose.get(vehicle), self._last_put.get(vehicle)
            self._last_pose[vehicle], self._last_put[vehicle] = now, put
            if vehicle in self._stopped and last is not None:
                self._stopped.discard(vehicle)
                stamped = put is not None and last_put is not None and put >= last_put  # one clock, in order
                gap = put - last_put if stamped else now - last  # type: ignore[operator]
                self._pose_gaps.setdefault(vehicle, []).append(gap)
                self.say(f"pose stream of {vehicle} resumed after {gap:.1f} s (t = {pose.t:.2f} s)")

    def _feeding(self, vehicle: str) -> bool:
        """Whether a process that ends the run for ``vehicle`` (its feeder) still runs."""
        return any(c.spec.ends_run and c.vehicle == vehicle and c.state != "finished" for c in self.children)

    def _watch_poses(self) -> None:
        """Say when a vehicle's pose stream stops (no pose for ``pose_gap_s`` while its feeder runs)."""
        now = time.monotonic()
        with self._pose_lock:
            for vehicle, last in self._last_pose.items():
                if vehicle in self._stopped or now - last <= self.pose_gap_s or not self._feeding(vehicle):
                    continue
                self._stopped.add(vehicle)
                self.say(f"pose stream of {vehicle} stopped: no pose for {now - last:.1f} s")

    def _supervise(self, bus: Bus, stop: threading.Event) -> str:
        """Check every process once; restart by policy. "running", "finished" (a process that ends the
        run exited cleanly) or "failed"."""
        for child in self.children:
            proc = child.proc
            if proc is None or proc.poll() is None:
                continue
            child.exit_code = proc.returncode
            if proc.returncode == 0 and child.spec.ends_run:
                if child.state == "finished":
                    continue
                child.state = "finished"
                waiting = [c.label for c in self.children if c.spec.ends_run and c.state != "finished"]
                if not waiting:
                    self.say(f"{child.label} finished: the run is complete")
                    return "finished"
                self.say(f"{child.label} finished; the run goes on until {', '.join(waiting)} finish")
                continue
            self.say(
                f"{child.label} crashed with exit code {proc.returncode}; last lines:\n"
                f"{self._last_lines(child)}"
            )
            can_restart = child.spec.restart == "on-failure" and child.restarts < child.spec.max_restarts
            if proc.returncode != 0 and can_restart:
                child.restarts += 1
                self.say(f"restarting {child.label} ({child.restarts}/{child.spec.max_restarts})")
                time.sleep(0.5)
                self._spawn(child)
                try:
                    self._wait_ready(bus, child, stop)
                except StackError as err:
                    self.say(f"restart failed: {err}")
                    return "failed"
                continue
            child.state = "crashed"
            return "failed"
        return "running"

    def _report(self) -> None:
        for child in self.children:
            pid = child.proc.pid if child.proc else "-"
            code = "-" if child.exit_code is None else child.exit_code
            self.say(
                f"  {child.label:<{self.width}}  pid {pid}  {child.state}  exit {code}  "
                f"restarts {child.restarts}"
            )


def terminate(procs: list[subprocess.Popen], timeout: float = 10.0) -> None:
    """SIGTERM every process (the last started first), then wait for each; kill what outlives
    ``timeout``."""
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def up(
    stack: str,
    vehicle: str | None = None,
    run_dir: str | None = None,
    duration_s: float | None = None,
    ready_timeout_s: float = 60.0,
    quiet: bool = False,
    record: bool = False,
    scenario: str | None = None,
    vehicles: list[str] | None = None,
    pose_gap_s: float = 5.0,
) -> int:
    """Entry point of ``setloc up`` (``vehicles``: a fleet on one stack)."""
    from shared.transport.service import ServiceConfig

    base = load_config(ServiceConfig)  # vehicle and bus settings from the environment
    vehicle = vehicles[0].partition("=")[0] if vehicles else vehicle or base.vehicle
    try:
        spec = load_stack(find_stack(stack))
        launcher = Launcher(
            spec,
            vehicle,
            Path(run_dir or f"runs/{time.strftime('%Y%m%d-%H%M%S')}"),
            ready_timeout_s=ready_timeout_s,
            bus_config=base.bus,
            quiet=quiet,
            record=record,
            scenario=scenario,
            fleet=vehicles,
            pose_gap_s=pose_gap_s,
        )
    except (StackError, keys.InvalidKey) as err:
        print(f"setloc up: {err}", file=sys.stderr)
        return 2
    return launcher.run(duration_s)
