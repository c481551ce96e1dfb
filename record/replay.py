"""`microforce replay FILE.mcap`: publish a recording back onto Zenoh, with its timing.

Every recorded key is republished with its payload unchanged (byte for byte: frames keep
their seq and times, so downstream processes see what they saw live) and its stream's QoS
(`keys.declare_stream_publisher`; status keys as status is published). ``--key-prefix P``
publishes on ``P/<key>`` instead, so replayed data cannot be mistaken for live data.

Timing follows publish_time (the acquisition time), scheduled on the monotonic clock:
message i goes out at ``anchor + (t_i - t_anchor) / speed``, in publish-time order (each
stream keeps its recorded order; across streams, messages are sorted by acquisition time
within a 2 s window of file order, see `by_publish_time`; a message already late goes at
once). ``--speed 0`` publishes as fast as possible.
Positions (``--start``, ``--end``, seek) are seconds since the acquisition time of the first
recorded message.

Control, while running: a queryable on ``microforce/<s>/control/replay`` for every sensor
in the file (`keys.control_key`). Each query parameter is a command, applied in order, and
every reply is the replay's state as JSON::

    session.get("microforce/s1/control/replay?pause")
    session.get("microforce/s1/control/replay?seek=12.5;speed=2;resume")
    session.get("microforce/s1/control/replay")          # state only

From a shell, ``microforce replay --control CMD [--control CMD ...] [--sensor ID]`` sends
one such query and prints each replay's reply as one JSON line (exit 2 if none answered, or
if a command was refused)::

    microforce replay --control pause
    microforce replay --control seek=12.5 --control speed=2 --control resume
    microforce replay --control status --sensor s1

Status: ``microforce/<s>/status/replay`` (streams with direction "out"). Progress: a bar on
stderr when it is a terminal, else one log line every 5 s.
"""

from __future__ import annotations

import argparse
import gc
import heapq
import json
import logging
import math
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.frame import FIXED_HEADER, SENSOR_PATTERN
from microforce.bus.process import Deadline, Stopper, liveliness_token, run_main
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    flush,
    open_session,
    zenoh_options_from_args,
)
from microforce.bus.status import SCHEMA as STATUS_SCHEMA
from microforce.bus.status import StatusBoard, StatusPublisher, StreamStats
from microforce.record.mcapio import (
    FRAME_ENCODING,
    RecordedMessage,
    RecordingInfo,
    read_info,
    read_messages,
)

log = logging.getLogger("microforce")
PROCESS = "replay"
SLICE_SECS = 0.05  # longest sleep between looks at the control queryable
SEEK_MARGIN_NS = 5_000_000_000  # log time may trail acquisition time by this much
MATCH_WAIT_SECS = 2.0
REORDER_HORIZON_NS = 2_000_000_000


@dataclass(frozen=True)
class ReplayConfig:
    source: Path
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    speed: float = 1.0
    loop: bool = False
    start_secs: float = 0.0
    end_secs: float | None = None
    key_prefix: str = ""
    progress: bool = True
    match_wait_secs: float = MATCH_WAIT_SECS

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ConfigError("--speed must be >= 0 (0 = as fast as possible)")
        if not (math.isfinite(self.start_secs) and self.start_secs >= 0):
            raise ConfigError("--start must be a number of seconds >= 0")
        if self.end_secs is not None and not (
            math.isfinite(self.end_secs) and self.end_secs > self.start_secs
        ):
            raise ConfigError("--end must be a number of seconds after --start")


def normalise_prefix(prefix: str) -> str:
    """``replay`` or ``replay/`` -> ``replay/``; a valid key expression of plain chunks."""
    prefix = prefix.strip("/")
    if not prefix:
        return ""
    if any(c in prefix for c in "*$?#") or "//" in prefix:
        raise ConfigError(f"--key-prefix {prefix!r}: plain key chunks only (no wildcards)")
    try:
        zenoh.KeyExpr(prefix)
    except zenoh.ZError as error:
        raise ConfigError(f"--key-prefix {prefix!r}: {error}") from None
    return prefix + "/"


