"""`microforce bench faults`: kill -9 each process of a running pipeline in turn, restart it
as systemd's ``Restart=always`` would, and measure how it comes back and what it cost.

One sensor (``f1``, real time) through a router on a free 127.0.0.1 port: acquire, estimate,
record (``-o faults.mcap``) and visualize (``--save``). In turn acquire, estimate, record,
visualize and the router get SIGKILL; after ``--restart-delay-secs`` (`launch`'s restart
backoff, 1 s; systemd's RestartSec in deploy/systemd is 2 s) the same command starts again;
the next fault follows ``--gap-secs`` later. Then the pipeline is stopped and the
recordings are read back: the recorder's restart left the dead run's file (kept, and
salvaged by the new recorder into ``faults.recovered-*.mcap``) and the new run's
``faults.mcap``.

Per fault:
- record: ``lost_at_kill_s`` (from its last frame in the salvaged file to the kill: what
  the dying recorder had not written) and ``down_s`` (from the kill to the new run's first
  frame: the restart delay and the start-up); together the gap in the recording.
- ``resume_s``: from the restart to the first sign that the pipeline works again past the
  restarted process: a force frame reaching this bench (acquire, estimate, router), the new
  recorder's status counting adc frames (record), the new visualiser's status showing
  frames taken in (visualize).
- ``recording``: what the recording shows of the outage: on the stream it hits (adc for
  acquire, record and router; force for estimate), the frames missing (seq) and the seconds
  of acquisition time between the last frame before and the first after.
- ``status``: what the status said of that loss (the recorder's counters for the stream:
  lost frames across the estimator's and the router's outages; ``previous_run`` of the
  restarted recorder for its own), and ``status_equals_recording``.
- ``machine_load_1m``: these machines are shared.
"""

from __future__ import annotations

import argparse
import itertools
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path
from typing import IO, Any

import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, NoAnswerError
from microforce.bus.frame import decode_header
from microforce.bus.localrouter import free_port, port_open
from microforce.bus.process import stop_child
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.deploy.launch import RESTART_BACKOFF_SECS
from microforce.record.reader import read_messages

SENSOR = "f1"
VICTIMS = ("acquire", "estimate", "record", "visualize", "router")
RESUME_TIMEOUT_SECS = 60.0


def parse(argv: list[str]) -> argparse.Namespace:
    parser = parser_for("bench faults", "kill -9 each process in turn; recovery and loss")
    parser.add_argument("--gap-secs", type=float, default=6.0, help="between two faults")
    parser.add_argument(
        "--restart-delay-secs",
        type=float,
        default=RESTART_BACKOFF_SECS,
        help=f"before a restart (default {RESTART_BACKOFF_SECS:g}, `launch`'s backoff)",
    )
    parser.add_argument("--keep", metavar="DIR", help="keep the recordings and logs in DIR")
    args = parser.parse_args(argv)
    if not 2 <= args.gap_secs <= 600:
        raise ConfigError("--gap-secs must be 2..600")
    if not 0 <= args.restart_delay_secs <= 60:
        raise ConfigError("--restart-delay-secs must be 0..60")
    return args


class Service:
    """One process as systemd runs it: the same command, restarted after it dies."""

    def __init__(self, name: str, argv: list[str], workdir: Path) -> None:
        self.name = name
        self.argv = argv
        self.workdir = workdir
        self.runs = 0
        self.proc = self._start()

    def _start(self) -> subprocess.Popen[bytes]:
        self.runs += 1
        log: IO[bytes] = open(self.workdir / f"{self.name}-{self.runs}.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen(
            [sys.executable, "-m", "microforce", *self.argv],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
        log.close()  # the child has its own descriptor
        return proc

    def kill_and_restart(self, delay_secs: float) -> tuple[float, int]:
        """SIGKILL, reap, wait `delay_secs`, start again; the monotonic time of the start and
        the wall time (ns, the acquisition clock) of the kill."""
        killed_ns = time.time_ns()
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)
        time.sleep(delay_secs)  # systemd's RestartSec: a wait by design, not for an event
        self.proc = self._start()
        return time.monotonic(), killed_ns

    def stop(self) -> int:
        return stop_child(self.proc, 60, name=self.name)


