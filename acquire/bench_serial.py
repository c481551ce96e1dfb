"""`microforce bench serial`: the serial source at full rate through a real pty, for minutes.

The board simulator (``python -m microforce.acquire.board_sim``) streams the simulated sensor
at 25 kHz on a pseudo-terminal; `microforce acquire --source serial` reads it and publishes
through a local router; this process subscribes to the adc frames for ``--secs`` seconds.

Figures:
- ``lost_samples``: the board's samples missing between the frames received, with
  ``reported_lost_samples`` and ``rejected`` from acquire's own status, and
  ``board_overrun_samples``, those the board dropped because the host did not read for longer
  than its 1 s buffer (a starved host, not the pipeline); ``values_exact``:
  every received volt equals what the simulator sent (binary: its volts bit for bit; line:
  its volts through the six printed decimals), each frame located in the board's samples by
  its values (so no clock is trusted for it); ``values_max_error_v``: the largest
  difference (0 when exact).
- ``t0_drift_ns``: how much the offset between each frame's t0 and the instant the board
  took that frame's first sample (from the board's own start time and sample number) varies
  over the run (max - min); ``t0_drift_periods`` in sample periods (goal: < 1);
  ``t0_offset_ns``: that offset at the start (the link's least latency). t0 moves only by
  counted clock steps (``clock_steps``, ``clock_stepped_us``: e.g. when a starved host
  anchored the clock late and a later read proves it, or the simulator itself fell behind
  its sample clock for seconds: ``board_max_lag_ms``, which a hardware-timed board never
  does; the host then follows it as a slow crystal).
- Timing baseline, same run: ``arrival_jitter_p99_us``, the spread (p99 - min) of the host's
  arrival times against the stamps, i.e. what stamping by arrival would have jittered;
  ``ratio`` = t0 jitter (max - min offset) / that spread.
- ``acquire_cpu_fraction``: acquire's CPU time over the run's wall time; baseline
  ``baseline_cpu_fraction``: `acquire --source sim` at the same rate for ``--baseline-secs``,
  measured just before; ``cpu_ratio`` = serial / sim.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from microforce.acquire.board_sim import V_IN_ADC, V_OUT_ADC
from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.serialproto import PROTOCOLS, encode_lines
from microforce.bus import keys
from microforce.bus.errors import ConfigError
from microforce.bus.frame import decode_frame
from microforce.bus.localrouter import local_router
from microforce.bus.messages import Status
from microforce.bus.process import Deadline, stop_child
from microforce.bus.session import ZenohOptions, open_session

RATE_HZ = 25_000
PERIOD_NS = 40_000
SEED = 7
DECIMALS = 6  # the board simulator's default for the line protocol


def cpu_secs(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as err:
        return subprocess.Popen(
            [sys.executable, "-m", *args], stdin=subprocess.DEVNULL, stdout=err, stderr=err
        )


def _events(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]


def sim_cpu_fraction(endpoint: str, secs: float, work: Path) -> float:
    """CPU fraction of `acquire --source sim` in real time (the baseline)."""
    proc = _start(["microforce", "acquire", "--connect", endpoint, "--seed", "1"], work / "sim.log")
    try:
        time.sleep(2.0)  # past the start-up (imports, session)
        cpu0, t0 = cpu_secs(proc.pid), time.monotonic()
        time.sleep(secs)
        return (cpu_secs(proc.pid) - cpu0) / (time.monotonic() - t0)
    finally:
        stop_child(proc)


def run(argv: list[str]) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="microforce bench serial")
    parser.add_argument("--secs", type=float, default=60.0, help="acquisition to measure")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="binary")
    parser.add_argument("--baseline-secs", type=float, default=10.0)
    args = parser.parse_args(argv)
    if not 1 <= args.secs <= 3600 or not 1 <= args.baseline_secs <= 600:
        raise ConfigError("--secs must be in 1..3600 and --baseline-secs in 1..600")
    with tempfile.TemporaryDirectory(prefix="mf-bench-serial-") as tmp, local_router() as endpoint:
        work = Path(tmp)
        baseline_cpu = sim_cpu_fraction(endpoint, args.baseline_secs, work)
        result = measure(endpoint, work, args.protocol, args.secs)
    result.update(
        baseline_cpu_fraction=round(baseline_cpu, 4),
        cpu_ratio=round(result["acquire_cpu_fraction"] / baseline_cpu, 3),
        load_average_1min=os.getloadavg()[0],
    )
    return result


def measure(endpoint: str, work: Path, protocol: str, secs: float) -> dict[str, Any]:
    link = work / "board"
    board_out = work / "board.out"
    with open(board_out, "wb") as out:
        board = subprocess.Popen(
            [
                *(sys.executable, "-m", "microforce.acquire.board_sim", "--link", str(link)),
                *("--protocol", protocol, "--seed", str(SEED)),
            ],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.DEVNULL,
        )
    acquire = None
    try:
        deadline = Deadline(90)  # the simulator starts slowly on a loaded host
        while not link.is_symlink():
            if board.poll() is not None or deadline.expired():
                raise ConfigError("the board simulator did not create its pty")
            time.sleep(0.02)
        scale = ["--scale", f"v_in={V_IN_ADC.step_v!r}", "--scale", f"v_out={V_OUT_ADC.step_v!r}"]
        with open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session:
            adc = session.declare_subscriber(
                keys.stream_key("s1", keys.ADC), zenoh.handlers.FifoChannel(1 << 15)
            )
            status = session.declare_subscriber(
                keys.status_key("s1", "acquire"), zenoh.handlers.FifoChannel(256)
            )
            command = ["microforce", "acquire", "--source", "serial", "--port", str(link)]
            command += ["--protocol", protocol, "--connect", endpoint]
            acquire = _start(command + (scale if protocol == "binary" else []), work / "acq.log")
            frames: list[tuple[int, int, int]] = []
            v_in: list[np.ndarray] = []
            v_out: list[np.ndarray] = []
            want = round(secs * RATE_HZ)
            received = 0
            cpu0: float | None = None
            t_cpu0 = 0.0
            deadline = Deadline(secs + 120)
            while received < want and not deadline.expired() and acquire.poll() is None:
                sample = adc.try_recv()
                if sample is None:
                    time.sleep(0.005)
                    continue
                frame = decode_frame(sample.payload.to_bytes())
                if cpu0 is None:
                    cpu0, t_cpu0 = cpu_secs(acquire.pid), time.monotonic()
                frames.append((frame.seq, frame.t0_ns, frame.n_samples))
                v_in.append(np.array(frame.channels["v_in_v"]))
                v_out.append(np.array(frame.channels["v_out_v"]))
                received += frame.n_samples
            if acquire.poll() is not None:
                raise ConfigError(f"acquire exited early: {(work / 'acq.log').read_text()[-500:]}")
            cpu_fraction = (cpu_secs(acquire.pid) - (cpu0 or 0.0)) / (time.monotonic() - t_cpu0)
            time.sleep(1.2)  # one more status period
            last: dict[str, Any] = {}
            while (message := status.try_recv()) is not None:
                last = Status.from_json(message.payload.to_bytes()).to_dict()
    finally:
        if acquire is not None:
            stop_child(acquire)
        board.send_signal(signal.SIGTERM)
        stop_child(board)
    if not frames:
        raise ConfigError("no adc frame arrived")
    found = figures(
        frames=frames,
        v_in=v_in,
        v_out=v_out,
        events=_events(board_out),
        status=last,
        protocol=protocol,
    )
    return found | {
        "protocol": protocol,
        "secs": secs,
        "acquire_cpu_fraction": round(cpu_fraction, 4),
    }


def board_values(total: int, protocol: str) -> tuple[np.ndarray, np.ndarray]:
    """What the simulated board sent for samples 0..total-1, as the host parses it (binary:
    its volts bit for bit; line: its volts through the printed decimals)."""
    front = FrontEnd(FrontEndConfig(seed=SEED, vin_adc=V_IN_ADC, vout_adc=V_OUT_ADC))
    blocks = front.next_block(total // 250 + 1)
    sim_in = np.concatenate([a.channels["v_in_v"] for a, _ in blocks])[:total]
    sim_out = np.concatenate([a.channels["v_out_v"] for a, _ in blocks])[:total]
    if protocol == "line":
        text = encode_lines(sim_in, sim_out, decimals=DECIMALS)
        parsed = np.fromstring(text.replace(b"\n", b","), dtype=np.float64, sep=",")
        sim_in, sim_out = parsed[0::2], parsed[1::2]
    return sim_in + 0.0, sim_out + 0.0  # + 0.0: -0.0 is sent as a count (or text) of 0


def locate(
    v_in: list[np.ndarray],
    v_out: list[np.ndarray],
    sim_in: np.ndarray,
    sim_out: np.ndarray,
    first: int,
) -> np.ndarray:
    """Each frame's first sample number on the board, found by its values: where the last
    one ended, else the next place its first 8 values occur (a gap)."""
    starts = []
    at = first
    for frame_in, frame_out in zip(v_in, v_out, strict=True):
        head_in, head_out = frame_in[:8] + 0.0, frame_out[:8] + 0.0
        k = head_in.shape[0]
        if not (
            np.array_equal(sim_in[at : at + k], head_in)
            and np.array_equal(sim_out[at : at + k], head_out)
        ):
            hits = np.flatnonzero(sim_in[at:] == head_in[0])
            at = next(
                (
                    at + int(h)
                    for h in hits
                    if np.array_equal(sim_in[at + h : at + h + k], head_in)
                    and np.array_equal(sim_out[at + h : at + h + k], head_out)
                ),
                -1,
            )
            if at < 0:
                raise ConfigError("a frame holds samples the board never sent")
        starts.append(at)
        at += frame_in.shape[0]
    return np.array(starts, dtype=np.int64)


def figures(
    *,
    frames: list[tuple[int, int, int]],
    v_in: list[np.ndarray],
    v_out: list[np.ndarray],
    events: list[dict[str, Any]],
    status: dict[str, Any],
    protocol: str,
) -> dict[str, Any]:
    seq = np.array([f[0] for f in frames])
    t0 = np.array([f[1] for f in frames], dtype=np.int64)
    n = np.array([f[2] for f in frames])
    start_ns = next(e["t0_ns"] for e in events if e["event"] == "start")
    stop = next((e for e in events if e["event"] == "stop"), {})
    connected = next(e["sample"] for e in events if e["event"] == "connected")
    sim_in, sim_out = board_values(int(stop.get("samples", 0)) or connected + 10**7, protocol)
    index = locate(v_in, v_out, sim_in, sim_out, connected)
    holes = index[1:] - (index[:-1] + n[:-1])
    mask = np.concatenate([np.arange(k, k + m) for k, m in zip(index, n, strict=True)])
    got_in, got_out = np.concatenate(v_in), np.concatenate(v_out)
    error_v = max(
        float(np.abs(got_in - sim_in[mask]).max()), float(np.abs(got_out - sim_out[mask]).max())
    )
    offset = t0 - (start_ns + index * PERIOD_NS)
    info = status.get("info", {})
    spread_us = info.get("clock_residual_p99_us", 0.0) - info.get("clock_residual_min_us", 0.0)
    drift = int(offset.max() - offset.min())
    return {
        "frames": int(seq.shape[0]),
        "samples": int(got_in.shape[0]),
        "seq_gaps": int(np.count_nonzero(np.diff(seq) != 1)),
        "lost_samples": int(holes[holes > 0].sum()),
        "reported_lost_samples": info.get("lost_samples"),
        "rejected": info.get("rejected"),
        # Samples the board dropped because the host did not read for longer than its buffer
        # (a starved host, not the pipeline): part of lost_samples.
        "board_overrun_samples": stop.get("overrun"),
        # How far the simulator fell behind its own sample clock (a starved process is no
        # hardware-timed board; beyond the clock tolerance the host follows it as a slow
        # crystal, which shows as clock steps and drift).
        "board_max_lag_ms": stop.get("max_lag_ms"),
        "values_exact": bool(error_v == 0.0),
        "values_max_error_v": error_v,
        "t0_offset_ns": int(offset[0]),
        "t0_drift_ns": drift,
        "t0_drift_periods": drift / PERIOD_NS,
        "clock_steps": info.get("clock_steps"),
        "clock_stepped_us": info.get("clock_stepped_us"),
        "arrival_jitter_p99_us": round(spread_us, 3),
        "ratio": round(drift / 1e3 / spread_us, 6) if spread_us else None,
    }
