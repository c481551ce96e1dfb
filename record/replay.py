"""`microforce replay FILE.mcap`: publish a recording back onto Zenoh, with its timing.

Every recorded frame stream is republished with its payload unchanged (byte for byte:
frames keep their seq and times, so downstream processes see what they saw live) and its
stream's QoS (`keys.declare_stream_publisher`). ``--key-prefix P`` publishes on ``P/<key>``
instead, so replayed data cannot be mistaken for live data.

Safe by default:
- the recorded status messages are not republished: they describe processes that are not
  running, and `microforce status` would show them as live ghosts (`microforce info` shows
  what they said); the replay's own status is marked ``"replayed": true``;
- before it publishes, the replay looks for live processes (liveliness tokens and their
  status) that publish a key it would publish, and refuses (exit 2) with one line naming
  them: a replay beside a live estimator would double every force frame. ``--key-prefix``
  avoids the clash, ``--allow-live`` publishes anyway;
- a file holding a key outside the microforce key space (``/robot/pose``) is refused with
  one line (`microforce filter --key` keeps the microforce keys).

One time base, the acquisition time (publish_time): the length, the positions (``--start``,
``--end``, seek: seconds since the first frame's acquisition time), the progress (of the
selected window) and the pacing all follow it, scheduled on the monotonic clock
(`microforce.record.timeline`): in acquisition-time order (each stream keeps its recorded
order; across streams, frames are sorted within a 2 s window of file order); a message
already late goes at once. ``--speed 0`` publishes as fast as possible. Messages are read
ahead on a helper thread and garbage is collected only in idle time
(`microforce.record.pacing`).

Control, while running, with the one control protocol (`microforce.bus.control`) on
``microforce/<s>/control/replay`` for every sensor in the file: ``pause``, ``resume``,
``seek`` (``{"position_s": 12.5}``), ``speed`` (``{"speed": 2}``), ``stop`` and ``status``;
each reply's result is the replay's state. From a shell, ``microforce replay --control CMD
[--control CMD ...] [--sensor ID]`` sends them in order and prints each replay's last state
as one JSON line (exit 1 if none answered, 2 if a command was refused)::

    microforce replay --control pause
    microforce replay --control seek=12.5 --control speed=2 --control resume
    microforce replay --control status --sensor s1

Status: ``microforce/<s>/status/replay`` (streams with direction "out"). Progress: a bar on
stderr when it is a terminal, else one log line every 5 s.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.control import ControlCall, ask
from microforce.bus.errors import ConfigError, FrameError, RecordingError
from microforce.bus.frame import SENSOR_PATTERN, decode_header
from microforce.bus.messages import ControlReply, ControlRequest
from microforce.bus.node import Node
from microforce.bus.process import Deadline, Stopper, run_main
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    open_session,
    zenoh_options_from_args,
)
from microforce.bus.status import StreamStats
from microforce.bus.window import Window
from microforce.record.layout import FRAME_ENCODING
from microforce.record.pacing import IdleCollector, Prefetcher
from microforce.record.reader import RecordedMessage, read_info, read_messages
from microforce.record.timeline import (
    CONTROL_COMMANDS,
    SEEK_MARGIN_NS,
    Progress,
    Timeline,
    apply_command,
    by_publish_time,
    publish_span,
)

log = logging.getLogger("microforce")
PROCESS = "replay"
SLICE_SECS = 0.05  # longest sleep at a time while paused
MATCH_WAIT_SECS = 2.0
CONTROL_TIMEOUT_SECS = 3.0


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
    allow_live: bool = False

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


@dataclass(frozen=True)
class ControlCommands:
    """``--control``: commands for running replays, not a replay of our own."""

    requests: tuple[ControlRequest, ...]
    sensor: str = "*"
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    timeout_secs: float = CONTROL_TIMEOUT_SECS


def parse_control(text: str) -> ControlRequest:
    """``pause``, ``seek=12.5``, ``speed=2`` ... as a `ControlRequest`."""
    name, _, value = text.partition("=")
    if name not in CONTROL_COMMANDS:
        raise ConfigError(
            f"--control {text!r}: unknown command (pause, resume, seek=SECS, speed=X, stop, status)"
        )
    if (name in ("seek", "speed")) != bool(value):
        raise ConfigError(f"--control {text!r}: seek and speed take =NUMBER, the others nothing")
    if not value:
        return ControlRequest(name)
    try:
        number = float(value)
    except ValueError:
        raise ConfigError(f"--control {text!r}: {value!r} is not a number") from None
    if not (math.isfinite(number) and number >= 0):
        raise ConfigError(f"--control {text!r}: must be a number >= 0")
    return ControlRequest(name, {"position_s" if name == "seek" else "speed": number})


def parse_args(argv: list[str] | None) -> ReplayConfig | ControlCommands:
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
        "--allow-live",
        action="store_true",
        help="publish even onto keys that a live process publishes (default: refuse)",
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
        if args.sensor != "*":
            keys.check_sensor(args.sensor)
        return ControlCommands(
            requests=tuple(parse_control(c) for c in args.control),
            sensor=args.sensor,
            zenoh=zenoh_options_from_args(args),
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
        allow_live=args.allow_live,
    )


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
            return keys.declare_frame_publisher(self.session, self.prefix + key)
        return keys.declare_status_publisher(self.session, self.prefix + key)


def matched(publisher: zenoh.Publisher) -> bool:
    # zenoh's stubs type matching_status as bool; it is a MatchingStatus object, always
    # truthy, whose `.matching` is the answer.
    status: Any = publisher.matching_status
    return bool(status.matching)


def sensors_of(keys_recorded: list[str]) -> list[str]:
    """The sensors of the recorded microforce keys (each gets a control key)."""
    sensors: list[str] = []
    for key in keys_recorded:
        try:
            info = keys.parse_key(key)
        except ConfigError:
            continue
        if info.sensor not in sensors and SENSOR_PATTERN.fullmatch(info.sensor):
            sensors.append(info.sensor)
    return sensors


class Replayer:
    """The replay loop: schedule, publish, obey control commands. Single-threaded: the
    commands run on the main thread, in the node's waits."""

    def __init__(self, config: ReplayConfig, *, node: Node, timeline: Timeline) -> None:
        self.config = config
        self.node = node
        self.stopper = node.stopper
        self.board = node.board
        self.timeline = timeline
        self.publishers = Publishers(node.session, config.key_prefix)
        node.declared_data()
        self.start_ns = int(config.start_secs * 1e9)
        self.end_ns = None if config.end_secs is None else int(config.end_secs * 1e9)
        window_end = min(self.end_ns or timeline.duration_ns, timeline.duration_ns)
        self.progress = Progress(config.progress, window_ns=(self.start_ns, window_end))
        self.collector: IdleCollector | None = None
        self._stats: dict[str, StreamStats | None] = {}
        self.lateness_s = Window()  # how late each timed message went out

    def messages_from(self, position_ns: int) -> Iterator[RecordedMessage]:
        """The frames from `position_ns` on (status messages are not replayed)."""
        timeline = self.timeline
        start_log = None
        if position_ns > 0 and timeline.log_follows_acquisition:
            start_log = max(0, timeline.origin_log_ns + position_ns - SEEK_MARGIN_NS)
        # else (a --pace max recording: 120 s acquired, received in 5 s) receive time says
        # nothing about where a position lies: read from the start, skip by acquisition time.
        for message in read_messages(self.config.source, frames_only=True, start_time_ns=start_log):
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
            self.node.sleep(0.01)

    def on_control(self, call: ControlCall) -> None:
        error = apply_command(self.timeline, call.request)
        if error is not None:
            call.refuse(error)
            return
        if call.command != "status":
            log.info("control: %s %s", call.command, json.dumps(dict(call.request.args)))
        call.reply(self.timeline.state())
        if self.timeline.stop:
            self.stopper.request("control: stop")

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

    def wait_until_due(self, position_ns: int) -> bool:
        """Sleep until the message is due (paused: until resumed), doing commands meanwhile;
        False to abandon it (stop, or a seek)."""
        timeline = self.timeline
        while True:
            self.node.service()
            if self.stopper.requested or timeline.seek_to_ns is not None:
                return False
            if timeline.paused:
                self.progress.show(timeline)
                self._idle(SLICE_SECS)
                self.node.sleep(SLICE_SECS)
                continue
            delay = timeline.due_in(position_ns)
            if delay <= 0:
                self.lateness_s.add(-delay)
                return True
            # Asleep until due, not spinning the last stretch: a spinning thread is the one
            # the scheduler preempts when the cores are busy.
            self._idle(delay)
            self.node.sleep(timeline.due_in(position_ns))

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
        if not self.stopper.requested and not timeline.stop:
            # The window is played to its end (the last frame starts before it, ends on it).
            timeline.position_ns = self.progress.window_ns[1] if self.progress.window_ns else 0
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
                    self.node.service()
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
        if stats is not None:
            try:
                header = decode_header(message.payload)
            except FrameError:
                return  # the recorder stored only valid frames: a damaged file, counted there
            stats.observe(header.seq, header.n_samples)


