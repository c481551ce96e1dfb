"""Local ports: a free one, whether one is taken, and a `microforce router` child process on
a free 127.0.0.1 port, for benchmarks and demos."""

from __future__ import annotations

import errno
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

from microforce.bus.errors import ConfigError, ServeError
from microforce.bus.process import stop_child


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something accepts TCP connections on host:port (bounded, 0.2 s)."""
    with socket.socket() as sock:
        sock.settimeout(0.2)
        return sock.connect_ex((host, port)) == 0


def ensure_can_listen(host: str, port: int, *, port_flag: str, host_flag: str) -> None:
    """ServeError (exit 1, one line naming the flag to change) unless a TCP server could
    listen on host:port now: checked before a server that fails late or obscurely starts."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as error:
        raise ServeError(
            f"cannot serve on {host}:{port}: {error.strerror or error} (check {host_flag})"
        ) from error
    family, kind, proto, _name, address = infos[0]
    with socket.socket(family, kind, proto) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers bind
        try:
            sock.bind(address)
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                why = f"the port is in use (give another with {port_flag})"
            elif error.errno == errno.EADDRNOTAVAIL:
                why = f"this host has no such address (give another with {host_flag})"
            else:
                why = f"{error.strerror} (check {host_flag} and {port_flag})"
            raise ServeError(f"cannot serve on {host}:{port}: {why}") from error


@contextmanager
def local_router(*, timeout_secs: float = 15.0) -> Iterator[str]:
    """Start a router, wait until it accepts connections, yield its endpoint, stop it."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "microforce", "router", "--listen", endpoint],
        stdin=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + timeout_secs
        while not port_open(port):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise ConfigError(f"the local router on {endpoint} did not start")
            time.sleep(0.02)
        yield endpoint
    finally:
        stop_child(proc)
