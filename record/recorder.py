"""The recorder's core, without Zenoh: received (key, payload, time) in, MCAP segments out.

`Recorder.handle` sorts each message by its key (`microforce.bus.keys.parse_key`): a frame
stream's payload goes through its stream's `Intake` (decoded, checked against its key,
counted: gaps are logged) and is stored unchanged; a status message is checked as one and
stored as JSON; anything else, and any payload that
fails validation, is counted as rejected, logged and dropped (a recording holds only what its
schema describes, so every reader can trust it; the status and the file's ``microforce.stats``
metadata say how many were dropped and why).

`SegmentedWriter` writes one file, or a series of them when rotated (by size, by age or on
request): ``FILE.mcap``, then ``FILE-001.mcap``, ``FILE-002.mcap``... Each segment is a complete
recording on its own (schemas, channels, the run and model metadata repeated); the writer is
single-threaded, so the message after the last one of a segment is the first of the next.
"""

from __future__ import annotations

import glob
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType

from microforce.bus import keys
from microforce.bus.errors import ConfigError, MessageError, RecordingError
from microforce.bus.intake import Intake
from microforce.bus.messages import Status
from microforce.bus.status import StatusBoard
from microforce.record.layout import MCAP_MAGIC, RUN_METADATA, STATS_METADATA
from microforce.record.writer import SessionWriter

log = logging.getLogger("microforce")


def segment_path(base: Path, index: int) -> Path:
    """The path of segment `index`: the base itself first, then ``<stem>-NNN<suffix>``."""
    if index == 0:
        return base
    return base.with_name(f"{base.stem}-{index:03d}{base.suffix}")


@dataclass(frozen=True)
class Rotation:
    """When to start a new segment (None = never, except on request)."""

    max_bytes: int | None = None
    max_secs: float | None = None


