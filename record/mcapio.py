"""Writing and reading microforce sessions as MCAP files.

Layout of a recording (docs/recording.md):
- one channel per Zenoh key (topic = the key, e.g. ``microforce/s1/adc``), message encoding
  ``microforce.frame.v1`` for frames (payload = the frame bytes, unchanged) or ``json`` for
  status messages;
- one schema record per encoding: ``microforce.frame.v1`` carries the byte layout table;
- publish_time = acquisition time of the frame's first sample, log_time = receive time,
  sequence = frame seq (low 32 bits);
- zstd chunks; metadata records ``microforce.run`` (configuration, host, versions),
  ``microforce.model.<sensor>`` (the model in use, as JSON under the key ``json``) and, written
  when the file is finished, ``microforce.stats`` (frames, gaps and rejections per stream).

A file whose disk filled up is cut back to its last flush and given a footer without a
summary: every message up to that flush stays readable here and by any MCAP reader.

Reading::

    from microforce.record.mcapio import read_messages, read_metadata
    for message in read_messages("session.mcap", keys=["microforce/s1/force"]):
        frame = message.frame()          # a bus.Frame
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import queue
import struct
import threading
import zlib
from collections import defaultdict
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import lz4.frame  # type: ignore[import-untyped]  # lz4 ships no type information
import mcap.writer
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import CompressionType

from microforce.bus import frame as wire
from microforce.bus.errors import FrameError, RecordingError
from microforce.bus.frame import Frame, decode_frame

ZSTD_LEVEL = 1


class _ZstdLevel:
    """What `mcap.writer` calls as ``zstandard.compress``, at `ZSTD_LEVEL`.

    mcap's Writer compresses each chunk with ``zstandard.compress(data)``, that is level 3,
    and has no option for it. On sensor frames (float64 samples of noisy 16/24-bit ADC
    readings) level 3 ran at ~60 MB/s on these machines and level 1 at ~150 MB/s with a
    slightly better ratio (3.6 vs 3.1): the difference between keeping up with 400 sensor
    streams or not. The output is ordinary zstd; every reader is unaffected.
    """

    def __init__(self) -> None:
        self._local = threading.local()  # a ZstdCompressor is not thread-safe

    def compress(self, data: bytes) -> bytes:
        compressor = getattr(self._local, "compressor", None)
        if compressor is None:
            compressor = self._local.compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        return bytes(compressor.compress(data))

    def __getattr__(self, name: str) -> Any:
        return getattr(zstandard, name)


mcap.writer.zstandard = _ZstdLevel()  # type: ignore[attr-defined,assignment]  # see _ZstdLevel

FRAME_ENCODING = wire.ENCODING
STATUS_ENCODING = "json"
FRAME_SCHEMA_NAME = "microforce.frame.v1"
FRAME_SCHEMA_ENCODING = "x-microforce-layout"  # text: the byte layout (bus/frame.py docstring)
STATUS_SCHEMA_NAME = "microforce.status.v1"
RUN_METADATA = "microforce.run"
MODEL_METADATA_PREFIX = "microforce.model."
KNOWN_ENCODINGS = (FRAME_ENCODING, STATUS_ENCODING)
MCAP_MAGIC = b"\x89MCAP0\r\n"
STATS_METADATA = "microforce.stats"


PAGE = 4096


class _SafeFile:
    """An unbuffered output file that knows how much of it is really on disk.

    mcap's Writer writes whole records (a chunk at a time), so no buffering is lost by
    writing straight to the descriptor, and after a failed write (a full disk) we can cut the
    file back to the end of its last complete record without a buffer flushing garbage later.
    """

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.position = 0
        self._sync_wanted = threading.Event()
        self._closing = False
        self._syncer: threading.Thread | None = None
        self.sync_error: OSError | None = None

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data).cast("B")
        total = len(view)
        while view:
            written = os.write(self.fd, view)
            self.position += written
            view = view[written:]
        return total

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        """Nothing is buffered here; see `sync` for the disk."""

    def sync(self) -> None:
        os.fsync(self.fd)

    def sync_soon(self) -> None:
        """fsync on a helper thread: a slow disk must not stall the writer (fsync takes what
        was written when it runs; the writer goes on appending meanwhile)."""
        if self.sync_error is not None:
            error, self.sync_error = self.sync_error, None
            raise error
        if self._syncer is None:
            self._syncer = threading.Thread(target=self._sync_loop, name="fsync", daemon=True)
            self._syncer.start()
        self._sync_wanted.set()

    def _sync_loop(self) -> None:
        dropped = 0
        while True:
            self._sync_wanted.wait()
            self._sync_wanted.clear()
            if self._closing:
                return
            synced = self.position
            try:
                os.fsync(self.fd)
            except OSError as error:  # reported to the writer at its next flush
                self.sync_error = error
                continue
            # What is on disk need not stay in the page cache: a recording is written once
            # and read later. Handing those pages back lets the next writes reuse them
            # instead of filling fresh memory (perf, bench recorder: about half of the write
            # thread was the kernel copying into new page-cache pages; without it 10.9-11.7 M
            # samples/s, with it 13.2-14.6 M).
            start = dropped & ~(PAGE - 1)
            with contextlib.suppress(OSError):
                os.posix_fadvise(self.fd, start, synced - start, os.POSIX_FADV_DONTNEED)
            dropped = synced

    def cut(self, offset: int, tail: bytes) -> None:
        os.ftruncate(self.fd, offset)
        os.lseek(self.fd, offset, os.SEEK_SET)
        self.position = offset
        self.write(tail)

    def close(self) -> None:
        if self._syncer is not None:
            self._closing = True
            self._sync_wanted.set()
            self._syncer.join(timeout=30)
        os.close(self.fd)


def _footer_only_tail() -> bytes:
    """DataEnd + Footer (no summary) + magic: ends a file cut back to a record boundary."""
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return bytes(builder.end()) + MCAP_MAGIC


class _ChunkPipeline:
    """An MCAP writer laid out exactly as mcap's `Writer` lays files out (the same records in
    the same order: header, schemas and channels inside the first chunk that follows their
    registration, each chunk followed by its message indexes, metadata written as it comes,
    then data end with the data CRC, the summary with its offsets, and the footer), but
    whose chunks are compressed and CRC-checked on one helper thread and written on another.

    Why: compressing and writing chunks was ~70% of the recorder's main thread (py-spy, 400
    streams at 25 kHz); zstd, zlib.crc32 and os.write release the GIL, so on helper threads
    they overlap the receiving and validating of the next messages. The writes have their own
    thread because a write can stall for a few hundred ms behind the once-a-second fsync
    (measured on this ext4: 228 ms), which must not stall compression. The owner thread only
    appends each message record to a bytearray (`add_message`: one header pack, two copies).

    Records reach the file in submission order (two FIFO stages). A write error stops the
    writing (what is queued is discarded); it is raised, the same OSError, by the next call on
    the owner thread. `flush` and `finish` wait until everything submitted is written.
    Not thread-safe: one owner thread.
    """

    _MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel, seq, log, publish
    _PENDING = 8  # chunks queued for compression before the owner waits (bounds memory)
    _WRITES = 256  # compressed chunks queued for the disk (~18 MB: rides out an fsync stall)

    def __init__(self, output: Any, *, chunk_size: int, compression: CompressionType) -> None:
        self._out = output
        self._chunk_size = chunk_size
        self._compression = compression
        self.position: int = output.tell()
        self._data_crc = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: defaultdict[int, int] = defaultdict(int)
        self._message_count = 0
        self._message_start = 0
        self._message_end = 0
        self._metadata_count = 0
        self._new_chunk()
        self.submitted = 0  # uncompressed bytes handed to the helpers (owner thread only)
        self.done = 0  # of those, how many are written (writer thread only)
        self.error: OSError | None = None
        self._jobs: queue.Queue[Any] = queue.Queue(maxsize=self._PENDING)
        self._writes: queue.Queue[Any] = queue.Queue(maxsize=self._WRITES)
        self._threads = [
            threading.Thread(target=self._compress_loop, name="mcap compress", daemon=True),
            threading.Thread(target=self._write_loop, name="mcap write", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    # -- owner thread ------------------------------------------------------------------------

    def _new_chunk(self) -> None:
        self._buf = bytearray()
        self._indexes: dict[int, list[tuple[int, int]]] = {}
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0

    def _submit(self, job: Any) -> None:
        if self.error is not None:
            raise self.error
        self._jobs.put(job)

    def start(self, profile: str, library: str) -> None:
        builder = RecordBuilder()
        Header(profile, library).write(builder)
        self._submit(("raw", MCAP_MAGIC + bytes(builder.end()), None))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, data=data, encoding=encoding, name=name)
        self._schemas[schema_id] = schema
        self._append_record(schema)
        return schema_id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        channel_id = len(self._channels) + 1
        channel = Channel(
            id=channel_id,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=metadata,
        )
        self._channels[channel_id] = channel
        self._append_record(channel)
        return channel_id

    def _append_record(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self._buf += builder.end()
        if len(self._buf) > self._chunk_size:
            self._finalize_chunk()

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        if self.error is not None:
            raise self.error
        buf = self._buf
        if self._message_count == 0:
            self._message_start = self._message_end = log_time
        elif log_time < self._message_start:
            self._message_start = log_time
        elif log_time > self._message_end:
            self._message_end = log_time
        self._message_count += 1
        self._channel_counts[channel_id] += 1
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1
        index = self._indexes.get(channel_id)
        if index is None:
            index = self._indexes[channel_id] = []
        index.append((log_time, len(buf)))
        buf += self._MESSAGE.pack(
            Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time
        )
        buf += data
        if len(buf) > self._chunk_size:
            self._finalize_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._metadata_count += 1
        builder = RecordBuilder()
        Metadata(name=name, metadata=data).write(builder)
        self._submit(("raw", bytes(builder.end()), name))

    def _finalize_chunk(self) -> None:
        if self._chunk_messages == 0:
            return  # as mcap's Writer: a chunk without messages is not written (yet)
        job = ("chunk", self._buf, self._chunk_start, self._chunk_end, self._indexes)
        self.submitted += len(self._buf)
        self._new_chunk()
        self._submit(job)

    def drain(self) -> None:
        """Wait until everything submitted is written."""
        self._drain()

    def _drain(self) -> None:
        self._jobs.join()  # everything compressed is queued for writing by then
        self._writes.join()
        if self.error is not None:
            raise self.error

    def flush(self) -> None:
        """Finish the open chunk and wait until everything submitted is written."""
        self._finalize_chunk()
        self._drain()

    def close(self) -> None:
        """Stop the helper (after a failure: what is still queued is discarded)."""
        if self._threads[0].is_alive():
            self._jobs.put(None)
        for thread in self._threads:
            thread.join(timeout=60)

    def finish(self) -> None:
        """The last chunk, data end, summary and footer, as mcap's `Writer.finish`."""
        self.flush()
        self.close()
        builder = RecordBuilder()
        DataEnd(self._data_crc).write(builder)
        self._write(bytes(builder.end()))
        summary_start = self.position
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Iterable[Any]) -> None:
            start = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(opcode, summary_start + start, summary.count - start))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        statistics = Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts=self._channel_counts,
            chunk_count=len(self._chunk_indexes),
            message_count=self._message_count,
            metadata_count=self._metadata_count,
            message_start_time=self._message_start,
            message_end_time=self._message_end,
            schema_count=len(self._schemas),
        )
        group(Opcode.STATISTICS, [statistics])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        summary_data = bytes(summary.end())
        summary_crc = zlib.crc32(summary_data)
        summary_crc = zlib.crc32(
            struct.pack(
                "<BQQQ",
                Opcode.FOOTER,
                8 + 8 + 4,
                0 if not summary_data else summary_start,
                summary_offset_start,
            ),
            summary_crc,
        )
        footer = RecordBuilder()
        Footer(
            summary_start=0 if not summary_data else summary_start,
            summary_offset_start=summary_offset_start,
            summary_crc=summary_crc,
        ).write(footer)
        self._out.write(summary_data)
        self._out.write(bytes(footer.end()) + MCAP_MAGIC)
        self.position += len(summary_data) + len(footer.end()) + len(MCAP_MAGIC)

    # -- helper thread -----------------------------------------------------------------------

    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._out.write(data)
        self._data_crc = zlib.crc32(data, self._data_crc)
        self.position += len(data)

    def _compress_loop(self) -> None:
        """Stage 1: compress each chunk and CRC its data; pass everything on in order."""
        compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        while True:
            job = self._jobs.get()
            if job is not None and job[0] == "chunk":
                job = self._compressed(compressor, *job[1:])
            self._writes.put(job)
            self._jobs.task_done()
            if job is None:
                return

    def _compressed(
        self,
        compressor: Any,
        data: bytearray,
        start_time: int,
        end_time: int,
        indexes: dict[int, list[tuple[int, int]]],
    ) -> tuple[Any, ...]:
        if self.error is not None:
            return ("failed",)
        try:
            if self._compression == CompressionType.ZSTD:
                name, compressed = "zstd", compressor.compress(data)
            elif self._compression == CompressionType.LZ4:
                name, compressed = "lz4", lz4.frame.compress(bytes(data))
            else:
                name, compressed = "", data
        except Exception as error:  # a ZstdError, say: reported as a failed write
            self.error = OSError(errno.EIO, f"compressing a chunk failed: {error}")
            return ("failed",)
        crc = zlib.crc32(data)
        return ("chunk", name, compressed, len(data), crc, start_time, end_time, indexes)

    def _write_loop(self) -> None:
        """Stage 2: write records in order (a write stalled by the disk, e.g. behind an
        fsync, does not stall the compression of the next chunks)."""
        while True:
            job = self._writes.get()
            try:
                if job is None:
                    return
                if self.error is None:
                    if job[0] == "raw":
                        self._write_raw(job[1], job[2])
                    elif job[0] == "chunk":
                        self._write_chunk(job)
            except OSError as error:
                self.error = error
            finally:
                if job is not None and job[0] == "chunk":
                    self.done += job[3]
                self._writes.task_done()

    def _write_raw(self, data: bytes, metadata_name: str | None) -> None:
        offset = self.position
        self._write(data)
        if metadata_name is not None:
            self._metadata_indexes.append(MetadataIndex(offset, len(data), metadata_name))

    def _write_chunk(self, job: tuple[Any, ...]) -> None:
        """A compressed chunk (from `_compressed`), then its message indexes."""
        _, name, compressed, size, crc, start_time, end_time, indexes = job
        encoded = name.encode()
        head = _CHUNK_HEAD.pack(
            Opcode.CHUNK,
            8 + 8 + 8 + 4 + 4 + len(encoded) + 8 + len(compressed),
            start_time,
            end_time,
            size,
            crc,
            len(encoded),
        )
        chunk_start = self.position
        self._write(head + encoded + struct.pack("<Q", len(compressed)))
        self._write(compressed)
        chunk_length = self.position - chunk_start
        index_start = self.position
        builder = RecordBuilder()
        offsets: dict[int, int] = {}
        for channel_id, records in indexes.items():
            offsets[channel_id] = index_start + builder.count
            MessageIndex(channel_id=channel_id, records=records).write(builder)
        index_data = bytes(builder.end())
        self._write(index_data)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start_time,
                message_end_time=end_time,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=len(index_data),
                compression=name,
                compressed_size=len(compressed),
                uncompressed_size=size,
            )
        )