class ForceArrivals:
    """(arrival monotonic, seq) of the force frames reaching this bench (bounded)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.frames: deque[tuple[float, int]] = deque(maxlen=100_000)
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(
            keys.stream_key(SENSOR, keys.FORCE), zenoh.handlers.Callback(self._on)
        )

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            seq = decode_header(sample.payload.to_bytes()).seq
        except ValueError:
            return
        with self._lock:
            self.frames.append((time.monotonic(), seq))

    def first_after(self, t: float) -> float | None:
        with self._lock:
            return next((at for at, _seq in self.frames if at > t), None)


def _wait(predicate: Any, what: str, timeout_secs: float = RESUME_TIMEOUT_SECS) -> Any:
    deadline = time.monotonic() + timeout_secs
    while True:
        found = predicate()
        if found is not None:
            return found
        if time.monotonic() > deadline:
            raise NoAnswerError(f"bench faults: no {what} within {timeout_secs:g} s")
        time.sleep(0.02)


def run(argv: list[str]) -> dict[str, Any]:
    args = parse(argv)
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="microforce-faults-"))
    workdir.mkdir(parents=True, exist_ok=True)
    output = workdir / "faults.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    net = ["--connect", endpoint]
    load_start = round(os.getloadavg()[0], 2)
    services: dict[str, Service] = {}
    results: dict[str, Any] = {}
    status_seen: dict[str, Any] = {}
    kills: dict[str, int] = {}
    try:
        services["router"] = Service("router", ["router", "--listen", endpoint], workdir)
        _wait(lambda: True if port_open(int(endpoint.rsplit(":", 1)[1])) else None, "router")
        services["record"] = Service(
            "record", ["record", "-o", str(output), "--sensor", SENSOR, *net], workdir
        )
        services["estimate"] = Service("estimate", ["estimate", "--sensor", SENSOR, *net], workdir)
        services["visualize"] = Service(
            "visualize",
            ["visualize", "--sensor", SENSOR, "--save", str(workdir / "v.rrd"), *net],
            workdir,
        )
        services["acquire"] = Service(
            "acquire",
            ["acquire", "--sensor", SENSOR, "--seed", "1", "--voltage", "square:5:1", *net],
            workdir,
        )
        with open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session:
            watch = StatusWatch(session, keys.status_key(SENSOR, "*"))
            force = ForceArrivals(session)

            def recorded(stream: str, pid: int | None = None) -> int | None:
                status = watch.latest("record", SENSOR)
                if status is None or (pid is not None and status.pid != pid):
                    return None
                found = status.stream(stream)
                return None if found is None else found.last_seq

            _wait(lambda: True if (recorded("force") or -1) >= 100 else None, "warm-up", 90)
            for victim in VICTIMS:
                service = services[victim]
                before = watch.latest("record", SENSOR)
                assert before is not None
                restarted, killed_ns = service.kill_and_restart(args.restart_delay_secs)
                kills[victim] = killed_ns
                pid = service.proc.pid
                if victim in ("acquire", "estimate", "router"):
                    at = _wait(lambda r=restarted: force.first_after(r), f"force after {victim}")
                elif victim == "record":
                    _wait(lambda p=pid: True if (recorded("adc", p) or -1) >= 0 else None,
                          "adc frames in the new recorder's status")  # fmt: skip
                    at = time.monotonic()
                else:

                    def shown(p: int = pid) -> bool | None:
                        status = watch.latest("visualize", SENSOR)
                        adc = None if status is None or status.pid != p else status.stream("adc")
                        return True if adc is not None and adc.frames > 0 else None

                    _wait(shown, "frames in the new visualiser's status")
                    at = time.monotonic()
                results[victim] = {"resume_s": round(at - restarted, 3)}
                time.sleep(args.gap_secs)  # the pipeline runs on between faults (by design)
                status_seen[victim] = watch.latest("record", SENSOR)
            final_adc = watch.latest("acquire", SENSOR)
            services["acquire"].stop()
            last = None if final_adc is None else final_adc.stream("adc")
            if last is not None and last.last_seq is not None:
                _wait(
                    lambda: True if (recorded("adc") or -1) >= last.last_seq else None,
                    "the last adc frame recorded",
                )
            status_seen["end"] = watch.latest("record", SENSOR)
            watch.close()
    finally:
        for name in ("acquire", "visualize", "estimate", "record", "router"):
            if name in services:
                services[name].stop()
    _read_back(workdir, output, results, status_seen, kills)
    return {
        "victims": list(VICTIMS),
        "restart_delay_secs": args.restart_delay_secs,
        "faults": results,
        "machine_load_1m": {"start": load_start, "end": round(os.getloadavg()[0], 2)},
    }


def _frames(path: Path, stream: str) -> list[tuple[int, int, int]]:
    """(seq, t0_ns, end_ns) of every frame of `stream` in a recording, in recorded order."""
    out = []
    for message in read_messages(path, keys=[keys.stream_key(SENSOR, stream)]):
        header = decode_header(message.payload)
        out.append((header.seq, header.t0_ns, header.t0_ns + header.duration_ns))
    return out


def _gaps(frames: list[tuple[int, int, int]]) -> list[dict[str, Any]]:
    """Every break in a stream: frames missing (seq) and seconds between the frames."""
    gaps = []
    for (seq, _t0, end), (next_seq, next_t0, _end) in itertools.pairwise(frames):
        if next_seq != seq + 1:
            gaps.append(
                {
                    "lost_frames": next_seq - seq - 1 if next_seq > seq else None,
                    "lost_secs": round((next_t0 - end) / 1e9, 6),
                    "restarted": next_seq <= seq,
                }
            )
    return gaps


def _read_back(
    workdir: Path,
    output: Path,
    results: dict[str, Any],
    status_seen: dict[str, Any],
    kills: dict[str, int],
) -> None:
    recovered = sorted(workdir.glob("faults.recovered-*.mcap"))
    first_run = recovered[0] if recovered else None
    # acquire and estimate fell in the first run (before the recorder's fault).
    if first_run is not None:
        adc_gaps = _gaps(_frames(first_run, "adc"))
        results["acquire"]["recording"] = adc_gaps[0] if adc_gaps else None
        force_gaps = [g for g in _gaps(_frames(first_run, "force")) if not g["restarted"]]
        results["estimate"]["recording"] = force_gaps[0] if force_gaps else None
        seen = status_seen.get("estimate")
        stream = None if seen is None else seen.stream("force")
        status_lost = None if stream is None else stream.lost_frames
        results["estimate"]["status"] = {"record_force_lost_frames": status_lost}
        results["estimate"]["status_equals_recording"] = (
            force_gaps[0]["lost_frames"] == status_lost if force_gaps else None
        )
        before = _frames(first_run, "adc")[-1]
        after = _frames(output, "adc")[0]
        gap = {
            "lost_frames": after[0] - before[0] - 1,
            "lost_secs": round((after[1] - before[2]) / 1e9, 6),
        }
        results["record"]["recording"] = gap
        # Of that gap, what the dying recorder had not written (from its last salvaged
        # frame to the kill) and the time it was not there (the kill to the first frame of
        # the new run: the restart delay and its start-up).
        killed = kills["record"]
        results["record"]["lost_at_kill_s"] = round((killed - before[2]) / 1e9, 3)
        results["record"]["down_s"] = round((after[1] - killed) / 1e9, 3)
        seen = status_seen.get("record")
        previous = None if seen is None else seen.info.get("previous_run")
        reported = None
        if previous is not None:
            reported = previous["streams"].get(keys.stream_key(SENSOR, "adc"))
        results["record"]["status"] = {"previous_run": reported}
        results["record"]["status_equals_recording"] = reported is not None and (
            reported["lost_frames"] == gap["lost_frames"]
            and abs(reported["lost_secs"] - gap["lost_secs"]) < 1e-6
        )
    router_gaps = _gaps(_frames(output, "adc"))
    results["router"]["recording"] = router_gaps[0] if router_gaps else {"lost_frames": 0}
    end = status_seen.get("end")
    stream = None if end is None else end.stream("adc")
    results["router"]["status"] = {
        "record_adc_lost_frames": None if stream is None else stream.lost_frames
    }
    results["router"]["status_equals_recording"] = stream is not None and stream.lost_frames == (
        router_gaps[0]["lost_frames"] if router_gaps else 0
    )
    results["files"] = [str(p.name) for p in sorted(workdir.glob("*.mcap"))]
