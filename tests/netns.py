"""Network namespaces for the multi-host tests: three "hosts" on this machine, torn down afterwards.

:class:`Hosts` makes ``<tag>-w`` (the world's host: world, channel, recorder) and ``<tag>-a``,
``<tag>-b`` (vehicles), each with its loopback up, and one veth pair from ``w`` to each of the
others: ``w`` is 10.250.1.1 towards ``a`` (10.250.1.2) and 10.250.2.1 towards ``b`` (10.250.2.2).
The addresses live only inside these namespaces (no route leaves them, nothing in the host's own
namespace changes), so two tests with different tags never clash. :meth:`Hosts.close` kills
every process left in the namespaces and deletes them (the veth pairs go with them), whatever
happened before.

Usable only as root with ``ip`` (iproute2): :func:`unavailable` says why not; under CI
(``CI`` set) that is a failure, not a skip.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import time

import pytest

W_A, A_W = "10.250.1.1", "10.250.1.2"
W_B, B_W = "10.250.2.1", "10.250.2.2"


def unavailable() -> str | None:
    """Why namespaces cannot be made here, or None."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` (iproute2) to make network namespaces"
    probe = f"cpfprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def require() -> None:
    """Skip (fail under CI) when namespaces cannot be made."""
    why = unavailable()
    if why:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the namespace tests: {why}")
        pytest.skip(why)


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


class Hosts:
    """Three namespaces ``w``, ``a``, ``b`` joined by veth pairs (see the module docstring)."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.ns = {h: f"{tag}-{h}" for h in "wab"}
        self.dev = {("w", "a"): "wa", ("a", "w"): "aw", ("w", "b"): "wb", ("b", "w"): "bw"}
        try:
            for ns in self.ns.values():
                ip("netns", "add", ns)
                ip("-n", ns, "link", "set", "lo", "up")
            for other, (w_ip, o_ip) in (("a", (W_A, A_W)), ("b", (W_B, B_W))):
                ip("link", "add", self.dev[("w", other)], "netns", self.ns["w"], "type", "veth",
                   "peer", "name", self.dev[(other, "w")], "netns", self.ns[other])
                ip("-n", self.ns["w"], "addr", "add", f"{w_ip}/24", "dev", self.dev[("w", other)])
                ip("-n", self.ns[other], "addr", "add", f"{o_ip}/24", "dev", self.dev[(other, "w")])
                ip("-n", self.ns["w"], "link", "set", self.dev[("w", other)], "up")
                ip("-n", self.ns[other], "link", "set", self.dev[(other, "w")], "up")
        except Exception:
            self.close()
            raise

    def prefix(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host]]

    def link(self, host: str, state: str) -> None:
        """``ip link set DEV down|up`` on ``host``'s end of its link to ``w``."""
        ip("-n", self.ns[host], "link", "set", self.dev[(host, "w")], state)

    def pids(self) -> list[int]:
        """Processes left in any of the namespaces."""
        out: list[int] = []
        for ns in self.ns.values():
            r = ip("netns", "pids", ns, check=False)
            out += [int(p) for p in r.stdout.split()]
        return out

    def close(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in self.pids():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, sig)
            deadline = time.monotonic() + 5.0
            while self.pids() and time.monotonic() < deadline:
                time.sleep(0.05)
        for ns in self.ns.values():
            ip("netns", "del", ns, check=False)
