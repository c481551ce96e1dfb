"""`microforce bench offline`: the offline tools on a short and a long recording: does their
memory stay flat as the recording grows, and how many times real time do they run?

Two recordings of one sensor (s1, 25 kHz, 10 ms frames: adc and truth, a ±10 V PRBS drive and
a 1 mN force step, the paper's noise), ``--short-minutes`` and ``--long-minutes`` long, are
written in this process (the simulated front end and the session writer: no Zenoh). Then each
command runs on each as a subprocess, alone:

- ``identify FILE --json``, ``estimate --input FILE --output OUT`` (the default force
  model), ``estimate:MODEL`` (the same with ``--force-model MODEL``, e.g.
  ``estimate:random-walk``; ``estimate:smoother`` with ``--smoother``),
  ``export FILE -o OUT.npz``, ``report FILE -o DIR`` (``--commands`` picks some).

Figures, per command and recording: ``peak_rss_mb`` (the child's high-water resident set,
VmHWM, read from /proc while it runs), ``secs``, ``x_real_time`` (recording seconds per
second of the command); for identify and report, which read only a window of the recording
(their ``--duration``, 10 and 20 s by default), also ``window_s`` and
``x_window_real_time`` (window seconds per second: what their speed is on the samples they
process);
``rss_long_over_short`` (the goal: ≤ 1.2, memory that does not grow with the recording, and
≤ 1 GB) and, as the same-run baseline for the timing figures, ``read_secs``: reading every
frame of the recording (the floor any offline tool pays) and ``ratio`` = secs / read_secs.
A command that fails is reported with its exit status and last stderr line.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.procinfo import usage
from microforce.record.reader import read_messages
from microforce.record.writer import SessionWriter

COMMANDS = ("identify", "estimate", "export", "report")
FORCE_MODELS = ("switch", "piecewise", "random-walk", "smooth", "smoother")
DEFAULT_COMMANDS = ("identify", "estimate", "estimate:random-walk", "export", "report")
WINDOW_SECS = {"identify": 10.0, "report": 20.0}  # their default --duration
MB = 1 << 20


def parse(argv: list[str]) -> argparse.Namespace:
    parser = parser_for("bench offline", "offline tools on a short and a long recording")
    parser.add_argument("--short-minutes", type=float, default=2.0)
    parser.add_argument("--long-minutes", type=float, default=20.0)
    parser.add_argument(
        "--commands",
        default=",".join(DEFAULT_COMMANDS),
        help=f"comma-separated, of {COMMANDS} and estimate:MODEL (MODEL of {FORCE_MODELS})",
    )
    parser.add_argument("--keep", metavar="DIR", help="keep the recordings in DIR")
    args = parser.parse_args(argv)
    wanted = tuple(c for c in args.commands.split(",") if c)
    known = COMMANDS + tuple(f"estimate:{m}" for m in FORCE_MODELS)
    if not wanted or any(c not in known for c in wanted):
        raise ConfigError(f"--commands: a comma-separated choice of {', '.join(known)}")
    args.commands = wanted
    if not 0 < args.short_minutes < args.long_minutes <= 24 * 60:
        raise ConfigError("--short-minutes must be positive and below --long-minutes")
    return args


def write_recording(path: Path, minutes: float) -> int:
    """`minutes` of simulated adc and truth frames of sensor s1; returns the frame count."""
    from microforce.acquire.frontend import FrontEnd, FrontEndConfig
    from microforce.acquire.profiles import parse_profile
    from microforce.bus.frame import encode_frame

    front = FrontEnd(
        FrontEndConfig(
            sensor="s1",
            voltage=parse_profile("prbs:10"),
            force=parse_profile("step:1e-3@0.1"),
            seed=11,
        ),
        start_ns=1_765_000_000_000_000_000,
    )
    frames = round(minutes * 60 * 100)
    with SessionWriter(path) as writer:
        done = 0
        while done < frames:
            for adc, truth in front.next_block(min(500, frames - done)):
                receive_ns = adc.t0_ns + adc.duration_ns + 1_000_000
                for key, frame in (("microforce/s1/adc", adc), ("microforce/s1/truth", truth)):
                    writer.write_frame(key, encode_frame(frame), log_time_ns=receive_ns,
                                       frame=frame)  # fmt: skip
                done += 1
    return frames


def _argv(command: str, source: Path, out: Path) -> list[str]:
    if command.startswith("estimate:"):
        model = command.split(":", 1)[1]
        extra = ["--smoother"] if model == "smoother" else ["--force-model", model]
        return ["estimate", "--input", str(source), "--output", str(out / "est.mcap"), *extra]
    return {
        "identify": ["identify", str(source), "--json"],
        "estimate": ["estimate", "--input", str(source), "--output", str(out / "est.mcap")],
        "export": ["export", str(source), "-o", str(out / "out.npz")],
        "report": ["report", str(source), "-o", str(out / "report")],
    }[command]


def measure(command: str, source: Path, workdir: Path, recording_secs: float) -> dict[str, Any]:
    """Run one command on one recording as a child; its peak RSS, time and outcome."""
    out = Path(tempfile.mkdtemp(prefix=f"{command}-", dir=workdir))
    start = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "microforce", *_argv(command, source, out)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    errors = proc.stderr
    assert errors is not None
    # The child's high-water mark (VmHWM) from /proc until it exits: wait4's ru_maxrss would
    # count this process's pages the forked child held before its exec (a 136 MB floor).
    peak = 0
    tail = bytearray()
    reader = threading.Thread(target=lambda: tail.extend(errors.read()), daemon=True)
    reader.start()
    while proc.poll() is None:
        found = usage(proc.pid)
        if found is not None:
            peak = max(peak, found.peak_rss_bytes)
        time.sleep(0.05)
    reader.join(timeout=10)
    stderr = bytes(tail)
    secs = time.monotonic() - start
    shutil.rmtree(out, ignore_errors=True)
    result: dict[str, Any] = {
        "exit_status": proc.returncode,
        "peak_rss_mb": round(peak / MB, 1),
        "secs": round(secs, 2),
        "x_real_time": round(recording_secs / secs, 1),
    }
    window = WINDOW_SECS.get(command)
    if window is not None:
        result["window_s"] = min(window, recording_secs)
        result["x_window_real_time"] = round(min(window, recording_secs) / secs, 2)
    if proc.returncode != 0:
        lines = stderr.decode(errors="replace").strip().splitlines()
        result["error"] = lines[-1] if lines else ""
    return result


def read_secs(path: Path) -> float:
    """The same-run baseline: every frame of the recording read once."""
    start = time.monotonic()
    for _message in read_messages(path, frames_only=True):
        pass
    return time.monotonic() - start


def run(argv: list[str]) -> dict[str, Any]:
    args = parse(argv)
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="microforce-off-"))
    workdir.mkdir(parents=True, exist_ok=True)
    recordings = {"short": args.short_minutes, "long": args.long_minutes}
    paths = {name: workdir / f"{name}.mcap" for name in recordings}
    for name, minutes in recordings.items():
        if not paths[name].exists():
            write_recording(paths[name], minutes)
    baseline = {name: round(read_secs(path), 2) for name, path in paths.items()}
    figures: dict[str, Any] = {}
    for command in args.commands:
        per: dict[str, Any] = {}
        for name, minutes in recordings.items():
            per[name] = measure(command, paths[name], workdir, minutes * 60)
            per[name]["ratio"] = round(per[name]["secs"] / baseline[name], 2)
        short, long = per["short"]["peak_rss_mb"], per["long"]["peak_rss_mb"]
        per["rss_long_over_short"] = round(long / short, 3) if short else None
        figures[command] = per
    result = {
        "recording_minutes": recordings,
        "recording_bytes": {name: path.stat().st_size for name, path in paths.items()},
        "read_secs": baseline,
        "commands": figures,
        "machine_load_1m": round(os.getloadavg()[0], 2),
    }
    if not args.keep:
        shutil.rmtree(workdir, ignore_errors=True)
    return result
