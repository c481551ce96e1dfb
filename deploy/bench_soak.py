"""`microforce bench soak`: the whole pipeline for minutes, many sensors: is anything lost, does
any process grow?

Through one router on 127.0.0.1 (a free port): ``--sensors`` acquire processes in real time
(``k00``, ``k01``... 25 kHz, 10 ms frames, a 1 Hz square drive and a 0.5 Hz force), one
estimator for all of them (``--sensor '*'``), the recorder and the visualiser saving a .rrd,
for ``--minutes``. Then the acquisitions stop (SIGTERM: their last frames flushed), the bench
waits until the recorder's status shows every stream's last frame, and stops the rest.

Figures:
- ``streams``: per recorded stream, frames ``sent`` (the publisher's last seq + 1, from its
  final status; for deflection and force, the adc frames the estimator took in) and
  ``recorded`` (in the file), ``gaps`` (seq jumps in the file);
  ``lost_frames``: sent − recorded over every stream, plus gaps.
- ``processes``: for each process, RSS at ``start`` (after the first tenth of the run),
  ``middle`` and ``end`` (MB), peak RSS, and CPU (% of one core over the run);
  ``rss_growth_ratio_max``: the largest end / middle RSS ratio over the processes (the
  goal: ≤ 1.10, memory that does not grow with the run's duration).
- ``machine_load_1m`` at the start and at the end: these machines are shared.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import IO, Any

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, NoAnswerError
from microforce.bus.localrouter import local_router
from microforce.bus.process import host_name, stop_child
from microforce.bus.procinfo import Usage, usage
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.record.reader import read_messages

STREAMS = ("adc", "truth", "deflection", "force")
MB = 1 << 20


def parse(argv: list[str]) -> argparse.Namespace:
    parser = parser_for("bench soak", "the whole pipeline for minutes: loss and memory")
    parser.add_argument("--sensors", type=int, default=8, help="acquire processes")
    parser.add_argument("--minutes", type=float, default=10.0, help="how long to run")
    parser.add_argument("--keep", metavar="DIR", help="keep the recording and logs in DIR")
    args = parser.parse_args(argv)
    if not 1 <= args.sensors <= 100:
        raise ConfigError("--sensors must be 1..100")
    if not 0 < args.minutes <= 24 * 60:
        raise ConfigError("--minutes must be positive (at most a day)")
    return args


class Watched:
    """One process of the pipeline and its usage at the moments of the run."""

    def __init__(self, name: str, pid: int) -> None:
        self.name = name
        self.pid = pid
        self.samples: dict[str, Usage | None] = {}
        self.exit_status: int | None = None

    def sample(self, when: str) -> None:
        self.samples[when] = usage(self.pid)

    def figures(self, wall_secs: float) -> dict[str, Any]:
        """RSS at each moment, peak RSS, end/middle growth, CPU from start to end."""

        def mb(found: Usage | None) -> float | None:
            return None if found is None else round(found.rss_bytes / MB, 1)

        start, middle, end = (self.samples.get(w) for w in ("start", "middle", "end"))
        growth = None
        if end is not None and middle is not None and middle.rss_bytes:
            growth = round(end.rss_bytes / middle.rss_bytes, 3)
        cpu = None
        if end is not None and start is not None and wall_secs > 0:
            cpu = round(100 * (end.cpu_secs - start.cpu_secs) / wall_secs, 1)
        return {
            "rss_mb": {"start": mb(start), "middle": mb(middle), "end": mb(end)},
            "peak_rss_mb": None if end is None else round(end.peak_rss_bytes / MB, 1),
            "rss_growth_ratio": growth,
            "cpu_percent": cpu,
            "exit_status": self.exit_status,
        }


class Child(Watched):
    """A pipeline process this bench started, with its log."""

    def __init__(self, name: str, argv: list[str], workdir: Path) -> None:
        self._log: IO[bytes] = open(workdir / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "microforce", *argv],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=self._log,
        )
        super().__init__(name, self.proc.pid)

    def stop(self, timeout_secs: float = 30.0) -> int:
        self.exit_status = stop_child(self.proc, timeout_secs, name=self.name)
        self._log.close()
        return self.exit_status


def run(argv: list[str]) -> dict[str, Any]:
    args = parse(argv)
    secs = args.minutes * 60
    sensors = [f"k{i:02d}" for i in range(args.sensors)]
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="microforce-soak-"))
    workdir.mkdir(parents=True, exist_ok=True)
    output = workdir / "soak.mcap"
    load_start = _load()
    children: dict[str, Child] = {}
    watched: list[Watched] = []
    sent: dict[str, int] = {}
    with local_router() as endpoint, ExitStack() as stack:
        router_pid = _router_pid(endpoint)
        if router_pid is not None:
            watched.append(Watched("router", router_pid))

        def start(name: str, *argv: str) -> None:
            child = children[name] = Child(name, [*argv, "--connect", endpoint], workdir)
            watched.append(child)

        options = ZenohOptions(mode="client", connect=(endpoint,))
        session = stack.enter_context(open_session(options))
        watch = stack.enter_context(StatusWatch(session, keys.status_key("*", "*")))
        try:
            start("record", "record", "-o", str(output))
            start("estimate", "estimate", "--sensor", "*")
            start("visualize", "visualize", "--save", str(workdir / "soak.rrd"))
            _wait_running(session, children)
            for index, sensor in enumerate(sensors):
                start(
                    f"acquire-{sensor}", "acquire", "--sensor", sensor, "--pace", "realtime",
                    "--seed", str(index), "--voltage", "square:5:1", "--force", "sine:2e-4:0.5",
                )  # fmt: skip
            begun = time.monotonic()
            for when, fraction in (("start", 0.1), ("middle", 0.5), ("end", 1.0)):
                while (left := begun + fraction * secs - time.monotonic()) > 0:
                    dead = [c.name for c in children.values() if c.proc.poll() is not None]
                    if dead:
                        raise NoAnswerError(f"bench soak: {', '.join(dead)} exited early")
                    time.sleep(min(1.0, left))
                for one in watched:
                    one.sample(when)
            wall_secs = 0.9 * secs  # from the start sample to the end sample
            for sensor in sensors:
                children[f"acquire-{sensor}"].stop()
            for sensor in sensors:
                status = watch.latest("acquire", sensor)
                adc = None if status is None else status.stream("adc")
                sent[sensor] = 0 if adc is None or adc.last_seq is None else adc.last_seq + 1
            _wait_recorded(watch, sent)
        finally:
            for child in children.values():
                if child.proc.poll() is None or child.exit_status is None:
                    child.stop(60)
    streams, lost = _read_back(output, sensors, sent)
    figures = {one.name: one.figures(wall_secs) for one in watched}
    growth = [f["rss_growth_ratio"] for f in figures.values() if f["rss_growth_ratio"]]
    result = {
        "sensors": args.sensors,
        "minutes": args.minutes,
        "lost_frames": lost,
        "rss_growth_ratio_max": max(growth) if growth else None,
        "streams": streams,
        "processes": figures,
        "recording_bytes": output.stat().st_size if output.exists() else 0,
        "machine_load_1m": {"start": load_start, "end": _load()},
    }
    if not args.keep:
        shutil.rmtree(workdir, ignore_errors=True)
    return result


def _router_pid(endpoint: str) -> int | None:
    """The local router's PID: the child of this process that listens on `endpoint`."""
    try:
        out = subprocess.run(
            ["pgrep", "-P", str(os.getpid()), "-f", f"router --listen {endpoint}"],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        ).stdout.split()
    except (OSError, subprocess.TimeoutExpired):
        return None
    return int(out[0]) if out else None


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _wait_running(session: Any, children: dict[str, Child]) -> None:
    """Until every child's liveliness token is up (a process with no sensor yet publishes no
    status, but declares its token once running)."""
    host = host_name()
    deadline = time.monotonic() + 60
    for child in children.values():
        token = keys.liveliness_key(child.name.split("-")[0], host, child.proc.pid)
        while not any(r.ok for r in session.liveliness().get(token, timeout=1)):
            if child.proc.poll() is not None or time.monotonic() > deadline:
                raise NoAnswerError(f"bench soak: {child.name} did not start (see its log)")
            time.sleep(0.1)


