"""`microforce bench latency`: end-to-end latency across hosts, adc frame to force frame.

Four network namespaces stand for four hosts on one bridge (as in tests/netns; needs root):
``daq`` runs `microforce acquire` (1 ms frames by default), ``router`` a `microforce router`,
``compute`` `microforce estimate`, and ``ops`` a receiver of ``microforce/s1/force``. For each
force frame the receiver notes its wall-clock receipt (one kernel, one clock for every
namespace) and the figure is

    latency beyond the frame = receipt time - (t0 of the adc frame + frame length)

that is, how long after its last sample was acquired a frame's force reaches another host:
acquire's pacing, two network hops through the router, decoding, the Kalman filter and
encoding. The first ``--warmup-secs`` are left out (start-up of the estimator).

Baseline, in the same run, between the same namespaces through the same router: raw Zenoh
put -> receive latency of a payload of the force frame's size (the sender stamps
``time.time_ns()`` into it), at the same rate. ``ratio_p50``/``ratio_p99`` are the pipeline's
figure over the baseline's.

Without root it runs the same processes on 127.0.0.1 (``"where": "loopback"``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.process import stop_child

SUBNET = "10.214.0"  # used only inside the namespaces this benchmark creates
HOSTS = ("router", "daq", "compute", "ops")
PYTHON = sys.executable
STAMP = struct.Struct("<q")


class Hosts:
    """Namespaces (or, without root, this host) and the processes started in them."""

    def __init__(self, *, netns: bool, rt_priority: int = 0) -> None:
        self.netns = netns
        self.rt_priority = rt_priority
        self.prefix = f"mfb{os.getpid() % 100000:05d}"
        self.address = {h: f"{SUBNET}.{10 + i}" if netns else "127.0.0.1" for i, h in
                        enumerate(HOSTS, start=1)}  # fmt: skip
        self.procs: list[subprocess.Popen[bytes]] = []
        self.logs = Path(tempfile.mkdtemp(prefix="microforce-bench-"))

    def _ip(self, *args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, timeout=20)

    def setup(self) -> None:
        if not self.netns:
            return
        switch = f"{self.prefix}-sw"
        self._ip("netns", "add", switch)
        self._ip("-n", switch, "link", "add", "br0", "type", "bridge")
        self._ip("-n", switch, "link", "set", "br0", "up")
        for index, host in enumerate(HOSTS, start=1):
            ns, outer, inner = (
                f"{self.prefix}-{host}",
                f"{self.prefix}{index}s",
                f"{self.prefix}{index}h",
            )
            self._ip("netns", "add", ns)
            self._ip("link", "add", inner, "type", "veth", "peer", "name", outer)
            self._ip("link", "set", outer, "netns", switch)
            self._ip("-n", switch, "link", "set", outer, "master", "br0", "up")
            self._ip("link", "set", inner, "netns", ns)
            self._ip("-n", ns, "addr", "add", f"{self.address[host]}/24", "dev", inner)
            self._ip("-n", ns, "link", "set", inner, "up")
            self._ip("-n", ns, "link", "set", "lo", "up")

    def start(self, host: str, argv: list[str], name: str) -> subprocess.Popen[bytes]:
        if self.rt_priority:  # SCHED_FIFO, as a lab host would run its data path
            argv = ["chrt", "-f", str(self.rt_priority), *argv]
        if self.netns:
            argv = ["ip", "netns", "exec", f"{self.prefix}-{host}", *argv]
        with (
            open(self.logs / f"{name}.out", "wb") as out,
            open(self.logs / f"{name}.err", "wb") as err,
        ):
            proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
        self.procs.append(proc)
        return proc

    def output(self, name: str) -> str:
        return (self.logs / f"{name}.out").read_text(errors="replace")

    def wait_for(self, name: str, text: str, proc: subprocess.Popen[bytes], secs: float) -> None:
        deadline = time.monotonic() + secs
        while text not in self.output(name):
            if proc.poll() is not None or time.monotonic() > deadline:
                err = (self.logs / f"{name}.err").read_text(errors="replace")[-2000:]
                raise ConfigError(f"bench: {name} did not get ready: {err.strip()}")
            time.sleep(0.02)

    def stop(self, proc: subprocess.Popen[bytes]) -> None:
        stop_child(proc, 15)

    def teardown(self) -> None:
        for proc in reversed(self.procs):
            self.stop(proc)
        if self.netns:
            for name in (*(f"{self.prefix}-{h}" for h in HOSTS), f"{self.prefix}-sw"):
                subprocess.run(
                    ["ip", "netns", "del", name], check=False, capture_output=True, timeout=20
                )
        shutil.rmtree(self.logs, ignore_errors=True)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _percentiles(values_ns: list[int]) -> tuple[float, float, int]:
    if not values_ns:
        raise ConfigError("bench: no sample was received")
    array = np.asarray(values_ns, dtype=np.float64) / 1e6
    return float(np.percentile(array, 50)), float(np.percentile(array, 99)), len(values_ns)


def _read_values(path: Path) -> list[int]:
    return [int(line) for line in path.read_text().split()] if path.exists() else []


def run(argv: list[str]) -> dict[str, Any]:
    parser = parser_for("bench latency", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("--secs", type=float, default=10.0, help="pipeline run length")
    parser.add_argument("--frame-ms", type=float, default=1.0, help="adc frame length (ms)")
    parser.add_argument("--warmup-secs", type=float, default=1.0)
    parser.add_argument("--where", choices=("auto", "netns", "loopback"), default="auto")
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run every process under SCHED_FIFO priority N (chrt; root), 0 = normal",
    )
    parser.add_argument(
        "--router",
        choices=("microforce", "zenohd"),
        default="microforce",
        help="which router to run (zenohd must be on PATH)",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE.json5",
        help="a Zenoh config for every process (e.g. to try transport settings)",
    )
    args = parser.parse_args(argv)
    if not (0 < args.warmup_secs < args.secs <= 600):
        raise ConfigError("--secs must be in (--warmup-secs, 600]")
    netns = args.where == "netns" or (args.where == "auto" and os.geteuid() == 0)
    if netns and (os.geteuid() != 0 or shutil.which("ip") is None):
        raise ConfigError("--where netns needs root and iproute2")
    if not (0 <= args.rt_priority <= 99) or (args.rt_priority and shutil.which("chrt") is None):
        raise ConfigError("--rt-priority must be 0..99 (and needs chrt)")
    hosts = Hosts(netns=netns, rt_priority=args.rt_priority)
    port = 7447 if netns else _free_port()
    router_ep = f"tcp/{hosts.address['router']}:{port}"
    extra = ["--zenoh-config", str(args.zenoh_config.resolve())] if args.zenoh_config else []
    connect = ["--connect", router_ep, *extra]
    mf = [PYTHON, "-m", "microforce"]
    me = [PYTHON, "-m", "microforce.deploy.bench"]
    frame_len_ns = round(args.frame_ms * 1e6)
    try:
        hosts.setup()
        if args.router == "zenohd":
            zenohd = shutil.which("zenohd")
            if zenohd is None:
                raise ConfigError("--router zenohd: zenohd is not on PATH")
            zenohd_config = ["-c", str(args.zenoh_config.resolve())] if args.zenoh_config else []
            router_argv = [zenohd, "-l", router_ep, "--no-multicast-scouting", *zenohd_config]
        else:
            router_argv = [*mf, "router", "--mode", "router", "--listen", router_ep, *extra]
        router = hosts.start("router", router_argv, "router")
        probe = [*me, "open", *connect]
        deadline = time.monotonic() + 20
        while subprocess.run(
            ["ip", "netns", "exec", f"{hosts.prefix}-ops", *probe] if netns else probe,
            check=False, capture_output=True, timeout=30,
        ).returncode != 0:  # fmt: skip
            if router.poll() is not None or time.monotonic() > deadline:
                raise ConfigError("bench: the router did not come up")
            time.sleep(0.1)

        # Baseline: raw put -> receive of a force-sized payload, daq -> router -> ops.
        size = _force_payload_size(args.frame_ms)
        n_base = round(min(args.secs, 5.0) * 1000 / args.frame_ms)
        base_out = hosts.logs / "baseline.txt"
        recv = hosts.start(
            "ops",
            [*me, "receive", "--raw", "--key", keys.bench_key("raw"), "--out", str(base_out),
             "--count", str(n_base), *connect],
            "baseline-receive",
        )  # fmt: skip
        hosts.wait_for("baseline-receive", "ready", recv, 20)
        send = hosts.start(
            "daq",
            [*me, "send", "--key", keys.bench_key("raw"), "--size", str(size), "--count",
             str(n_base), "--interval-ms", str(args.frame_ms), *connect],
            "baseline-send",
        )  # fmt: skip
        send.wait(timeout=args.secs + 60)
        recv.wait(timeout=30)
        base = _read_values(base_out)
        warm = round(args.warmup_secs * 1000 / args.frame_ms)
        base_p50, base_p99, base_n = _percentiles(base[min(warm, len(base) // 2) :])

        # The pipeline: acquire (daq) -> router -> estimate (compute) -> router -> ops.
        est = hosts.start("compute", [*mf, "estimate", "--sensor", "s1", *connect], "estimate")
        pipe_out = hosts.logs / "pipeline.txt"
        recv = hosts.start(
            "ops",
            [*me, "receive", "--key", keys.stream_key("s1", keys.FORCE), "--out", str(pipe_out),
             "--frame-ns", str(frame_len_ns), "--secs", str(args.secs + 30), *connect],
            "pipeline-receive",
        )  # fmt: skip
        hosts.wait_for("pipeline-receive", "ready", recv, 20)
        adc_out = hosts.logs / "adc.txt"
        adc_recv = hosts.start(
            "ops",
            [*me, "receive", "--key", keys.stream_key("s1", keys.ADC), "--out", str(adc_out),
             "--frame-ns", str(frame_len_ns), "--secs", str(args.secs + 30), *connect],
            "adc-receive",
        )  # fmt: skip
        hosts.wait_for("adc-receive", "ready", adc_recv, 20)
        _wait_status(hosts, netns, connect, "estimate")
        acquire = hosts.start(
            "daq",
            [*mf, "acquire", "--frame-ms", str(args.frame_ms), "--duration", str(args.secs),
             "--seed", "1", *connect],
            "acquire",
        )  # fmt: skip
        acquire.wait(timeout=args.secs + 60)
        n_frames = round(args.secs * 1000 / args.frame_ms)
        deadline = time.monotonic() + 15
        while len(_read_values(pipe_out)) < n_frames and time.monotonic() < deadline:
            time.sleep(0.05)
        hosts.stop(recv)
        hosts.stop(adc_recv)
        hosts.stop(est)
        values = _read_values(pipe_out)
        p50, p99, n = _percentiles(values[warm:])
        adc_p50, adc_p99, _ = _percentiles(_read_values(adc_out)[warm:])
    finally:
        hosts.teardown()
    return {
        "where": "netns" if netns else "loopback",
        "router": args.router,
        "rt_priority": args.rt_priority,
        "frame_ms": args.frame_ms,
        "frames_expected": n_frames,
        "frames_received": len(values),
        "samples": n,
        "latency_beyond_frame_p50_ms": round(p50, 4),
        "latency_beyond_frame_p99_ms": round(p99, 4),
        "goal_p99_ms": 2.0,
        # The same figure for the adc frames themselves, received on the same host: what
        # acquire's pacing and one hop through the router cost before the estimator.
        "adc_beyond_frame_p50_ms": round(adc_p50, 4),
        "adc_beyond_frame_p99_ms": round(adc_p99, 4),
        "baseline_payload_bytes": size,
        "baseline_samples": base_n,
        "baseline_put_to_receive_p50_ms": round(base_p50, 4),
        "baseline_put_to_receive_p99_ms": round(base_p99, 4),
        "ratio_p50": round(p50 / base_p50, 2),
        "ratio_p99": round(p99 / base_p99, 2),
    }


def _force_payload_size(frame_ms: float) -> int:
    from microforce.bus.frame import Frame, encode_frame

    n = max(1, round(frame_ms * 25))  # the paper's sensor: 25 kHz
    channels = {"force_n": np.zeros(n), "sigma_n": np.zeros(n)}
    return len(encode_frame(Frame("s1", 0, 0, 40_000, channels)))


def _wait_status(hosts: Hosts, netns: bool, connect: list[str], process: str) -> None:
    argv = [PYTHON, "-m", "microforce", "status", "--json", "--wait-secs", "1.2", *connect]
    if netns:
        argv = ["ip", "netns", "exec", f"{hosts.prefix}-ops", *argv]
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        out = subprocess.run(argv, check=False, capture_output=True, text=True, timeout=30)
        if f'"process": "{process}"' in out.stdout:
            return
    raise ConfigError(f"bench: {process} did not show up in status")


# The helper processes: `python -m microforce.deploy.bench send|receive|open ...`.


def _helper(argv: list[str]) -> int:
    import zenoh

    from microforce.bus.frame import decode_frame
    from microforce.bus.process import Stopper, StopRequested
    from microforce.bus.session import (
        add_zenoh_arguments,
        flush,
        open_session,
        zenoh_options_from_args,
    )

    parser = argparse.ArgumentParser(prog="deploy.bench")
    parser.add_argument("role", choices=("send", "receive", "open"))
    parser.add_argument("--key", default="")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--count", type=int, default=0)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--interval-ms", type=float, default=1.0)
    parser.add_argument("--secs", type=float, default=60.0)
    parser.add_argument("--frame-ns", type=int, default=0)
    parser.add_argument("--raw", action="store_true")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    stopper = Stopper().install()
    with open_session(zenoh_options_from_args(args)) as session:
        if args.role == "open":
            return 0 if list(session.info.routers_zid()) else 1
        if args.role == "send":
            pub = keys.declare_bench_publisher(session, args.key)
            padding = bytes(max(0, args.size - STAMP.size))
            start = time.monotonic()
            for i in range(args.count):
                if not stopper.sleep(start + i * args.interval_ms / 1e3 - time.monotonic()):
                    break
                pub.put(STAMP.pack(time.time_ns()) + padding)
            flush(session)  # no undeclare: it would overtake the tail (see acquire/cli.py)
            return 0
        sub = session.declare_subscriber(args.key, zenoh.handlers.FifoChannel(65536))
        print("ready", flush=True)
        values: list[int] = []
        # A blocking receive (not a polling loop, which would take the CPU the pipeline
        # needs); SIGTERM, or the alarm at --secs, ends it.
        signal.setitimer(signal.ITIMER_REAL, args.secs)
        signal.signal(signal.SIGALRM, lambda *_: stopper.request("--secs elapsed"))
        try:
            while not (args.count and len(values) >= args.count):
                try:
                    with stopper.waiting():
                        sample = sub.recv()
                except StopRequested:
                    break
                now = time.time_ns()
                payload = sample.payload.to_bytes()
                if args.raw:
                    values.append(now - STAMP.unpack_from(payload)[0])
                else:
                    frame = decode_frame(payload)
                    values.append(now - frame.t0_ns - args.frame_ns)
        finally:
            assert args.out is not None
            args.out.write_text("\n".join(str(v) for v in values) + "\n")
            sub.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(_helper(sys.argv[1:]))
