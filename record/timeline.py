"""Where a replay is in its recording, how it gets there, and how it shows it.

Positions are ns since the acquisition time (publish_time) of the recording's first message;
message i is due at ``anchor + (t_i - t_anchor) / speed`` on the monotonic clock, and the
control commands (`apply_command`) pause, resume, seek and change the speed by moving the
anchor. `by_publish_time` puts a recording (stored in receive order) into acquisition-time
order; `publish_span` finds its first and last acquisition times.
"""

from __future__ import annotations

import heapq
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from microforce.bus.errors import FrameError, MessageError, RecordingError
from microforce.bus.frame import decode_header
from microforce.bus.messages import ControlRequest
from microforce.record.layout import FRAME_ENCODING
from microforce.record.reader import RecordedMessage, RecordingInfo, read_messages

log = logging.getLogger("microforce")
SEEK_MARGIN_NS = 5_000_000_000  # log time may trail acquisition time by this much
REORDER_HORIZON_NS = 2_000_000_000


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
    # receive time advances with acquisition time (a real-time recording), so a position
    # can be looked up by log time; not so for a --pace max one
    log_follows_acquisition: bool = True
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


CONTROL_COMMANDS = ("pause", "resume", "seek", "speed", "stop", "status")
"""The replay's commands: ``seek`` takes ``position_s`` (seconds since the recording's first
acquisition time), ``speed`` takes ``speed`` (1 = real time, 0 = as fast as possible)."""


def apply_command(timeline: Timeline, request: ControlRequest) -> str | None:
    """Apply one control command to the timeline; return an error text, or None."""
    name = request.command
    try:
        if name == "pause":
            timeline.paused = True
        elif name == "resume":
            timeline.paused = False
            timeline.reanchor()
        elif name == "seek":
            secs = request.arg("position_s", float)
            if secs < 0:
                return f"seek position_s={secs}: must be seconds >= 0"
            timeline.seek_to_ns = int(secs * 1e9)
        elif name == "speed":
            speed = request.arg("speed", float)
            if speed < 0:
                return f"speed={speed}: must be >= 0"
            timeline.speed = speed
            timeline.reanchor()
        elif name == "stop":
            timeline.stop = True
        elif name != "status":
            return f"unknown command {name!r} ({', '.join(CONTROL_COMMANDS)})"
    except MessageError as error:
        return f"{name}: {error}"
    return None


def publish_span(path: Path, info: RecordingInfo) -> tuple[int, int, int]:
    """(first acquisition time, the log time of that frame, end of the last frame's
    acquisition) over the recording's frame streams: the one time base of replay, filter and
    the exports. Status messages are stamped with their receive time, another clock, and do
    not count (a ``--pace max`` recording holds 120 s of data received in 5 s).

    Each stream's acquisition times increase in file order, so its first message and its
    last ones suffice: read per key through the file's index, not the whole file.
    """
    frame_keys = [k for k, e in info.encodings.items() if e == FRAME_ENCODING]
    if not frame_keys or info.end_log_ns is None:
        raise RecordingError(f"{path}: the recording holds no frames (no microforce data)")
    first: tuple[int, int] | None = None
    end: int | None = None
    for key in frame_keys:
        for message in read_messages(path, keys=[key]):
            if first is None or message.publish_time_ns < first[0]:
                first = (message.publish_time_ns, message.log_time_ns)
            break
        tail = read_messages(path, keys=[key], start_time_ns=info.end_log_ns - SEEK_MARGIN_NS)
        last = _last_end(tail)
        if last is None:  # the stream ended long before the file: read it all
            last = _last_end(read_messages(path, keys=[key]))
        if last is not None:
            end = last if end is None else max(end, last)
    if first is None or end is None:
        raise RecordingError(f"{path}: the recording holds no frames (no microforce data)")
    return first[0], first[1], end


def _last_end(messages: Iterator[RecordedMessage]) -> int | None:
    """The acquisition time just after the last sample of the last frame among `messages`."""
    last: RecordedMessage | None = None
    for message in messages:
        last = message
    if last is None:
        return None
    try:
        header = decode_header(last.payload)
    except FrameError:
        return last.publish_time_ns
    return header.t0_ns + header.duration_ns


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


class Progress:
    """A bar on a terminal, a periodic log line otherwise: the position within the selected
    window (``--start`` to ``--end``, acquisition time)."""

    def __init__(self, enabled: bool, *, window_ns: tuple[int, int] | None = None) -> None:
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.next_at = 0.0
        self.window_ns = window_ns

    def show(self, timeline: Timeline, *, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now < self.next_at and not final:
            return
        self.next_at = now + (0.2 if self.tty else 5.0)
        start, end = self.window_ns or (0, timeline.duration_ns)
        span = end - start
        done = (timeline.position_ns - start) / span if span > 0 else 1.0
        done = min(1.0, max(0.0, done))
        state = "paused" if timeline.paused else f"x{timeline.speed:g}"
        text = (
            f"{timeline.position_ns / 1e9:8.2f} s in {start / 1e9:.2f}..{end / 1e9:.2f} s "
            f"{state}, {timeline.published} frames"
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
