"""`microforce bench estimator`: how fast the estimator runs, how many sensors it sustains.

Figures (units in the names; baselines measured in the same run, these machines are shared):

- ``samples_per_s``: the frame path (`SensorEstimator.process` on 250-sample adc frames,
  steady state: validation, filter, fixed lag, derived frames) with ``--force-model
  random-walk --lag-ms 2``, against ``baseline_samples_per_s``, a per-sample filterpy
  predict/update loop on the same data; ``ratio`` (goal >= 200). ``by_model``: the same for
  each force model and lag (`CONFIGS`); ``piecewise_samples_per_s`` and
  ``switch_samples_per_s`` (the default) with the 2 ms lag.
- ``startup_samples_per_s``: the time-varying start-up phase (per sample, precomputed gains).
- ``sensors_sustained`` (with `TRIAL_FORCE_MODEL` and a 2 ms lag): the largest N of 25 kHz
  sensors for which one estimator process,
  fed in real time through a router by one publisher process emitting N sensors' adc frames,
  handled every frame (the last seq of every sensor in its status within DRAIN_LIMIT_S of the
  publisher's end) with a median data lag (publication minus acquisition of the frame's last
  sample, on the sensor clock) under LAG_LIMIT_MS (goal >= 50); N in 1, 25, 50, 75, 100,
  150, 200, 300, stopping at the first failure.
- ``latency_p50_ms`` / ``latency_p99_ms``: adc frame receipt to force frame publication,
  inside the estimator, with one sensor and at the largest sustained N.

Options: ``--quick`` (a shorter run), ``--seconds S`` per trial, ``--max-sensors N``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np

from microforce.bus.cli import parser_for
from microforce.bus.process import stop_child

FRAME = 250
LAG_LIMIT_MS = 100.0
DRAIN_LIMIT_S = 2.0  # one status period (1 s) for the last seq to show, plus 1 s of backlog
TRIAL_FORCE_MODEL = "random-walk"
ESTIMATE = [sys.executable, "-m", "microforce", "estimate", "--force-model", TRIAL_FORCE_MODEL]
ESTIMATE += ["--lag-ms", "2"]
"""The Zenoh trials run the fastest force model with a 2 ms lag: their figure is capacity."""


def _frames(seconds: float, *, sensor: str = "s1", seed: int = 1) -> list[Any]:
    from microforce.acquire.frontend import FrontEnd, FrontEndConfig
    from microforce.acquire.profiles import parse_profile

    front = FrontEnd(
        FrontEndConfig(
            sensor=sensor,
            voltage=parse_profile("step:15@0.05"),
            force=parse_profile("step:1e-3@0.1"),
            seed=seed,
        )
    )
    return [front.next_frames()[0] for _ in range(round(seconds / (FRAME * 4e-5)))]


CONFIGS: dict[str, dict[str, Any]] = {
    "random_walk_lag2ms": {"force_model": "random-walk", "lag_samples": 50},
    "random_walk": {"force_model": "random-walk", "lag_samples": 0},
    "piecewise_lag2ms": {"force_model": "piecewise", "lag_samples": 50},
    "switch_lag2ms": {"force_model": "switch", "lag_samples": 50},
    "switch": {"force_model": "switch", "lag_samples": 0},
}
"""The frame path's configurations; the first is the headline figure (``samples_per_s``)."""


