"""A `microforce router` child process on a free 127.0.0.1 port, for benchmarks and demos."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

from microforce.bus.errors import ConfigError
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
