"""The chunk writer under `microforce.record.writer.SessionWriter`: MCAP records laid out
exactly as mcap's `Writer` lays them, with chunks compressed and written on helper threads,
into an unbuffered file that knows how much of it is on disk (`SafeFile`)."""

from __future__ import annotations

import contextlib
import errno
import os
import queue
import struct
import tempfile
import threading
import zlib
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import lz4.frame  # type: ignore[import-untyped]  # lz4 ships no type information
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import CompressionType

from microforce.record.layout import MCAP_MAGIC, ZSTD_LEVEL

PAGE = 4096


class SafeFile:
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


def footer_only_tail() -> bytes:
    """DataEnd + Footer (no summary) + magic: ends a file cut back to a record boundary."""
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return bytes(builder.end()) + MCAP_MAGIC


class ChunkWriter:
    """An MCAP writer laid out exactly as mcap's `Writer` lays files out (the same records in
    the same order: header, schemas and channels inside the first chunk that follows their
    registration, each chunk followed by its message indexes, metadata written as it comes,
    then data end with the data CRC, the summary with its offsets, and the footer), but
    whose chunks are compressed and CRC-checked on one helper thread and written on another.

    Why: compressing and writing chunks would be most of the recorder's main thread; zstd,
    zlib.crc32 and os.write release the GIL, so on helper threads they overlap the receiving
    and validating of the next messages. The writes have their own thread because a write can
    stall for hundreds of ms behind the once-a-second fsync, which must not stall
    compression. The owner thread only appends each message record to a bytearray
    (`add_message`: one header pack, two copies).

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
        # The chunk index records, serialised as each chunk is written (~0.4 KB a chunk with
        # 32 channels; ChunkIndex objects with their offset dicts cost ten times that: a
        # 10-minute soak's recorder grew 50 % on them) and spooled to an unnamed temporary
        # file past 1 MB: the summary needs every one at the end, but nothing of them need
        # stay in memory meanwhile, however long the file.
        self._chunk_index_spool = tempfile.SpooledTemporaryFile(max_size=1 << 20)  # noqa: SIM115
        self._chunk_count = 0
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: defaultdict[int, int] = defaultdict(int)
        self._message_count = 0
        self._message_start = 0
        self._message_end = 0
        self._metadata_count = 0
        self._chunks_closed = 0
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
        # Preallocated (a chunk rarely outgrows it by more than one message): appending 4 KB
        # messages to a growing bytearray reallocated and copied it every few messages
        # (bytearray grows by 1/8), which cost more than the rest of `add_message`.
        self._buf = bytearray(self._chunk_size + _SLACK)
        self._used = 0  # bytes of `_buf` that hold records
        self._indexes: dict[int, list[tuple[int, int]]] = {}
        self._chunk_start = _NO_TIME  # min/max of log times (set by the first message)
        self._chunk_end = -1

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
        self._append(builder.end())
        if self._used > self._chunk_size:
            self._finalize_chunk()

    def _append(self, data: bytes | bytearray | memoryview) -> None:
        start = self._used
        end = start + len(data)
        if end > len(self._buf):
            self._buf.extend(bytes(end - len(self._buf)))
        self._buf[start:end] = data
        self._used = end

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        # The recorder's per-frame path: only the chunk's own bookkeeping here; the file's
        # counts and time span are folded in once per chunk (`_finalize_chunk`).
        if self.error is not None:
            raise self.error
        if log_time < self._chunk_start:  # noqa: PLR1730 - a compare costs less than min()
            self._chunk_start = log_time
        if log_time > self._chunk_end:  # noqa: PLR1730 - likewise
            self._chunk_end = log_time
        index = self._indexes.get(channel_id)
        if index is None:
            index = self._indexes[channel_id] = []
        start = self._used
        index.append((log_time, start))
        size = len(data)
        end = start + 31 + size
        buf = self._buf
        if end > len(buf):
            buf.extend(bytes(end - len(buf)))
        # The record header packed in place and the payload copied in place: no temporaries.
        self._MESSAGE.pack_into(
            buf, start, _MESSAGE_OPCODE, 22 + size, channel_id, sequence, log_time, publish_time
        )
        buf[start + 31 : end] = data
        self._used = end
        if end > self._chunk_size:
            self._finalize_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._metadata_count += 1
        builder = RecordBuilder()
        Metadata(name=name, metadata=data).write(builder)
        self._submit(("raw", bytes(builder.end()), name))

    def _finalize_chunk(self) -> None:
        if not self._indexes:
            return  # as mcap's Writer: a chunk without messages is not written (yet)
        for channel_id, index in self._indexes.items():
            self._channel_counts[channel_id] += len(index)
            self._message_count += len(index)
        if self._chunk_start < self._message_start or self._chunks_closed == 0:
            self._message_start = self._chunk_start
        self._message_end = max(self._message_end, self._chunk_end)
        self._chunks_closed += 1
        records = memoryview(self._buf)[: self._used]  # the buffer is not reused: no copy
        job = ("chunk", records, self._chunk_start, self._chunk_end, self._indexes)
        self.submitted += self._used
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
            chunk_count=self._chunk_count,
            message_count=self._message_count,
            metadata_count=self._metadata_count,
            message_start_time=self._message_start,
            message_end_time=self._message_end,
            schema_count=len(self._schemas),
        )
        group(Opcode.STATISTICS, [statistics])
        start = summary.count
        self._chunk_index_spool.seek(0)
        summary.write(self._chunk_index_spool.read())
        self._chunk_index_spool.close()
        offsets.append(
            SummaryOffset(Opcode.CHUNK_INDEX, summary_start + start, summary.count - start)
        )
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
        data: memoryview,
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
        # The message indexes and the chunk index packed with struct directly (as
        # `MessageIndex.write` and `ChunkIndex.write` lay them out): mcap's RecordBuilder
        # makes one pack and one write per field, ~10 µs of GIL-holding Python per channel
        # per chunk on this thread, as much as the main thread's whole work per message.
        index_start = self.position
        parts: list[bytes] = []
        offsets: list[int] = []
        at = index_start
        for channel_id, records in indexes.items():
            n = len(records)
            if n == 1:
                part = _INDEX_OF_ONE.pack(_INDEX_OPCODE, 22, channel_id, 16, *records[0])
            else:
                flat = [value for record in records for value in record]
                part = _INDEX_HEAD.pack(_INDEX_OPCODE, 6 + 16 * n, channel_id, 16 * n)
                part += struct.pack(f"<{2 * n}Q", *flat)
            offsets += (channel_id, at)
            at += len(part)
            parts.append(part)
        index_data = b"".join(parts)
        self._write(index_data)
        count = len(indexes)
        encoded_offsets = struct.pack("<" + "HQ" * count, *offsets)
        body = (
            _CHUNK_INDEX_HEAD.pack(start_time, end_time, chunk_start, chunk_length, 10 * count)
            + encoded_offsets
            + struct.pack("<QI", len(index_data), len(encoded))
            + encoded
            + struct.pack("<QQ", len(compressed), size)
        )
        self._chunk_index_spool.write(struct.pack("<BQ", _CHUNK_INDEX_OPCODE, len(body)) + body)
        self._chunk_count += 1


_NO_TIME = 1 << 64  # above every u64 log time
_MESSAGE_OPCODE = int(Opcode.MESSAGE)
_INDEX_OPCODE = int(Opcode.MESSAGE_INDEX)
_CHUNK_INDEX_OPCODE = int(Opcode.CHUNK_INDEX)
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, records' byte length
_INDEX_OF_ONE = struct.Struct("<BQHIQQ")  # the same with its one (log time, offset) record
# start, end, chunk offset, chunk length, offsets' byte length (then the offsets)
_CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")
_SLACK = 64 << 10  # room past the chunk size for the message that ends a chunk
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, size, crc, name length
