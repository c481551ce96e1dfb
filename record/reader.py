"""Reading microforce sessions from MCAP files::

from microforce.record.reader import read_messages, read_metadata
for message in read_messages("session.mcap", keys=["microforce/s1/force"]):
    frame = message.frame()          # a microforce.Frame
"""

from __future__ import annotations

import itertools
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from microforce.bus.errors import ConfigError, FrameError, RecordingError
from microforce.bus.frame import Frame, decode_frame
from microforce.record.layout import (
    FRAME_ENCODING,
    FRAME_SCHEMA_NAME,
    KNOWN_ENCODINGS,
    MCAP_MAGIC,
)

DAMAGE_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    EOFError,
    ValueError,  # a bad string (UnicodeDecodeError), a CRC mismatch
    OSError,
    struct.error,
    zstandard.ZstdError,  # a damaged zstd chunk: not a ValueError (found by tests/fuzz)
    RuntimeError,  # lz4.frame's own error for a damaged lz4 chunk
    OverflowError,  # a length field beyond what can be read
    LookupError,  # a message on a channel or schema id the file never declared
    MemoryError,  # a damaged length field asking for more bytes than exist (tests/fuzz)
)
"""What reading a damaged MCAP file raises from inside the mcap library and its
decompressors: each becomes one RecordingError naming the file."""


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording, with its key, times and unchanged payload."""

    key: str
    encoding: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int

    @property
    def is_frame(self) -> bool:
        return self.encoding == FRAME_ENCODING

    def frame(self) -> Frame:
        """The payload decoded as a frame (RecordingError if it is not a valid one)."""
        if not self.is_frame:
            raise RecordingError(f"{self.key}: message encoding {self.encoding!r} is not a frame")
        try:
            return decode_frame(self.payload)
        except FrameError as error:
            raise RecordingError(f"{self.key}: {error}") from error

    def json(self) -> Any:
        return json.loads(self.payload)


def _open(path: str | Path) -> IO[bytes]:
    try:
        handle = open(path, "rb")  # noqa: SIM115 - closed by the callers' with-blocks
    except OSError as error:
        raise RecordingError(f"cannot read {path}: {error.strerror}") from error
    head = handle.read(8)
    handle.seek(0)
    if head != MCAP_MAGIC:
        handle.close()
        raise RecordingError(f"{path}: not an MCAP file (bad magic)")
    return handle


def _unreadable(path: str | Path, error: BaseException) -> RecordingError:
    text = " ".join(str(error).split()) or type(error).__name__
    return RecordingError(
        f"{path}: unreadable or truncated MCAP ({text}); try `microforce recover`"
    )


def _check_encoding(path: str | Path, topic: str, encoding: str, schema: str | None = None) -> None:
    """A channel must be named by a key and carry frames (with the frame schema) or JSON
    status."""
    if not topic or not topic.isprintable():
        # A damaged topic (a NUL ends a name in a zip file: NPZ members would collide).
        raise RecordingError(f"{path}: channel topic {topic!r} is not a key (a damaged file?)")
    if encoding not in KNOWN_ENCODINGS:
        raise RecordingError(
            f"{path}: channel {topic!r} has unknown encoding {encoding!r} "
            "(not a microforce recording?)"
        )
    if encoding == FRAME_ENCODING and schema is not None and schema != FRAME_SCHEMA_NAME:
        raise RecordingError(
            f"{path}: channel {topic!r} has unknown schema {schema!r} "
            f"(this reader knows {FRAME_SCHEMA_NAME})"
        )


def _schema_of(summary: Any, channel: Any) -> str | None:
    schema = summary.schemas.get(channel.schema_id)
    return None if schema is None else str(schema.name)


def _has_footer(handle: IO[bytes]) -> bool:
    """Whether the file ends with the MCAP magic (a writer that died leaves none)."""
    handle.seek(0, os.SEEK_END)
    size = handle.tell()
    if size < 2 * len(MCAP_MAGIC):
        handle.seek(0)
        return False
    handle.seek(size - len(MCAP_MAGIC))
    tail = handle.read(len(MCAP_MAGIC))
    handle.seek(0)
    return tail == MCAP_MAGIC


def read_messages(
    path: str | Path,
    *,
    keys: Iterable[str] | None = None,
    frames_only: bool = False,
    start_time_ns: int | None = None,
    end_time_ns: int | None = None,
) -> Iterator[RecordedMessage]:
    """Every message of a finished recording, in log-time order (file order for a file that
    was cut back after a full disk), optionally only log times in [start, end).

    Raises RecordingError for a file that is not MCAP, is truncated (no footer: run
    `microforce recover`), or holds a channel of an unknown encoding.
    """
    wanted = None if keys is None else set(keys)
    with _open(path) as handle:
        try:
            if not _has_footer(handle):
                raise RecordingError(
                    f"{path}: truncated (no footer: its writer died?); try `microforce recover`"
                )
            reader = make_reader(handle, validate_crcs=True)  # damage is an error, never silent
            summary = reader.get_summary()
            if summary is not None:
                for channel in summary.channels.values():
                    _check_encoding(
                        path, channel.topic, channel.message_encoding, _schema_of(summary, channel)
                    )
            ordered = (
                None
                if summary is None
                else _chunk_ordered(handle, summary, wanted, start_time_ns, end_time_ns)
            )
            messages = (
                reader.iter_messages(
                    topics=wanted, starting_at=start_time_ns, ending_before=end_time_ns
                )
                if ordered is None
                else ordered
            )
            for schema, channel, message in messages:
                encoding = channel.message_encoding
                if summary is None:
                    name = None if schema is None else str(schema.name)
                    _check_encoding(path, channel.topic, encoding, name)
                if frames_only and encoding != FRAME_ENCODING:
                    continue
                yield RecordedMessage(
                    key=channel.topic,
                    encoding=encoding,
                    payload=bytes(message.data),
                    log_time_ns=message.log_time,
                    publish_time_ns=message.publish_time,
                    sequence=message.sequence,
                )
        except RecordingError:
            raise
        except DAMAGE_ERRORS as error:
            raise _unreadable(path, error) from error


@dataclass(frozen=True)
class RecordingInfo:
    """A finished recording's channels (key -> message encoding), message counts per key
    and log-time span, from its summary (or, without one, by reading it)."""

    encodings: dict[str, str]
    counts: dict[str, int]
    start_log_ns: int | None
    end_log_ns: int | None

    def check_keys(self, wanted: Iterable[str], source: str | Path) -> None:
        """ConfigError naming the first `--key` of `wanted` the recording does not hold."""
        missing = [k for k in wanted if k not in self.counts]
        if missing:
            raise ConfigError(
                f"--key {missing[0]}: not in {source} (its keys: {', '.join(sorted(self.counts))})"
            )


def read_info(path: str | Path) -> RecordingInfo:
    with _open(path) as handle:
        try:
            if not _has_footer(handle):
                raise RecordingError(
                    f"{path}: truncated (no footer: its writer died?); try `microforce recover`"
                )
            summary = make_reader(handle).get_summary()
        except RecordingError:
            raise
        except DAMAGE_ERRORS as error:
            raise _unreadable(path, error) from error
    if summary is not None and summary.statistics is not None:
        encodings: dict[str, str] = {}
        counts: dict[str, int] = {}
        for channel in summary.channels.values():
            _check_encoding(
                path, channel.topic, channel.message_encoding, _schema_of(summary, channel)
            )
            encodings[channel.topic] = channel.message_encoding
        for channel_id, count in summary.statistics.channel_message_counts.items():
            if channel_id not in summary.channels:
                raise _unreadable(path, LookupError(f"counts for undeclared channel {channel_id}"))
            topic = summary.channels[channel_id].topic
            counts[topic] = counts.get(topic, 0) + count
        stats = summary.statistics
        empty = stats.message_count == 0
        return RecordingInfo(
            encodings,
            counts,
            None if empty else stats.message_start_time,
            None if empty else stats.message_end_time,
        )
    encodings, counts = {}, {}
    start: int | None = None
    end: int | None = None
    for message in read_messages(path):
        encodings.setdefault(message.key, message.encoding)
        counts[message.key] = counts.get(message.key, 0) + 1
        start = message.log_time_ns if start is None else min(start, message.log_time_ns)
        end = message.log_time_ns if end is None else max(end, message.log_time_ns)
    return RecordingInfo(encodings, counts, start, end)


def read_summary(path: str | Path) -> dict[str, int]:
    """Message count per key of a finished recording (from its summary, or by reading it)."""
    return read_info(path).counts


def _chunk_ordered(
    handle: IO[bytes],
    summary: Any,
    wanted: set[str] | None,
    start_ns: int | None,
    end_ns: int | None,
) -> Iterator[tuple[Any, Any, Any]] | None:
    """The messages in log-time order as `McapReader.iter_messages` yields them (ties in file
    order), for a file whose chunks follow each other in time (each ends no later than the
    next begins: what every microforce writer makes); None for any other file, which then
    goes through the library's own ordering. That one keeps a heap of every message of the
    open chunks, ordered by Python comparisons: ~15 % of reading a recording, where a chunk
    at a time sorted by its log times (a stable sort: file order for equal times) gives the
    same sequence."""
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    if not chunks or any(
        a.message_end_time > b.message_start_time for a, b in itertools.pairwise(chunks)
    ):
        return None
    channels = summary.channels
    ids = None if wanted is None else {i for i, c in channels.items() if c.topic in wanted}

    def messages() -> Iterator[tuple[Any, Any, Any]]:
        for index in chunks:
            if start_ns is not None and index.message_end_time < start_ns:
                continue
            if end_ns is not None and index.message_start_time >= end_ns:
                continue
            if ids is not None and not ids & set(index.message_index_offsets):
                continue
            handle.seek(index.chunk_start_offset + 1 + 8)
            chunk = Chunk.read(ReadDataStream(handle))
            found = [
                record
                for record in breakup_chunk(chunk, validate_crc=True)
                if isinstance(record, Message)
                and (ids is None or record.channel_id in ids)
                and (start_ns is None or record.log_time >= start_ns)
                and (end_ns is None or record.log_time < end_ns)
            ]
            found.sort(key=lambda record: record.log_time)
            for record in found:
                channel = channels[record.channel_id]
                schema = None if channel.schema_id == 0 else summary.schemas[channel.schema_id]
                yield schema, channel, record

    return messages()


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every metadata record of a finished recording, by name (a later record of the same
    name, e.g. a model re-read after a restart, replaces an earlier one)."""
    with _open(path) as handle:
        try:
            if not _has_footer(handle):
                raise RecordingError(
                    f"{path}: truncated (no footer: its writer died?); try `microforce recover`"
                )
            reader = make_reader(handle, validate_crcs=True)  # damage is an error, never silent
            return {record.name: dict(record.metadata) for record in reader.iter_metadata()}
        except RecordingError:
            raise
        except DAMAGE_ERRORS as error:
            raise _unreadable(path, error) from error


def stream_messages(handle: IO[bytes]) -> Iterator[tuple[Any, Any]]:
    """(channel, message) of every complete record of a possibly broken file, in file order.

    No footer or index needed; stops at the first incomplete record (RecordingError if a
    complete-looking record is damaged). `record.recover` goes further (it also salvages the
    messages of a truncated last chunk).
    """
    reader = NonSeekingReader(handle, validate_crcs=True)
    try:
        for _schema, channel, message in reader.iter_messages():
            yield channel, message
    except DAMAGE_ERRORS as error:
        raise RecordingError(f"stopped at a damaged record: {error}") from error
