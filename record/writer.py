"""Writing a microforce session as an MCAP file (the layout: `microforce.record.layout`).

A file whose disk filled up is cut back to its last flush and given a footer without a
summary: every message up to that flush stays readable here and by any MCAP reader.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType

from microforce.bus import frame as wire
from microforce.bus.errors import OutputError
from microforce.bus.frame import Frame
from microforce.record.chunks import ChunkWriter, SafeFile, footer_only_tail
from microforce.record.layout import (
    FRAME_ENCODING,
    FRAME_SCHEMA_ENCODING,
    FRAME_SCHEMA_NAME,
    MODEL_METADATA_PREFIX,
    STATUS_ENCODING,
    STATUS_SCHEMA_NAME,
)


class SessionWriter:
    """An MCAP writer for microforce keys. Not thread-safe: one owner thread.

    Use as a context manager, or call `finish()`: an unfinished file has no footer.
    Any failure to write (a full disk, a vanished mount) raises `OutputError`; the file is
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
        self._safe: SafeFile | None = None
        if isinstance(output, str | Path):
            self.path: Path | None = Path(output)
            try:
                self._safe = SafeFile(self.path)
            except OSError as error:
                raise OutputError(f"cannot write {output}: {error.strerror}") from error
            self._file: IO[bytes] | SafeFile = self._safe
        else:
            self.path = None
            self._file = output
        self._writer = ChunkWriter(self._file, chunk_size=chunk_size, compression=compression)
        self._channels: dict[str, int] = {}
        self.messages_written = 0
        self.bytes_written = 0
        self.messages_flushed = 0
        self.messages_lost = 0
        self._good_offset = 0
        self._finished = False
        self._failed: OutputError | None = None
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
        """Turn an OSError from a write into one OutputError, keeping the file readable."""
        if self._failed is not None:
            raise self._failed
        try:
            yield
        except OSError as error:
            self._failed = self._fail(error)
            raise self._failed from error

    def _fail(self, error: OSError) -> OutputError:
        name = self.path if self.path is not None else "the output"
        reason = error.strerror or str(error)
        self.messages_lost = self.messages_written - self.messages_flushed
        self._finished = True
        self._writer.close()  # nothing is written behind our back from here on
        if self._safe is None:
            return OutputError(f"cannot write {name}: {reason}")
        try:
            self._safe.cut(self._good_offset, footer_only_tail())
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
        return OutputError(f"cannot write {name}: {reason}; {kept}")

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

    def write_message(
        self, channel_id: int, payload: bytes, log_time_ns: int, publish_time_ns: int, seq: int
    ) -> None:
        """Store one message on a channel from `channel` (the recorder's per-frame path:
        positional and without a context manager, as it runs tens of thousands of times a
        second). Times must fit MCAP's u64 fields: the caller's intake checked them."""
        if self._failed is not None:
            raise self._failed
        try:
            self._writer.add_message(
                channel_id, log_time_ns, payload, publish_time_ns, seq & 0xFFFFFFFF
            )
        except OSError as error:
            self._failed = self._fail(error)
            raise self._failed from error
        self.messages_written += 1
        self.bytes_written += len(payload)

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
