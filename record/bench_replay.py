"""`microforce bench replay`: how faithfully and how fast `microforce replay` republishes.

A recording of ``--secs`` seconds of sensor s1 (adc and truth frames of 10 ms from the
simulated front end, receive times 10.3 ms after acquisition, and a status message a second
stamped with its receive time, as `microforce record` writes them) is replayed through a
local router by a real `microforce replay` process, under a key prefix, and received here
by a thread that only stamps each sample on the monotonic clock (this process's cycle collector
held off meanwhile, so that the instrument adds no stalls of its own).

Figures:
- ``timing_error_p50_ms`` / ``timing_error_p99_ms`` / ``timing_error_max_ms`` (speed 1):
  |replayed inter-frame interval - recorded interval (acquisition times)|, per stream, all
  frames. Goal: p99 <= 2 ms. ``baseline_sleep_error_p99_ms``: the same figure for a process
  that just sleeps 10 ms at a time on the monotonic clock, run for as long right after the
  replay (how noisy the machine is this minute); ``timing_ratio_p99`` = replay over baseline.
- ``replay_late_p99_ms``: how late the replay itself put each message out, by its own clock
  (its last log line): the replay's share of the timing error, the rest is the router and the
  receiver waking up.
- ``identical``: every frame's payload byte for byte, each stream in its recorded order,
  at both speeds.
- ``speed0_real_time_factor``: recorded span / time to replay it all at ``--speed 0``
  (goal >= 50), and ``speed0_messages_per_s``.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.localrouter import free_port, local_router
from microforce.bus.session import ZenohOptions, open_session
from microforce.record.reader import read_messages
from microforce.record.writer import SessionWriter


def make_recording(path: Path, secs: float) -> int:
    """A realistic recording of `secs` seconds; returns the frames per stream."""
    from microforce.acquire.frontend import FrontEnd, FrontEndConfig
    from microforce.acquire.profiles import parse_profile

    front = FrontEnd(
        FrontEndConfig(voltage=parse_profile("step:15@0.05"), seed=1), start_ns=time.time_ns()
    )
    from microforce.bus.frame import encode_frame

    count = round(secs * 100)
    next_status = None
    with SessionWriter(path) as writer:
        for _ in range(count):
            adc, truth = front.next_frames()
            received = adc.t0_ns + adc.duration_ns + 300_000
            for name, frame in (("adc", adc), ("truth", truth)):
                writer.write_frame(
                    keys.stream_key("s1", name),
                    encode_frame(frame),
                    log_time_ns=received,
                    frame=frame,
                )
            if next_status is None or received >= next_status:
                next_status = received + 1_000_000_000
                status = {"schema": "microforce.status.v1", "process": "acquire"}
                writer.write_json(
                    keys.status_key("s1", "acquire"),
                    json.dumps(status).encode(),
                    log_time_ns=received + 200_000,
                )
    return count


class Receiver(threading.Thread):
    """Stamps every sample of one subscription on the monotonic clock, nothing else."""

    def __init__(self, sub: Any, expected: int) -> None:
        super().__init__(name="bench-receive", daemon=True)
        self.sub = sub
        self.expected = expected
        self.samples: list[tuple[int, str, bytes]] = []

    def run(self) -> None:
        frames = 0
        while frames < self.expected:
            sample = self.sub.recv()
            stamp = time.monotonic_ns()
            key = str(sample.key_expr)
            self.samples.append((stamp, key, sample.payload.to_bytes()))
            frames += "/status/" not in key


def sleep_baseline(secs: float) -> float:
    """p99 error (ms) of 10 ms sleeps on the monotonic clock, in this process."""
    event = threading.Event()
    stamps = [time.monotonic_ns()]
    start = time.monotonic()
    while time.monotonic() - start < secs:
        due = start + len(stamps) * 0.01
        event.wait(max(0.0, due - time.monotonic()))
        stamps.append(time.monotonic_ns())
    errors = np.abs(np.diff(stamps) - 10_000_000) / 1e6
    return float(np.percentile(errors, 99))


def replay_once(
    network: list[str],
    session: zenoh.Session,
    path: Path,
    *,
    prefix: str,
    speed: float,
    frames: int,
) -> tuple[list[tuple[int, str, bytes]], float | None]:
    sub = session.declare_subscriber(
        f"{prefix}/{keys.ROOT}/s1/**", zenoh.handlers.FifoChannel(1 << 16)
    )
    receiver = Receiver(sub, expected=2 * frames)
    # The instrument must not add its own stalls: this process holds every recorded message,
    # and an automatic collection here would hold the receiving thread off the GIL.
    gc.freeze()
    gc.disable()
    receiver.start()
    proc = subprocess.run(
        [sys.executable, "-m", "microforce", "replay", str(path), "--key-prefix", prefix,
         "--speed", str(speed), "--no-progress", *network],
        stdin=subprocess.DEVNULL, capture_output=True, timeout=600, check=False,
    )  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"replay failed: {proc.stderr.decode(errors='replace')}")
    late_p99_ms = None
    for line in proc.stderr.decode(errors="replace").splitlines():
        if "WARNING" in line or "ERROR" in line:
            print(f"bench replay: {line}", file=sys.stderr)
        found = re.search(r"went out late by .*p99 ([0-9.]+) ms", line)
        if found:
            late_p99_ms = float(found.group(1))
    receiver.join(timeout=30)
    gc.enable()
    gc.unfreeze()
    if not receiver.is_alive():  # else it is blocked in recv(): leave it to the session
        sub.undeclare()
    return receiver.samples, late_p99_ms


def run(argv: list[str]) -> dict[str, Any]:
    parser = parser_for("bench replay", "replay timing fidelity and speed")
    parser.add_argument("--secs", type=float, default=10.0, help="length of the recording")
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the bench and every process it starts (router, replay, the sleeping "
        "baseline) under SCHED_FIFO priority N, as a lab host runs its data path (root); "
        "0 = normal scheduling",
    )
    parser.add_argument(
        "--direct",
        action="store_true",
        help="the replay connects to the receiver as a Zenoh peer, no router between: "
        "what the router's hop adds to the timing error",
    )
    args = parser.parse_args(argv)
    if not 0 <= args.rt_priority <= 99:
        raise ConfigError("--rt-priority must be 0..99")
    if args.rt_priority:
        try:  # children inherit the policy: router, replay and baseline alike
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except PermissionError as error:
            raise ConfigError(f"--rt-priority needs root (SCHED_FIFO): {error}") from error
    workdir = Path(tempfile.mkdtemp(prefix="microforce-bench-replay-"))
    try:
        path = workdir / "bench.mcap"
        frames = make_recording(path, args.secs)
        recorded = {
            key: [m for m in read_messages(path, keys=[key])]
            for key in (keys.stream_key("s1", "adc"), keys.stream_key("s1", "truth"))
        }
        with contextlib.ExitStack() as stack:
            if args.direct:
                endpoint = f"tcp/127.0.0.1:{free_port()}"
                options = ZenohOptions(mode="peer", listen=(endpoint,))
                network = ["--mode", "peer", "--connect", endpoint]
            else:
                endpoint = stack.enter_context(local_router())
                options = ZenohOptions(mode="client", connect=(endpoint,))
                network = ["--connect", endpoint]
            session = stack.enter_context(open_session(options))
            timed, late_p99_ms = replay_once(
                network, session, path, prefix="rp", speed=1.0, frames=frames
            )
            # The baseline sleeps in its own process right after the replay, not alongside:
            # its own wake-ups every 10 ms would compete with the replay's for the cores.
            sleeper = subprocess.run(
                [sys.executable, "-c", "import sys; from microforce.record.bench_replay import "
                 f"sleep_baseline; print(sleep_baseline({args.secs}))"],
                capture_output=True, stdin=subprocess.DEVNULL, timeout=120, check=True,
            )  # fmt: skip
            baseline = float(sleeper.stdout)
            fast, _ = replay_once(network, session, path, prefix="fast", speed=0.0, frames=frames)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)

    errors: list[float] = []
    identical = True
    for key, messages in recorded.items():
        for prefix, samples in (("rp", timed), ("fast", fast)):
            mine = [s for s in samples if s[1] == f"{prefix}/{key}"]
            identical &= [s[2] for s in mine] == [m.payload for m in messages]
        mine = [s for s in timed if s[1] == f"rp/{key}"]
        got = np.diff([s[0] for s in mine])
        wanted = np.diff([m.publish_time_ns for m in messages])
        if len(got) == len(wanted):
            errors.extend((np.abs(got - wanted) / 1e6).tolist())
    frames_fast = [s for s in fast if "/status/" not in s[1]]
    span_s = args.secs
    fast_s = (frames_fast[-1][0] - frames_fast[0][0]) / 1e9 if len(frames_fast) > 1 else 0.0
    p99 = float(np.percentile(errors, 99)) if errors else float("nan")
    return {
        "rt_priority": args.rt_priority,
        "through": "a direct peer link" if args.direct else "a local router",
        "recording_secs": span_s,
        "frames_per_stream": frames,
        "identical": identical and len(errors) == 2 * (frames - 1),
        "speed1_frames_received": sum("/status/" not in s[1] for s in timed),
        "speed0_frames_received": len(frames_fast),
        "timing_error_p50_ms": round(float(np.percentile(errors, 50)), 3) if errors else None,
        "timing_error_p99_ms": round(p99, 3),
        "timing_error_max_ms": round(max(errors), 3) if errors else None,
        "timing_goal_p99_ms": 2.0,
        "baseline_sleep_error_p99_ms": round(baseline, 3),
        "timing_ratio_p99": round(p99 / baseline, 3) if baseline else None,
        "replay_late_p99_ms": late_p99_ms,
        "speed0_secs": round(fast_s, 3),
        "speed0_real_time_factor": round(span_s / fast_s, 1) if fast_s else None,
        "speed0_goal_real_time_factor": 50,
        "speed0_messages_per_s": round(len(fast) / fast_s) if fast_s else None,
    }
