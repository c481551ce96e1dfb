"""What a recording holds, counted in one streaming pass (bounded memory, any size).

`StreamCount` counts one frame stream from its frame headers alone (no samples decoded):
frames, samples, gaps (jumps in seq, as `record.load`'s ``StreamArrays.gaps`` counts them),
lost frames (the frames those jumps skip), the acquisition-time span and the real rate
(samples over that span). `summarise` runs it over every message of a file;
`microforce info` prints the result, `merge` and `filter` report with it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microforce.bus import keys as keyspace
from microforce.bus.errors import ConfigError, FrameError, RecordingError
from microforce.bus.frame import FrameHeader, decode_header
from microforce.record.layout import FRAME_ENCODING
from microforce.record.reader import RecordedMessage, RecordingInfo, read_info


@dataclass
class StreamCount:
    """One frame stream's counters, fed frame header by frame header in recorded order."""

    key: str
    frames: int = 0
    samples: int = 0
    gaps: int = 0
    lost_frames: int = 0
    first_t0_ns: int | None = None
    end_ns: int | None = None  # acquisition time just after the last sample
    period_ns: int | None = None
    channels: tuple[str, ...] = ()
    first_seq: int | None = None
    last_seq: int | None = None
    first_log_ns: int | None = None
    last_log_ns: int | None = None

    def add(self, header: FrameHeader, log_time_ns: int) -> None:
        if self.last_seq is not None:
            step = header.seq - self.last_seq
            if step != 1:
                self.gaps += 1
                self.lost_frames += max(0, step - 1)
        else:
            self.first_seq = header.seq
            self.first_t0_ns = header.t0_ns
            self.period_ns = header.period_ns
            self.channels = header.channel_names
            self.first_log_ns = log_time_ns
        self.last_seq = header.seq
        self.last_log_ns = log_time_ns
        self.frames += 1
        self.samples += header.n_samples
        end = header.t0_ns + header.n_samples * header.period_ns
        self.end_ns = end if self.end_ns is None else max(self.end_ns, end)

    @property
    def span_s(self) -> float:
        if self.first_t0_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.first_t0_ns) / 1e9

    @property
    def rate_hz(self) -> float:
        """Samples per second of acquisition time over the whole file (gaps included)."""
        span = self.span_s
        return self.samples / span if span > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        try:
            info = keyspace.parse_key(self.key)
            sensor, stream = info.sensor, info.prefix + info.kind
        except ConfigError:
            sensor, stream = "", self.key
        return {
            "sensor": sensor,
            "stream": stream,
            "frames": self.frames,
            "samples": self.samples,
            "gaps": self.gaps,
            "lost_frames": self.lost_frames,
            "rate_hz": round(self.rate_hz, 6),
            "nominal_rate_hz": None if not self.period_ns else round(1e9 / self.period_ns, 6),
            "channels": list(self.channels),
            "first_seq": self.first_seq,
            "last_seq": self.last_seq,
            "start_ns": self.first_t0_ns,
            "end_ns": self.end_ns,
            "span_s": round(self.span_s, 9),
        }


@dataclass
class Summary:
    """Every stream's count, the status messages per key and the time spans."""

    streams: dict[str, StreamCount] = field(default_factory=dict)
    status: dict[str, int] = field(default_factory=dict)
    foreign: dict[str, int] = field(default_factory=dict)  # JSON channels of other keys
    messages: int = 0
    first_log_ns: int | None = None
    last_log_ns: int | None = None

    def add(self, message: RecordedMessage) -> None:
        self.messages += 1
        if self.first_log_ns is None:
            self.first_log_ns = message.log_time_ns
        self.last_log_ns = message.log_time_ns
        if not message.is_frame:
            into = self.status if _is_status_key(message.key) else self.foreign
            into[message.key] = into.get(message.key, 0) + 1
            return
        try:
            header = decode_header(message.payload)
        except FrameError as error:
            raise RecordingError(f"{message.key}: {error}") from error
        count = self.streams.get(message.key)
        if count is None:
            count = self.streams[message.key] = StreamCount(message.key)
        count.add(header, message.log_time_ns)

    @property
    def start_ns(self) -> int | None:
        starts = [s.first_t0_ns for s in self.streams.values() if s.first_t0_ns is not None]
        return min(starts) if starts else None

    @property
    def end_ns(self) -> int | None:
        ends = [s.end_ns for s in self.streams.values() if s.end_ns is not None]
        return max(ends) if ends else None

    @property
    def duration_s(self) -> float:
        start, end = self.start_ns, self.end_ns
        return 0.0 if start is None or end is None else (end - start) / 1e9

    @property
    def sensors(self) -> list[str]:
        found: list[str] = []
        for key in (*self.streams, *self.status):
            try:
                sensor = keyspace.parse_key(key).sensor
            except ConfigError:
                continue
            if sensor not in found:
                found.append(sensor)
        return sorted(found)


def _is_status_key(key: str) -> bool:
    try:
        return keyspace.parse_key(key).kind == "status"
    except ConfigError:
        return False


def summarise(messages: Iterable[RecordedMessage]) -> Summary:
    summary = Summary()
    for message in messages:
        summary.add(message)
    return summary


def require_frames(path: Path, *, streams: tuple[str, ...] = ()) -> RecordingInfo:
    """The recording's info, or RecordingError (exit 2, one line) when it holds no
    microforce frame stream (of one of `streams`, e.g. ``("adc",)``, when given): a command
    given someone else's MCAP says so instead of finishing with nothing."""
    info = read_info(path)
    found = []
    for key, encoding in info.encodings.items():
        if encoding != FRAME_ENCODING:
            continue
        try:
            kind = keyspace.parse_key(key).kind
        except ConfigError:
            continue
        if not streams or kind in streams:
            found.append(key)
    if not found:
        what = " or ".join(streams) + " " if streams else ""
        keys_text = ", ".join(sorted(info.encodings)) or "none"
        raise RecordingError(
            f"{path}: no microforce data (no {what}frame stream; its channels: {keys_text})"
        )
    return info
