"""`microforce bench acquire`: how fast the simulated front end runs, and how well it paces.

Figures:
- ``core_samples_per_s``: FrontEnd + frame encoding, frames of 250 samples, in-process, one
  frame per pass as in real time; ``core_max_pace_samples_per_s``: the same, simulating
  0.1 s of frames per pass as ``--pace max`` does;
  ``baseline_samples_per_s``: the same plant, noise and ADC as a per-sample Python loop,
  measured in the same run; ``ratio`` = core / baseline; ``realtime_factor`` = core / 25 kHz.
- ``zenoh_max_samples_per_s``: `microforce acquire --pace max` through a local router, as
  received by a subscriber in this process (adc stream), and its ``zenoh_realtime_factor``.
- ``lateness_p50_ms`` / ``lateness_p99_ms`` / ``late_frames``: `microforce acquire` in real
  time for ``--realtime-secs``, from its final status (lateness of each publication against
  its frame's deadline on the monotonic clock).
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
from typing import Any

import numpy as np
import zenoh

from microforce.acquire.cli import MAX_PACE_SAMPLES
from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus import keys
from microforce.bus.frame import decode_frame, encode_frame
from microforce.bus.localrouter import local_router
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch

RATE_HZ = 25_000


def core_rate(seconds: float, frames_per_pass: int = 1) -> float:
    """FrontEnd + encoding of both frames, `frames_per_pass` frames simulated at a time."""
    front = FrontEnd(FrontEndConfig(voltage=parse_profile("step:15@0.05"), seed=1))
    samples = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for adc, truth in front.next_block(frames_per_pass):
            encode_frame(adc)
            encode_frame(truth)
            samples += adc.n_samples
    return samples / (time.perf_counter() - start)


def baseline_rate(n_samples: int) -> float:
    """The same simulation, one sample at a time in Python (what the core must beat)."""
    config = FrontEndConfig(seed=1)
    A, B, C_meas, C_defl = config.plant.measured_plant()
    rng = np.random.default_rng(1)
    sigma_m = math.sqrt(config.model.measurement_var_m2)
    sigma_v = math.sqrt(config.model.input_var_v2)
    step_out, step_in = config.vout_adc.step_v, config.vin_adc.step_v
    x = np.zeros((A.shape[0], 1))
    voltage = parse_profile("step:15@0.05")
    start = time.perf_counter()
    for k in range(n_samples):
        v = float(voltage(np.array([k / RATE_HZ]))[0])
        x = A @ x + B * v
        y = float((C_meas @ x)[0, 0]) + sigma_m * rng.standard_normal()
        _v_out = round(y * config.model.volts_per_m / step_out) * step_out
        _v_in = round((v + sigma_v * rng.standard_normal()) / step_in) * step_in
        _defl = float((C_defl @ x)[0, 0])
    return n_samples / (time.perf_counter() - start)


def zenoh_max_rate(endpoint: str, duration_secs: float) -> tuple[float, int]:
    """Samples/s of `acquire --pace max` as received here, and how many were lost."""
    expected_frames = round(duration_secs * RATE_HZ / 250)
    with open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session:
        sub = session.declare_subscriber(
            keys.stream_key("s1", "adc"), zenoh.handlers.FifoChannel(1 << 14)
        )
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "microforce",
                "acquire",
                "--pace",
                "max",
                "--duration",
                str(duration_secs),
                "--seed",
                "1",
                "--connect",
                endpoint,
            ],
            stdin=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        received = 0
        first = last = 0.0
        deadline = time.monotonic() + 120
        try:
            while received < expected_frames and time.monotonic() < deadline:
                sample = sub.try_recv()
                if sample is None:
                    if proc.poll() is not None and received and time.monotonic() - last > 2:
                        break
                    time.sleep(0.0005)
                    continue
                decode_frame(sample.payload.to_bytes())
                last = time.monotonic()
                if received == 0:
                    first = last
                received += 1
        finally:
            proc.wait(timeout=30)
    rate = (received - 1) * 250 / (last - first) if received > 1 else 0.0
    return rate, expected_frames - received


def realtime_lateness(endpoint: str, seconds: float) -> dict[str, Any]:
    with (
        open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session,
        StatusWatch(session, keys.status_key("s1", "acquire")) as watch,
    ):
        subprocess.run(
            [
                sys.executable,
                "-m",
                "microforce",
                "acquire",
                "--duration",
                str(seconds),
                "--seed",
                "1",
                "--connect",
                endpoint,
            ],
            stdin=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            timeout=seconds + 60,
            check=True,
        )
        final = watch.wait(
            lambda w: s if (s := w.latest("acquire")) is not None and s.final else None,
            timeout_secs=5,
            what="acquire's final status",
        )
    adc = final.stream("adc")
    return {
        "lateness_p50_ms": final.info.get("lateness_p50_ms"),
        "lateness_p99_ms": final.info.get("lateness_p99_ms"),
        "late_frames": final.info.get("late_frames"),
        "realtime_frames": adc.frames if adc is not None else None,
    }


def run(argv: list[str]) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="microforce bench acquire")
    parser.add_argument("--core-secs", type=float, default=3.0)
    parser.add_argument(
        "--max-secs",
        type=float,
        default=100.0,
        help="seconds of samples to push through Zenoh at --pace max",
    )
    parser.add_argument("--realtime-secs", type=float, default=10.0)
    args = parser.parse_args(argv)
    baseline = baseline_rate(20_000)
    core = core_rate(args.core_secs)
    core_block = core_rate(args.core_secs, frames_per_pass=MAX_PACE_SAMPLES // 250)
    with local_router() as endpoint:
        zenoh_rate, lost = zenoh_max_rate(endpoint, args.max_secs)
        pacing = realtime_lateness(endpoint, args.realtime_secs)
    return {
        "core_samples_per_s": round(core),
        "baseline_samples_per_s": round(baseline),
        "ratio": round(core / baseline, 1),
        "realtime_factor": round(core / RATE_HZ, 1),
        "core_max_pace_samples_per_s": round(core_block),
        "core_max_pace_realtime_factor": round(core_block / RATE_HZ, 1),
        "zenoh_max_samples_per_s": round(zenoh_rate),
        "zenoh_realtime_factor": round(zenoh_rate / RATE_HZ, 1),
        "zenoh_lost_frames": lost,
        **pacing,
    }
