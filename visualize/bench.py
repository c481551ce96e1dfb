"""`microforce bench visualize`: how fast the visualiser logs, and whether it keeps up live.

Figures (one JSON object):
- ``samples_per_s``: input samples (all four streams) the visualiser turns into Rerun data
  and logs with ``send_columns`` per second, at the default decimation, to a file sink;
- ``full_rate_samples_per_s``: the same with decimation off (every sample logged);
- ``baseline_samples_per_s``: per-sample ``rr.log`` of one scalar series, measured in the
  same run; ``ratio`` = full_rate / baseline (both log every sample), ``ratio_default`` =
  samples_per_s / baseline;
- live (``--live-secs``, default 30): a router, the real ``acquire`` at 25 kHz real time,
  the real ``estimate`` and ``visualize --save``, each its own process: the frames the
  visualiser dropped, the frames it saw, its resident memory (start, max, end, growth over
  the second half, a trace every 5 s; MiB) and CPU.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from microforce.bus.cli import parser_for
from microforce.bus.process import Deadline, stop_child
from microforce.visualize.core import SessionView, ViewConfig
from microforce.visualize.synthetic import FrameSet, StandInSession
from microforce.visualize.viewer import RerunOutput, Sinks


def _frames(seconds: float) -> list[FrameSet]:
    source = StandInSession(seed=1)
    return [source.next() for _ in range(round(seconds / 0.01))]


def core_rate(frames: list[FrameSet], *, decimate: int, directory: Path) -> dict[str, float]:
    """Frames → SessionView → send_columns to a file sink, batches of 5 frames (50 ms)."""
    output = RerunOutput(Sinks(save=directory / f"core-{decimate}.rrd"), window_secs=10.0)
    view = SessionView(ViewConfig(decimate=decimate))
    samples = points = 0
    start = time.perf_counter()
    for k, frame_set in enumerate(frames):
        for stream, frame in frame_set.items():
            view.add_frame(stream, frame)
            samples += frame.n_samples
        if k == 0:
            output.add_sensor("s1", about="bench", decimation="bench")
        if k % 5 == 4:
            points += output.send(view.take_columns())
            output.send_bars(view.take_bars())
    points += output.send(view.take_columns())
    output.close()
    elapsed = time.perf_counter() - start
    return {"samples_per_s": samples / elapsed, "points_per_s": points / elapsed}


def baseline_rate(n_samples: int, directory: Path) -> float:
    """Per-sample rr.log (set_time + Scalars) of one series to a file sink."""
    import rerun as rr

    rec = rr.RecordingStream("microforce-bench", send_properties=False)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    rec.set_sinks(rr.FileSink(str(directory / "baseline.rrd")))
    values = np.random.default_rng(1).standard_normal(n_samples)
    t0 = 1_700_000_000_000_000_000
    start = time.perf_counter()
    for i in range(n_samples):
        rec.set_time("acquisition_time", timestamp=np.datetime64(t0 + i * 40_000, "ns"))
        rec.log("s1/deflection/measured", rr.Scalars(values[i]))
    rec.flush(timeout_sec=30.0)
    elapsed = time.perf_counter() - start
    rec.disconnect()
    return n_samples / elapsed


def _rss_mib(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _cpu_secs(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _start(*args: str, log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as err:
        return subprocess.Popen(
            [sys.executable, "-m", "microforce", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )


def _stop(proc: subprocess.Popen[bytes]) -> int:
    return stop_child(proc, 15)


def live(seconds: float, directory: Path) -> dict[str, Any]:
    """The real processes at 25 kHz for `seconds`; the visualiser's drops, memory, CPU."""

    from microforce.bus import keys
    from microforce.bus.errors import NoAnswerError
    from microforce.bus.localrouter import free_port
    from microforce.bus.session import ZenohOptions, open_session
    from microforce.bus.watch import StatusWatch

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs: list[subprocess.Popen[bytes]] = []
    net = ("--connect", endpoint)
    try:
        procs.append(_start("router", "--listen", endpoint, log=directory / "router.err"))
        with (
            open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session,
            StatusWatch(session, keys.status_key("s1", "*")) as watch,
        ):

            def wait_for(process: str, secs: float) -> None:
                watch.wait(
                    partial(StatusWatch.latest, process=process),
                    timeout_secs=secs,
                    what=f"{process} started",
                )

            rrd = directory / "live.rrd"
            viz = _start(
                "visualize", "--sensor", "s1", "--save", str(rrd), *net, log=directory / "v.err"
            )
            procs.append(viz)
            wait_for("visualize", 60)
            estimator = None
            if importlib.util.find_spec("microforce.estimate.cli") is not None:
                estimator = _start("estimate", "--sensor", "s1", *net, log=directory / "e.err")
                procs.append(estimator)
                wait_for("estimate", 60)
            acquire = _start(
                "acquire", "--duration", str(seconds), "--seed", "1", *net, log=directory / "a.err"
            )
            procs.append(acquire)
            rss: list[float] = []
            cpu_start = _cpu_secs(viz.pid) or 0.0
            started = time.monotonic()
            deadline = Deadline(seconds + 30)
            while acquire.poll() is None and not deadline.expired():
                value = _rss_mib(viz.pid)
                if value is not None:
                    rss.append(value)
                time.sleep(1.0)  # a 1 Hz memory sample
            busy_secs = time.monotonic() - started
            cpu_secs = (_cpu_secs(viz.pid) or 0.0) - cpu_start
            last = seconds * 100 - 1
            wanted = ("adc", "truth", "deflection", "force") if estimator else ("adc",)
            with contextlib.suppress(NoAnswerError):
                watch.wait(
                    lambda w: all(w.last_seq("visualize", s) == last for s in wanted) or None,
                    timeout_secs=20,
                    what="the visualiser at the last frame",
                )
            final = watch.latest("visualize")
            streams = dict(final.streams) if final is not None else {}
            _stop(viz)
    finally:
        for proc in reversed(procs):
            _stop(proc)
    return {
        "live_secs": seconds,
        "live_estimator": "microforce.estimate.cli" if estimator else "none (adc and truth only)",
        "live_frames_seen": {k: v.frames for k, v in streams.items()},
        "live_dropped_frames": sum(v.lost_frames for v in streams.values()),
        "live_rss_start_mib": round(rss[1] if len(rss) > 1 else float("nan"), 1),
        "live_rss_max_mib": round(max(rss) if rss else float("nan"), 1),
        "live_rss_end_mib": round(rss[-1] if rss else float("nan"), 1),
        "live_rss_samples": len(rss),
        "live_rss_growth_second_half_mib": round(rss[-1] - rss[len(rss) // 2], 1) if rss else None,
        "live_rss_trace_mib": [round(v) for v in rss[::5]],
        "live_cpu_percent": round(100 * cpu_secs / busy_secs, 1) if busy_secs else None,
        "live_rrd_mib": round(rrd.stat().st_size / 2**20, 1) if rrd.exists() else None,
    }


def run(argv: list[str]) -> dict[str, Any]:
    parser = parser_for("bench visualize", "visualiser logging rate and live keeping-up")
    parser.add_argument("--seconds", type=float, default=10.0, help="data for the rate figures")
    parser.add_argument("--baseline-samples", type=int, default=20_000)
    parser.add_argument("--live-secs", type=float, default=30.0, help="0 = no live run")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="microforce-bench-viz-") as tmp:
        directory = Path(tmp)
        frames = _frames(args.seconds)
        decimated = core_rate(frames, decimate=25, directory=directory)
        full = core_rate(frames, decimate=1, directory=directory)
        baseline = baseline_rate(args.baseline_samples, directory)
        result: dict[str, Any] = {
            "samples_per_s": round(decimated["samples_per_s"]),
            "points_per_s": round(decimated["points_per_s"]),
            "full_rate_samples_per_s": round(full["samples_per_s"]),
            "baseline_samples_per_s": round(baseline),
            "ratio": round(full["samples_per_s"] / baseline, 1),
            "ratio_default": round(decimated["samples_per_s"] / baseline, 1),
            "decimate": 25,
            "real_time_samples_per_s_needed": 4 * 25_000,
        }
        if args.live_secs > 0:
            result.update(live(args.live_secs, directory))
    return result
