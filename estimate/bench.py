"""`microforce bench estimator`: how fast the estimator runs, how many sensors it sustains.

Figures (units in the names; baselines measured in the same run, these machines are shared):

- ``samples_per_s``: the frame path (`SensorEstimator.process` on 250-sample adc frames,
  steady state: validation, filter, fixed lag, derived frames) with ``--force-model
  random-walk --lag-ms 2``, against ``baseline_samples_per_s``, a per-sample filterpy
  predict/update loop on the same data; ``ratio`` (goal >= 200). ``by_model``: the same for
  each force model and lag (`CONFIGS`); ``piecewise_samples_per_s`` and
  ``switch_samples_per_s`` (the default) with the 2 ms lag.
- ``many_sensors``: `MANY_SENSORS` random-walk sensors (2 ms lag) whose frames arrive
  together, each through its intake and its steady path: samples/s of all of
  them per process, against the same filterpy baseline (``ratio``); ``us_per_frame`` (the
  median round's) and ``after_pause_us_per_frame``: the CPU of a frame when each step of
  the sensors follows a 10 ms sleep, as in the live process between bursts
  (``after_pause_over_warm``: their ratio).
- ``startup_samples_per_s``: the time-varying start-up phase (a prefix scan, precomputed gains).
- ``sensors_sustained`` (with `TRIAL_FORCE_MODEL` and a 2 ms lag): the largest N of 25 kHz
  sensors for which one estimator process,
  fed in real time through a router by one publisher process emitting N sensors' adc frames,
  handled every frame (the last seq of every sensor in its status within DRAIN_LIMIT_S of the
  publisher's end) with a median data lag (publication minus acquisition of the frame's last
  sample, on the sensor clock) under LAG_LIMIT_MS (goal >= 150); N in 1, 25, 50, 75, 100,
  150, 200, 300 up to the first failure, then `REFINE` halvings between the last N kept up
  with and that failure. Each trial runs long enough for its lag to be judged on the
  steady state (`_trial_seconds`) and says the cores each process used. The publisher's
  payloads are pre-encoded (`_payloads`, from frames built once per run: `pool_file`) so
  that it stays cheaper than what it feeds; each trial says whether it kept
  real time (``publisher_kept_time``), and ``sensors_sustained_limited_by`` whether the
  first failure was the estimator's or the publisher's (then the figure is a lower bound).
- ``latency_p50_ms`` / ``latency_p99_ms``: adc frame receipt to force frame publication,
  inside the estimator, with one sensor and at the largest sustained N.
- ``sensors_sustained_2_shards``: the same with two estimator processes on this host,
  ``--shard 0/2`` and ``1/2`` (each the owner's status must show its sensors' last seq), from
  the one-process figure up; ``shards_ratio`` = that over ``sensors_sustained`` (goal 1.8).
  The sensors are named `trial_sensor` (they split over two shards as a fleet does).
- ``shard_failover_s``: two shards estimating ``FAILOVER_SENSORS`` sensors, one killed
  (SIGKILL): how long after the kill the last of its sensors' force frames flowed again,
  from the other shard (goal 3 s), timed from force frames received here.

Options: ``--quick`` (a shorter run), ``--seconds S`` per trial, ``--max-sensors N``,
``--no-shards`` (skip the shard trials), ``--in-process-only`` / ``--zenoh-only``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import pickle
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from microforce.bus.cli import parser_for
from microforce.bus.process import stop_child
from microforce.bus.procinfo import usage
from microforce.bus.window import DEFAULT_SIZE as WINDOW_SIZE

FRAME = 250
SETTLE_S = 0.5
FAILOVER_SENSORS = 20
STEPS = (25, 50, 75, 100, 150, 200, 300)
REFINE = 3
"""Halvings of the interval between the last N kept up with and the first failure: the
sustained figures (and their ratio) to within an eighth of that interval, not a whole step."""
REFINE_TO = 5
WARMUP_S = 2.0
"""The start of a trial, whose lags (every filter starting at once) are not judged."""
LAG_WINDOW = WINDOW_SIZE
"""The estimator's lag percentiles are over its last this many frames (`bus.window`)."""
LAG_LIMIT_MS = 100.0
SLOW_PUT_S = 1e-3
"""A put that took longer waited for room downstream (a put takes ~10 µs otherwise)."""
DRAIN_LIMIT_S = 2.0  # one status period (1 s) for the last seq to show, plus 1 s of backlog
BLOCKED_LIMIT = 0.05
"""A publisher whose puts waited more than this fraction of the trial was pushed back."""
TRIAL_FORCE_MODEL = "random-walk"
ESTIMATE = [sys.executable, "-m", "microforce", "estimate", "--force-model", TRIAL_FORCE_MODEL]
ESTIMATE += ["--lag-ms", "2"]
"""The Zenoh trials run the fastest force model with a 2 ms lag: their figure is capacity."""