class SegmentedWriter:
    """A `SessionWriter` that can be rotated to a new file without losing a message."""

    def __init__(
        self,
        base: Path,
        *,
        run_metadata: dict[str, Any],
        rotation: Rotation = Rotation(),
        chunk_size: int = 1 << 20,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        self.base = base
        self.compression = compression
        self.rotation = rotation
        self.chunk_size = chunk_size
        self.run_metadata = run_metadata
        self.models: dict[str, str] = {}
        self.paths: list[Path] = []
        self.messages_total = 0
        self.stats_provider: Any = None  # () -> dict, written into each finished segment
        self.unfinished: list[Path] = []  # recordings a writer that died left here (kept)
        self._finished: SessionWriter | None = None
        self._writer = self._open(0)

    def _open(self, index: int) -> SessionWriter:
        path = segment_path(self.base, index)
        kept = keep_unfinished(path)
        if kept is not None:
            self.unfinished.append(kept)
        writer = SessionWriter(path, chunk_size=self.chunk_size, compression=self.compression)
        self.paths.append(path)
        self._opened = time.monotonic()
        previous = str(self.paths[-2].name) if len(self.paths) > 1 else ""
        writer.write_metadata(
            RUN_METADATA,
            {**self.run_metadata, "segment": index, "previous_segment": previous},
        )
        for sensor, model_json in self.models.items():
            writer.write_model(sensor, model_json)
        log.info("recording to %s", path)
        return writer

    @property
    def current(self) -> SessionWriter:
        return self._writer

    @property
    def path(self) -> Path:
        return self.paths[-1]

    def write_model(self, sensor: str, model_json: str) -> None:
        if self.models.get(sensor) == model_json:
            return
        self.models[sensor] = model_json
        self._writer.write_model(sensor, model_json)

    def due(self) -> bool:
        """Whether the rotation policy asks for a new segment now."""
        rotation = self.rotation
        if rotation.max_secs is not None and time.monotonic() - self._opened >= rotation.max_secs:
            return True
        if rotation.max_bytes is None:
            return False
        writer = self._writer
        if writer.bytes_on_disk + writer.bytes_in_flight < rotation.max_bytes:
            return False
        writer.settle()  # only near the size: chunks are compressed and written on helpers
        return writer.bytes_on_disk >= rotation.max_bytes

    def rotate(self) -> None:
        """Finish this segment and open the next one."""
        self._finish_current()
        self._writer = self._open(len(self.paths))

    def _finish_current(self) -> None:
        writer = self._writer
        if self._finished is writer:
            return  # a rotation finished it, then could not open the next segment
        self._finished = writer
        stats = self.stats_provider() if self.stats_provider is not None else {}
        writer.write_metadata(STATS_METADATA, {"messages": writer.messages_written, **stats})
        writer.finish()
        self.messages_total += writer.messages_written
        log.info("finished %s: %d messages", self.path, writer.messages_written)

    def finish(self) -> None:
        self._finish_current()


def _finished_recording(path: Path) -> bool:
    """Whether `path` ends with the MCAP magic (a writer that died leaves none)."""
    try:
        with open(path, "rb") as handle:
            handle.seek(0, 2)
            size = handle.tell()
            handle.seek(max(0, size - len(MCAP_MAGIC)))
            return size >= 2 * len(MCAP_MAGIC) and handle.read() == MCAP_MAGIC
    except OSError:
        return False


def existing_recordings(base: Path) -> list[Path]:
    """The files a recording to `base` would replace: the base and its rotated segments
    (empty files hold nothing to lose, and an unfinished one, left by a writer that died, is
    kept aside by `keep_unfinished`, never replaced: a restarted recorder may start again)."""
    found = [base] if base.is_file() and _finished_recording(base) else []
    pattern = f"{glob.escape(base.stem)}-[0-9][0-9][0-9]{glob.escape(base.suffix)}"
    found += sorted(p for p in base.parent.glob(pattern) if _finished_recording(p))
    return found


def refuse_existing(base: Path, *, flag: str = "-o") -> None:
    """ConfigError (exit 2) if recording to `base` would replace a file (give --overwrite)."""
    found = existing_recordings(base)
    if found:
        more = f" (and {len(found) - 1} more segment(s))" if len(found) > 1 else ""
        raise ConfigError(
            f"{flag} {base}: {found[0]} exists{more}; give --overwrite to replace it, "
            "or another name"
        )


def keep_unfinished(path: Path) -> Path | None:
    """A finished recording at `path` is overwritten, as ``-o`` does; an unfinished one (its
    writer died: a restarted service would otherwise truncate the only copy before anyone
    ran `microforce recover`) is renamed to ``<stem>.unfinished-<time><suffix>`` first."""
    try:
        with open(path, "rb") as handle:
            handle.seek(0, 2)
            size = handle.tell()
            handle.seek(max(0, size - len(MCAP_MAGIC)))
            finished = size >= 2 * len(MCAP_MAGIC) and handle.read() == MCAP_MAGIC
    except FileNotFoundError:
        return None
    except OSError as error:
        raise RecordingError(f"cannot read the existing {path}: {error.strerror}") from error
    if finished or size == 0:
        return None
    stamp = time.strftime("%Y%m%dT%H%M%S")
    kept = path.with_name(f"{path.stem}.unfinished-{stamp}{path.suffix}")
    path.rename(kept)
    log.warning("%s was an unfinished recording: kept as %s (microforce recover)", path, kept)
    return kept


class _Route:
    """What the recorder does with one key: its kind, its stream's intake, and its channel
    in the segment being written (looked up again after a rotation)."""

    __slots__ = ("channel_id", "end_ns", "first", "intake", "kind", "sensor", "writer")

    def __init__(self, kind: str, intake: Intake | None = None, sensor: str = "") -> None:
        self.kind = kind
        self.intake = intake
        self.sensor = sensor
        self.writer: SessionWriter | None = None
        self.channel_id = 0
        self.first: tuple[int, int] | None = None  # (seq, t0_ns) of this run's first frame
        self.end_ns = 0  # where the latest frame ended (the stream's span, for the stats)


class Recorder:
    """Validates, counts and stores received messages; single-threaded."""

    def __init__(self, writer: SegmentedWriter, board: StatusBoard) -> None:
        self.writer = writer
        self.board = board
        self.rejected_keys = 0
        self.new_sensors: list[str] = []  # sensors seen for the first time, for the shell
        self._seen_sensors: set[str] = set()
        self._routes: dict[str, _Route] = {}
        writer.stats_provider = self.stats

    def _route(self, key: str) -> _Route:
        try:
            info = keys.parse_key(key)
        except ConfigError:
            route = _Route("reject")
        else:
            if info.kind in keys.STREAMS:
                if info.sensor not in self._seen_sensors:
                    self._seen_sensors.add(info.sensor)
                    self.new_sensors.append(info.sensor)
                name = info.prefix + info.kind
                stats = self.board.sensor(info.sensor).stream(name, "in")
                route = _Route("frame", Intake(stats, sensor=info.sensor), info.sensor)
            elif info.kind == "status":
                route = _Route("status", None, info.sensor)
            else:
                route = _Route("reject")
        if route.kind == "frame":  # only frame streams' (forgotten with their sensor)
            self._routes[key] = route
        return route

    def first_frames(self) -> dict[str, tuple[int, int]]:
        """(seq, t0_ns) of the first frame this run recorded, per key."""
        return {key: r.first for key, r in self._routes.items() if r.first is not None}

    def forget(self, sensor: str) -> None:
        """Drop what the recorder keeps of a sensor that went away (`Node.forget_idle_sensors`):
        its streams' routes and intakes, and its model for the next segments."""
        for key in [k for k, route in self._routes.items() if route.sensor == sensor]:
            del self._routes[key]
        self._seen_sensors.discard(sensor)
        self.writer.models.pop(sensor, None)

    def handle(self, key: str, payload: bytes, log_time_ns: int) -> bool:
        """Store one received message; False if it was rejected (counted and logged)."""
        route = self._routes.get(key) or self._route(key)
        if route.kind == "frame":
            assert route.intake is not None
            times = route.intake.accept_times(payload)
            if times is None:
                return False
            seq, t0_ns, end_ns = times
            writer = self.writer.current
            if route.writer is not writer:
                route.channel_id = writer.channel(key)
                route.writer = writer
                if route.first is None:
                    route.first = (seq, t0_ns)
            writer.write_message(route.channel_id, payload, log_time_ns, t0_ns, seq)
            if end_ns > route.end_ns:  # noqa: PLR1730 - a compare costs less than max() here
                route.end_ns = end_ns
            return True
        if route.kind == "status":
            try:
                Status.from_json(payload)
            except MessageError as error:
                self._reject_key(key, f"not a status message ({error})")
                return False
            self.writer.current.write_json(key, payload, log_time_ns=log_time_ns)
            return True
        self._reject_key(key, "not a microforce frame stream or status key")
        return False

    def _reject_key(self, key: str, why: str) -> None:
        self.rejected_keys += 1
        if self.rejected_keys <= 10 or self.rejected_keys % 1000 == 0:
            log.error("rejected a message on %s: %s (%d so far)", key, why, self.rejected_keys)

    def stats(self) -> dict[str, Any]:
        """Per-stream counters (``sensor/stream``) and the rejected-key count; rate_hz is
        the stream's rate over the whole recording (samples over the acquisition span), not
        the status's rate of the last second (0 once the stream has stopped)."""
        spans = {
            (route.sensor, route.intake.stats.name): (route.first[1], route.end_ns)
            for route in list(self._routes.values())
            if route.first is not None and route.intake is not None
        }
        streams: dict[str, Any] = {}
        for sensor, status in list(self.board.sensors.items()):
            for name, stats in list(status.streams.items()):
                counters = stats.snapshot().to_dict()
                first, end = spans.get((sensor, name), (0, 0))
                span_s = (end - first) / 1e9
                counters["rate_hz"] = round(counters["samples"] / span_s, 6) if span_s > 0 else 0.0
                counters["span_s"] = span_s
                streams[f"{sensor}/{name}"] = counters
        return {"streams": streams, "rejected_messages": self.rejected_keys}


def previous_run_losses(
    last_end_ns: dict[str, int], last_seq: dict[str, int], first: dict[str, tuple[int, int]]
) -> dict[str, dict[str, Any]]:
    """Per key, what is missing between the previous (dead) run's last recorded frame and
    this run's first one: frames (when the publisher kept counting) and seconds of
    acquisition time (the gap a reader of both files sees)."""
    out: dict[str, dict[str, Any]] = {}
    for key, (seq, t0_ns) in first.items():
        if key not in last_end_ns:
            continue
        previous = last_seq[key]
        out[key] = {
            "lost_frames": seq - previous - 1 if seq > previous else None,
            "lost_secs": round((t0_ns - last_end_ns[key]) / 1e9, 6),
            "previous_last_seq": previous,
            "first_seq": seq,
        }
    return out


def parse_size(text: str) -> int:
    """``1000``, ``64K``, ``100M``, ``2G`` (binary multiples) as a positive byte count."""
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    spec = text.strip().upper().removesuffix("B")
    factor = units.get(spec[-1:], 1)
    number = spec[:-1] if spec[-1:] in units else spec
    try:
        value = int(float(number) * factor)
    except ValueError:
        raise ConfigError(f"--rotate-size {text!r}: expected bytes, e.g. 100M or 2G") from None
    if value < 64 << 10:
        raise ConfigError(f"--rotate-size {text!r}: must be at least 64K")
    return value