def _wait_recorded(watch: StatusWatch, sent: dict[str, int]) -> None:
    """Until the recorder's status shows the last adc and truth frame of every sensor, and
    the estimator's derived ones (a generous deadline: a loaded machine is slow)."""

    def done(w: StatusWatch) -> bool | None:
        for sensor, frames in sent.items():
            for stream in STREAMS:
                seq = w.last_seq("record", stream, sensor)
                if frames and (seq is None or seq < frames - 1):
                    return None
        return True

    with contextlib.suppress(NoAnswerError):  # what did not arrive is counted as lost
        watch.wait(done, timeout_secs=120, what="every stream's last frame recorded")


def _read_back(path: Path, sensors: list[str], sent: dict[str, int]) -> tuple[dict[str, Any], int]:
    counts: dict[str, int] = {}
    gaps: dict[str, int] = {}
    last: dict[str, int] = {}
    for message in read_messages(path, frames_only=True):
        key = message.key
        counts[key] = counts.get(key, 0) + 1
        previous = last.get(key)
        if previous is not None and message.sequence != previous + 1:
            gaps[key] = gaps.get(key, 0) + 1
        last[key] = message.sequence
    streams: dict[str, Any] = {}
    lost = 0
    for sensor in sensors:
        for stream in STREAMS:
            key = keys.stream_key(sensor, stream)
            recorded = counts.get(key, 0)
            expected = sent.get(sensor, 0)
            streams[key] = {"sent": expected, "recorded": recorded, "gaps": gaps.get(key, 0)}
            lost += max(0, expected - recorded) + gaps.get(key, 0)
    return streams, lost
