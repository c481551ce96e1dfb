"""Writing and reading microforce sessions as MCAP files.

Layout of a recording (docs/recording-format.md):
- one channel per Zenoh key (topic = the key, e.g. ``microforce/s1/adc``), message encoding
  ``microforce.frame.v1`` for frames (payload = the frame bytes, unchanged) or ``json`` for
  status messages;
- one schema record per encoding: ``microforce.frame.v1`` carries the byte layout table;
- publish_time = acquisition time of the frame's first sample, log_time = receive time,
  sequence = frame seq (low 32 bits);
- zstd chunks; metadata records ``microforce.run`` (configuration, host, versions) and
  ``microforce.model.<sensor>`` (the model in use, as JSON under the key ``json``).

Reading::

    from record.mcapio import read_messages, read_metadata
    for message in read_messages("session.mcap", keys=["microforce/s1/force"]):
        frame = message.frame()          # a bus.Frame
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from bus import frame as wire
from bus.errors import FrameError, RecordingError
from bus.frame import Frame, decode_frame

FRAME_ENCODING = wire.ENCODING
STATUS_ENCODING = "json"
FRAME_SCHEMA_NAME = "microforce.frame.v1"
FRAME_SCHEMA_ENCODING = "x-microforce-layout"  # text: the byte layout (bus/frame.py docstring)
STATUS_SCHEMA_NAME = "microforce.status.v1"
RUN_METADATA = "microforce.run"
MODEL_METADATA_PREFIX = "microforce.model."
KNOWN_ENCODINGS = (FRAME_ENCODING, STATUS_ENCODING)


class SessionWriter:
    """An MCAP writer for microforce keys. Not thread-safe: one owner thread.

    Use as a context manager, or call `finish()`: an unfinished file has no footer.
    """

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        chunk_size: int = 1 << 20,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        if isinstance(output, str | Path):
            self.path: Path | None = Path(output)
            try:
                self._file: IO[bytes] = open(output, "wb")  # noqa: SIM115 - closed in finish()
            except OSError as error:
                raise RecordingError(f"cannot write {output}: {error.strerror}") from error
            self._owns_file = True
        else:
            self.path = None
            self._file = output
            self._owns_file = False
        self._writer = Writer(
            self._file, chunk_size=chunk_size, compression=compression, enable_data_crcs=True
        )
        self._writer.start(profile="", library="microforce")
        self._frame_schema = self._writer.register_schema(
            FRAME_SCHEMA_NAME, FRAME_SCHEMA_ENCODING, (wire.__doc__ or "").encode("utf-8")
        )
        self._status_schema = self._writer.register_schema(
            STATUS_SCHEMA_NAME, "jsonschema", json.dumps({"type": "object"}).encode("utf-8")
        )
        self._channels: dict[str, int] = {}
        self.messages_written = 0
        self.bytes_written = 0
        self._finished = False

    def channel(self, key: str, encoding: str = FRAME_ENCODING) -> int:
        channel_id = self._channels.get(key)
        if channel_id is None:
            schema = self._frame_schema if encoding == FRAME_ENCODING else self._status_schema
            channel_id = self._writer.register_channel(key, encoding, schema, {"key": key})
            self._channels[key] = channel_id
        return channel_id

    def write_frame(self, key: str, payload: bytes, *, log_time_ns: int, frame: Frame) -> None:
        """Store one frame's bytes unchanged on the key's channel."""
        self._writer.add_message(
            self.channel(key, FRAME_ENCODING),
            log_time=log_time_ns,
            data=payload,
            publish_time=frame.t0_ns,
            sequence=frame.seq & 0xFFFFFFFF,
        )
        self.messages_written += 1
        self.bytes_written += len(payload)

    def write_json(self, key: str, payload: bytes, *, log_time_ns: int) -> None:
        """Store a JSON message (status) with publish_time = log_time."""
        self._writer.add_message(
            self.channel(key, STATUS_ENCODING),
            log_time=log_time_ns,
            data=payload,
            publish_time=log_time_ns,
        )
        self.messages_written += 1
        self.bytes_written += len(payload)

    def write_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; non-string values are stored as JSON text."""
        self._writer.add_metadata(
            name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}
        )

    def write_model(self, sensor: str, model_json: str) -> None:
        self.write_metadata(MODEL_METADATA_PREFIX + sensor, {"json": model_json})

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (bounds what a crash can lose)."""
        if hasattr(self._writer, "_finalize_chunk"):
            self._writer._finalize_chunk()  # mcap's flush point for the open chunk
        self._file.flush()

    def finish(self) -> None:
        """Write the summary and footer, and close the file if we opened it."""
        if self._finished:
            return
        self._finished = True
        try:
            self._writer.finish()
            self._file.flush()
        finally:
            if self._owns_file:
                self._file.close()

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
    if head != b"\x89MCAP0\r\n":
        handle.close()
        raise RecordingError(f"{path}: not an MCAP file (bad magic)")
    return handle


def read_messages(
    path: str | Path,
    *,
    keys: Iterable[str] | None = None,
    frames_only: bool = False,
) -> Iterator[RecordedMessage]:
    """Every message of a finished recording, in log-time order.

    Raises RecordingError for a file that is not MCAP, is truncated (no footer: run
    `microforce recover`), or holds a channel of an unknown encoding.
    """
    wanted = None if keys is None else set(keys)
    with _open(path) as handle:
        try:
            reader = make_reader(handle)
            summary = reader.get_summary()
            if summary is None:
                raise RecordingError(f"{path}: truncated (no summary); try `microforce recover`")
            for channel in summary.channels.values():
                if channel.message_encoding not in KNOWN_ENCODINGS:
                    raise RecordingError(
                        f"{path}: channel {channel.topic!r} has unknown encoding "
                        f"{channel.message_encoding!r} (not a microforce recording?)"
                    )
            for _schema, channel, message in reader.iter_messages(topics=wanted):
                encoding = channel.message_encoding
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
        except (McapError, EOFError, ValueError, OSError) as error:
            if isinstance(error, RecordingError):
                raise
            text = " ".join(str(error).split()) or type(error).__name__
            raise RecordingError(
                f"{path}: unreadable or truncated MCAP ({text}); try `microforce recover`"
            ) from error


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every metadata record of a finished recording, by name."""
    with _open(path) as handle:
        try:
            reader = make_reader(handle)
            return {record.name: dict(record.metadata) for record in reader.iter_metadata()}
        except (McapError, EOFError, ValueError, OSError) as error:
            text = " ".join(str(error).split()) or type(error).__name__
            raise RecordingError(f"{path}: unreadable or truncated MCAP ({text})") from error


def stream_messages(handle: IO[bytes]) -> Iterator[tuple[Any, Any]]:
    """(channel, message) of every complete record of a possibly broken file, in file order.

    For `recover`: no footer or index needed; stops quietly at the first incomplete record.
    """
    reader = NonSeekingReader(handle, validate_crcs=True)
    try:
        for _schema, channel, message in reader.iter_messages():
            yield channel, message
    except (McapError, EOFError, ValueError) as error:
        raise RecordingError(f"stopped at a damaged record: {error}") from error