def trial_sensor(i: int) -> str:
    """The name of the publisher's sensor `i`. Over two shards s000... split as a fleet
    typically does (the larger share 50-53 % from 50 sensors up, against about
    0.5 + 0.4/sqrt(N) expected): b000... gave 58-66 %, which alone capped `shards_ratio` at
    1.5-1.7 (the larger shard is the one that falls behind)."""
    return f"s{i:03d}"


def _frames(
    seconds: float, *, sensor: str = "s1", seed: int = 1, settled: bool = False
) -> list[Any]:
    """A 15 V step at 50 ms and a 1 mN step at 0.1 s; `settled`: both from the start, the
    first SETTLE_S left out (its ringing), so that the frames cycled make a seamless stream
    (a jump at each wrap would fail the model check and widen every σ)."""
    from microforce.acquire.frontend import FrontEnd, FrontEndConfig
    from microforce.acquire.profiles import parse_profile

    front = FrontEnd(
        FrontEndConfig(
            sensor=sensor,
            voltage=parse_profile("step:15@0" if settled else "step:15@0.05"),
            force=parse_profile("step:1e-3@0" if settled else "step:1e-3@0.1"),
            seed=seed,
        )
    )
    skip = round(SETTLE_S / (FRAME * 4e-5)) if settled else 0
    frames = [front.next_frames()[0] for _ in range(skip + round(seconds / (FRAME * 4e-5)))]
    return frames[skip:]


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

    many = _many_sensors(frames[: warm + 20], steady)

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
    many_s: list[float] = []
    paused_s: list[float] = []
    for r in range(rounds):
        # Each on frames of its own (a frame fed twice would be a seq going back).
        many_s.append(many.time_round(2 * r, 2 * rounds))
        paused_s.append(many.time_round_after_pause(2 * r + 1, 2 * rounds))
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
    warm_us = 1e6 * FRAME * float(np.median(many_s))
    paused_us = 1e6 * float(np.median(paused_s))
    many_sensors = {
        "sensors": MANY_SENSORS,
        "samples_per_s": round(1.0 / min(many_s)),
        "ratio": round(1.0 / min(many_s) / baseline, 1),
        "us_per_sample": round(1e6 * min(many_s), 4),
        "median_ratio": round(float(np.median(theirs_s) / np.median(many_s)), 1),
        "with": "--force-model random-walk --lag-ms 2",
        "us_per_frame": round(warm_us, 1),
        "after_pause_us_per_frame": round(paused_us, 1),
        "pause_ms": PAUSE_S * 1e3,
        "after_pause_over_warm": round(paused_us / warm_us, 2),
    }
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
        "many_sensors": many_sensors,
        "startup_samples_per_s": round(warm * FRAME / startup_s),
        "startup_samples": startup,
    }


MANY_SENSORS = 100
PAUSE_S = 0.01
"""The sleep before each step of `time_round_after_pause`: one frame length (10 ms)."""


