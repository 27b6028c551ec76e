"""Shared fixtures: a private Zenoh router per test on a free loopback port, real processes, a bus."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from shared.transport.bus import Bus, BusConfig

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def setloc_cli(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    """Run ``setloc *argv`` to its end (output captured as text)."""
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


class SetlocUp:
    """``setloc up *argv`` running, its output read on a thread: ``lines``, and ``pids`` by process
    name as the launcher reports them (``<name> is up (pid N)``)."""

    def __init__(self, *argv: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "up", *argv],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        self.lines: list[str] = []
        self.pids: dict[str, int] = {}
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            if " is up (pid " in line:
                name = line.split(" is up (pid ")[0].split()[-1]
                self.pids[name] = int(line.rsplit("(pid ", 1)[1].split(")")[0])

    @property
    def output(self) -> str:
        return "".join(self.lines)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint(monkeypatch: pytest.MonkeyPatch) -> str:
    """A fresh router endpoint; every process started by the test inherits it via SETLOC_BUS__CONNECT."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("SETLOC_BUS__CONNECT", ep)
    return ep


class Procs:
    """Real processes started by a test, stopped (and, if need be, killed) at teardown."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(
        self, *argv: str, env: dict[str, str] | None = None, clean: bool = False
    ) -> subprocess.Popen[bytes]:
        """Start ``python *argv`` with this environment plus ``env``; ``clean``: without the caller's
        ``SETLOC_*`` settings."""
        base = {k: v for k, v in os.environ.items() if not (clean and k.startswith("SETLOC_"))}
        proc = subprocess.Popen(
            [sys.executable, *argv],
            cwd=ROOT,
            env={**base, "PYTHONUNBUFFERED": "1", **(env or {})},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        self.procs.append(proc)
        return proc

    def stop(self, proc: subprocess.Popen[bytes], timeout: float = 10.0) -> str:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stdout is None or proc.stdout.closed:
            return ""
        return proc.stdout.read().decode(errors="replace")

    def stop_all(self) -> None:
        for proc in reversed(self.procs):
            self.stop(proc)


@pytest.fixture
def procs() -> Iterator[Procs]:
    p = Procs()
    try:
        yield p
    finally:
        p.stop_all()


@pytest.fixture
def bus(endpoint: str) -> Iterator[Bus]:
    """The test's own peer on the test's bus (closed at teardown: an open session hangs exit)."""
    with Bus(BusConfig(connect=[endpoint])) as b:
        yield b


@pytest.fixture
def router(procs: Procs, bus: Bus) -> subprocess.Popen[bytes]:
    proc = procs.start("-m", "deploy.cli", "router")
    if not bus.wait_alive("setloc/pool/alive/router/0", timeout=20):
        pytest.fail(f"router did not come up:\n{procs.stop(proc)}")
    return proc


@pytest.fixture
def wait_for() -> Callable[..., bool]:
    def wait(cond: Callable[[], bool], timeout: float = 10.0, period: float = 0.02) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(period)
        return cond()

    return wait


@pytest.fixture(scope="session")
def offline_run() -> Callable[[str], tuple]:
    """``offline_run(name)``: a simulated scenario and the positioner's fix for each epoch, cached for
    the session (the positioner over paris-loop takes a while)."""
    from shared.estimators.pipeline import positioner_fixes
    from sim_feeder.generate import simulate
    from sim_feeder.scenario import load_scenario

    cache: dict[str, tuple] = {}

    def get(name: str) -> tuple:
        if name not in cache:
            run = simulate(load_scenario(name))
            cache[name] = (run, positioner_fixes(run))
        return cache[name]

    return get


#: the modules that take longest (pytest --durations on a clean clone): collected first, so that with
#: the suite spread over workers (make test: pytest-xdist, a module per worker at a time) the long
#: ones start at once rather than last
LONGEST_FIRST = ("test_stack_e2e", "test_positioner", "test_replay", "test_anytime", "test_report")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        name = Path(str(item.fspath)).stem
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: the order inside each rank is kept
