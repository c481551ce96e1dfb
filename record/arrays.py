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
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.bus import keys as keyspace
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.model import Model
from microforce.record.models import recorded_model
from microforce.record.reader import read_messages, read_metadata


@dataclass(frozen=True, eq=False)
class StreamArrays:
    """One recorded frame stream, its frames concatenated in recorded order."""

    key: str
    sensor: str
    name: str
    period_ns: int
    t_ns: npt.NDArray[np.int64]
    frame_seq: npt.NDArray[np.uint64]
    frame_samples: npt.NDArray[np.int64]  # samples in each frame
    channels: Mapping[str, npt.NDArray[np.float64]]

    @property
    def n_samples(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def gaps(self) -> int:
        """Jumps in frame_seq (frames the recording does not have)."""
        if self.frame_seq.shape[0] < 2:
            return 0
        return int(np.count_nonzero(np.diff(self.frame_seq.astype(np.int64)) != 1))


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
    def __init__(self, key: str, sensor: str, name: str) -> None:
        self.key, self.sensor, self.name = key, sensor, name
        self.t0: list[int] = []
        self.period: list[int] = []
        self.seq: list[int] = []
        self.counts: list[int] = []
        self.names: tuple[str, ...] | None = None
        self.blocks: dict[str, list[npt.NDArray[np.float64]]] = {}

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
        for n in names:
            self.blocks[n].append(frame.channels[n])

    def build(self) -> StreamArrays:
        counts = np.asarray(self.counts, dtype=np.int64)
        starts = np.repeat(np.asarray(self.t0, dtype=np.int64), counts)
        periods = np.repeat(np.asarray(self.period, dtype=np.int64), counts)
        first = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64)
        index = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(first, counts)
        channels = {
            n: np.concatenate(blocks).astype(np.float64, copy=False)
            for n, blocks in self.blocks.items()
        }
        return StreamArrays(
            key=self.key,
            sensor=self.sensor,
            name=self.name,
            period_ns=self.period[0],
            t_ns=starts + index * periods,
            frame_seq=np.asarray(self.seq, dtype=np.uint64),
            frame_samples=counts,
            channels=channels,
        )


def load(path: str | Path, *, keys: Iterable[str] | None = None) -> Recording:
    """Load a finished recording (all frame streams, or only `keys`) into numpy arrays.

    Raises RecordingError for a file that is not a readable microforce recording.
    """
    path = Path(path)
    builders: dict[str, _Builder] = {}
    status: dict[str, list[Any]] = {}
    wanted = None if keys is None else list(keys)
    for message in read_messages(path, keys=wanted):
        if not message.is_frame:
            try:
                status.setdefault(message.key, []).append(message.json())
            except ValueError:
                continue  # the recorder stores only valid JSON; a foreign file may not
            continue
        builder = builders.get(message.key)
        if builder is None:
            try:
                info = keyspace.parse_key(message.key)
            except ConfigError:
                info = keyspace.KeyInfo("", "", message.key.rsplit("/", 1)[-1], None)
            builder = builders[message.key] = _Builder(message.key, info.sensor, info.kind)
        builder.add(message.key, message.frame())
    if wanted is not None:
        missing = [k for k in wanted if k not in builders and k not in status]
        if missing:
            raise RecordingError(f"{path}: no messages on {', '.join(missing)}")
    return Recording(
        path=path,
        streams={key: b.build() for key, b in builders.items()},
        metadata=read_metadata(path),
        status=status,
    )
