"""A recording as numpy arrays: the Python API behind `microforce export`.

::

    from microforce import record
    rec = record.load("session.mcap")
    force = rec.stream("s1", "force")       # or rec["microforce/s1/force"]
    force.t_ns                              # int64, acquisition time of every sample
    force.channels["force_n"]               # float64, one value per sample
    force.frame_seq                         # uint64, one per frame
    rec.model("s1")                         # the bus.model.Model recorded, or None

`Recording.arrays()` is the flat mapping `microforce export` writes to NPZ (docs/recording.md):
``K/t_ns``, ``K/<channel>`` and ``K/frame_seq`` for every frame stream K.

A part of a recording, without reading the rest into memory::

    rec = record.load("day.mcap", keys=["microforce/s1/adc"], start_s=600, end_s=660)
    for chunk in record.iter_chunks("day.mcap", keys=["microforce/s1/adc"]):
        chunk.t_ns, chunk.channels["v_out_v"]   # whole frames, about `chunk_samples` each

`start_s`/`end_s` are seconds from the recording's first message, by receive (log) time, the
time MCAP indexes: chunks outside the range are not even decompressed. `iter_chunks` holds at
most about `chunk_samples` samples per stream, however long the recording.

Frames stay in recorded order. A stream whose frames do not follow one another (a seq that
is not the next, or a t0 half a frame or more from where the last frame ended: the continuity
rule of `microforce.bus.intake`) is still loaded as recorded; `StreamArrays.breaks` says
where. A seq going back is such a break (the publisher restarted): frames are never sorted,
which would need the whole stream in memory, and a reliable Zenoh stream does not reorder.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.bus import keys as keyspace
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.frame import FLAG_CLIPPED
from microforce.bus.model import Model
from microforce.record.models import recorded_model
from microforce.record.reader import read_info, read_messages, read_metadata

CHUNK_SAMPLES = 1 << 18
"""Samples per stream that `iter_chunks` gathers before it yields (~10 s at 25 kHz)."""


def frame_breaks(
    seq: npt.NDArray[np.int64],
    t0_ns: npt.NDArray[np.int64],
    samples: npt.NDArray[np.int64],
    period_ns: npt.NDArray[np.int64],
) -> npt.NDArray[np.int64]:
    """Indices of the frames that do not follow the one before them: the continuity rule of
    `microforce.bus.intake` (seq the next, t0 within half a frame of the last one's end),
    over per-frame arrays at once."""
    if seq.shape[0] < 2:
        return np.zeros(0, dtype=np.int64)
    length_ns = samples[:-1] * period_ns[:-1]
    expected = t0_ns[:-1] + length_ns
    half = np.maximum(1, length_ns // 2)
    broken = (np.diff(seq) != 1) | (np.abs(t0_ns[1:] - expected) >= half)
    return np.flatnonzero(broken).astype(np.int64) + 1


@dataclass(frozen=True, eq=False)
class StreamArrays:
    """One recorded frame stream (or a run of whole frames of it), in recorded order."""

    key: str
    sensor: str
    name: str
    period_ns: int  # of the first frame (see frame_period_ns)
    t_ns: npt.NDArray[np.int64]
    frame_seq: npt.NDArray[np.uint64]
    frame_samples: npt.NDArray[np.int64]  # samples in each frame
    channels: Mapping[str, npt.NDArray[np.float64]]
    frame_t0_ns: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    frame_period_ns: npt.NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(0, dtype=np.int64)
    )
    frame_flags: npt.NDArray[np.uint16] = field(
        default_factory=lambda: np.zeros(0, dtype=np.uint16)
    )

    @property
    def n_samples(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.frame_seq.shape[0])

    @property
    def gaps(self) -> int:
        """Jumps in frame_seq (frames the recording does not have)."""
        if self.frame_seq.shape[0] < 2:
            return 0
        return int(np.count_nonzero(np.diff(self.frame_seq.astype(np.int64)) != 1))

    def breaks(self) -> npt.NDArray[np.int64]:
        """Indices of the frames that do not follow the frame before them, by the continuity
        rule of `microforce.bus.intake` (seq the next, t0 within half a frame of where the
        last one ended): a gap, a restart (seq back) or a clock step. Empty when contiguous."""
        return frame_breaks(
            self.frame_seq.astype(np.int64),
            self.frame_t0_ns,
            self.frame_samples,
            self.frame_period_ns,
        )

    @property
    def clipped_frames(self) -> int:
        """Frames flagged FLAG_CLIPPED (a sample on an ADC rail)."""
        return int(np.count_nonzero(self.frame_flags & FLAG_CLIPPED))


@dataclass(frozen=True, eq=False)
class Recording:
    """Every frame stream of a recording, with its metadata and status messages."""

    path: Path
    streams: Mapping[str, StreamArrays]
    metadata: Mapping[str, Mapping[str, str]]
    status: Mapping[str, list[Any]] = field(default_factory=dict)

    def __getitem__(self, key: str) -> StreamArrays:
        try:
            return self.streams[key]
        except KeyError:
            raise KeyError(
                f"{key!r} is not recorded; recorded: {', '.join(self.streams)}"
            ) from None

    def stream(self, sensor: str, name: str, *, key_prefix: str = "") -> StreamArrays:
        """The stream `name` (adc, truth, deflection, force) of `sensor`."""
        return self[key_prefix + keyspace.stream_key(sensor, name)]

    def model(self, sensor: str) -> Model | None:
        """The model recorded for `sensor` (asked of the estimator), or None."""
        return recorded_model(self.metadata, sensor, source=self.path)

    def arrays(self) -> dict[str, npt.NDArray[Any]]:
        """The export layout: ``K/t_ns``, ``K/<channel>``, ``K/frame_seq`` per stream K."""
        out: dict[str, npt.NDArray[Any]] = {}
        for key, stream in self.streams.items():
            out[f"{key}/t_ns"] = stream.t_ns
            for name, values in stream.channels.items():
                out[f"{key}/{name}"] = values
            out[f"{key}/frame_seq"] = stream.frame_seq
        return out


class _Builder:
    """Gathers the frames of one stream until they are built into one `StreamArrays`."""

    def __init__(self, key: str, sensor: str, name: str) -> None:
        self.key, self.sensor, self.name = key, sensor, name
        self.names: tuple[str, ...] | None = None
        self._clear()

    def _clear(self) -> None:
        self.t0: list[int] = []
        self.period: list[int] = []
        self.seq: list[int] = []
        self.counts: list[int] = []
        self.flags: list[int] = []
        self.blocks: dict[str, list[npt.NDArray[np.float64]]] = {n: [] for n in self.names or ()}
        self.samples = 0

    def add(self, payload_key: str, frame: Any) -> None:
        names = tuple(frame.channels)
        if self.names is None:
            self.names = names
            self.blocks = {n: [] for n in names}
        elif names != self.names:
            raise RecordingError(
                f"{payload_key}: channels changed from {list(self.names)} to {list(names)} "
                f"at seq {frame.seq}"
            )
        self.t0.append(frame.t0_ns)
        self.period.append(frame.period_ns)
        self.seq.append(frame.seq)
        self.counts.append(frame.n_samples)
        self.flags.append(frame.flags)
        self.samples += frame.n_samples
        for n in names:
            self.blocks[n].append(frame.channels[n])

    def take(self) -> StreamArrays:
        """The frames gathered so far, as arrays; the builder starts empty again."""
        counts = np.asarray(self.counts, dtype=np.int64)
        t0 = np.asarray(self.t0, dtype=np.int64)
        period = np.asarray(self.period, dtype=np.int64)
        starts = np.repeat(t0, counts)
        periods = np.repeat(period, counts)
        first = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64)
        index = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(first, counts)
        channels = {
            n: np.concatenate(blocks).astype(np.float64, copy=False)
            if blocks
            else np.zeros(0, dtype=np.float64)
            for n, blocks in self.blocks.items()
        }
        built = StreamArrays(
            key=self.key,
            sensor=self.sensor,
            name=self.name,
            period_ns=self.period[0] if self.period else 0,
            t_ns=starts + index * periods,
            frame_seq=np.asarray(self.seq, dtype=np.uint64),
            frame_samples=counts,
            channels=channels,
            frame_t0_ns=t0,
            frame_period_ns=period,
            frame_flags=np.asarray(self.flags, dtype=np.uint16),
        )
        self._clear()
        return built


def _log_range(path: Path, start_s: float | None, end_s: float | None) -> tuple[int | None, ...]:
    """[start, end) in log-time ns for seconds from the recording's first message."""
    if start_s is None and end_s is None:
        return None, None
    for name, value in (("start_s", start_s), ("end_s", end_s)):
        if value is not None and not value >= 0:
            raise ConfigError(f"{name} must be >= 0 seconds, got {value}")
    if start_s is not None and end_s is not None and end_s <= start_s:
        raise ConfigError(f"end_s {end_s} must lie after start_s {start_s}")
    first = read_info(path).start_log_ns
    if first is None:
        return None, None
    return (
        None if start_s is None else first + round(start_s * 1e9),
        None if end_s is None else first + round(end_s * 1e9),
    )


def _messages(
    path: Path,
    keys: list[str] | None,
    start_s: float | None,
    end_s: float | None,
    status: dict[str, list[Any]] | None,
) -> Iterator[tuple[str, Any]]:
    """(key, frame) of every frame message wanted, in log-time order; status JSON into
    `status` (when given)."""
    start_ns, end_ns = _log_range(path, start_s, end_s)
    for message in read_messages(
        path, keys=keys, frames_only=status is None, start_time_ns=start_ns, end_time_ns=end_ns
    ):
        if not message.is_frame:
            if status is not None:
                try:
                    status.setdefault(message.key, []).append(message.json())
                except ValueError:
                    continue  # the recorder stores only valid JSON; a foreign file may not
            continue
        yield message.key, message.frame()


def _builder(key: str) -> _Builder:
    try:
        info = keyspace.parse_key(key)
    except ConfigError:
        info = keyspace.KeyInfo("", "", key.rsplit("/", 1)[-1], None)
    return _Builder(key, info.sensor, info.kind)


def iter_chunks(
    path: str | Path,
    *,
    keys: Iterable[str] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    chunk_samples: int = CHUNK_SAMPLES,
) -> Iterator[StreamArrays]:
    """The frame streams of a finished recording (all, or only `keys`; optionally only
    [start_s, end_s) seconds from its first message) as runs of whole frames of about
    `chunk_samples` samples (at least one frame each), each stream's runs in order.

    Memory is bounded by `chunk_samples` per stream, not by the recording's length. Raises
    RecordingError for a file that is not a readable microforce recording.
    """
    if chunk_samples < 1:
        raise ConfigError(f"chunk_samples must be positive, got {chunk_samples}")
    path = Path(path)
    wanted = None if keys is None else list(keys)
    builders: dict[str, _Builder] = {}
    for key, frame in _messages(path, wanted, start_s, end_s, None):
        builder = builders.get(key)
        if builder is None:
            builder = builders[key] = _builder(key)
        builder.add(key, frame)
        if builder.samples >= chunk_samples:
            yield builder.take()
    for builder in builders.values():
        if builder.seq:
            yield builder.take()


def load(
    path: str | Path,
    *,
    keys: Iterable[str] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
) -> Recording:
    """Load a finished recording (all frame streams, or only `keys`; optionally only
    [start_s, end_s) seconds from its first message, by log time) into numpy arrays.

    Everything asked for is held in memory: for a long recording ask for a part, or go
    through it with `iter_chunks`. Raises RecordingError for a file that is not a readable
    microforce recording.
    """
    path = Path(path)
    builders: dict[str, _Builder] = {}
    status: dict[str, list[Any]] = {}
    wanted = None if keys is None else list(keys)
    for key, frame in _messages(path, wanted, start_s, end_s, status):
        builder = builders.get(key)
        if builder is None:
            builder = builders[key] = _builder(key)
        builder.add(key, frame)
    if wanted is not None and start_s is None and end_s is None:
        missing = [k for k in wanted if k not in builders and k not in status]
        if missing:
            raise RecordingError(f"{path}: no messages on {', '.join(missing)}")
    return Recording(
        path=path,
        streams={key: b.take() for key, b in builders.items()},
        metadata=read_metadata(path),
        status=status,
    )
