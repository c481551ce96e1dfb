"""Network namespaces standing in for hosts, joined by veth links to one bridge.

`lab` builds, for one test, a switch namespace holding a bridge and one namespace per host,
each with an ``eth0`` on 10.213.0.0/24 (a range used only inside these namespaces: nothing
else is ever addressed) and its own host name (a UTS namespace per process), so status shows
real host names. Processes run inside with ``ip netns exec`` (which execs, so the PID we hold
is the process itself) and are stopped by that PID. Teardown stops every process, then
deletes every namespace and link by name, whatever happened in the test.

Needs root and iproute2: skipped elsewhere, but fails under CI=true (CI runs as root).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.conftest import ROOT, Proc, stop_procs, wait_until

SUBNET = "10.213.0"
PYTHON = sys.executable
PROBE = [PYTHON, "-m", "tests.netns.probe"]


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


@dataclass
class Host:
    name: str
    ns: str
    address: str


@dataclass
class Lab:
    """A set of hosts on one switch; start processes in them, stop them all at the end."""

    prefix: str
    tmp_path: Path
    hosts: dict[str, Host] = field(default_factory=dict)
    procs: list[Proc] = field(default_factory=list)
    links: list[str] = field(default_factory=list)

    @property
    def switch(self) -> str:
        return f"{self.prefix}-sw"

    def add_host(self, name: str) -> Host:
        index = len(self.hosts) + 1
        host = Host(name, f"{self.prefix}-{name}", f"{SUBNET}.{10 + index}")
        outer, inner = f"{self.prefix}{index}s", f"{self.prefix}{index}h"
        self.links.append(outer)
        _ip("netns", "add", host.ns)
        self.hosts[name] = host
        _ip("link", "add", inner, "type", "veth", "peer", "name", outer)
        _ip("link", "set", outer, "netns", self.switch)
        _ip("-n", self.switch, "link", "set", outer, "master", "br0", "up")
        _ip("link", "set", inner, "netns", host.ns)
        _ip("-n", host.ns, "link", "set", inner, "name", "eth0")
        _ip("-n", host.ns, "addr", "add", f"{host.address}/24", "dev", "eth0")
        _ip("-n", host.ns, "link", "set", "eth0", "up")
        _ip("-n", host.ns, "link", "set", "lo", "up")
        return host

    def argv_in(self, host: str, argv: list[str]) -> list[str]:
        """`argv` run inside `host`'s namespace, under its own host name."""
        ns = self.hosts[host].ns
        inner = " ".join(_quote(a) for a in argv)
        return [
            "ip", "netns", "exec", ns,
            "unshare", "--uts", "sh", "-c", f"hostname {host} && exec {inner}",
        ]  # fmt: skip

    def start_argv(self, host: str, argv: list[str], *, label: str | None = None) -> Proc:
        index = len(self.procs)
        name = f"{index}-{host}-{label or Path(argv[0]).name}"
        out, err = self.tmp_path / f"{name}.out", self.tmp_path / f"{name}.err"
        with open(out, "wb") as out_f, open(err, "wb") as err_f:
            popen = subprocess.Popen(
                self.argv_in(host, argv),
                stdout=out_f,
                stderr=err_f,
                stdin=subprocess.DEVNULL,
                cwd=ROOT,
            )
        proc = Proc(popen, out, err, [label or Path(argv[0]).name, *argv[1:]])
        self.procs.append(proc)
        return proc

    def start(self, host: str, *args: str) -> Proc:
        """`microforce ARGS...` in `host`."""
        return self.start_argv(host, [PYTHON, "-m", "microforce", *args], label=args[0])

    def run(
        self, host: str, argv: list[str], *, timeout_secs: float = 60.0
    ) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            self.argv_in(host, argv),
            capture_output=True,
            text=True,
            timeout=timeout_secs,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
        )

    def microforce(
        self, host: str, *args: str, timeout_secs: float = 60.0
    ) -> subprocess.CompletedProcess[str]:
        return self.run(host, [PYTHON, "-m", "microforce", *args], timeout_secs=timeout_secs)

    def port_open(self, host: str, address: str, port: int) -> bool:
        """Whether `host` can open a TCP connection to address:port (bounded, ~0.5 s)."""
        code = (
            "import socket,sys; s=socket.socket(); s.settimeout(0.5); "
            f"sys.exit(s.connect_ex(({address!r}, {port})))"
        )
        return self.run(host, [PYTHON, "-c", code], timeout_secs=10).returncode == 0

    def wait_port(
        self, host: str, address: str, port: int, proc: Proc, timeout_secs: float = 20.0
    ) -> None:
        wait_until(
            lambda: proc.popen.poll() is not None or self.port_open(host, address, port),
            timeout_secs,
            f"{address}:{port} reachable from {host}",
        )
        assert proc.popen.poll() is None, f"{proc.args[0]} exited:\n{proc.stderr()}"

    def stop_all(self) -> None:
        stop_procs(self.procs)

    def teardown(self) -> None:
        try:
            self.stop_all()
        finally:
            for host in self.hosts.values():
                _ip("netns", "del", host.ns, check=False)
            _ip("netns", "del", self.switch, check=False)
            for link in self.links:  # only left behind if setup failed half-way
                if _ip("link", "show", link, check=False).returncode == 0:
                    _ip("link", "del", link, check=False)


def _quote(text: str) -> str:
    import shlex

    return shlex.quote(text)


def _require_root() -> None:
    problem = None
    if os.geteuid() != 0:
        problem = "network-namespace tests need root"
    elif shutil.which("ip") is None or shutil.which("unshare") is None:
        problem = "network-namespace tests need iproute2 (ip) and util-linux (unshare)"
    if problem is None:
        return
    if os.environ.get("CI") == "true":
        pytest.fail(f"{problem}; CI runs as root with both installed")
    pytest.skip(problem)


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    """An empty lab network; call `lab.add_host(name)` for each host the test needs."""
    _require_root()
    prefix = f"mft{os.getpid() % 100000:05d}"[:8]
    net = Lab(prefix, tmp_path)
    try:
        _ip("netns", "add", net.switch)
        _ip("-n", net.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", net.switch, "link", "set", "br0", "up")
        yield net
    finally:
        net.teardown()


def endpoint(host: Host, port: int = 7447, proto: str = "tcp") -> str:
    return f"{proto}/{host.address}:{port}"