class _ManySensors:
    """MANY_SENSORS random-walk sensors (2 ms lag), one frame each per step, filtered as the
    live shell does when their frames arrive together (each through its intake, then
    `SensorEstimator.process_frames`)."""

    def __init__(self, warmup: list[Any], steady: list[Any]) -> None:
        from microforce.bus.model import paper_model
        from microforce.estimate.core import new_estimator

        self.estimators = [
            new_estimator(f"b{i:03d}", paper_model(), "force", force_model="random-walk",
                          lag_samples=50)
            for i in range(MANY_SENSORS)
        ]  # fmt: skip
        self.steady = steady
        for frame in warmup:
            self._step(frame)

    def _step(self, frame: Any) -> None:
        from microforce.bus.frame import trusted_frame

        for est in self.estimators:
            relabelled = trusted_frame(
                sensor=est.sensor,
                seq=frame.seq,
                t0_ns=frame.t0_ns,
                period_ns=frame.period_ns,
                channels=dict(frame.channels),
                n_samples=frame.n_samples,
            )
            accepted = est.own_intake.accept_frame(relabelled)
            assert accepted is not None
            est.process_frames([accepted])

    def time_round(self, r: int, rounds: int) -> float:
        """Seconds per sample (per sensor) over round r's frames (a tenth of the frame
        path's: each is MANY_SENSORS frames)."""
        frames = self._round(r, rounds)
        t = time.perf_counter()
        for frame in frames:
            self._step(frame)
        return (time.perf_counter() - t) / (len(frames) * FRAME * MANY_SENSORS)

    def time_round_after_pause(self, r: int, rounds: int) -> float:
        """CPU seconds per frame (per sensor) over round r's frames when each step follows a
        `PAUSE_S` sleep, as in the live process, which sleeps between its sensors' bursts
        of frames: what the step costs once the machine has run other work meanwhile."""
        cpu_s = 0.0
        frames = self._round(r, rounds)
        for frame in frames:
            time.sleep(PAUSE_S)
            t = time.thread_time()
            self._step(frame)
            cpu_s += time.thread_time() - t
        return cpu_s / (len(frames) * MANY_SENSORS)

    def _round(self, r: int, rounds: int) -> list[Any]:
        per = max(1, len(self.steady) // rounds // 10)
        return self.steady[r * per : (r + 1) * per]


def _many_sensors(warmup: list[Any], steady: list[Any]) -> _ManySensors:
    from microforce.bus.process import one_blas_thread

    one_blas_thread()  # as the live estimator runs
    return _ManySensors(warmup, steady)


# --- through Zenoh ---------------------------------------------------------------------------
def publish_main(argv: list[str]) -> int:
    """A publisher process: N sensors' adc frames in real time (10 ms frames), then a summary
    JSON line on stdout."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--sensors", type=int, required=True)
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--pool", type=Path, default=None, help="the frames to cycle (pickled)")
    args = parser.parse_args(argv)
    from microforce.bus import keys
    from microforce.bus.session import ZenohOptions, flush, open_session

    # One second of frames, re-labelled and cycled: the bench builds them once for all its
    # publishers (`pool_file`), which then start at once and spend no CPU beside the trial's.
    if args.pool is not None:
        from microforce.bus.frame import decode_frame

        pool = [decode_frame(payload) for payload in pickle.loads(args.pool.read_bytes())]
    else:
        pool = _frames(1.0, settled=True)
    sensors = [trial_sensor(i) for i in range(args.sensors)]
    payload = _payloads(pool, sensors)
    n_frames = round(args.seconds / (FRAME * 4e-5))
    late = 0
    worst_late_ms = 0.0
    blocked_s = 0.0  # in puts that waited (Zenoh's BLOCK: the receivers pushing back)
    cpu0 = time.process_time()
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
            t0 = start_ns + seq * FRAME * 40_000
            for i, pub in enumerate(pubs):
                data = payload(i, seq, t0)
                before = time.perf_counter()
                pub.put(data)
                took = time.perf_counter() - before
                if took > SLOW_PUT_S:
                    blocked_s += took
        flush(session)
    summary = {"frames": n_frames, "late_frames": late, "worst_late_ms": worst_late_ms}
    summary |= {"blocked_s": round(blocked_s, 3), "cpu_s": round(time.process_time() - cpu0, 3)}
    print(json.dumps(summary))
    return 0


@contextlib.contextmanager
def pool_file() -> Iterator[Path]:
    """The publisher's frames, built once and kept (encoded, pickled) in a temporary file for
    `--pool`."""
    from microforce.bus.frame import encode_frame

    with tempfile.TemporaryDirectory(prefix="microforce-bench-") as tmp:
        path = Path(tmp) / "pool.pickle"
        path.write_bytes(pickle.dumps([encode_frame(f) for f in _frames(1.0, settled=True)]))
        yield path


def _payloads(pool: list[Any], sensors: list[str]) -> Callable[[int, int, int], bytes]:
    """payload(i, seq, t0_ns): the adc payload of sensor i's frame `seq` (pool frame seq mod
    its length) at t0_ns, as `encode_frame` would make it (checked here for one), built from
    each sensor's header and each pool frame's samples encoded once: the publisher stands for
    N front ends, so its cost per frame must stay well below the estimator's."""
    from microforce.bus.frame import decode_header, encode_frame, trusted_frame

    def frame_of(sensor: str, k: int, seq: int, t0_ns: int) -> Any:
        base = pool[k]
        return trusted_frame(sensor=sensor, seq=seq, t0_ns=t0_ns, period_ns=base.period_ns,
                             channels=dict(base.channels), n_samples=base.n_samples)  # fmt: skip

    heads = []
    for sensor in sensors:
        whole = encode_frame(frame_of(sensor, 0, 0, 0))
        heads.append(whole[: decode_header(whole).header_len])
    size = len(heads[0]) if heads else 0
    samples = [encode_frame(frame_of(sensors[0], k, 0, 0))[size:] for k in range(len(pool))]
    at = struct.Struct("<Qq")  # seq and t0_ns, at byte 8 of the header (bus/frame.py)

    def payload(i: int, seq: int, t0_ns: int) -> bytes:
        head = bytearray(heads[i])
        at.pack_into(head, 8, seq, t0_ns)
        return bytes(head) + samples[seq % len(samples)]

    if sensors:
        check = encode_frame(frame_of(sensors[-1], 3 % len(pool), 3, 12_345))
        assert payload(len(sensors) - 1, 3, 12_345) == check, "the publisher's payloads"
    return payload


