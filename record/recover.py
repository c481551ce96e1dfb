"""`microforce recover BROKEN.mcap -o FIXED.mcap`: salvage a recording whose writer died.

A writer killed mid-run leaves no summary and no footer, often a last record cut short, and
never the chunk it was still filling in memory. The salvage reads the file record by record
from the start (no index needed) and rewrites every complete message, with its schema,
channel and metadata records, to a new, finished file:

- complete chunks are decompressed and CRC-checked; a damaged one is skipped (its length is
  still known, so the records after it are read) and reported;
- the last chunk, if cut short, is decompressed as far as its data goes and its complete
  messages are kept too (they cannot be CRC-checked; the report counts them apart);
- a message whose channel record was lost (schema and channel records live in the first
  chunk that follows their registration, so a damaged first chunk takes them with it) is
  kept on the channel the file's summary declares for its id, when the file has one, else
  on the key its payload names: a frame's sensor and channel names (``v_in_v, v_out_v`` is
  ``microforce/<sensor>/adc``, ...), a status message's sensor and process; the report
  counts the channels restored so (``restored_channels``) and what could not be kept;
- what is lost is reported: the bytes after the last complete record, the time span the cut
  chunk announced but did not deliver, and the writer's unflushed tail (at most --flush-secs,
  one second by default, with `microforce record`).

The output gets a ``microforce.recovered`` metadata record holding the report.
"""

from __future__ import annotations

import json
import logging
import struct
import sys
import zlib
from collections import Counter
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import IO, Any

import lz4.frame  # type: ignore[import-untyped]  # lz4 ships no type information
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from microforce.bus import frame as wire
from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import (
    ConfigError,
    FrameError,
    MessageError,
    OutputError,
    RecordingError,
)
from microforce.bus.frame import decode_header
from microforce.bus.messages import Status
from microforce.bus.process import run_main
from microforce.bus.progress import Progress
from microforce.record.layout import (
    FRAME_ENCODING,
    FRAME_SCHEMA_ENCODING,
    FRAME_SCHEMA_NAME,
    MCAP_MAGIC,
    STATUS_ENCODING,
)
from microforce.record.reader import DAMAGE_ERRORS

log = logging.getLogger("microforce")
RECORD_HEAD = struct.Struct("<BQ")
RECOVERED_METADATA = "microforce.recovered"