CONTROL_COMMANDS = ("pause", "resume", "seek", "speed", "stop", "status")
CONTROL_TIMEOUT_SECS = 3.0


@dataclass(frozen=True)
class ControlRequest:
    """``--control``: commands for running replays, not a replay of our own."""

    commands: tuple[str, ...]  # "pause", "seek=12.5", ...
    sensor: str = "*"
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    timeout_secs: float = CONTROL_TIMEOUT_SECS

    def __post_init__(self) -> None:
        for command in self.commands:
            name, _, value = command.partition("=")
            if name not in CONTROL_COMMANDS:
                raise ConfigError(
                    f"--control {command!r}: unknown command (pause, resume, seek=SECS, "
                    "speed=X, stop, status)"
                )
            if (name in ("seek", "speed")) != bool(value) or any(c in value for c in ";&?"):
                raise ConfigError(
                    f"--control {command!r}: seek and speed take =NUMBER, the others nothing"
                )
        if self.sensor != "*":
            keys.check_sensor(self.sensor)

    @property
    def selector(self) -> str:
        key = keys.control_key(self.sensor, PROCESS)
        wanted = [c for c in self.commands if c != "status"]
        return key + ("?" + ";".join(wanted) if wanted else "")


def parse_args(argv: list[str] | None) -> ReplayConfig | ControlRequest:
    parser = parser_for(PROCESS, "publish a recording back onto Zenoh")
    parser.add_argument("source", type=Path, metavar="FILE.mcap", nargs="?")
    parser.add_argument(
        "--speed", type=float, default=1.0, help="1 = real time (default), 0 = as fast as possible"
    )
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument(
        "--start", type=float, default=0.0, metavar="SECS", help="start this far in"
    )
    parser.add_argument("--end", type=float, default=None, metavar="SECS", help="stop here")
    parser.add_argument(
        "--key-prefix",
        default="",
        metavar="P",
        help="publish on P/<recorded key>, so the replay cannot be mistaken for live data",
    )
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a progress bar on a terminal, else a log line every 5 s (default: on)",
    )
    parser.add_argument(
        "--control",
        action="append",
        default=[],
        metavar="CMD",
        help="instead of replaying, command the running replays and print their state: "
        "pause, resume, seek=SECS, speed=X, stop, status (repeatable, applied in order)",
    )
    parser.add_argument(
        "--sensor",
        default="*",
        metavar="ID",
        help="with --control: only the replay of this sensor (default: every replay)",
    )
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    if args.control:
        if args.source is not None:
            raise ConfigError("--control commands running replays: give no FILE.mcap with it")
        return ControlRequest(
            commands=tuple(args.control), sensor=args.sensor, zenoh=zenoh_options_from_args(args)
        )
    if args.source is None:
        raise ConfigError("give the FILE.mcap to replay (or --control CMD)")
    if args.sensor != "*":
        raise ConfigError("--sensor goes with --control; a replay publishes what it recorded")
    if not args.source.is_file():
        raise ConfigError(f"{args.source}: no such file")
    return ReplayConfig(
        source=args.source,
        zenoh=zenoh_options_from_args(args),
        speed=args.speed,
        loop=args.loop,
        start_secs=args.start,
        end_secs=args.end,
        key_prefix=normalise_prefix(args.key_prefix),
        progress=args.progress,
    )


@dataclass
class Timeline:
    """Where the replay is: positions in ns since `origin_ns` (an acquisition time)."""

    origin_ns: int
    origin_log_ns: int
    duration_ns: int
    speed: float
    paused: bool = False
    position_ns: int = 0
    loops: int = 0
    published: int = 0
    seek_to_ns: int | None = None
    stop: bool = False
    # the schedule: position anchor_pos_ns is due at monotonic anchor_mono
    anchor_mono: float | None = None
    anchor_pos_ns: int = 0

    def reanchor(self) -> None:
        self.anchor_mono = None

    def due_in(self, position_ns: int) -> float:
        """Seconds until the message at `position_ns` is due (<= 0: now)."""
        if self.speed == 0:
            return 0.0
        now = time.monotonic()
        if self.anchor_mono is None:
            self.anchor_mono, self.anchor_pos_ns = now, position_ns
            return 0.0
        due = self.anchor_mono + (position_ns - self.anchor_pos_ns) / 1e9 / self.speed
        return due - now

    def state(self) -> dict[str, Any]:
        return {
            "position_s": round(self.position_ns / 1e9, 6),
            "duration_s": round(self.duration_ns / 1e9, 6),
            "speed": self.speed,
            "paused": self.paused,
            "loops": self.loops,
            "published": self.published,
        }


