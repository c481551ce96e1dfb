"""Frames as Foxglove messages: one protobuf message per sample, stamped with its
acquisition time, its schema a protobuf FileDescriptorSet (what Foxglove, the mcap CLI and
every MCAP protobuf reader decode from the schema record alone).

The message of stream ``<name>`` (adc, truth, deflection, force, or a stream of another key)
is ``microforce.foxglove.<Name>Sample``::

    message ForceSample {
      int64  t_ns      = 1;  // acquisition time of this sample, ns since the Unix epoch
      uint64 frame_seq = 2;  // the frame it came from
      double force_n   = 3;  // one double per channel, in the frame's order, named as
      double sigma_n   = 4;  //   in the frame (a '-' becomes '_')
    }

A message's log_time (MCAP) or timestamp (WebSocket) is ``t_ns`` too, so Foxglove's timeline
is the acquisition timeline. The descriptors are built with Google's protobuf library
(`descriptor_pb2`), and the messages encoded by it: nothing here writes protobuf by hand.

`Decimator` keeps every Nth sample of a stream, a real sample with its own time (no
averaging), for views that do not need 25 kHz.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from microforce.bus import keys as keyspace
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.frame import Frame

PACKAGE = "microforce.foxglove"
SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"
STATUS_JSON_SCHEMA = {"type": "object", "title": "microforce.status.v1"}
_FIELD = descriptor_pb2.FieldDescriptorProto


def field_name(channel: str) -> str:
    """A channel name as a protobuf field name (letters, digits, '_'; not starting with a
    digit)."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", channel)
    return f"c_{name}" if name[:1].isdigit() else name


def message_name(key: str) -> str:
    """``ForceSample`` for ``microforce/s1/force``; another key's last chunk otherwise."""
    try:
        stream = keyspace.parse_key(key).kind
    except ConfigError:
        stream = key.rstrip("/").rsplit("/", 1)[-1]
    parts = [p for p in re.split(r"[^A-Za-z0-9]", stream) if p]
    name = "".join(p[:1].upper() + p[1:] for p in parts) or "Stream"
    if name[:1].isdigit():
        name = "S" + name
    return f"{name}Sample"


@dataclass(frozen=True)
class SampleSchema:
    """The protobuf message of one stream: its name, schema bytes and message class."""

    name: str  # the full name, e.g. microforce.foxglove.ForceSample
    channels: tuple[str, ...]
    fields: tuple[str, ...]
    data: bytes  # a serialised FileDescriptorSet: the MCAP schema record's data
    message_class: Any

    def encode(self, t_ns: int, frame_seq: int, values: Sequence[float]) -> bytes:
        message = self.message_class(t_ns=t_ns, frame_seq=frame_seq)
        for name, value in zip(self.fields, values, strict=True):
            setattr(message, name, value)
        data: bytes = message.SerializeToString()
        return data


def sample_schema(key: str, channels: Sequence[str]) -> SampleSchema:
    """The message for the frames of `key`, whose channels are `channels`."""
    fields = tuple(field_name(c) for c in channels)
    if len(set(fields)) != len(fields) or {"t_ns", "frame_seq"} & set(fields):
        raise RecordingError(f"{key}: channels {list(channels)} cannot be protobuf fields")
    short = message_name(key)
    proto = descriptor_pb2.FileDescriptorProto(
        name=f"microforce/foxglove/{short}.proto", package=PACKAGE, syntax="proto3"
    )
    message = proto.message_type.add(name=short)
    message.field.add(name="t_ns", number=1, type=_FIELD.TYPE_INT64, label=_FIELD.LABEL_OPTIONAL)
    message.field.add(
        name="frame_seq", number=2, type=_FIELD.TYPE_UINT64, label=_FIELD.LABEL_OPTIONAL
    )
    for number, name in enumerate(fields, start=3):
        message.field.add(
            name=name, number=number, type=_FIELD.TYPE_DOUBLE, label=_FIELD.LABEL_OPTIONAL
        )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(proto)
    full = f"{PACKAGE}.{short}"
    message_class = message_factory.GetMessageClass(pool.FindMessageTypeByName(full))
    data = descriptor_pb2.FileDescriptorSet(file=[proto]).SerializeToString()
    return SampleSchema(full, tuple(channels), fields, data, message_class)


def decimation_for(period_ns: int, max_rate_hz: float) -> int:
    """Keep one sample in N so that at most `max_rate_hz` remain (0: every sample)."""
    if max_rate_hz <= 0:
        return 1
    rate_hz = 1e9 / period_ns
    return max(1, math.ceil(rate_hz / max_rate_hz - 1e-9))


class Decimator:
    """Picks every `every`-th sample of a stream, counting across frames."""

    def __init__(self, every: int) -> None:
        if every < 1:
            raise ValueError("every must be >= 1")
        self.every = every
        self._offset = 0  # index in the next frame of the next sample to keep

    def indices(self, n_samples: int) -> range:
        picked = range(self._offset, n_samples, self.every)
        self._offset = (self._offset - n_samples) % self.every
        return picked


def frame_messages(
    schema: SampleSchema, frame: Frame, decimator: Decimator
) -> Iterator[tuple[int, bytes]]:
    """(acquisition time in ns, encoded message) of every kept sample of `frame`."""
    names = tuple(frame.channels)
    if names != schema.channels:
        raise RecordingError(
            f"channels changed from {list(schema.channels)} to {list(names)} at seq {frame.seq}"
        )
    picked = decimator.indices(frame.n_samples)
    if not picked:
        return
    columns = [frame.channels[n][picked.start : picked.stop : picked.step].tolist() for n in names]
    t0, period, seq = frame.t0_ns, frame.period_ns, frame.seq
    for row, index in enumerate(picked):
        t_ns = t0 + index * period
        yield t_ns, schema.encode(t_ns, seq, [column[row] for column in columns])