@dataclass
class Report:
    """What a salvage found, kept and lost."""

    input_bytes: int = 0
    complete: bool = False  # the file had its footer: nothing was lost
    bytes_salvaged: int = 0  # offset of the end of the last complete record
    messages: Counter[str] = field(default_factory=Counter)
    messages_from_cut_chunk: int = 0
    damaged_chunks: int = 0
    damaged_records: int = 0
    restored_channels: dict[str, str] = field(default_factory=dict)  # key -> from where
    messages_without_channel: int = 0  # on a lost channel that nothing could name
    metadata_records: int = 0
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    cut_record: str | None = None  # what the incomplete last record was
    cut_span_ns: tuple[int, int] | None = None  # log times the cut chunk covered
    frame_gaps: dict[str, int] = field(default_factory=dict)
    last_seq: dict[str, int] = field(default_factory=dict)
    last_end_ns: dict[str, int] = field(default_factory=dict)  # the last frame's end, per key
    invalid_frames: int = 0

    @property
    def bytes_lost(self) -> int:
        return self.input_bytes - self.bytes_salvaged if not self.complete else 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "complete": self.complete,
            "input_bytes": self.input_bytes,
            "bytes_salvaged": self.bytes_salvaged,
            "bytes_lost": self.bytes_lost,
            "messages": sum(self.messages.values()),
            "messages_per_key": dict(self.messages),
            "messages_from_cut_chunk": self.messages_from_cut_chunk,
            "damaged_chunks": self.damaged_chunks,
            "damaged_records": self.damaged_records,
            "restored_channels": self.restored_channels,
            "messages_without_channel": self.messages_without_channel,
            "metadata_records": self.metadata_records,
            "first_log_time_ns": self.first_log_time_ns,
            "last_log_time_ns": self.last_log_time_ns,
            "cut_record": self.cut_record,
            "cut_chunk_log_time_span_ns": list(self.cut_span_ns) if self.cut_span_ns else None,
            "frame_gaps_per_key": self.frame_gaps,
            "last_seq_per_key": self.last_seq,
            "last_end_ns_per_key": self.last_end_ns,
            "invalid_frames": self.invalid_frames,
        }

    def lost_text(self) -> str:
        damage = [
            f"{count} {what}"
            for count, what in (
                (self.damaged_chunks, "damaged chunk(s)"),
                (self.damaged_records, "damaged record(s)"),
                (self.messages_without_channel, "message(s) of a lost channel"),
            )
            if count
        ]
        if self.complete:
            if damage:
                return "lost: " + ", ".join(damage) + " (the file was otherwise complete)"
            return "nothing lost: the file was complete"
        parts = [f"{self.bytes_lost} bytes after the last complete record"]
        if self.cut_record:
            parts.append(f"(a cut {self.cut_record} record)")
        if self.cut_span_ns is not None and self.last_log_time_ns is not None:
            missing_s = max(0, self.cut_span_ns[1] - self.last_log_time_ns) / 1e9
            parts.append(f"{missing_s:.3f} s of the cut chunk's span")
        parts += damage
        parts.append(
            "and whatever the writer had not flushed when it died (microforce record "
            "flushes every second)"
        )
        return "lost: " + ", ".join(parts)