def _estimators(endpoint: str, shards: int) -> list[subprocess.Popen[bytes]]:
    """`shards` estimator processes for every sensor (--shard i/N when more than one)."""
    procs = []
    for i in range(shards):
        shard = ["--shard", f"{i}/{shards}"] if shards > 1 else []
        procs.append(
            subprocess.Popen(
                [*ESTIMATE, "--sensor", "*", "--connect", endpoint, *shard],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
    return procs


def _cpu_secs(pids: list[int]) -> list[float | None]:
    """Each process's CPU time so far (user + system, all its threads; None if gone)."""
    found = [usage(pid) for pid in pids]
    return [None if one is None else one.cpu_secs for one in found]


def _cores(before: list[float | None], after: list[float | None], wall_s: float) -> list[Any]:
    """The cores each process used between two `_cpu_secs` readings `wall_s` apart."""
    return [
        None if a is None or b is None or wall_s <= 0 else round((b - a) / wall_s, 2)
        for a, b in zip(before, after, strict=True)
    ]


def _trial_seconds(seconds: float, sensors: int, fewest: int) -> float:
    """How long a trial of `sensors` publishes when its least busy estimator has `fewest` of
    them: at least `seconds`, and for a capacity trial (more than one sensor) long enough that each
    estimator's lag window (its last `LAG_WINDOW` frames) fills after `WARMUP_S`: every
    trial's lag is then judged on the steady state, whatever its frames per process (a
    window that also held the start-up, where every filter starts at once, failed two
    shards of 20-25 sensors each that one process of 45 passed)."""
    if sensors <= 1:
        return seconds
    return max(seconds, math.ceil(10 * (WARMUP_S + LAG_WINDOW * FRAME * 4e-5 / fewest)) / 10)


def trial(
    endpoint: str,
    sensors: int,
    seconds: float,
    *,
    shards: int = 1,
    router_pid: int | None = None,
    pool: Path | None = None,
) -> dict[str, Any]:
    """Run `shards` estimators and one N-sensor publisher for `seconds`; did they keep up?
    Also the cores each estimator, the publisher and the router (`router_pid`) used while
    the publisher ran, and the load average: what the machine had left."""
    from microforce.bus import keys
    from microforce.bus.session import ZenohOptions, open_session
    from microforce.bus.watch import StatusWatch
    from microforce.estimate.shard import owner

    split = [0] * shards
    for i in range(sensors):
        split[owner(trial_sensor(i), range(shards)) or 0] += 1
    run_s = _trial_seconds(seconds, sensors, min(split))
    python = sys.executable
    ests = _estimators(endpoint, shards)
    watched = [est.pid for est in ests] + ([router_pid] if router_pid is not None else [])
    try:
        with open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session:
            watch = StatusWatch(session, keys.status_key("*", "estimate"))
            time.sleep(1.5 + shards)  # they import, subscribe and (shards) find each other
            load_before = round(os.getloadavg()[0], 2)
            cpu_before = _cpu_secs(watched)
            started = time.monotonic()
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
                    str(run_s),
                    *(["--pool", str(pool)] if pool is not None else []),
                ],
                capture_output=True,
                text=True,
                timeout=run_s + 60,
                check=False,
            )
            pub_wall_s = time.monotonic() - started
            cores = _cores(cpu_before, _cpu_secs(watched), pub_wall_s)
            published = json.loads(pub.stdout.strip().splitlines()[-1]) if pub.stdout else {}
            final_seq = int(published.get("frames", 0)) - 1
            deadline = time.monotonic() + 5.0
            done = False
            while time.monotonic() < deadline:
                seen = [watch.last_seq("estimate", "adc", trial_sensor(i)) for i in range(sensors)]
                if all(s == final_seq for s in seen):
                    done = True
                    break
                time.sleep(0.1)
            drain_s = round(5.0 - (deadline - time.monotonic()), 2)
            time.sleep(1.1)  # one more status period: the percentiles of the whole run
            latest = watch.latest("estimate")
            # The worst shard's median lag (each shard's own status says its own).
            lags = [s.info.get("lag_p50_ms") for s in watch.all() if s.process == "estimate"]
            watch.close()
    finally:
        for est in ests:
            stop_child(est)
    info = dict(latest.info) if latest is not None else {}
    known = [lag for lag in lags if lag is not None]
    lag_p50 = max(known) if known else None
    # Kept up: every frame handled within the drain (no backlog left) and the typical data
    # lag bounded. The lag is measured against each frame's sensor-clock time, so a
    # publisher held back by BLOCK (or starved of CPU) shows in it too.
    kept_up = bool(
        done and drain_s <= DRAIN_LIMIT_S and lag_p50 is not None and lag_p50 < LAG_LIMIT_MS
    )
    # The publisher is judged too: one that could not keep real time (its frames went out
    # later than the lag limit) for want of CPU makes the lag its own, not the estimator's;
    # one held back in its puts (BLOCK) was late because what it feeds could not keep up.
    worst_late_ms = published.get("worst_late_ms")
    publisher_kept_time = worst_late_ms is not None and worst_late_ms < LAG_LIMIT_MS
    blocked_s = float(published.get("blocked_s", 0.0))
    pushed_back = blocked_s > BLOCKED_LIMIT * run_s
    return {
        "sensors": sensors,
        "shards": shards,
        "sensors_per_shard": split,
        "seconds": run_s,
        "kept_up": kept_up,
        "publisher_kept_time": publisher_kept_time,
        "publisher_blocked_s": blocked_s,
        "publisher_pushed_back": pushed_back,
        "publisher_cpu_s": published.get("cpu_s"),
        "publisher_worst_late_ms": None if worst_late_ms is None else round(worst_late_ms, 1),
        "all_frames_handled": done,
        "drain_s": drain_s,
        "publisher_late_frames": published.get("late_frames"),
        "lag_p50_ms": lag_p50,
        "lag_p99_ms": info.get("lag_p99_ms"),
        "latency_p50_ms": info.get("latency_p50_ms"),
        "latency_p99_ms": info.get("latency_p99_ms"),
        # While the publisher ran (its import and matching wait included): cores per process.
        "estimator_cores": cores[:shards],
        "router_cores": cores[shards] if router_pid is not None else None,
        "publisher_cores": (
            round(float(published["cpu_s"]) / pub_wall_s, 2) if "cpu_s" in published else None
        ),
        "load_average_1min": load_before,
    }