def check_keys(source: Path, encodings: dict[str, str]) -> dict[str, str]:
    """The frame keys to replay; RecordingError (one line) for a key outside microforce's."""
    frames: dict[str, str] = {}
    for key, encoding in encodings.items():
        try:
            info = keys.parse_key(key)
        except ConfigError:
            raise RecordingError(
                f"{source}: channel {key!r} ({encoding}) is not a microforce key: replay "
                "publishes microforce recordings only (`microforce filter --key K` keeps "
                "the keys you want)"
            ) from None
        if encoding == FRAME_ENCODING and info.kind in keys.STREAMS:
            frames[key] = encoding
    if not frames:
        raise RecordingError(f"{source}: no microforce frame streams to replay")
    return frames


LIVE_STATUS_WAIT_SECS = 2.5  # over two status periods: every live process has said what it does


def live_publishers(options: ZenohOptions, wanted: set[str]) -> dict[str, str]:
    """The keys of `wanted` that a live process publishes, each with who does (from the
    liveliness tokens and those processes' status: streams with direction "out")."""
    from microforce.bus.watch import StatusWatch
    from microforce.deploy.status import parse_liveliness_key

    with open_session(options) as session:
        alive: set[tuple[str, str, int]] = set()
        for reply in session.liveliness().get(keys.LIVELINESS_ALL, timeout=1.0):
            if reply.ok is not None:
                ident = parse_liveliness_key(str(reply.ok.key_expr))
                if ident is not None:
                    alive.add(ident)
        if not alive:
            return {}
        found: dict[str, str] = {}
        with StatusWatch(session, keys.status_key("*", "*")) as watch:
            deadline = Deadline(LIVE_STATUS_WAIT_SECS)
            while not deadline.expired():
                seen = {(s.process, s.host, s.pid) for s in watch.all()}
                if alive <= seen:
                    break
                time.sleep(0.05)
            for status in watch.all():
                if (status.process, status.host, status.pid) not in alive or status.final:
                    continue
                for name, stream in status.streams.items():
                    prefix, _, kind = name.rpartition("/")
                    if stream.direction != "out" or kind not in keys.STREAMS:
                        continue
                    key = (prefix + "/" if prefix else "") + keys.stream_key(status.sensor, kind)
                    if key in wanted:
                        found.setdefault(
                            key, f"{status.process} (pid {status.pid} on {status.host})"
                        )
    return found