class Salvager:
    """Reads a possibly broken MCAP file and copies its complete records to a new writer."""

    def __init__(
        self,
        source: IO[bytes],
        writer: Writer,
        report: Report,
        *,
        declared: tuple[dict[int, Schema], dict[int, Channel]] = ({}, {}),
    ) -> None:
        self.source = source
        self.writer = writer
        self.report = report
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        # The summary's schema and channel records (a finished file's), for messages whose
        # own records were in a damaged chunk.
        self.declared_schemas, self.declared_channels = declared
        self._inferred: dict[str, int] = {}  # key -> output channel id, named from payloads
        self._frame_schema: int | None = None
        self.header: Header | None = None
        self._seq: dict[str, int] = {}
        self.progress: Progress | None = None  # bytes read, if shown

    def run(self) -> None:
        source = self.source
        if source.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordingError("not an MCAP file (bad magic)")
        offset = len(MCAP_MAGIC)
        self.report.bytes_salvaged = offset
        while True:
            head = source.read(RECORD_HEAD.size)
            if not head:
                return
            if len(head) < RECORD_HEAD.size:
                self.report.cut_record = "record header"
                return
            opcode, length = RECORD_HEAD.unpack(head)
            body = source.read(length) if length < 1 << 33 else b""
            if len(body) < length:
                self.report.cut_record = _opcode_name(opcode)
                if opcode == Opcode.CHUNK:
                    self._cut_chunk(body)
                return
            offset += RECORD_HEAD.size + length
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self.report.complete = True
                self.report.bytes_salvaged = self.report.input_bytes
                return
            self._record(opcode, body)
            self.report.bytes_salvaged = offset
            if self.progress is not None:
                self.progress.set(offset)

    def _record(self, opcode: int, body: bytes) -> None:
        try:
            self._parse_record(opcode, body)
        except DAMAGE_ERRORS as error:  # a complete record whose contents are damaged
            self._damaged(opcode, error)

    def _damaged(self, opcode: int, error: BaseException) -> None:
        self.report.damaged_records += 1
        log.error("skipped a damaged %s record: %s", _opcode_name(opcode), error)

    def _parse_record(self, opcode: int, body: bytes) -> None:
        stream = ReadDataStream(BytesIO(body))
        if opcode == Opcode.HEADER:
            self.header = Header.read(stream)
        elif opcode == Opcode.CHUNK:
            chunk = Chunk.read(stream)
            try:
                data = _decompress(chunk.compression, chunk.data, chunk.uncompressed_size)
                if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                    raise ValueError("CRC mismatch")
            except (ValueError, zstandard.ZstdError, RuntimeError) as error:
                self.report.damaged_chunks += 1
                log.error("skipped a damaged chunk: %s", error)
                return
            self._inner(data, cut=False)
        elif opcode == Opcode.METADATA:
            metadata = Metadata.read(stream)
            self.writer.add_metadata(metadata.name, dict(metadata.metadata))
            self.report.metadata_records += 1
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            self._inner_record(opcode, body, cut=False)
        # indexes, statistics, attachments and unknown records are rebuilt or skipped

    def _cut_chunk(self, body: bytes) -> None:
        """Salvage the complete messages at the start of a chunk whose end is missing."""
        fixed = struct.Struct("<QQQI")
        if len(body) < fixed.size + 4:
            return
        start, end, _size, _crc = fixed.unpack_from(body)
        self.report.cut_span_ns = (start, end)
        pos = fixed.size
        (name_len,) = struct.unpack_from("<I", body, pos)
        pos += 4
        compression = body[pos : pos + name_len].decode("utf-8", "replace")
        pos += name_len + 8  # the records' length
        if pos > len(body):
            return
        data = body[pos:]
        try:
            if compression == "zstd":
                data = zstandard.ZstdDecompressor().decompressobj().decompress(data)
            elif compression == "lz4":
                data = lz4.frame.LZ4FrameDecompressor().decompress(data)
            elif compression:
                return
        except (zstandard.ZstdError, RuntimeError) as error:
            log.error("could not decompress the cut chunk: %s", error)
            return
        self._inner(data, cut=True)

    def _inner(self, data: bytes, *, cut: bool) -> None:
        pos = 0
        while pos + RECORD_HEAD.size <= len(data):
            opcode, length = RECORD_HEAD.unpack_from(data, pos)
            pos += RECORD_HEAD.size
            if pos + length > len(data):
                return  # a cut chunk ends mid-record
            try:
                self._inner_record(opcode, data[pos : pos + length], cut=cut)
            except DAMAGE_ERRORS as error:
                self._damaged(opcode, error)
            pos += length

    def _add_schema(self, schema: Schema) -> None:
        if schema.id not in self.schemas:
            self.schemas[schema.id] = schema
            self.schema_ids[schema.id] = self.writer.register_schema(
                schema.name, schema.encoding, schema.data
            )

    def _add_channel(self, channel: Channel) -> None:
        if channel.id not in self.channels:
            self.channels[channel.id] = channel
            self.channel_ids[channel.id] = self.writer.register_channel(
                channel.topic,
                channel.message_encoding,
                self.schema_ids.get(channel.schema_id, 0),
                dict(channel.metadata),
            )

    def _inner_record(self, opcode: int, body: bytes, *, cut: bool) -> None:
        stream = ReadDataStream(BytesIO(body))
        if opcode == Opcode.SCHEMA:
            self._add_schema(Schema.read(stream))
        elif opcode == Opcode.CHANNEL:
            self._add_channel(Channel.read(stream))
        elif opcode == Opcode.MESSAGE:
            message = Message.read(stream, len(body))
            channel = self.channels.get(message.channel_id) or self._lost_channel(message)
            if channel is None:
                self.report.messages_without_channel += 1
                if self.report.messages_without_channel == 1:
                    log.error("skipped a message of unknown channel %d", message.channel_id)
                return
            out_id = self.channel_ids.get(channel.id)
            if out_id is None:  # a channel named from its payload (`_lost_channel`)
                out_id = self._inferred[channel.topic]
            self.writer.add_message(
                out_id,
                log_time=message.log_time,
                data=message.data,
                publish_time=message.publish_time,
                sequence=message.sequence,
            )
            self._count(channel, message, cut=cut)

    def _lost_channel(self, message: Message) -> Channel | None:
        """The channel of a message whose channel record was lost: the summary's record
        for its id, else one named from its payload (None if neither can name it)."""
        declared = self.declared_channels.get(message.channel_id)
        if declared is not None:
            schema = self.declared_schemas.get(declared.schema_id)
            if schema is not None:
                self._add_schema(schema)
            self._add_channel(declared)
            self._restored(declared.topic, "the summary")
            return declared
        named = _name_from_payload(message.data)
        if named is None:
            return None
        key, encoding = named
        if key not in self._inferred:
            schema_id = 0
            if encoding == FRAME_ENCODING:
                if self._frame_schema is None:
                    self._frame_schema = self.writer.register_schema(
                        FRAME_SCHEMA_NAME,
                        FRAME_SCHEMA_ENCODING,
                        (wire.__doc__ or "").encode("utf-8"),
                    )
                schema_id = self._frame_schema
            self._inferred[key] = self.writer.register_channel(
                key, encoding, schema_id, {"key": key}
            )
            self._restored(key, "its payload")
        # Not entered in self.channels: another lost id may name the same key.
        return Channel(
            id=-1, topic=key, message_encoding=encoding, schema_id=0, metadata={"key": key}
        )

    def _restored(self, key: str, source: str) -> None:
        if key not in self.report.restored_channels:
            self.report.restored_channels[key] = source
            log.warning("%s: its channel record was lost; restored from %s", key, source)

    def _count(self, channel: Channel, message: Message, *, cut: bool) -> None:
        report = self.report
        key = channel.topic
        report.messages[key] += 1
        if cut:
            report.messages_from_cut_chunk += 1
        if report.first_log_time_ns is None:
            report.first_log_time_ns = message.log_time
        report.last_log_time_ns = max(report.last_log_time_ns or 0, message.log_time)
        if channel.message_encoding != FRAME_ENCODING:
            return
        try:
            header = decode_header(message.data)
        except FrameError:
            report.invalid_frames += 1
            return
        seq = header.seq
        report.last_end_ns[key] = header.t0_ns + header.duration_ns
        last = self._seq.get(key)
        if last is not None and seq != last + 1:
            report.frame_gaps[key] = report.frame_gaps.get(key, 0) + 1
        self._seq[key] = seq
        report.last_seq[key] = seq