_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, size, crc, name length


class SessionWriter:
    """An MCAP writer for microforce keys. Not thread-safe: one owner thread.

    Use as a context manager, or call `finish()`: an unfinished file has no footer.
    Any failure to write (a full disk, a vanished mount) raises `RecordingError`; the file is
    then cut back to its last `flush()` and ended with a footer, so what was flushed stays
    readable (`messages_lost` says how many messages were not).
    """

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        chunk_size: int = 1 << 20,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        self._safe: _SafeFile | None = None
        if isinstance(output, str | Path):
            self.path: Path | None = Path(output)
            try:
                self._safe = _SafeFile(self.path)
            except OSError as error:
                raise RecordingError(f"cannot write {output}: {error.strerror}") from error
            self._file: IO[bytes] | _SafeFile = self._safe
        else:
            self.path = None
            self._file = output
        self._writer = _ChunkPipeline(self._file, chunk_size=chunk_size, compression=compression)
        self._channels: dict[str, int] = {}
        self.messages_written = 0
        self.bytes_written = 0
        self.messages_flushed = 0
        self.messages_lost = 0
        self._good_offset = 0
        self._finished = False
        self._failed: RecordingError | None = None
        with self._guard():
            self._writer.start(profile="", library="microforce")
            self._frame_schema = self._writer.register_schema(
                FRAME_SCHEMA_NAME, FRAME_SCHEMA_ENCODING, (wire.__doc__ or "").encode("utf-8")
            )
            self._status_schema = self._writer.register_schema(
                STATUS_SCHEMA_NAME, "jsonschema", json.dumps({"type": "object"}).encode("utf-8")
            )
            self._writer.flush()  # the header is on disk (the schemas wait for a message)
        self._good_offset = self._writer.position

    @contextmanager
    def _guard(self) -> Iterator[None]:
        """Turn an OSError from a write into one RecordingError, keeping the file readable."""
        if self._failed is not None:
            raise self._failed
        try:
            yield
        except OSError as error:
            self._failed = self._fail(error)
            raise self._failed from error

    def _fail(self, error: OSError) -> RecordingError:
        name = self.path if self.path is not None else "the output"
        reason = error.strerror or str(error)
        self.messages_lost = self.messages_written - self.messages_flushed
        self._finished = True
        self._writer.close()  # nothing is written behind our back from here on
        if self._safe is None:
            return RecordingError(f"cannot write {name}: {reason}")
        try:
            self._safe.cut(self._good_offset, _footer_only_tail())
            kept = (
                f"the file keeps the {self.messages_flushed} messages written up to the last "
                f"flush ({self.messages_lost} lost) and stays readable"
            )
        except OSError as second:
            kept = (
                f"could not end the file either ({second.strerror}); "
                f"`microforce recover` salvages its first {self.messages_flushed} messages"
            )
        finally:
            self._safe.close()
        return RecordingError(f"cannot write {name}: {reason}; {kept}")

    @property
    def bytes_on_disk(self) -> int:
        """Bytes handed to the file so far (the open chunk and the chunks still being
        compressed or written are not counted: see `bytes_in_flight`)."""
        return self._writer.position

    @property
    def bytes_in_flight(self) -> int:
        """Uncompressed bytes of the chunks handed over but not yet written (an upper bound of
        what they will add to `bytes_on_disk`)."""
        return self._writer.submitted - self._writer.done

    def settle(self) -> None:
        """Wait until every closed chunk is written (`bytes_on_disk` is then exact)."""
        with self._guard():
            self._writer.drain()

    def channel(self, key: str, encoding: str = FRAME_ENCODING) -> int:
        channel_id = self._channels.get(key)
        if channel_id is None:
            schema = self._frame_schema if encoding == FRAME_ENCODING else self._status_schema
            with self._guard():
                channel_id = self._writer.register_channel(key, encoding, schema, {"key": key})
            self._channels[key] = channel_id
        return channel_id

    def write_frame(self, key: str, payload: bytes, *, log_time_ns: int, frame: Frame) -> None:
        """Store one frame's bytes unchanged on the key's channel."""
        self.write_raw(
            key,
            FRAME_ENCODING,
            payload,
            log_time_ns=log_time_ns,
            publish_time_ns=frame.t0_ns,
            sequence=frame.seq,
        )

    def write_json(self, key: str, payload: bytes, *, log_time_ns: int) -> None:
        """Store a JSON message (status) with publish_time = log_time."""
        self.write_raw(
            key, STATUS_ENCODING, payload, log_time_ns=log_time_ns, publish_time_ns=log_time_ns
        )

    def write_raw(
        self,
        key: str,
        encoding: str,
        payload: bytes,
        *,
        log_time_ns: int,
        publish_time_ns: int,
        sequence: int = 0,
    ) -> None:
        """Store a message as given (replay and recover keep the original times)."""
        channel_id = self.channel(key, encoding)
        with self._guard():
            self._writer.add_message(
                channel_id,
                log_time=log_time_ns,
                data=payload,
                publish_time=publish_time_ns,
                sequence=sequence & 0xFFFFFFFF,
            )
        self.messages_written += 1
        self.bytes_written += len(payload)

    def write_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; non-string values are stored as JSON text."""
        with self._guard():
            self._writer.add_metadata(
                name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}
            )

    def write_model(self, sensor: str, model_json: str) -> None:
        self.write_metadata(MODEL_METADATA_PREFIX + sensor, {"json": model_json})

    def flush(self, *, sync: bool = False) -> None:
        """Close the open chunk and hand it to the OS (bounds what a crash can lose);
        with `sync`, also have it fsynced, on a helper thread (bounds what a power cut can
        lose without stalling the caller)."""
        with self._guard():
            self._writer.flush()
            if sync and self._safe is not None:
                self._safe.sync_soon()
        self._good_offset = self._writer.position
        self.messages_flushed = self.messages_written

    def finish(self) -> None:
        """Write the summary and footer, and close the file if we opened it."""
        if self._finished:
            return
        with self._guard():
            self._writer.finish()
            if self._safe is not None:
                self._safe.sync()
        self._finished = True
        self.messages_flushed = self.messages_written
        if self._safe is not None:
            self._safe.close()
        else:
            self._file.flush()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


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
    """A channel must carry frames (with the frame schema) or JSON status."""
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
            reader = make_reader(handle)
            summary = reader.get_summary()
            if summary is not None:
                for channel in summary.channels.values():
                    _check_encoding(
                        path, channel.topic, channel.message_encoding, _schema_of(summary, channel)
                    )
            for schema, channel, message in reader.iter_messages(
                topics=wanted, start_time=start_time_ns, end_time=end_time_ns
            ):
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
        except (McapError, EOFError, ValueError, OSError, struct.error) as error:
            raise _unreadable(path, error) from error


@dataclass(frozen=True)
class RecordingInfo:
    """A finished recording's channels (key -> message encoding), message counts per key
    and log-time span, from its summary (or, without one, by reading it)."""

    encodings: dict[str, str]
    counts: dict[str, int]
    start_log_ns: int | None
    end_log_ns: int | None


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
        except (McapError, EOFError, ValueError, OSError, struct.error) as error:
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


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every metadata record of a finished recording, by name (a later record of the same
    name, e.g. a model re-read after a restart, replaces an earlier one)."""
    with _open(path) as handle:
        try:
            if not _has_footer(handle):
                raise RecordingError(
                    f"{path}: truncated (no footer: its writer died?); try `microforce recover`"
                )
            reader = make_reader(handle)
            return {record.name: dict(record.metadata) for record in reader.iter_metadata()}
        except RecordingError:
            raise
        except (McapError, EOFError, ValueError, OSError, struct.error) as error:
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
    except (McapError, EOFError, ValueError, struct.error) as error:
        raise RecordingError(f"stopped at a damaged record: {error}") from error
