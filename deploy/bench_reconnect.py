"""`microforce bench reconnect`: how soon data flows again after the router comes back.

On 127.0.0.1: a `microforce router` subprocess, a publisher and a subscriber session (clients,
1 kHz of BLOCK puts). The router is killed (SIGKILL), stays down ``--down-secs``, and a new
one starts on the same port; the figure is the time from the new router listening to the
first sample received. Measured with microforce's client config (`bus.session`, connect/retry
capped at 1 s) and, as the baseline in the same run, with Zenoh's own retry defaults (backing
off to 4 s). Also reported: whether any put blocked for longer than 50 ms while the router
was away (it should not: with no route a put returns at once).
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from typing import Any

import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.process import stop_child
from microforce.bus.session import ZenohOptions, zenoh_config


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _start_router(port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "microforce", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 20
    while not _listening(port):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise ConfigError("bench reconnect: the router did not start")
        time.sleep(0.02)
    return proc


def _client_config(port: int, *, zenoh_defaults: bool) -> zenoh.Config:
    config = zenoh_config(ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
    if zenoh_defaults:  # Zenoh's own retry: 1 s, doubling up to 4 s
        config.insert_json5(
            "connect/retry",
            '{"period_init_ms": 1000, "period_max_ms": 4000, "period_increase_factor": 2}',
        )
    return config


def _one_round(down_secs: float, *, zenoh_defaults: bool) -> dict[str, float]:
    port = _free_port()
    router = _start_router(port)
    try:
        config = _client_config(port, zenoh_defaults=zenoh_defaults)
        with (
            zenoh.open(config) as pub_session,
            zenoh.open(_client_config(port, zenoh_defaults=zenoh_defaults)) as sub_session,
        ):
            probe = keys.bench_key("reconnect")
            sub = sub_session.declare_subscriber(probe, zenoh.handlers.FifoChannel(100_000))
            pub = keys.declare_bench_publisher(pub_session, probe)
            longest_put = 0.0

            def put_for(secs: float) -> None:
                nonlocal longest_put
                end = time.monotonic() + secs
                while time.monotonic() < end:
                    start = time.monotonic()
                    pub.put(b"x" * 64)
                    longest_put = max(longest_put, time.monotonic() - start)
                    time.sleep(0.001)

            put_for(0.5)
            router.send_signal(signal.SIGKILL)
            router.wait(timeout=10)
            put_for(down_secs)
            while sub.try_recv() is not None:  # what arrived before the router died
                pass
            router = _start_router(port)
            up = time.monotonic()
            deadline = up + 30
            resumed = None
            while resumed is None and time.monotonic() < deadline:
                pub.put(b"x" * 64)
                if sub.try_recv() is not None:
                    resumed = time.monotonic() - up
                time.sleep(0.001)
            sub.undeclare()
            pub.undeclare()
    finally:
        stop_child(router)
    if resumed is None:
        raise ConfigError("bench reconnect: no data within 30 s of the router's return")
    return {"resumed_secs": resumed, "longest_put_secs": longest_put}


def run(argv: list[str]) -> dict[str, Any]:
    parser = parser_for("bench reconnect", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument(
        "--down-secs",
        default="5,6.5,8",
        metavar="S,S,...",
        help="how long the router stays away, one round each (default 5,6.5,8: where the "
        "router comes back in a retry cycle decides the wait, so several phases are tried)",
    )
    args = parser.parse_args(argv)
    try:
        downs = [float(x) for x in args.down_secs.split(",")]
    except ValueError as error:
        raise ConfigError(f"--down-secs: {error}") from error
    if not downs or not all(0 < d <= 60 for d in downs):
        raise ConfigError("--down-secs must be numbers in (0, 60]")
    ours = [_one_round(d, zenoh_defaults=False) for d in downs]
    theirs = [_one_round(d, zenoh_defaults=True) for d in downs]
    worst = max(r["resumed_secs"] for r in ours)
    worst_base = max(r["resumed_secs"] for r in theirs)
    return {
        "router_down_secs": downs,
        "resumed_after_router_up_secs": [round(r["resumed_secs"], 3) for r in ours],
        "resumed_worst_secs": round(worst, 3),
        "baseline_zenoh_default_retry_resumed_secs": [round(r["resumed_secs"], 3) for r in theirs],
        "baseline_worst_secs": round(worst_base, 3),
        "ratio_worst": round(worst / max(worst_base, 1e-6), 3),
        "longest_put_while_down_ms": round(1e3 * max(r["longest_put_secs"] for r in ours), 3),
    }
