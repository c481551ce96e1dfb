"""`microforce export FILE.mcap -o OUT.mcap --format foxglove`: a recording as Foxglove
plots it.

An offline conversion (the live recorder is not touched and not slowed): every frame
stream becomes one channel of the same topic (the key) carrying one protobuf message per
sample (`record.foxglove_messages`: ``t_ns``, ``frame_seq`` and one double per channel,
e.g. ``force_n``, ``sigma_n``), each stamped with the sample's acquisition time as its
log_time and publish_time, so Foxglove's timeline is the acquisition timeline (the raw
recording's log_time is the receive time). Status and other JSON channels are copied as JSON,
at their recorded time. Every sample is kept unless ``--max-rate-hz`` asks for fewer: then
one sample in N (a real sample with its own time, not an average), N = ceil(rate /
max-rate-hz), per stream, stated in the ``microforce.export`` metadata record. The
recording's metadata (run, models, stats) is carried over.

Written with Foxglove's own SDK (foxglove-sdk: its MCAP writer, zstd chunks), the messages
encoded by Google's protobuf library. One streaming pass, bounded memory.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from microforce.bus.errors import OutputError, RecordingError
from microforce.bus.frame import Frame, decode_frame
from microforce.bus.progress import Progress
from microforce.record.foxglove_messages import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    STATUS_JSON_SCHEMA,
    Decimator,
    SampleSchema,
    decimation_for,
    frame_messages,
    sample_schema,
)
from microforce.record.reader import RecordedMessage, read_info, read_messages, read_metadata
from microforce.record.summary import Summary

log = logging.getLogger("microforce")
EXPORT_METADATA = "microforce.export"
COMPRESSION_THREADS = 0
"""zstd on the writing thread: an export shares the machine with the live pipeline."""


class FoxgloveChannels:
    """The Foxglove channels of one sink (an MCAP file or a WebSocket server), created as
    streams appear: a protobuf channel per frame stream, a JSON channel per other key."""

    def __init__(self, context: Any, *, max_rate_hz: float) -> None:
        self.context = context
        self.max_rate_hz = max_rate_hz
        self.schemas: dict[str, SampleSchema] = {}
        self.decimators: dict[str, Decimator] = {}
        self.channels: dict[str, Any] = {}
        self.samples: dict[str, int] = {}

    def frame_channel(self, key: str, channels: tuple[str, ...], period_ns: int) -> Any:
        channel = self.channels.get(key)
        if channel is None:
            import foxglove

            schema = self.schemas[key] = sample_schema(key, channels)
            every = decimation_for(period_ns, self.max_rate_hz)
            self.decimators[key] = Decimator(every)
            self.samples[key] = 0
            channel = self.channels[key] = foxglove.Channel(
                key,
                schema=foxglove.Schema(
                    name=schema.name, encoding=SCHEMA_ENCODING, data=schema.data
                ),
                message_encoding=MESSAGE_ENCODING,
                context=self.context,
                metadata={"key": key, "one_sample_in": str(every)},
            )
        return channel

    def json_channel(self, key: str) -> Any:
        channel = self.channels.get(key)
        if channel is None:
            import foxglove

            channel = self.channels[key] = foxglove.Channel(
                key,
                schema=foxglove.Schema(
                    name=str(STATUS_JSON_SCHEMA["title"]),
                    encoding="jsonschema",
                    data=json.dumps(STATUS_JSON_SCHEMA).encode(),
                ),
                message_encoding="json",
                context=self.context,
                metadata={"key": key},
            )
        return channel

    def log_frame(self, key: str, frame: Frame) -> int:
        """Log the kept samples of one frame; how many."""
        channel = self.frame_channel(key, tuple(frame.channels), frame.period_ns)
        kept = 0
        try:
            for t_ns, data in frame_messages(self.schemas[key], frame, self.decimators[key]):
                channel.log(data, log_time=t_ns)
                kept += 1
        except RecordingError as error:
            raise RecordingError(f"{key}: {error}") from error
        self.samples[key] += kept
        return kept

    def decimation(self) -> dict[str, int]:
        return {key: d.every for key, d in self.decimators.items()}


def export_foxglove(
    source: Path,
    output: Path,
    *,
    keys: tuple[str, ...] = (),
    max_rate_hz: float = 0.0,
    overwrite: bool = False,
    progress: bool = True,
) -> int:
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    info = read_info(source)
    wanted = list(keys) or None
    total = sum(n for k, n in info.counts.items() if wanted is None or k in wanted)
    metadata = read_metadata(source)
    context = foxglove.Context()
    channels = FoxgloveChannels(context, max_rate_hz=max_rate_hz)
    summary = Summary()
    options = MCAPWriteOptions(compression_threads=COMPRESSION_THREADS)
    try:
        writer = foxglove.open_mcap(
            output, allow_overwrite=overwrite, context=context, writer_options=options
        )
    except Exception as error:  # foxglove raises its own error types; one line for a user
        raise OutputError(f"cannot write {output}: {' '.join(str(error).split())}") from error
    with writer, Progress("export", total=total, unit="msg", enabled=progress) as shown:
        for name, record in metadata.items():
            writer.write_metadata(name, dict(record))
        for message in shown.track(read_messages(source, keys=wanted)):
            _log(channels, message)
            summary.add(message)
        if not summary.streams:
            raise RecordingError(f"{source}: no frame streams to export")
        writer.write_metadata(
            EXPORT_METADATA,
            {
                "format": "foxglove",
                "source": str(source),
                "max_rate_hz": repr(max_rate_hz),
                "one_sample_in": json.dumps(channels.decimation()),
                "message": "one protobuf message per sample; log_time = acquisition time",
            },
        )
    for key, count in summary.streams.items():
        log.info(
            "%s: %d frames, %d samples, %d written (one in %d)",
            key,
            count.frames,
            count.samples,
            channels.samples[key],
            channels.decimators[key].every,
        )
    log.info("wrote %s", output)
    return 0


def _log(channels: FoxgloveChannels, message: RecordedMessage) -> None:
    if message.is_frame:
        try:
            channels.log_frame(message.key, decode_frame(message.payload))
        except RecordingError:
            raise
        except ValueError as error:  # FrameError: the recorder stored only valid frames
            raise RecordingError(f"{message.key}: {error}") from error
        return
    channels.json_channel(message.key).log(message.payload, log_time=message.publish_time_ns)