def frame_path(seconds: float, baseline_samples: int, rounds: int = 5) -> dict[str, Any]:
    """The frame path's rate, per force model and lag, against filterpy's per-sample loop on
    the same data and design (the random-walk filter).

    All are timed in `rounds` alternating rounds and the best round of each is kept: on a
    shared machine the minimum is the figure least disturbed by other processes.
    """
    from filterpy.kalman import KalmanFilter

    from microforce.bus.model import paper_model
    from microforce.estimate.core import new_estimator

    frames = _frames(seconds)
    first = new_estimator("s1", paper_model(), "force", force_model="random-walk")
    startup = len(first.design.schedule.K)
    warm = -(-startup // FRAME) + 1
    for frame in frames[:warm]:  # builds the design's shared tables once
        first.process_frame(frame)
    est = new_estimator("s1", paper_model(), "force", force_model="random-walk")
    t = time.perf_counter()
    for frame in frames[:warm]:  # a sensor (re)starting: time it
        est.process_frame(frame)
    startup_s = time.perf_counter() - t
    estimators = {}
    for name, options in CONFIGS.items():
        e = new_estimator("s1", paper_model(), "force", **options)
        for frame in frames[: warm + 20]:  # past the start-up and the hand-over
            e.process_frame(frame)
        estimators[name] = e
    steady = frames[warm + 20 :]

    d = est.design
    u = np.concatenate([f.channels["v_in_v"] for f in frames])[:baseline_samples]
    z = d.measurement_m(np.concatenate([f.channels["v_out_v"] for f in frames]))
    kf = KalmanFilter(dim_x=d.n, dim_z=1, dim_u=1)
    kf.F, kf.B, kf.H, kf.Q, kf.R = d.A, d.B, d.H, d.Q, np.array([[d.R]])
    kf.P = d.P0.copy()
    rows = d.rows
    out = np.empty((u.size, rows.shape[0]))
    per_frame = max(1, len(steady) // rounds)
    per_loop = max(1, u.size // rounds)
    ours_s: dict[str, list[float]] = {name: [] for name in CONFIGS}
    theirs_s = []
    for r in range(rounds):
        for name, e in estimators.items():
            t = time.perf_counter()
            for frame in steady[r * per_frame : (r + 1) * per_frame]:
                e.process_frame(frame)
            ours_s[name].append((time.perf_counter() - t) / (per_frame * FRAME))
        t = time.perf_counter()
        for k in range(r * per_loop, (r + 1) * per_loop):
            kf.update(z[k])
            out[k] = rows @ kf.x[:, 0]
            kf.predict(u=u[k])
        theirs_s.append((time.perf_counter() - t) / per_loop)
    baseline = 1.0 / min(theirs_s)
    by_model = {
        name: {
            "samples_per_s": round(1.0 / min(times)),
            "ratio": round(baseline * min(times) ** -1 / baseline**2 * baseline, 1),
            "us_per_sample": round(1e6 * min(times), 4),
            "median_ratio": round(float(np.median(theirs_s) / np.median(times)), 1),
        }
        for name, times in ours_s.items()
    }
    for figures in by_model.values():
        figures["ratio"] = round(figures["samples_per_s"] / baseline, 1)
    head = by_model[next(iter(CONFIGS))]
    return {
        "samples_per_s": head["samples_per_s"],
        "baseline_samples_per_s": round(baseline),
        "ratio": head["ratio"],
        "us_per_sample": head["us_per_sample"],
        "baseline_us_per_sample": round(1e6 / baseline, 2),
        "median_ratio": head["median_ratio"],
        "headline": f"{next(iter(CONFIGS))} (--force-model random-walk --lag-ms 2)",
        "frame_samples": FRAME,
        "by_model": by_model,
        "piecewise_samples_per_s": by_model["piecewise_lag2ms"]["samples_per_s"],
        "switch_samples_per_s": by_model["switch_lag2ms"]["samples_per_s"],
        "startup_samples_per_s": round(warm * FRAME / startup_s),
        "startup_samples": startup,
    }


# --- through Zenoh ---------------------------------------------------------------------------
def publish_main(argv: list[str]) -> int:
    """A publisher process: N sensors' adc frames in real time (10 ms frames), then a summary
    JSON line on stdout."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--sensors", type=int, required=True)
    parser.add_argument("--seconds", type=float, required=True)
    args = parser.parse_args(argv)
    from microforce.bus import keys
    from microforce.bus.frame import Frame, encode_frame
    from microforce.bus.session import ZenohOptions, flush, open_session

    pool = _frames(1.0)  # one second of frames, re-labelled per sensor and cycled
    sensors = [f"b{i:03d}" for i in range(args.sensors)]
    n_frames = round(args.seconds / (FRAME * 4e-5))
    late = 0
    worst_late_ms = 0.0
    with open_session(ZenohOptions(mode="client", connect=(args.connect,))) as session:
        pubs = [keys.declare_stream_publisher(session, s, keys.ADC) for s in sensors]
        deadline = time.monotonic() + 10
        # matching_status is an object whose `.matching` is the boolean (the stubs say bool).
        while not all(getattr(p.matching_status, "matching", False) for p in pubs):
            if time.monotonic() > deadline:
                print(json.dumps({"error": "no subscriber matched"}))
                return 1
            time.sleep(0.01)
        start_ns = time.time_ns()
        start = time.monotonic()
        for seq in range(n_frames):
            due = start + (seq + 1) * FRAME * 4e-5
            pause = due - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            else:
                late += 1
                worst_late_ms = max(worst_late_ms, -pause * 1e3)
            base = pool[seq % len(pool)]
            t0 = start_ns + seq * FRAME * 40_000
            for sensor, pub in zip(sensors, pubs, strict=True):
                frame = Frame(
                    sensor=sensor,
                    seq=seq,
                    t0_ns=t0,
                    period_ns=40_000,
                    channels=base.channels,
                )
                pub.put(encode_frame(frame))
        flush(session)
    print(json.dumps({"frames": n_frames, "late_frames": late, "worst_late_ms": worst_late_ms}))
    return 0


def trial(endpoint: str, sensors: int, seconds: float) -> dict[str, Any]:
    """Run one estimator and one N-sensor publisher for `seconds`; did it keep up?"""
    from microforce.bus import keys
    from microforce.bus.session import ZenohOptions, open_session
    from microforce.bus.watch import StatusWatch

    python = sys.executable
    est = subprocess.Popen(
        [*ESTIMATE, "--sensor", "*", "--connect", endpoint],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        with open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session:
            watch = StatusWatch(session, keys.status_key("*", "estimate"))
            time.sleep(1.5)  # the estimator imports and subscribes (the publisher also waits)
            pub = subprocess.run(
                [
                    python,
                    "-m",
                    "microforce.estimate.bench",
                    "publish",
                    "--connect",
                    endpoint,
                    "--sensors",
                    str(sensors),
                    "--seconds",
                    str(seconds),
                ],
                capture_output=True,
                text=True,
                timeout=seconds + 60,
                check=False,
            )
            published = json.loads(pub.stdout.strip().splitlines()[-1]) if pub.stdout else {}
            final_seq = int(published.get("frames", 0)) - 1
            deadline = time.monotonic() + 5.0
            done = False
            while time.monotonic() < deadline:
                seen = [watch.last_seq("estimate", "adc", f"b{i:03d}") for i in range(sensors)]
                if all(s == final_seq for s in seen):
                    done = True
                    break
                time.sleep(0.1)
            drain_s = round(5.0 - (deadline - time.monotonic()), 2)
            time.sleep(1.1)  # one more status period: the percentiles of the whole run
            latest = watch.latest("estimate")
            watch.close()
    finally:
        stop_child(est)
    info = dict(latest.info) if latest is not None else {}
    lag_p50 = info.get("lag_p50_ms")
    # Kept up: every frame handled within the drain (no backlog left) and the typical data
    # lag bounded. The lag is measured against each frame's sensor-clock time, so a
    # publisher held back by BLOCK (or starved of CPU) shows in it too.
    kept_up = bool(
        done and drain_s <= DRAIN_LIMIT_S and lag_p50 is not None and lag_p50 < LAG_LIMIT_MS
    )
    return {
        "sensors": sensors,
        "kept_up": kept_up,
        "all_frames_handled": done,
        "drain_s": drain_s,
        "publisher_late_frames": published.get("late_frames"),
        "lag_p50_ms": lag_p50,
        "lag_p99_ms": info.get("lag_p99_ms"),
        "latency_p50_ms": info.get("latency_p50_ms"),
        "latency_p99_ms": info.get("latency_p99_ms"),
    }


def through_zenoh(seconds: float, max_sensors: int) -> dict[str, Any]:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [sys.executable, "-m", "microforce", "router", "--listen", endpoint],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    trials: list[dict[str, Any]] = []
    try:
        time.sleep(1.0)
        single = trial(endpoint, 1, seconds)
        trials.append(single)
        best = 1 if single["kept_up"] else 0
        best_trial = single
        for n in (25, 50, 75, 100, 150, 200, 300):
            if n > max_sensors:
                break
            result = trial(endpoint, n, seconds)
            trials.append(result)
            if not result["kept_up"]:
                break
            best, best_trial = n, result
    finally:
        os.kill(router.pid, signal.SIGTERM)
        router.wait(timeout=10)
    return {
        "sensors_sustained": best,
        "sensors_sustained_with": f"--force-model {TRIAL_FORCE_MODEL} --lag-ms 2",
        "sensors_goal": 50,
        "lag_p50_limit_ms": LAG_LIMIT_MS,
        "drain_limit_s": DRAIN_LIMIT_S,
        "trial_seconds": seconds,
        "latency_p50_ms": single["latency_p50_ms"],
        "latency_p99_ms": single["latency_p99_ms"],
        "latency_at_max_p50_ms": best_trial["latency_p50_ms"],
        "latency_at_max_p99_ms": best_trial["latency_p99_ms"],
        "trials": trials,
    }


def run(argv: list[str]) -> dict[str, Any]:
    parser = parser_for("bench estimator", "estimator throughput and real-time capacity")
    parser.add_argument("--quick", action="store_true", help="shorter runs")
    parser.add_argument("--seconds", type=float, default=None, help="seconds per Zenoh trial")
    parser.add_argument("--max-sensors", type=int, default=300)
    parser.add_argument("--in-process-only", action="store_true", help="skip the Zenoh trials")
    args = parser.parse_args(argv)
    seconds = args.seconds or (2.0 if args.quick else 4.0)
    result: dict[str, Any] = {"load_average_1min": round(os.getloadavg()[0], 2)}
    result |= frame_path(4.0 if args.quick else 10.0, 10_000 if args.quick else 25_000)
    if not args.in_process_only:
        result.update(through_zenoh(seconds, args.max_sensors))
    result["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    return result


if __name__ == "__main__":
    if sys.argv[1:2] == ["publish"]:
        sys.exit(publish_main(sys.argv[2:]))
    print(json.dumps(run(sys.argv[1:])))