def _name_from_payload(payload: bytes) -> tuple[str, str] | None:
    """(key, encoding) a payload names by itself: a frame of a known stream (its sensor and
    channel names), or a status message (its sensor and process); None otherwise."""
    try:
        header = decode_header(payload)
    except FrameError:
        pass
    else:
        names = set(header.channel_names)
        for stream in keys.STREAMS.values():
            if names == set(stream.channels):
                return keys.stream_key(header.sensor, stream), FRAME_ENCODING
        return None
    try:
        status = Status.from_json(payload)
        return keys.status_key(status.sensor, status.process), STATUS_ENCODING
    except (MessageError, ConfigError):
        return None


def _declared(handle: IO[bytes]) -> tuple[dict[int, Schema], dict[int, Channel]]:
    """The schema and channel records of a finished file's summary (none without one, or
    when it is damaged too), leaving the file at its start."""
    found: tuple[dict[int, Schema], dict[int, Channel]] = ({}, {})
    try:
        if _ends_with_magic(handle):
            summary = make_reader(handle).get_summary()
            if summary is not None:
                found = (dict(summary.schemas), dict(summary.channels))
    except DAMAGE_ERRORS:
        pass  # salvaged from the records themselves
    handle.seek(0)
    return found


def _ends_with_magic(handle: IO[bytes]) -> bool:
    handle.seek(0, 2)
    size = handle.tell()
    if size < 2 * len(MCAP_MAGIC):
        return False
    handle.seek(size - len(MCAP_MAGIC))
    ends = handle.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    handle.seek(0)
    return ends


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        return bytes(zstandard.decompress(data, size))
    if compression == "lz4":
        return bytes(lz4.frame.decompress(data))
    if compression == "":
        return data
    raise ValueError(f"unknown compression {compression!r}")


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"opcode {opcode:#x}"


