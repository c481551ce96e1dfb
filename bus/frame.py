"""The frame: a block of consecutive samples of one stream, and its binary codec.

Wire format ``microforce.frame.v1`` (all integers little-endian; documented byte by byte in
docs/frame-format.md so that a C, Rust or JS client can follow it)::

    offset size  field
    0      4     magic  b"MFRM"
    4      1     version (1)
    5      1     n_channels (1..32)
    6      2     flags (u16, FLAG_* below)
    8      8     seq (u64): frame sequence number, consecutive per stream
    16     8     t0_ns (i64): acquisition time of the first sample, ns since the Unix epoch
    24     8     period_ns (i64, > 0): sample period
    32     4     n_samples (u32, 1..MAX_SAMPLES)
    36     2     header_len (u16): offset of the sample data, a multiple of 8
    38     1     sensor_len (u8, 1..64)
    39     1     reserved (0)
    40     ...   sensor id (ASCII), then per channel: name_len (u8) + name (ASCII),
                 then zero padding up to header_len
    header_len   n_channels blocks of n_samples float64 (IEEE 754, little-endian),
                 one block per channel in header order

The payload's length must be exactly header_len + 8 * n_channels * n_samples.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import FrameError

ENCODING = "microforce.frame.v1"
"""Versioned encoding string: the Zenoh encoding schema and the MCAP message encoding."""

MAGIC = b"MFRM"
VERSION = 1
MAX_CHANNELS = 32
MAX_SAMPLES = 1 << 20
MAX_NAME_LEN = 64
FIXED_HEADER = struct.Struct("<4sBBHQqqIHBB")
assert FIXED_HEADER.size == 40
VARYING = struct.Struct("<HQq")
"""flags, seq and t0_ns: the header bytes 6..24, all that differs between consecutive frames
of a stream that keeps its shape."""

FLAG_CLIPPED = 0x0001
"""At least one sample of this frame sat on an ADC rail: the values there are not the signal."""
FLAG_REPLAYED = 0x0002
"""The frame was republished from a recording, not acquired live."""
FLAG_FORCE_STEP = 0x0004
"""A force frame: the estimator detected a step of the tip force whose onset lies in this
frame (or, when the frame holding the onset had already been published, before it: this is
the first force frame published after the detection)."""

NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
SENSOR_PATTERN = re.compile(r"[A-Za-z0-9-][A-Za-z0-9_-]{0,63}")
"""Sensor ids: letters, digits, '-', '_'; a leading '_' is reserved (see bus.keys)."""

FloatArray = npt.NDArray[np.float64]


def _check_name(kind: str, name: str, pattern: re.Pattern[str] = NAME_PATTERN) -> None:
    if not pattern.fullmatch(name):
        raise FrameError(f"frame: invalid {kind} {name!r} (letters, digits, '-', '_', 1-64)")


@dataclass(frozen=True, eq=False)
class Frame:
    """A block of `n_samples` consecutive samples of one stream of one sensor.

    `channels` maps each channel name (e.g. ``v_out_v``) to a 1-D float64 array; all have the
    same length. Sample i was acquired at ``t0_ns + i * period_ns``.
    """

    sensor: str
    seq: int
    t0_ns: int
    period_ns: int
    channels: Mapping[str, FloatArray]
    flags: int = 0
    n_samples: int = field(init=False)

    def __post_init__(self) -> None:
        _check_name("sensor id", self.sensor, SENSOR_PATTERN)
        if not 0 <= self.seq < 1 << 64:
            raise FrameError(f"frame: seq {self.seq} is outside 0..2^64-1")
        if not -(1 << 63) <= self.t0_ns < 1 << 63:
            raise FrameError(f"frame: t0_ns {self.t0_ns} does not fit in int64")
        if not 0 < self.period_ns < 1 << 63:
            raise FrameError(f"frame: period_ns must be positive, got {self.period_ns}")
        if not 0 <= self.flags < 1 << 16:
            raise FrameError(f"frame: flags {self.flags} do not fit in u16")
        if not 1 <= len(self.channels) <= MAX_CHANNELS:
            raise FrameError(f"frame: needs 1..{MAX_CHANNELS} channels, got {len(self.channels)}")
        arrays: dict[str, FloatArray] = {}
        n: int | None = None
        for name, values in self.channels.items():
            _check_name("channel name", name)
            array = np.asarray(values, dtype=np.float64)
            if array.ndim != 1:
                raise FrameError(f"frame: channel {name!r} must be 1-D, got shape {array.shape}")
            if n is None:
                n = array.shape[0]
            elif array.shape[0] != n:
                raise FrameError(
                    f"frame: channel {name!r} has {array.shape[0]} samples, others have {n}"
                )
            arrays[name] = array
        assert n is not None
        if not 1 <= n <= MAX_SAMPLES:
            raise FrameError(f"frame: needs 1..{MAX_SAMPLES} samples, got {n}")
        object.__setattr__(self, "channels", MappingProxyType(arrays))
        object.__setattr__(self, "n_samples", n)

    @property
    def duration_ns(self) -> int:
        """Time covered by the frame: n_samples periods."""
        return self.n_samples * self.period_ns

    def t_ns(self) -> npt.NDArray[np.int64]:
        """Acquisition time of every sample, int64 ns since the Unix epoch."""
        return self.t0_ns + np.arange(self.n_samples, dtype=np.int64) * self.period_ns

    def __repr__(self) -> str:
        names = ",".join(self.channels)
        return (
            f"Frame(sensor={self.sensor!r}, seq={self.seq}, t0_ns={self.t0_ns}, "
            f"period_ns={self.period_ns}, n_samples={self.n_samples}, channels=[{names}], "
            f"flags={self.flags:#x})"
        )


def trusted_frame(
    *,
    sensor: str,
    seq: int,
    t0_ns: int,
    period_ns: int,
    channels: dict[str, FloatArray],
    n_samples: int,
    flags: int = 0,
) -> Frame:
    """A Frame built without `Frame`'s checks, for code whose fields are valid by
    construction: a decoder that has checked the header, a producer of 1-D float64 arrays
    of `n_samples` under fixed names for an id it validated once. At 25 kHz in frames of 5
    samples the checks were a third of a frame's path. tests/unit/test_frame.py checks the
    result equals a checked Frame."""
    frame = _new(Frame)
    # Its fields in one update of its __dict__ (a frozen dataclass's own setattr is refused;
    # seven object.__setattr__ calls took twice as long).
    frame.__dict__.update(
        sensor=sensor,
        seq=seq,
        t0_ns=t0_ns,
        period_ns=period_ns,
        channels=MappingProxyType(channels),
        flags=flags,
        n_samples=n_samples,
    )
    return frame


_new = object.__new__


def header_length(sensor: str, channel_names: list[str]) -> int:
    """Bytes before the sample data for these names, padded to a multiple of 8."""
    raw = FIXED_HEADER.size + len(sensor) + sum(1 + len(name) for name in channel_names)
    return (raw + 7) // 8 * 8


_NAMES_CACHE_SIZE = 1024
"""Distinct (sensor, channel names) kept by the codec's caches (a fleet's streams)."""
_names_part: dict[tuple[str, tuple[str, ...]], tuple[int, bytes]] = {}


def _encoded_names(sensor: str, names: tuple[str, ...]) -> tuple[int, bytes]:
    """(header_len, the header's bytes after the fixed part, padding included)."""
    found = _names_part.get((sensor, names))
    if found is None:
        header_len = header_length(sensor, list(names))
        if header_len > 0xFFFF:  # pragma: no cover - impossible with the name limits above
            raise FrameError("frame: header too long")
        raw = sensor.encode("ascii") + b"".join(
            bytes([len(name)]) + name.encode("ascii") for name in names
        )
        found = (header_len, raw + bytes(header_len - FIXED_HEADER.size - len(raw)))
        if len(_names_part) >= _NAMES_CACHE_SIZE:
            _names_part.clear()
        _names_part[(sensor, names)] = found
    return found


_F8 = np.dtype("<f8")
_shapes: dict[tuple[str, tuple[str, ...], int, int], tuple[bytes, bytes]] = {}
"""Per stream shape (sensor, names, period, length): the header bytes around flags, seq and
t0 (0..6 and 24..header_len), the same for every frame of that shape."""


def encode_frame(frame: Frame) -> bytes:
    """Serialise a frame to the ``microforce.frame.v1`` wire format.

    The header is built once per stream shape (`_shapes`): a frame costs the pack of its
    flags, seq and t0 and one join of its channels' bytes (half of packing the whole header
    and copying the samples into a fresh array, which the live path paid per frame)."""
    channels = frame.channels
    names = tuple(channels)
    key = (frame.sensor, names, frame.period_ns, frame.n_samples)
    parts = _shapes.get(key)
    if parts is None:
        header_len, names_part = _encoded_names(frame.sensor, names)
        fixed = FIXED_HEADER.pack(
            MAGIC,
            VERSION,
            len(names),
            0,
            0,
            0,
            frame.period_ns,
            frame.n_samples,
            header_len,
            len(frame.sensor),
            0,
        )
        parts = (fixed[:6], fixed[24:] + names_part)
        if len(_shapes) >= _NAMES_CACHE_SIZE:
            _shapes.clear()
        _shapes[key] = parts
    head, tail = parts
    data = [
        values.tobytes() if values.dtype == _F8 else values.astype(_F8).tobytes()
        for values in channels.values()
    ]
    return b"".join((head, VARYING.pack(frame.flags, frame.seq, frame.t0_ns), tail, *data))


@dataclass(frozen=True)
class FrameHeader:
    """A frame's header, validated: everything but the samples (see `decode_header`)."""

    sensor: str
    seq: int
    t0_ns: int
    period_ns: int
    n_samples: int
    flags: int
    channel_names: tuple[str, ...]
    header_len: int

    @property
    def duration_ns(self) -> int:
        return self.n_samples * self.period_ns


def decode_header(payload: bytes | bytearray | memoryview) -> FrameHeader:
    """Parse and check a ``microforce.frame.v1`` payload's header and length, without
    touching its samples (for whoever needs only seq, times and names: a recorder, a
    replay). Raises `FrameError` naming the problem, as `decode_frame` does."""
    buf = memoryview(payload).cast("B")
    size = len(buf)
    if size < FIXED_HEADER.size:
        raise FrameError(f"frame: truncated: {size} bytes, the fixed header alone is 40")
    (
        magic,
        version,
        n_channels,
        flags,
        seq,
        t0_ns,
        period_ns,
        n_samples,
        header_len,
        sensor_len,
        _reserved,
    ) = FIXED_HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise FrameError(f"frame: bad magic {bytes(magic)!r}, not a microforce frame")
    if version != VERSION:
        raise FrameError(f"frame: version {version} is not supported (this reader knows 1)")
    if not 1 <= n_channels <= MAX_CHANNELS:
        raise FrameError(f"frame: {n_channels} channels, must be 1..{MAX_CHANNELS}")
    if not 1 <= n_samples <= MAX_SAMPLES:
        raise FrameError(f"frame: {n_samples} samples, must be 1..{MAX_SAMPLES}")
    if period_ns <= 0:
        raise FrameError(f"frame: period_ns must be positive, got {period_ns}")
    if header_len % 8 or header_len < FIXED_HEADER.size:
        raise FrameError(f"frame: header_len {header_len} is not a multiple of 8 >= 40")
    expected = header_len + 8 * n_channels * n_samples
    if size < expected:
        raise FrameError(
            f"frame: truncated: {size} bytes, header says {header_len} + 8*{n_channels}*"
            f"{n_samples} = {expected}"
        )
    if size > expected:
        raise FrameError(
            f"frame: oversized: {size} bytes, header says {header_len} + 8*{n_channels}*"
            f"{n_samples} = {expected}"
        )
    if header_len > _CACHED_HEADER_MAX:  # only padding can make it this long: not cached
        sensor, names = _check_names(buf, n_channels, sensor_len, header_len)
    else:
        raw_names = bytes(buf[FIXED_HEADER.size : header_len])
        known = _decoded_names.get((n_channels, sensor_len, raw_names))
        if known is None:
            known = _check_names(buf, n_channels, sensor_len, header_len)
            if len(_decoded_names) >= _NAMES_CACHE_SIZE:
                _decoded_names.clear()
            _decoded_names[(n_channels, sensor_len, raw_names)] = known
        sensor, names = known
    return FrameHeader(sensor, seq, t0_ns, period_ns, n_samples, flags, names, header_len)


_CACHED_HEADER_MAX = header_length("s" * MAX_NAME_LEN, ["c" * MAX_NAME_LEN] * MAX_CHANNELS)
_decoded_names: dict[tuple[int, int, bytes], tuple[str, tuple[str, ...]]] = {}
"""Header name parts already checked, so a stream's frames are not checked again each
(the names of a stream do not change from frame to frame)."""


def _check_names(
    buf: memoryview, n_channels: int, sensor_len: int, header_len: int
) -> tuple[str, tuple[str, ...]]:
    pos = FIXED_HEADER.size
    end = pos + sensor_len
    if sensor_len == 0 or end > header_len:
        raise FrameError(f"frame: sensor id length {sensor_len} does not fit the header")
    sensor = _ascii(buf[pos:end], "sensor id")
    _check_name("sensor id", sensor, SENSOR_PATTERN)
    pos = end
    names: list[str] = []
    for index in range(n_channels):
        if pos >= header_len:
            raise FrameError(f"frame: channel name {index} lies beyond header_len {header_len}")
        name_len = buf[pos]
        end = pos + 1 + name_len
        if name_len == 0 or end > header_len:
            raise FrameError(f"frame: channel name {index} (length {name_len}) overruns header")
        name = _ascii(buf[pos + 1 : end], "channel name")
        _check_name("channel name", name)
        names.append(name)
        pos = end
    if len(set(names)) != len(names):
        raise FrameError(f"frame: duplicate channel names {names}")
    if any(buf[pos:header_len]):
        raise FrameError("frame: non-zero header padding")
    return sensor, tuple(names)


def repeats_header(
    payload: bytes | bytearray | memoryview, size: int, head: bytes, tail: bytes, header_len: int
) -> bool:
    """Whether `payload` has a known frame's shape: its length `size`, its bytes 0..6 `head`
    and 24..header_len `tail` (all of a header but flags, seq and t0, `VARYING`), so that
    only those need reading."""
    return len(payload) == size and payload[24:header_len] == tail and payload[:6] == head


class HeaderDecoder:
    """`decode_header` for one stream, fast on a stream whose frames keep their shape.

    Consecutive frames of a stream differ only in flags, seq and t0 (bytes 6..24): when a
    payload has the last valid one's length and the same bytes elsewhere in its header, those
    three are all that is read (no names re-checked), so a consumer that needs no samples
    (the recorder) pays ~1 µs a frame instead of ~10. Anything else goes through
    `decode_header` and becomes the new reference. Raises `FrameError` exactly as it does.
    """

    __slots__ = ("_head", "_last", "_size", "_tail")

    def __init__(self) -> None:
        self._last: FrameHeader | None = None
        self._size = -1
        self._head = b""
        self._tail = b""

    def decode(self, payload: bytes | bytearray | memoryview) -> FrameHeader:
        last = self._last
        if last is not None and repeats_header(
            payload, self._size, self._head, self._tail, last.header_len
        ):
            flags, seq, t0_ns = VARYING.unpack_from(payload, 6)
            return FrameHeader(
                last.sensor,
                seq,
                t0_ns,
                last.period_ns,
                last.n_samples,
                flags,
                last.channel_names,
                last.header_len,
            )
        header = decode_header(payload)
        self._last = header
        self._size = len(payload)
        self._head = bytes(payload[:6])
        self._tail = bytes(payload[24 : header.header_len])
        return header


def decode_frame(payload: bytes | bytearray | memoryview) -> Frame:
    """Parse a ``microforce.frame.v1`` payload.

    Raises `FrameError` (a `ValueError`) naming the problem for a payload that is truncated,
    oversized, inconsistent or of another version. The channel arrays are read-only views of
    the payload (no copy).
    """
    return frame_of(payload, decode_header(payload))


def frame_of(payload: bytes | bytearray | memoryview, header: FrameHeader) -> Frame:
    """The frame of `payload` whose header `header` is (`decode_header`'s, or a
    `HeaderDecoder`'s for the same payload): its channels are read-only views of it."""
    names = header.channel_names
    data = np.frombuffer(
        payload, dtype="<f8", count=len(names) * header.n_samples, offset=header.header_len
    ).reshape(len(names), header.n_samples)
    # Every field was checked by decode_header; seq (u64), t0_ns (i64), flags (u16) fit by
    # the struct's own widths.
    return trusted_frame(
        sensor=header.sensor,
        seq=header.seq,
        t0_ns=header.t0_ns,
        period_ns=header.period_ns,
        channels={name: data[row] for row, name in enumerate(names)},
        n_samples=header.n_samples,
        flags=header.flags,
    )


def _ascii(raw: memoryview, kind: str) -> str:
    try:
        return bytes(raw).decode("ascii")
    except UnicodeDecodeError as error:
        raise FrameError(f"frame: {kind} is not ASCII") from error