def _sustained(
    endpoint: str,
    seconds: float,
    max_sensors: int,
    *,
    shards: int,
    start_at: int = 0,
    router_pid: int | None = None,
    pool: Path | None = None,
) -> tuple[int, dict[str, Any] | None, list[dict[str, Any]]]:
    """The largest N that `shards` estimators keep up with: `start_at` and the `STEPS`
    above it up to the first failure, then `REFINE` halvings of the interval between the
    last N kept up with and that failure (to a multiple of `REFINE_TO`)."""
    trials: list[dict[str, Any]] = []
    best, best_trial, failed = 0, None, None

    def attempt(n: int) -> bool:
        nonlocal best, best_trial, failed
        result = trial(endpoint, n, seconds, shards=shards, router_pid=router_pid, pool=pool)
        trials.append(result)
        if result["kept_up"]:
            best, best_trial = n, result
        else:
            failed = n
        return bool(result["kept_up"])

    for n in sorted({start_at, *STEPS} - {0}):
        if n > max_sensors:
            break
        if n >= start_at and not attempt(n):
            break
    for _ in range(REFINE):
        if failed is None:
            break
        middle = REFINE_TO * round((best + failed) / 2 / REFINE_TO)
        if not best < middle < failed:
            break
        attempt(middle)
    return best, best_trial, trials


