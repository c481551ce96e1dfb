"""`microforce bench latency`: end-to-end latency across hosts, adc frame to force frame.

Four network namespaces stand for four hosts on one bridge (as in tests/netns; needs root):
``daq`` runs `microforce acquire` (1 ms frames by default), ``router`` a `microforce router`,
``compute`` `microforce estimate`, and ``ops`` a receiver of ``microforce/s1/force`` (a
controller). For each force frame the receiver notes its wall-clock receipt (one kernel, one
clock for every namespace) and the figure is

    latency beyond the frame = receipt time - (t0 of the adc frame + frame length)

that is, how long after its last sample was acquired a frame's force reaches another host.
``--topology router`` (the default): every process a client of the router, so the path is
acquire -> router -> estimator -> router -> receiver. ``--topology direct`` (deploy/README.md,
"Direct links"): acquire and the estimator linked as Zenoh peers, the receiver linked to the
estimator, so the path is acquire -> estimator -> receiver; the router still serves status and
an adc receiver on ops (what a recorder gets). The first ``--warmup-secs`` are left out of the
percentiles (start-up of the estimator), not out of the counts or the maxima.

Per hop (``hops``), from the timing stamps each frame carries (`microforce.bus.stamps`):
``pacing`` (frame end -> acquire's put), ``to_estimator`` (-> the estimator's receipt),
``estimator`` (-> its put of the force frame), ``to_consumer`` (-> the receiver's receipt);
each with p50, p99, mean and its share of the mean total. ``estimator_behind_max_ms`` is the
largest (estimator's put - frame end) over every frame: how far behind real time it ever was.

Baselines, in the same run, between the same namespaces, of a payload of the force frame's
size at the frame rate (at most 1 kHz while the pipeline runs; the sender stamps
``time.time_ns()`` into it), measured while the pipeline runs (``--baseline before``: for 5 s
before it, as earlier versions did): a raw
put -> receive through the router (``baseline_*``: daq -> router -> ops, one router hop),
and over a direct peer link (``direct_baseline_*``: daq -> ops). ``ratio_p50`` /
``ratio_p99`` are the pipeline's figures over the router baseline's; ``direct_ratio_*`` over
the direct one's.

Without root it runs the same processes on 127.0.0.1 (``"where": "loopback"``).
"""

from __future__ import annotations

import argparse
import gc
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
import numpy.typing as npt

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.process import stop_child
from microforce.estimate.pipeline import FORCE_MODELS

SUBNET = "10.214.0"  # used only inside the namespaces this benchmark creates
HOSTS = ("router", "daq", "compute", "ops")
PYTHON = sys.executable
STAMP = struct.Struct("<q")
TOPOLOGIES = ("router", "direct")
HOPS = ("pacing", "to_estimator", "estimator", "to_consumer")
MISSING = -(1 << 62)  # a hop the receiver could not split (a frame without stamps)
BASELINE_MIN_INTERVAL_MS = 1.0
READY_SECS = 60.0
"""How long a helper may take to start (and link) on a loaded machine."""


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


def _read_rows(path: Path) -> npt.NDArray[np.int64]:
    """The receiver's rows: seq, total, then each hop (ns; MISSING where not split)."""
    if not path.exists() or not path.read_text().strip():
        return np.zeros((0, 2 + len(HOPS)), dtype=np.int64)
    return np.loadtxt(path, dtype=np.int64, ndmin=2)


def _hop_figures(rows: npt.NDArray[np.int64]) -> dict[str, dict[str, float | None]]:
    """p50, p99, mean (ms) of each hop, and its share of the mean total."""
    total_mean = float(np.mean(rows[:, 1])) if len(rows) else 0.0
    out: dict[str, dict[str, float | None]] = {}
    for index, hop in enumerate(HOPS, start=2):
        values = rows[:, index][rows[:, index] != MISSING] / 1e6
        if not len(values):
            out[hop] = {"p50_ms": None, "p99_ms": None, "mean_ms": None, "share": None}
            continue
        mean = float(np.mean(values))
        out[hop] = {
            "p50_ms": round(float(np.percentile(values, 50)), 4),
            "p99_ms": round(float(np.percentile(values, 99)), 4),
            "mean_ms": round(mean, 4),
            "share": round(mean * 1e6 / total_mean, 3) if total_mean else None,
        }
    return out