def recover(source: Path, output: Path, *, progress: bool = False) -> Report:
    """Salvage `source` into `output` (a finished recording); return what was found
    (with `progress`, the bytes read so far are shown on stderr)."""
    if source.resolve() == output.resolve():
        raise ConfigError("-o must differ from the broken file (it is read while writing)")
    report = Report()
    try:
        handle = open(source, "rb")  # noqa: SIM115 - closed below
    except OSError as error:
        raise RecordingError(f"cannot read {source}: {error.strerror}") from error
    try:
        with handle:
            handle.seek(0, 2)
            report.input_bytes = handle.tell()
            handle.seek(0)
            try:
                out = open(output, "wb")  # noqa: SIM115 - closed below
            except OSError as error:
                raise OutputError(f"cannot write {output}: {error.strerror}") from error
            with out:
                writer = Writer(out, compression=CompressionType.ZSTD, enable_data_crcs=True)
                salvager = Salvager(handle, writer, report, declared=_declared(handle))
                if handle.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    raise RecordingError(f"{source}: not an MCAP file (bad magic)")
                handle.seek(0)
                first = _peek_header(handle)
                writer.start(
                    profile=first.profile if first else "",
                    library=first.library if first else "microforce recover",
                )
                with Progress(
                    "recover", total=report.input_bytes, unit="B", enabled=progress
                ) as shown:
                    salvager.progress = shown
                    salvager.run()
                writer.add_metadata(
                    RECOVERED_METADATA,
                    {"source": str(source), "report": json.dumps(report.as_dict())},
                )
                writer.finish()
    except (RecordingError, OutputError):
        output.unlink(missing_ok=True)
        raise
    except OSError as error:
        raise OutputError(f"cannot write {output}: {error.strerror or error}") from error
    return report


def _peek_header(handle: IO[bytes]) -> Header | None:
    """The Header record (to keep its profile), leaving the file at its start."""
    handle.seek(len(MCAP_MAGIC))
    head = handle.read(RECORD_HEAD.size)
    header = None
    if len(head) == RECORD_HEAD.size:
        opcode, length = RECORD_HEAD.unpack(head)
        body = handle.read(min(length, 1 << 16))
        if opcode == Opcode.HEADER and len(body) == length:
            try:
                header = Header.read(ReadDataStream(BytesIO(body)))
            except DAMAGE_ERRORS:
                header = None  # salvaged without its profile
    handle.seek(0)
    return header


@dataclass(frozen=True)
class RecoverConfig:
    source: Path
    output: Path
    as_json: bool = False


def parse_args(argv: list[str] | None) -> RecoverConfig:
    parser = parser_for("recover", "salvage a recording whose writer died")
    parser.add_argument("source", type=Path, metavar="BROKEN.mcap")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="FIXED.mcap")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    args = parser.parse_args(argv)
    if not args.source.is_file():
        raise ConfigError(f"{args.source}: no such file")
    return RecoverConfig(args.source, args.output, args.json)


def run(config: RecoverConfig) -> int:
    report = recover(config.source, config.output, progress=True)
    if config.as_json:
        print(json.dumps(report.as_dict()))
    else:
        total = sum(report.messages.values())
        print(f"salvaged {total} messages to {config.output}", file=sys.stderr)
        for key, count in sorted(report.messages.items()):
            last = report.last_seq.get(key)
            seq = f", last seq {last}" if last is not None else ""
            gaps = report.frame_gaps.get(key, 0)
            print(f"  {key}: {count} messages{seq}, {gaps} gap(s)", file=sys.stderr)
        print(report.lost_text(), file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("recover", lambda: run(parse_args(argv)))
