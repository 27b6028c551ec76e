"""The multi-host suite (``make test-multihost``): hosts are Linux network namespaces made by the test."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from deploy.netns import Lab, unavailable

ROOT = Path(__file__).resolve().parents[2]
ZENOH = ROOT / "deploy" / "zenoh"


@pytest.fixture
def netns() -> None:
    """Skip, saying why, where network namespaces cannot be made (asked only by tests that need them)."""
    why_not = unavailable()
    if why_not is not None:
        pytest.skip(f"no network namespaces here: {why_not}")


class HostProc:
    """A process inside a lab host; its output is kept (and can be waited on) line by line."""

    def __init__(self, lab: Lab, host: str, argv: list[str], env: dict[str, str]) -> None:
        self.host = host
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.proc = lab.popen(
            host, [sys.executable, *argv], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
        )
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            with self._cond:
                self.lines.append(raw.decode(errors="replace").rstrip("\n"))
                self._cond.notify_all()

    def wait_line(self, text: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not any(text in line for line in self.lines):
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    return any(text in line for line in self.lines)
                self._cond.wait(min(left, 0.5))
        return True

    def text(self, last: int = 60) -> str:
        with self._cond:
            return "\n".join(f"  {self.host}| {line}" for line in self.lines[-last:])

    def stop(self, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def clean_env(**extra: str) -> dict[str, str]:
    """The test's environment without any SETLOC_ setting of the caller's, plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SETLOC_")}
    env.update(PYTHONUNBUFFERED="1", **extra)
    return env


def stop_all(started: list[HostProc]) -> None:
    """Stop a lab's processes, the last started first (call it before the lab goes)."""
    for p in reversed(started):
        p.stop()


@pytest.fixture
def lab_procs() -> Iterator[list[HostProc]]:
    """Processes a test starts in its lab; any still running at the end (a failed test) are stopped."""
    started: list[HostProc] = []
    try:
        yield started
    finally:
        stop_all(started)
