"""A lab of Linux network namespaces: separate "hosts" on one machine, for multi-host tests and benches.

:class:`Lab` creates one namespace per host and a veth pair per link (``10.<net>.<k>.1`` on the first
host, ``.2`` on the second), each with its own loopback; nothing is connected to the machine's own
network, so traffic stays between the lab's namespaces. Processes run inside a host with
:meth:`Lab.popen` (``ip netns exec``: the process itself, so signals reach it); :meth:`Lab.cut` and
:meth:`Lab.restore` take a link down and up. Everything is removed on :meth:`Lab.close`.

Needs root (CAP_NET_ADMIN and CAP_SYS_ADMIN) and iproute2; :func:`unavailable` says why not.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from typing import Any


class LabError(RuntimeError):
    """The namespaces or links could not be created."""


def _ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if res.returncode != 0:
        raise LabError(f"ip {' '.join(args)}: {res.stderr.strip() or res.returncode}")


def unavailable() -> str | None:
    """Why network namespaces cannot be made here, or None when they can."""
    if shutil.which("ip") is None:
        return "iproute2 ('ip') is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"setloc-probe-{os.getpid()}"
    try:
        _ip("netns", "add", name)
    except LabError as err:
        return f"cannot create a network namespace: {err}"
    with contextlib.suppress(LabError):
        _ip("netns", "del", name)
    return None


@dataclass
class Link:
    a: str
    b: str
    net: str  # e.g. "10.77.1"
    if_a: str
    if_b: str

    def addr(self, host: str) -> str:
        return f"{self.net}.1" if host == self.a else f"{self.net}.2"


@dataclass
class Lab:
    """Hosts (namespaces) joined by point-to-point links; ``with Lab(...) as lab:`` removes them after."""

    hosts: list[str]
    links: list[tuple[str, str]]
    prefix: str = field(default_factory=lambda: f"sl{os.getpid() % 100000}")
    net: int = 77
    _links: list[Link] = field(default_factory=list, init=False)
    _made: list[str] = field(default_factory=list, init=False)

    def ns(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def __enter__(self) -> Lab:
        try:
            for host in self.hosts:
                _ip("netns", "add", self.ns(host))
                self._made.append(self.ns(host))
                _ip("-n", self.ns(host), "link", "set", "lo", "up")
            for k, (a, b) in enumerate(self.links, start=1):
                link = Link(a, b, f"10.{self.net}.{k}", f"to-{b}"[:15], f"to-{a}"[:15])
                _ip(
                    "link",
                    "add",
                    "name",
                    f"{self.prefix}a{k}",
                    "type",
                    "veth",
                    "peer",
                    "name",
                    f"{self.prefix}b{k}",
                )
                _ip("link", "set", f"{self.prefix}a{k}", "netns", self.ns(a), "name", link.if_a)
                _ip("link", "set", f"{self.prefix}b{k}", "netns", self.ns(b), "name", link.if_b)
                for host, ifname in ((a, link.if_a), (b, link.if_b)):
                    _ip("-n", self.ns(host), "addr", "add", f"{link.addr(host)}/24", "dev", ifname)
                    _ip("-n", self.ns(host), "link", "set", ifname, "up")
                self._links.append(link)
        except LabError:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Delete the namespaces (their veth ends go with them); processes still inside should be gone."""
        for name in reversed(self._made):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)
        self._made.clear()

    def link(self, a: str, b: str) -> Link:
        for link in self._links:
            if {link.a, link.b} == {a, b}:
                return link
        raise KeyError(f"no link between {a} and {b}")

    def addr(self, host: str, toward: str) -> str:
        """The address of ``host`` on its link to ``toward``."""
        return self.link(host, toward).addr(host)

    def cut(self, a: str, b: str) -> None:
        """Take the link between ``a`` and ``b`` down (on ``a``'s side, as a pulled cable)."""
        link = self.link(a, b)
        _ip("-n", self.ns(link.a), "link", "set", link.if_a, "down")

    def restore(self, a: str, b: str) -> None:
        link = self.link(a, b)
        _ip("-n", self.ns(link.a), "link", "set", link.if_a, "up")

    def popen(self, host: str, argv: list[str], **kwargs: Any) -> subprocess.Popen[bytes]:
        """Start ``argv`` inside ``host`` (``ip netns exec`` execs it: the pid is the process's own)."""
        return subprocess.Popen(["ip", "netns", "exec", self.ns(host), *argv], **kwargs)