def _limited_by(trials: list[dict[str, Any]], *, shards: int) -> str | None:
    """What stopped the search of `shards`-process trials: the first failed trial's
    estimator, or its publisher if that could not keep real time without being pushed back
    (then the figure is a lower bound of the estimator's); None if none failed (the search
    ran out of steps)."""
    for one in trials:
        if one["shards"] == shards and not one["kept_up"]:
            ahead = one["publisher_kept_time"] or one["publisher_pushed_back"]
            return "estimator" if ahead else "publisher"
    return None


def failover(endpoint: str, pool: Path | None = None) -> dict[str, Any]:
    """Two shards, FAILOVER_SENSORS sensors; one shard killed: how long until each of its
    sensors' force frames flowed again (from the other), timed from their receipt here."""
    import threading

    import zenoh

    from microforce.bus import keys
    from microforce.bus.session import ZenohOptions, open_session
    from microforce.estimate.shard import owner

    sensors = [trial_sensor(i) for i in range(FAILOVER_SENSORS)]
    moved = [s for s in sensors if owner(s, {0, 1}) == 1]
    received: dict[str, list[float]] = {s: [] for s in sensors}
    lock = threading.Lock()

    def on_force(sample: zenoh.Sample) -> None:
        sensor = str(sample.key_expr).split("/")[1]
        with lock:
            if sensor in received:
                received[sensor].append(time.monotonic())

    ests = _estimators(endpoint, 2)
    publisher = None
    try:
        with open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session:
            sub = session.declare_subscriber(
                keys.stream_key("*", keys.FORCE), zenoh.handlers.Callback(on_force)
            )
            time.sleep(3.0)  # they import, subscribe and find each other
            publisher = subprocess.Popen(
                [sys.executable, "-m", "microforce.estimate.bench", "publish", "--connect",
                 endpoint, "--sensors", str(len(sensors)), "--seconds", "40",
                 *(["--pool", str(pool)] if pool is not None else [])],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip

            def flowing() -> bool:  # every sensor's force frames in the last half second
                now = time.monotonic()
                with lock:
                    return all(times and times[-1] > now - 0.5 for times in received.values())

            deadline = time.monotonic() + 30.0  # the publisher imports and builds its frames
            while not flowing() and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(1.0)  # steady state
            ests[1].send_signal(signal.SIGKILL)
            killed = time.monotonic()
            time.sleep(6.0)
            sub.undeclare()
    finally:
        if publisher is not None:
            stop_child(publisher)
        for est in ests:
            stop_child(est)
    after: list[float] = []
    with lock:
        for sensor in moved:
            times = [t for t in received[sensor] if t > killed]
            # The frames still in flight from the dead shard arrive within milliseconds;
            # the outage ends at the first frame after the longest silence.
            gaps = [(b - a, b) for a, b in zip([killed, *times], times, strict=False)]
            after.append(max(gaps)[1] - killed if gaps else float("inf"))
    worst = max(after) if after else None
    return {
        "shard_failover_s": None if worst is None or worst == float("inf") else round(worst, 3),
        "shard_failover_goal_s": 3.0,
        "shard_failover_sensors_moved": len(moved),
        "shard_failover_sensors": len(sensors),
    }


def through_zenoh(seconds: float, max_sensors: int, *, shard_trials: bool) -> dict[str, Any]:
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
    shards: dict[str, Any] = {}
    stack = contextlib.ExitStack()
    try:
        time.sleep(1.0)
        pool = stack.enter_context(pool_file())
        single = trial(endpoint, 1, seconds, router_pid=router.pid, pool=pool)
        trials = [single]
        best, best_trial, more = _sustained(
            endpoint, seconds, max_sensors, shards=1, router_pid=router.pid, pool=pool
        )
        trials += more
        if best == 0 and single["kept_up"]:
            best, best_trial = 1, single
        if shard_trials:
            # From the one-process figure up: two shards must at least match it.
            best2, _trial2, more2 = _sustained(
                endpoint,
                seconds,
                max_sensors,
                shards=2,
                start_at=best,
                router_pid=router.pid,
                pool=pool,
            )
            trials += more2
            shards = {
                "sensors_sustained_2_shards": best2,
                "sensors_sustained_2_shards_limited_by": _limited_by(more2, shards=2),
                "shards_ratio": round(best2 / best, 2) if best else None,
                "shards_ratio_goal": 1.8,
                **failover(endpoint, pool),
            }
    finally:
        stack.close()
        os.kill(router.pid, signal.SIGTERM)
        router.wait(timeout=10)
    best_trial = best_trial or single
    return {
        "sensors_sustained": best,
        "sensors_sustained_with": f"--force-model {TRIAL_FORCE_MODEL} --lag-ms 2",
        "sensors_sustained_limited_by": _limited_by(trials, shards=1),
        "sensors_goal": 150,
        "lag_p50_limit_ms": LAG_LIMIT_MS,
        "drain_limit_s": DRAIN_LIMIT_S,
        "trial_seconds": seconds,
        "latency_p50_ms": single["latency_p50_ms"],
        "latency_p99_ms": single["latency_p99_ms"],
        "latency_at_max_p50_ms": best_trial["latency_p50_ms"],
        "latency_at_max_p99_ms": best_trial["latency_p99_ms"],
        **shards,
        "trials": trials,
    }


def run(argv: list[str]) -> dict[str, Any]:
    parser = parser_for("bench estimator", "estimator throughput and real-time capacity")
    parser.add_argument("--quick", action="store_true", help="shorter runs")
    parser.add_argument("--seconds", type=float, default=None, help="seconds per Zenoh trial")
    parser.add_argument("--max-sensors", type=int, default=300)
    parser.add_argument("--in-process-only", action="store_true", help="skip the Zenoh trials")
    parser.add_argument("--no-shards", action="store_true", help="skip the shard trials")
    parser.add_argument(
        "--zenoh-only", action="store_true", help="skip the in-process figures (frame path)"
    )
    args = parser.parse_args(argv)
    if args.zenoh_only and args.in_process_only:
        parser.error("--zenoh-only and --in-process-only exclude each other")
    seconds = args.seconds or (2.0 if args.quick else 4.0)
    result: dict[str, Any] = {"load_average_1min": round(os.getloadavg()[0], 2)}
    if not args.zenoh_only:
        result |= frame_path(4.0 if args.quick else 10.0, 10_000 if args.quick else 25_000)
    if not args.in_process_only:
        result.update(through_zenoh(seconds, args.max_sensors, shard_trials=not args.no_shards))
    result["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    return result


if __name__ == "__main__":
    if sys.argv[1:2] == ["publish"]:
        sys.exit(publish_main(sys.argv[2:]))
    print(json.dumps(run(sys.argv[1:])))