HOP_PATHS = {
    "router": {
        "pacing": "frame end -> acquire's put",
        "to_estimator": "acquire -> router -> estimator (receipt)",
        "estimator": "estimator: receipt -> put of the force frame",
        "to_consumer": "estimator -> router -> receiver",
    },
    "direct": {
        "pacing": "frame end -> acquire's put",
        "to_estimator": "acquire -> estimator over the direct link (receipt)",
        "estimator": "estimator: receipt -> put of the force frame",
        "to_consumer": "estimator -> receiver over the direct link",
    },
}


def run(argv: list[str]) -> dict[str, Any]:
    parser = parser_for("bench latency", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("--secs", type=float, default=10.0, help="pipeline run length")
    parser.add_argument("--frame-ms", type=float, default=1.0, help="adc frame length (ms)")
    parser.add_argument("--warmup-secs", type=float, default=1.0)
    parser.add_argument("--where", choices=("auto", "netns", "loopback"), default="auto")
    parser.add_argument(
        "--topology",
        choices=TOPOLOGIES,
        default="router",
        help="router: every process a client of the router; direct: acquire, estimator and "
        "receiver linked as Zenoh peers (deploy/README.md)",
    )
    parser.add_argument(
        "--force-model",
        default=None,
        choices=FORCE_MODELS,
        help="the estimator's --force-model (default: its own default; random-walk is the "
        "light one, docs/latency.md)",
    )
    parser.add_argument(
        "--baseline",
        choices=("during", "before"),
        default="during",
        help="measure the baselines while the pipeline runs (default: both see the same "
        "load) or for 5 s before it",
    )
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
    samples = args.frame_ms * 25  # the paper's sensor: 25 kHz
    if not (samples >= 1 and abs(samples - round(samples)) < 1e-6):
        raise ConfigError(f"--frame-ms {args.frame_ms} is not a whole number of 0.04 ms samples")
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
    n_frames = round(args.secs * 1000 / args.frame_ms)
    warm = round(args.warmup_secs * 1000 / args.frame_ms)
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

        # Baselines: raw put -> receive of a force-sized payload, daq -> ops, through the
        # router and over a direct peer link; at the frame rate, before the pipeline or
        # (default) while it runs, so that both see the machine as it is then.
        size = _force_payload_size(args.frame_ms)
        during = args.baseline == "during"
        # While the pipeline runs, at most 1 kHz: at 0.2 ms frames two baselines at the frame
        # rate took as much CPU as the pipeline they measure against.
        base_interval_ms = max(args.frame_ms, BASELINE_MIN_INTERVAL_MS) if during else args.frame_ms
        n_base = round((args.secs if during else min(args.secs, 5.0)) * 1000 / base_interval_ms)
        base_warm = min(round(args.warmup_secs * 1000 / base_interval_ms), n_base // 2)
        direct_ep = f"tcp/{hosts.address['ops']}:{port + 2 if netns else _free_port()}"
        baseline_nets = {
            "router": (connect, connect),
            "direct": (["--mode", "peer", "--listen", direct_ep, *extra],
                       ["--mode", "peer", "--connect", direct_ep, *extra]),
        }  # fmt: skip
        baseline_runs: dict[str, tuple[subprocess.Popen[bytes], Path]] = {}
        senders: list[subprocess.Popen[bytes]] = []
        meter = CpuMeter({})

        def start_baseline(name: str) -> subprocess.Popen[bytes]:
            recv_net, send_net = baseline_nets[name]
            key = keys.bench_key(f"raw-{name}")
            out = hosts.logs / f"baseline-{name}.txt"
            recv = hosts.start(
                "ops",
                [*me, "receive", "--raw", "--key", key, "--out", str(out), "--count",
                 str(n_base), "--secs", str(args.secs + 120), *recv_net],
                f"baseline-{name}-receive",
            )  # fmt: skip
            hosts.wait_for(f"baseline-{name}-receive", "ready", recv, READY_SECS)
            baseline_runs[name] = (recv, out)
            return hosts.start(
                "daq",
                [*me, "send", "--key", key, "--size", str(size), "--count", str(n_base),
                 "--interval-ms", str(base_interval_ms), *send_net],
                f"baseline-{name}-send",
            )  # fmt: skip

        if not during:
            for name in baseline_nets:
                start_baseline(name).wait(timeout=args.secs + 60)

        # The pipeline: acquire (daq) -> estimate (compute) -> receiver (ops), through the
        # router or over direct links; an adc receiver on ops is a client of the router.
        estimator_ep = f"tcp/{hosts.address['compute']}:{port + 1 if netns else _free_port()}"
        if args.topology == "direct":
            est_net = ["--mode", "peer", "--listen", estimator_ep, *connect]
            acq_net = ["--mode", "peer", *connect, "--connect", estimator_ep]
            recv_net = ["--mode", "peer", "--connect", estimator_ep, *extra]
        else:
            est_net, acq_net, recv_net = connect, connect, connect
        model_args = ["--force-model", args.force_model] if args.force_model else []
        est = hosts.start(
            "compute", [*mf, "estimate", "--sensor", "s1", *model_args, *est_net], "estimate"
        )
        pipe_out = hosts.logs / "pipeline.txt"
        recv = hosts.start(
            "ops",
            [*me, "receive", "--key", keys.stream_key("s1", keys.FORCE), "--out", str(pipe_out),
             "--frame-ns", str(frame_len_ns), "--secs", str(args.secs + 60), "--count",
             str(n_frames), *recv_net],
            "pipeline-receive",
        )  # fmt: skip
        hosts.wait_for("pipeline-receive", "ready", recv, READY_SECS)
        adc_out = hosts.logs / "adc.txt"
        adc_recv = hosts.start(
            "ops",
            [*me, "receive", "--key", keys.stream_key("s1", keys.ADC), "--out", str(adc_out),
             "--frame-ns", str(frame_len_ns), "--secs", str(args.secs + 60), "--count",
             str(n_frames), *connect],
            "adc-receive",
        )  # fmt: skip
        hosts.wait_for("adc-receive", "ready", adc_recv, READY_SECS)
        _wait_status(hosts, netns, connect, "estimate")
        if during:
            senders = [start_baseline(name) for name in baseline_nets]
        acquire = hosts.start(
            "daq",
            [*mf, "acquire", "--frame-ms", str(args.frame_ms), "--duration", str(args.secs),
             "--seed", "1", *acq_net],
            "acquire",
        )  # fmt: skip
        slices = {"acquire": acquire, "estimate": est, "router": router, "receiver": recv,
                  **{f"baseline_{n}_receiver": r[0] for n, r in baseline_runs.items()}}  # fmt: skip
        meter = CpuMeter({"acquire": acquire, "estimate": est, "router": router,
                          "receiver": recv, **{f"baseline_{n}_sender": snd for n, snd in
                                               zip(baseline_nets, senders, strict=False)},
                          **{f"baseline_{n}_receiver": run[0] for n, run in
                             baseline_runs.items() if during}})  # fmt: skip
        started = time.monotonic()
        slice_us: dict[str, float | None] = {}
        while acquire.poll() is None:
            if time.monotonic() > started + args.secs + 120:
                raise ConfigError("bench: acquire did not end")
            meter.sample(time.monotonic() - started)
            # The last reading while acquire runs: each process sets its slice once its
            # session opens, which on a loaded machine can be seconds after it started.
            for name, proc in slices.items():
                if (reading := _slice_us(proc.pid)) is not None:
                    slice_us[name] = reading
            time.sleep(CPU_SAMPLE_SECS)
        deadline = time.monotonic() + 30
        while (recv.poll() is None or adc_recv.poll() is None) and time.monotonic() < deadline:
            time.sleep(0.05)  # each receiver ends by itself at --count
        for sender in senders:
            sender.wait(timeout=60)
        hosts.stop(recv)
        hosts.stop(adc_recv)
        hosts.stop(est)
        rows = _read_rows(pipe_out)
        adc_rows = _read_rows(adc_out)
        baselines = {}
        for name, (base_recv, out) in baseline_runs.items():
            hosts.stop(base_recv)
            baselines[name] = _percentiles(_read_values(out)[base_warm:])
    finally:
        hosts.teardown()
    if not len(rows):
        raise ConfigError("bench: no force frame was received")
    cpu = meter.per_event_us(
        from_secs=args.warmup_secs,
        events_per_sec={
            name: 1e3 / (base_interval_ms if name.startswith("baseline") else args.frame_ms)
            for name in meter.procs
        },
    )
    seqs = rows[:, 0]
    steady = rows[seqs >= warm]
    p50, p99, n = _percentiles(steady[:, 1].tolist())
    adc_p50, adc_p99, _ = _percentiles(adc_rows[adc_rows[:, 0] >= warm][:, 1].tolist())
    (base_p50, base_p99, base_n), (dbase_p50, dbase_p99, dbase_n) = (
        baselines["router"],
        baselines["direct"],
    )
    # The estimator's put - frame end = pacing + to_estimator + estimator, every frame.
    upto_estimator = rows[:, 2:5]
    split = np.all(upto_estimator != MISSING, axis=1)
    behind_ns = np.sum(upto_estimator[split], axis=1) if np.any(split) else np.zeros(1)
    unique = np.unique(seqs)
    return {
        "where": "netns" if netns else "loopback",
        "topology": args.topology,
        "force_model": args.force_model or "default",
        "baseline": args.baseline,
        "router": args.router,
        "rt_priority": args.rt_priority,
        "frame_ms": args.frame_ms,
        "secs": args.secs,
        "frames_expected": n_frames,
        "frames_received": len(rows),
        "lost_frames": int(n_frames - len(unique)),
        "duplicate_frames": int(len(rows) - len(unique)),
        "adc_frames_received_via_router": len(adc_rows),
        "samples": n,
        "latency_beyond_frame_p50_ms": round(p50, 4),
        "latency_beyond_frame_p99_ms": round(p99, 4),
        "latency_beyond_frame_max_ms": round(float(np.max(rows[:, 1])) / 1e6, 4),
        "goal_p99_ms": 2.0,
        "estimator_behind_max_ms": round(float(np.max(behind_ns)) / 1e6, 4),
        "hops": _hop_figures(steady),
        # CPU (user + system, all threads) per frame of each process, from /proc, over the
        # run after the warm-up; the baselines' per message. And the share of a core.
        "cpu_per_frame_us": {k: v[0] for k, v in cpu.items()},
        "cpu_cores": {k: v[1] for k, v in cpu.items()},
        "hop_paths": HOP_PATHS[args.topology],
        # Each process's scheduler slice (µs; Linux's /proc/PID/sched): the live path's and
        # the baselines' ask for 100 (bus.process.short_slice), the default is ~1400 here.
        "slice_us": slice_us,
        # The adc frames, received on ops from the router (what a recorder gets): acquire's
        # pacing and one router hop.
        "adc_beyond_frame_p50_ms": round(adc_p50, 4),
        "adc_beyond_frame_p99_ms": round(adc_p99, 4),
        "baseline_payload_bytes": size,
        "baseline_interval_ms": base_interval_ms,
        "baseline_samples": base_n,
        "baseline_put_to_receive_p50_ms": round(base_p50, 4),
        "baseline_put_to_receive_p99_ms": round(base_p99, 4),
        "direct_baseline_samples": dbase_n,
        "direct_baseline_put_to_receive_p50_ms": round(dbase_p50, 4),
        "direct_baseline_put_to_receive_p99_ms": round(dbase_p99, 4),
        "ratio_p50": round(p50 / base_p50, 2),
        "ratio_p99": round(p99 / base_p99, 2),
        "direct_ratio_p50": round(p50 / dbase_p50, 2),
        "direct_ratio_p99": round(p99 / dbase_p99, 2),
    }


CPU_SAMPLE_SECS = 0.25
TICKS_PER_SEC = os.sysconf("SC_CLK_TCK")


class CpuMeter:
    """CPU time of some processes, sampled from /proc while they run."""

    def __init__(self, procs: dict[str, subprocess.Popen[bytes]]) -> None:
        self.procs = procs
        self.samples: dict[str, list[tuple[float, float]]] = {name: [] for name in procs}

    def sample(self, at_secs: float) -> None:
        for name, proc in self.procs.items():
            try:
                fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError, IndexError):
                continue  # gone
            # utime, stime: fields 14 and 15 of stat(5), 12 and 13 after the ')'.
            self.samples[name].append(
                (at_secs, (int(fields[11]) + int(fields[12])) / TICKS_PER_SEC)
            )

    def per_event_us(
        self, *, from_secs: float, events_per_sec: dict[str, float]
    ) -> dict[str, tuple[float | None, float | None]]:
        """(CPU µs per event, cores) of each process between `from_secs` and its last sample."""
        out: dict[str, tuple[float | None, float | None]] = {}
        for name, points in self.samples.items():
            kept = [p for p in points if p[0] >= from_secs]
            if len(kept) < 2 or kept[-1][0] - kept[0][0] < 1.0:
                out[name] = (None, None)
                continue
            secs = kept[-1][0] - kept[0][0]
            cores = (kept[-1][1] - kept[0][1]) / secs
            out[name] = (round(cores / events_per_sec[name] * 1e6, 1), round(cores, 3))
        return out


def _slice_us(pid: int) -> float | None:
    """A process's main-thread scheduler slice (µs), where the kernel shows it."""
    try:
        for line in Path(f"/proc/{pid}/sched").read_text().splitlines():
            if line.startswith("se.slice"):
                return round(int(line.split(":")[1]) / 1e3, 1)
    except (OSError, ValueError):
        pass
    return None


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

    from microforce.bus.frame import HeaderDecoder
    from microforce.bus.process import Stopper, StopRequested, short_slice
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
    # The controller, and the raw hops of the baselines, schedule as the live path does.
    short_slice()
    with open_session(zenoh_options_from_args(args)) as session:
        if args.role == "open":
            return 0 if list(session.info.routers_zid()) else 1
        if args.role == "send":
            pub = keys.declare_bench_publisher(session, args.key)
            gc.collect()
            gc.freeze()
            padding = bytes(max(0, args.size - STAMP.size))
            start = time.monotonic()
            for i in range(args.count):
                if not stopper.sleep(start + i * args.interval_ms / 1e3 - time.monotonic()):
                    break
                pub.put(STAMP.pack(time.time_ns()) + padding)
            flush(session)  # no undeclare: it would overtake the tail (see acquire/cli.py)
            return 0
        if args.mode == "peer" and args.connect:
            # A controller linked to the estimator: ready once the link is up, so that its
            # subscription is known there before the first frame.
            deadline = time.monotonic() + READY_SECS - 10
            while not list(session.info.peers_zid()) and time.monotonic() < deadline:
                time.sleep(0.02)
        sub = session.declare_subscriber(args.key, zenoh.handlers.FifoChannel(65536))
        # What the set-up made is no work for the garbage collector, as in the live path's
        # processes (`Node.running`); the receivers of the baselines are this code too.
        gc.collect()
        gc.freeze()
        print("ready", flush=True)
        # Per frame, only what must be read then (its receipt time, its validated header's
        # seq and t0, its stamps): the hops are worked out after the run, so the receiver,
        # the controller of the figure, costs the machine little more than its receive.
        received: list[tuple[int, int, int, bytes | None]] = []
        headers = HeaderDecoder()
        count = 0
        # A blocking receive (not a polling loop, which would take the CPU the pipeline
        # needs); SIGTERM, or the alarm at --secs, ends it.
        signal.setitimer(signal.ITIMER_REAL, args.secs)
        signal.signal(signal.SIGALRM, lambda *_: stopper.request("--secs elapsed"))
        try:
            while not (args.count and count >= args.count):
                try:
                    with stopper.waiting():
                        sample = sub.recv()
                except StopRequested:
                    break
                now = time.time_ns()
                payload = sample.payload.to_bytes()
                count += 1
                if args.raw:
                    received.append((now, STAMP.unpack_from(payload)[0], 0, None))
                    continue
                header = headers.decode(payload)
                attachment = sample.attachment
                received.append(
                    (now, header.seq, header.t0_ns, None if attachment is None else
                     attachment.to_bytes())
                )  # fmt: skip
        finally:
            assert args.out is not None
            args.out.write_text("\n".join(_rows(received, raw=args.raw, frame_ns=args.frame_ns)))
            sub.undeclare()
    return 0


def _rows(
    received: list[tuple[int, int, int, bytes | None]], *, raw: bool, frame_ns: int
) -> list[str]:
    """The receiver's rows from what it noted per frame: raw, each put -> receive (ns);
    else seq, total, then each hop (`_read_rows`)."""
    from microforce.bus.stamps import Hops, read_stamps

    if raw:
        return [str(now - sent) for now, sent, _, _ in received] + [""]
    rows = []
    for now, seq, t0_ns, attachment in received:
        stamps = read_stamps(attachment)
        hops = Hops.of(stamps, frame_end_ns=t0_ns + frame_ns, received_ns=now)
        split = (hops.pacing, hops.to_estimator, hops.estimator, hops.to_consumer)
        if stamps is not None and not stamps.estimator_put_ns:  # an adc frame
            split = (stamps.source_put_ns - t0_ns - frame_ns, None, None, None)
        cells = " ".join(str(MISSING if v is None else v) for v in split)
        rows.append(f"{seq} {hops.total} {cells}")
    return [*rows, ""]


if __name__ == "__main__":
    sys.exit(_helper(sys.argv[1:]))