def run(config: ReplayConfig) -> int:
    info = read_info(config.source)
    frame_keys = check_keys(config.source, info.encodings)
    sensors = sensors_of(list(frame_keys))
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
    timeline = Timeline(origin, origin_log, duration, config.speed)
    if info.end_log_ns is not None and duration > 0:
        timeline.log_follows_acquisition = (info.end_log_ns - origin_log) >= 0.9 * duration
    if not config.allow_live:
        clash = live_publishers(config.zenoh, {config.key_prefix + k for k in frame_keys})
        if clash:
            key, who = next(iter(clash.items()))
            more = f" (and {len(clash) - 1} more key(s))" if len(clash) > 1 else ""
            raise ConfigError(
                f"{key} is published live by {who}{more}: a replay onto it would mix the two; "
                "give --key-prefix P to replay beside it, or --allow-live to mix on purpose"
            )
    with Node(PROCESS, config.zenoh, sensors=sensors) as node:
        node.board.replayed = True
        replayer = Replayer(config, node=node, timeline=timeline)
        for sensor in sensors:
            node.serve_control(sensor, replayer.on_control)

        def refresh() -> None:
            late = replayer.lateness_s.summary(scale=1e3, digits=3)
            node.board.info.update(
                file=str(config.source),
                key_prefix=config.key_prefix,
                lateness_p99_ms=late["p99"],
                **timeline.state(),
            )

        refresh()
        node.every(0.5, refresh)
        replayer.declare_all(frame_keys)
        node.running()
        log.info(
            "replaying %s (%.2f s, %d frames) at speed %g%s",
            config.source,
            duration / 1e9,
            sum(info.counts[k] for k in frame_keys),
            config.speed,
            f" on {config.key_prefix}..." if config.key_prefix else "",
        )
        replayer.run()
        refresh()
    late = replayer.lateness_s.summary(scale=1e3, digits=3)
    if late["p99"] is not None and config.speed > 0:
        log.info(
            "published %d messages; the latest %d went out late by p50 %.3f ms, "
            "p99 %.3f ms, max %.3f ms",
            timeline.published,
            min(replayer.lateness_s.count, len(replayer.lateness_s.values())),
            late["p50"],
            late["p99"],
            late["max"],
        )
    else:
        log.info("published %d messages", timeline.published)
    return 0


def control(commands: ControlCommands) -> int:
    """Send each command in turn to the running replays; print each one's last state as a
    JSON line."""
    last: dict[str, ControlReply] = {}
    stopper = Stopper().install()
    try:
        with open_session(commands.zenoh) as session, stopper.waiting():
            for request in commands.requests:
                for reply in ask(
                    session,
                    sensor=commands.sensor,
                    process=PROCESS,
                    request=request,
                    timeout_secs=commands.timeout_secs,
                ):
                    last[reply.sensor] = reply
    finally:
        stopper.restore()
    for sensor, reply in sorted(last.items()):
        print(json.dumps({"key": keys.control_key(sensor, PROCESS), **reply.result}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    def start() -> int:
        parsed = parse_args(argv)
        return control(parsed) if isinstance(parsed, ControlCommands) else run(parsed)

    return run_main(PROCESS, start)