def apply_command(timeline: Timeline, name: str, value: str) -> str | None:
    """Apply one control command; return an error text, or None."""
    try:
        if name == "pause":
            timeline.paused = True
        elif name == "resume":
            timeline.paused = False
            timeline.reanchor()
        elif name == "seek":
            secs = float(value)
            if not (math.isfinite(secs) and secs >= 0):
                return f"seek={value}: must be seconds >= 0"
            timeline.seek_to_ns = int(secs * 1e9)
        elif name == "speed":
            speed = float(value)
            if not (math.isfinite(speed) and speed >= 0):
                return f"speed={value}: must be >= 0"
            timeline.speed = speed
            timeline.reanchor()
        elif name == "stop":
            timeline.stop = True
        elif name not in ("status", ""):
            return f"unknown command {name!r} (pause, resume, seek=SECS, speed=X, stop, status)"
    except ValueError:
        return f"{name}={value}: not a number"
    return None


class Publishers:
    """One publisher per replayed key, with the QoS its kind is published with live."""

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self.session = session
        self.prefix = prefix
        self.by_key: dict[str, zenoh.Publisher] = {}
        self.frame_publishers: list[zenoh.Publisher] = []

    def get(self, key: str, encoding: str) -> zenoh.Publisher:
        publisher = self.by_key.get(key)
        if publisher is None:
            publisher = self.by_key[key] = self._declare(key, encoding)
        return publisher

    def _declare(self, key: str, encoding: str) -> zenoh.Publisher:
        try:
            info = keys.parse_key(key)
        except ConfigError:
            info = None
        if info is not None and info.kind in keys.STREAMS:
            publisher = keys.declare_stream_publisher(
                self.session,
                info.sensor,
                keys.STREAMS[info.kind],
                key_prefix=self.prefix + info.prefix,
            )
            self.frame_publishers.append(publisher)
            return publisher
        if encoding == FRAME_ENCODING:  # a frame stream under a key we do not know
            return self.session.declare_publisher(
                self.prefix + key,
                encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(FRAME_ENCODING),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        # Status, as it is published live: a snapshot the next one replaces.
        return self.session.declare_publisher(
            self.prefix + key,
            encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(STATUS_SCHEMA),
            congestion_control=zenoh.CongestionControl.DROP,
        )


def matched(publisher: zenoh.Publisher) -> bool:
    # zenoh's stubs type matching_status as bool; it is a MatchingStatus object, always
    # truthy, whose `.matching` is the answer.
    status: Any = publisher.matching_status
    return bool(status.matching)


class Progress:
    """A bar on a terminal, a periodic log line otherwise."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.next_at = 0.0

    def show(self, timeline: Timeline, *, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now < self.next_at and not final:
            return
        self.next_at = now + (0.2 if self.tty else 5.0)
        done = timeline.position_ns / timeline.duration_ns if timeline.duration_ns else 1.0
        done = min(1.0, max(0.0, done))
        state = "paused" if timeline.paused else f"x{timeline.speed:g}"
        text = (
            f"{timeline.position_ns / 1e9:8.2f} / {timeline.duration_ns / 1e9:.2f} s "
            f"{state}, {timeline.published} messages"
        )
        if self.tty:
            width = 30
            bar = "#" * round(done * width)
            sys.stderr.write(f"\r[{bar:<{width}}] {done * 100:5.1f}% {text}   ")
            if final:
                sys.stderr.write("\n")
            sys.stderr.flush()
        else:
            log.info("replay %5.1f%%: %s", done * 100, text)


def sensors_of(keys_recorded: list[str]) -> list[str]:
    """The sensors of the recorded microforce keys (each gets a control queryable)."""
    sensors: list[str] = []
    for key in keys_recorded:
        try:
            info = keys.parse_key(key)
        except ConfigError:
            continue
        if info.sensor not in sensors and SENSOR_PATTERN.fullmatch(info.sensor):
            sensors.append(info.sensor)
    return sensors


def publish_span(path: Path, info: RecordingInfo) -> tuple[int, int, int]:
    """(first publish time, its log time, last publish time) of the recording."""
    first: RecordedMessage | None = None
    for message in read_messages(path):
        first = message
        break
    if first is None or info.end_log_ns is None:
        raise RecordingError(f"{path}: the recording holds no messages")
    last_pub = first.publish_time_ns
    tail_start = max(0, info.end_log_ns - SEEK_MARGIN_NS)
    for message in read_messages(path, start_time_ns=tail_start):
        last_pub = max(last_pub, message.publish_time_ns)
    return first.publish_time_ns, first.log_time_ns, last_pub


def by_publish_time(
    messages: Iterator[RecordedMessage], horizon_ns: int = REORDER_HORIZON_NS
) -> Iterator[RecordedMessage]:
    """The messages in publish-time order, sorted within a `horizon_ns` window of file order.

    A file is in receive order; a status message is stamped with its receive time, a frame
    with its (earlier) acquisition time, so in file order a status message can stand before
    frames acquired before it. Replaying in file order would hold those frames back. Each
    stream's own order is kept (its publish times increase); ties keep file order.
    """
    heap: list[tuple[int, int, RecordedMessage]] = []
    newest: int | None = None
    for index, message in enumerate(messages):
        heapq.heappush(heap, (message.publish_time_ns, index, message))
        if newest is None or message.publish_time_ns > newest:
            newest = message.publish_time_ns
        while heap[0][0] <= newest - horizon_ns:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


class Prefetcher:
    """Reads messages ahead on a helper thread, so decompressing and parsing a chunk (several
    ms in Python) never delays a message that is due. Bounded: at most `depth` messages."""

    _END = object()

    def __init__(self, messages: Iterator[RecordedMessage], depth: int = 4096) -> None:
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._ready = threading.Event()  # the queue was full once, or the reading is done
        self._messages = messages
        self._thread = threading.Thread(target=self._run, name="replay-read", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for message in self._messages:
                while not self._stop.is_set():
                    try:
                        self._queue.put(message, timeout=0.1)
                        break
                    except queue.Full:
                        self._ready.set()
                        continue
                if self._stop.is_set():
                    return
            self._put_end(self._END)
        except RecordingError as error:  # handed to the main thread, raised there
            self._put_end(error)

    def _put_end(self, item: Any) -> None:
        self._ready.set()
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def wait_ready(self, timeout_secs: float) -> None:
        """Wait (bounded) until the read-ahead is full, so that the first seconds of a timed
        replay do not compete with a reader racing to fill it."""
        self._ready.wait(timeout_secs)

    def __iter__(self) -> Iterator[RecordedMessage]:
        while True:
            item = self._queue.get()
            if item is self._END:
                return
            if isinstance(item, RecordingError):
                raise item
            yield item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class IdleCollector:
    """Python's cycle collector, run by the replay loop in its idle time only.

    Left automatic, a collection runs whenever some thread's allocations trip it, mostly the
    read-ahead thread's, and holds the GIL while a message falls due: measured, a 1.4 ms
    young-generation collection at the same message of every run. Here the objects alive at
    the start are frozen (never scanned again), and a collection runs only where the next
    message is due in more than `MIN_SLACK_SECS` plus twice what that generation last cost:
    the young generation every `interval_secs`, the middle one every tenth time, all of them
    every `full_every_secs` (or at once, whatever the slack, after ten times that: a replay
    never waits for slack for ever). Refcounting frees what a replay makes; this is only for
    cycles.
    """

    MIN_SLACK_SECS = 0.003

    def __init__(self, interval_secs: float = 0.5, full_every_secs: float = 30.0) -> None:
        self.interval_secs = interval_secs
        self.full_every_secs = full_every_secs
        self.was_enabled = gc.isenabled()
        self.cost_secs = [0.0, 0.0, 0.0]
        self.runs = 0
        gc.disable()
        gc.freeze()
        now = time.monotonic()
        self.next_at = now + interval_secs
        self.last_full = now

    def idle(self, slack_secs: float) -> None:
        """There are `slack_secs` free before the next message: collect if it is time."""
        now = time.monotonic()
        if now < self.next_at:
            return
        since_full = now - self.last_full
        generation = 2 if since_full >= self.full_every_secs else (1 if self.runs % 10 == 9 else 0)
        overdue = since_full >= 10 * self.full_every_secs
        if not overdue and slack_secs < self.MIN_SLACK_SECS + 2 * self.cost_secs[generation]:
            return
        started = time.perf_counter()
        gc.collect(generation)
        self.cost_secs[generation] = time.perf_counter() - started
        self.runs += 1
        self.next_at = now + self.interval_secs
        if generation == 2:
            self.last_full = now

    def close(self) -> None:
        gc.unfreeze()
        if self.was_enabled:
            gc.enable()


class Replayer:
    """The replay loop: schedule, publish, obey control commands. Single-threaded."""

    def __init__(
        self,
        config: ReplayConfig,
        *,
        session: zenoh.Session,
        stopper: Stopper,
        board: StatusBoard,
        timeline: Timeline,
        queryables: list[Any],
    ) -> None:
        self.config = config
        self.session = session
        self.stopper = stopper
        self.board = board
        self.timeline = timeline
        self.queryables = queryables
        self.publishers = Publishers(session, config.key_prefix)
        self.progress = Progress(config.progress)
        self.collector: IdleCollector | None = None
        self._stats: dict[str, StreamStats | None] = {}
        # how late each timed message went out (the latest 10 000, for the status)
        self.lateness_s: deque[float] = deque(maxlen=10_000)
        self.start_ns = int(config.start_secs * 1e9)
        self.end_ns = None if config.end_secs is None else int(config.end_secs * 1e9)

    def messages_from(self, position_ns: int) -> Iterator[RecordedMessage]:
        timeline = self.timeline
        start_log = None
        if position_ns > 0:
            start_log = max(0, timeline.origin_log_ns + position_ns - SEEK_MARGIN_NS)
        for message in read_messages(self.config.source, start_time_ns=start_log):
            if message.publish_time_ns - timeline.origin_ns >= position_ns:
                yield message

    def declare_all(self, encodings: dict[str, str]) -> None:
        """Declare every publisher first, and wait (bounded) for subscribers to match, so
        the first messages are not put before the routes to the subscribers exist."""
        for key, encoding in encodings.items():
            self.publishers.get(key, encoding)
        wait = Deadline(self.config.match_wait_secs)
        frame_pubs = self.publishers.frame_publishers
        while frame_pubs and not wait.expired() and not self.stopper.requested:
            if all(matched(p) for p in frame_pubs):
                break
            self.poll_control()
            self.stopper.sleep(0.01)

    def lateness_ms(self) -> dict[str, float] | None:
        """How late the latest timed messages went out: p50, p99 and max, in ms."""
        late = sorted(self.lateness_s)
        if not late:
            return None
        return {
            "p50": late[len(late) // 2] * 1e3,
            "p99": late[int(0.99 * (len(late) - 1))] * 1e3,
            "max": late[-1] * 1e3,
        }

    def stats_for(self, message: RecordedMessage) -> StreamStats | None:
        if message.key in self._stats:
            return self._stats[message.key]
        stats = None
        if message.is_frame:
            try:
                info = keys.parse_key(message.key)
                stats = self.board.sensor(info.sensor).stream(info.prefix + info.kind, "out")
            except ConfigError:
                stats = None
        self._stats[message.key] = stats
        return stats

    def poll_control(self) -> None:
        for queryable in self.queryables:
            while True:
                query = queryable.try_recv()
                if query is None:
                    break
                errors = []
                for name, value in query.parameters:
                    error = apply_command(self.timeline, name, value)
                    if error is not None:
                        errors.append(error)
                    else:
                        log.info("control: %s%s", name, f"={value}" if value else "")
                reply = {**self.timeline.state(), "errors": errors}
                # On the sensor's own key, so that a query for every replay tells them apart.
                query.reply(queryable.key_expr, json.dumps(reply))
                query.drop()
        if self.timeline.stop:
            self.stopper.request("control: stop")

    def wait_until_due(self, position_ns: int) -> bool:
        """Sleep until the message is due (paused: until resumed); False to abandon it
        (stop, or a seek)."""
        timeline = self.timeline
        while True:
            self.poll_control()
            if self.stopper.requested or timeline.seek_to_ns is not None:
                return False
            if timeline.paused:
                self.progress.show(timeline)
                self._idle(SLICE_SECS)
                self.stopper.sleep(SLICE_SECS)
                continue
            delay = timeline.due_in(position_ns)
            if delay <= 0:
                self.lateness_s.append(-delay)
                return True
            # Asleep until due, not spinning the last stretch: a spinning thread is the one
            # the scheduler preempts when the cores are busy (measured under 2 CPU hogs:
            # p50 timing error 3.0-3.6 ms spinning the last 1 ms, 0.08-0.18 ms asleep).
            self._idle(delay)
            self.stopper.sleep(min(timeline.due_in(position_ns), SLICE_SECS))

    def _idle(self, slack_secs: float) -> None:
        if self.collector is not None:
            self.collector.idle(slack_secs)

    def run(self) -> None:
        self.collector = IdleCollector()
        try:
            self._run()
        finally:
            self.collector.close()
            self.collector = None

    def _run(self) -> None:
        timeline = self.timeline
        position = self.start_ns
        last_poll = time.monotonic()
        while not self.stopper.requested:
            timeline.reanchor()
            interrupted = False
            prefetcher = Prefetcher(by_publish_time(self.messages_from(position)))
            if timeline.speed > 0:
                prefetcher.wait_ready(5.0)
            try:
                interrupted = self._play(prefetcher, last_poll)
            finally:
                prefetcher.close()
            if self.stopper.requested:
                break
            # A loop or a seek jumps in seq on purpose: not a gap, nor a restarted publisher.
            for stats in self._stats.values():
                if stats is not None:
                    stats.restart()
            if interrupted and timeline.seek_to_ns is not None:
                position, timeline.seek_to_ns = timeline.seek_to_ns, None
                timeline.position_ns = position
                log.info("seek to %.3f s", position / 1e9)
                continue
            if not self.config.loop:
                break
            timeline.loops += 1
            position = self.start_ns
        self.progress.show(timeline, final=True)

    def _play(self, messages: Prefetcher, last_poll: float) -> bool:
        """Publish until the end (False) or a stop or seek (True)."""
        timeline = self.timeline
        for message in messages:
            pos = message.publish_time_ns - timeline.origin_ns
            if self.end_ns is not None and pos >= self.end_ns:
                return False
            if timeline.speed == 0 and not timeline.paused:
                now = time.monotonic()
                if now - last_poll >= SLICE_SECS:  # at full speed, look only now and then
                    last_poll = now
                    self.poll_control()
                    self._idle(math.inf)
                proceed = not self.stopper.requested and timeline.seek_to_ns is None
            else:
                proceed = self.wait_until_due(pos)
            if not proceed:
                return True
            self.publish(message, pos)
            self.progress.show(timeline)
        return False

    def publish(self, message: RecordedMessage, position_ns: int) -> None:
        publisher = self.publishers.get(message.key, message.encoding)
        publisher.put(message.payload)
        timeline = self.timeline
        timeline.position_ns = position_ns
        timeline.published += 1
        stats = self.stats_for(message)
        if stats is not None and len(message.payload) >= FIXED_HEADER.size:
            fields = FIXED_HEADER.unpack_from(message.payload)
            stats.observe(fields[4], fields[7])  # seq, n_samples


def run(config: ReplayConfig) -> int:
    info = read_info(config.source)
    sensors = sensors_of(list(info.counts))
    origin, origin_log, last = publish_span(config.source, info)
    duration = max(0, last - origin)
    if config.start_secs * 1e9 > duration:
        raise ConfigError(
            f"--start {config.start_secs} is beyond the end of the recording "
            f"({duration / 1e9:.3f} s)"
        )
    # The reader thread parses in Python: let the main thread have the GIL back within 1 ms
    # of its deadline (the default switch interval, 5 ms, would be the timing error).
    sys.setswitchinterval(0.001)
    stopper = Stopper().install()
    board = StatusBoard(PROCESS)
    timeline = Timeline(origin, origin_log, duration, config.speed)
    for sensor in sensors:
        board.sensor(sensor)
    try:
        with open_session(config.zenoh) as session, liveliness_token(session, PROCESS):
            queryables = [
                session.declare_queryable(
                    keys.control_key(sensor, PROCESS), zenoh.handlers.FifoChannel(64)
                )
                for sensor in sensors
            ]
            replayer = Replayer(
                config,
                session=session,
                stopper=stopper,
                board=board,
                timeline=timeline,
                queryables=queryables,
            )

            def refresh() -> None:
                late = replayer.lateness_ms()
                board.info.update(
                    file=str(config.source),
                    key_prefix=config.key_prefix,
                    lateness_p99_ms=round(late["p99"], 3) if late else None,
                    **timeline.state(),
                )

            refresh()
            with StatusPublisher(session, board, on_tick=refresh) as status:
                replayer.declare_all(info.encodings)
                board.state = "running"
                log.info(
                    "replaying %s (%.2f s, %d messages) at speed %g%s",
                    config.source,
                    duration / 1e9,
                    sum(info.counts.values()),
                    config.speed,
                    f" on {config.key_prefix}..." if config.key_prefix else "",
                )
                replayer.run()
                board.state = "stopped" if stopper.requested else "finished"
                refresh()
                status.close()  # the last status, put before the flush so that it arrives
                # The tail may still be queued behind a slow subscriber (BLOCK): give it
                # time to reach the router before the session closes (close drops it).
                flush(session)
            # Publishers are not undeclared: the undeclaration overtakes frames still queued
            # for a slow subscriber and the router drops them; closing the session does not.
            for queryable in queryables:
                queryable.undeclare()
            late = replayer.lateness_ms()
            if late and config.speed > 0:
                log.info(
                    "published %d messages; the latest %d went out late by p50 %.3f ms, "
                    "p99 %.3f ms, max %.3f ms",
                    timeline.published,
                    len(replayer.lateness_s),
                    late["p50"],
                    late["p99"],
                    late["max"],
                )
            else:
                log.info("published %d messages", timeline.published)
    finally:
        stopper.restore()
    return 0


def control(request: ControlRequest) -> int:
    """Send `request` to the running replays; print each one's state as a JSON line."""
    answered = 0
    refused: list[str] = []
    with open_session(request.zenoh) as session:
        replies = session.get(request.selector, timeout=request.timeout_secs)
        for reply in replies:
            if reply.ok is None:
                text = reply.err.payload.to_string() if reply.err is not None else "no reply"
                if text != "Timeout":  # Zenoh's word for a queryable that did not answer
                    refused.append(text)
                continue
            try:
                state = json.loads(reply.ok.payload.to_string())
            except ValueError as error:
                refused.append(f"{reply.ok.key_expr}: the reply is not JSON ({error})")
                continue
            answered += 1
            print(json.dumps({"key": str(reply.ok.key_expr), **state}), flush=True)
            refused.extend(f"{reply.ok.key_expr}: {e}" for e in state.get("errors", []))
    if refused:
        raise ConfigError("; ".join(refused))
    if not answered:
        raise ConfigError(
            f"no replay answered on {keys.control_key(request.sensor, PROCESS)} within "
            f"{request.timeout_secs:g} s (is one running, on this router?)"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    def start() -> int:
        parsed = parse_args(argv)
        return control(parsed) if isinstance(parsed, ControlRequest) else run(parsed)

    return run_main(PROCESS, start)
