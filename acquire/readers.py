"""Block readers for a lab's files: TDMS (npTDMS), WAV (soundfile), CSV and NPZ.

Each reader streams its file in blocks (bounded memory: an hour-long file is never loaded
whole) and returns `Chunk`s of raw samples, indexed by their position on the file's timeline:
the row number, or, for a CSV or NPZ file with a time column (``t_ns``, ``time_s``, ``t_s``)
and no ``--rate-hz``, the sample number that time gives (so a file with holes in it keeps
them, as gaps).

What each format says about itself:

| format | channel spec (`--channel v_in=SPEC`) | rate from | rails known |
|---|---|---|---|
| .tdms | ``GROUP/CHANNEL`` (or a channel name unique in the file) | ``wf_increment`` | no |
| .wav  | channel index (0, 1, ...) | the header's sample rate | PCM: the full-scale codes |
| .csv  | column name (header row; or a 0-based index) | a time column | no |
| .npz  | array name (a ``.../v_in_v`` of `microforce export` is found alone) | ``.../t_ns`` | no |

WAV samples are read as float64 full-scale fractions, exactly as libsndfile normalises them
(int16 code c → c / 32768, int24 → c / 2^23, int32 → c / 2^31, float32 → its value), before
``--scale``/``--offset``.
"""

from __future__ import annotations

import itertools
import math
import struct
import zipfile
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np
import numpy.typing as npt

from microforce.acquire.assembler import Chunk
from microforce.bus.errors import ConfigError

FloatArray = npt.NDArray[np.float64]
FORMATS = (".tdms", ".wav", ".csv", ".npz")
DEFAULT_CHANNELS = {
    ".tdms": ("v_in_v", "v_out_v"),
    ".wav": ("0", "1"),
    ".csv": ("v_in_v", "v_out_v"),
    ".npz": ("v_in_v", "v_out_v"),
}
TIME_COLUMNS = {"t_ns": 1e-9, "time_s": 1.0, "t_s": 1.0}
"""Time column names and their unit in seconds."""
READ_ERRORS: tuple[type[Exception], ...] = (
    OSError,
    ValueError,  # numpy and npTDMS on malformed data
    RuntimeError,  # soundfile.LibsndfileError
    KeyError,
    IndexError,
    EOFError,
    struct.error,
    zipfile.BadZipFile,
    zlib.error,
)
"""What npTDMS, soundfile, zipfile and numpy raise for a missing, damaged or foreign file."""


@dataclass(frozen=True)
class FileSpec:
    """What the flags say about the input file (validated before anything is opened)."""

    path: Path
    v_in: str | None = None  # None: the format's default (DEFAULT_CHANNELS)
    v_out: str | None = None
    rate_hz: float | None = None  # None: from the file

    def __post_init__(self) -> None:
        if self.path.suffix.lower() not in FORMATS:
            raise ConfigError(
                f"--input {self.path}: unknown format {self.path.suffix or '(no extension)'!r};"
                f" one of {', '.join(FORMATS)}"
            )
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ConfigError(f"--rate-hz must be a positive number, got {self.rate_hz!r}")

    @property
    def suffix(self) -> str:
        return self.path.suffix.lower()

    @property
    def channels(self) -> tuple[str, str]:
        default_in, default_out = DEFAULT_CHANNELS[self.suffix]
        return (self.v_in or default_in, self.v_out or default_out)


class Reader(Protocol):
    """A file opened for streaming."""

    rate_hz: float | None
    """The sample rate the file states (None: it states none)."""
    n_samples: int | None
    """Samples per pass, where known before reading."""
    rejected: Counter[str]

    def read(self, n: int) -> list[Chunk]:
        """Up to `n` further samples ([] at the end of the file)."""

    def rewind(self) -> None:
        """Back to the first sample (for --loop); indices start again at 0."""

    def end_index(self) -> int:
        """The index after the last sample read in this pass."""

    def describe(self) -> dict[str, Any]:
        """What was opened, for the log and the status."""

    def close(self) -> None: ...


def open_reader(spec: FileSpec) -> Reader:
    """Open `spec.path` and check its channels; ConfigError names what is wrong."""
    if not spec.path.is_file():
        raise ConfigError(f"--input {spec.path}: no such file")
    opener: dict[str, Callable[[FileSpec], Reader]] = {
        ".tdms": TdmsReader,
        ".wav": WavReader,
        ".csv": CsvReader,
        ".npz": NpzReader,
    }
    try:
        return opener[spec.suffix](spec)
    except ConfigError:
        raise
    except READ_ERRORS as error:
        raise ConfigError(
            f"--input {spec.path}: not a readable {spec.suffix} file: {error}"
        ) from None


def read_failure(path: Path, error: BaseException) -> str:
    """The one-line message for a file that fails mid-read."""
    return f"--input {path}: read failed: {type(error).__name__}: {error}"


# --- TDMS -------------------------------------------------------------------------------------
class TdmsReader:
    """A LabVIEW TDMS file, read channel slice by channel slice (npTDMS streaming mode)."""

    def __init__(self, spec: FileSpec) -> None:
        from nptdms import TdmsFile

        self.path = spec.path
        self.rejected: Counter[str] = Counter()
        self._file = TdmsFile.open(spec.path)
        try:
            names = spec.channels
            self._channels = [
                self._find(name, role) for name, role in zip(names, ("v_in", "v_out"), strict=True)
            ]
            lengths = [len(c) for c in self._channels]
            if lengths[0] != lengths[1]:
                raise ConfigError(
                    f"--input {spec.path}: v_in ({names[0]}) has {lengths[0]} samples, v_out "
                    f"({names[1]}) {lengths[1]}: they must be sampled together"
                )
            self.n_samples: int | None = lengths[0]
            self.rate_hz = self._rate()
            self._position = 0
        except BaseException:
            self._file.close()
            raise

    def _find(self, spec: str, role: str) -> Any:
        groups = self._file.groups()
        group_name, sep, channel_name = spec.rpartition("/")
        if sep:
            for group in groups:
                if group.name == group_name:
                    for channel in group.channels():
                        if channel.name == channel_name:
                            return channel
        else:
            found = [c for g in groups for c in g.channels() if c.name == spec]
            if len(found) == 1:
                return found[0]
            if len(found) > 1:
                raise ConfigError(
                    f"--input {self.path}: channel {spec!r} is in several groups; name it as "
                    f"--channel {role}=GROUP/{spec}"
                )
        available = ", ".join(f"{g.name}/{c.name}" for g in groups for c in g.channels())
        raise ConfigError(
            f"--input {self.path}: no channel {spec!r} for {role} (has: {available or 'none'});"
            f" use --channel {role}=GROUP/CHANNEL"
        )

    def _rate(self) -> float | None:
        rates = []
        for channel in self._channels:
            increment = channel.properties.get("wf_increment")
            if increment is not None:
                increment = float(increment)
                if not (math.isfinite(increment) and increment > 0):
                    raise ConfigError(f"--input {self.path}: wf_increment {increment!r} is invalid")
                rates.append(1.0 / increment)
        if len(rates) == 2 and abs(rates[0] - rates[1]) > 1e-9 * rates[0]:
            raise ConfigError(
                f"--input {self.path}: v_in is sampled at {rates[0]:g} Hz, v_out at {rates[1]:g} Hz"
            )
        return rates[0] if rates else None

    def read(self, n: int) -> list[Chunk]:
        assert self.n_samples is not None
        count = min(n, self.n_samples - self._position)
        if count <= 0:
            return []
        v_in, v_out = (
            np.asarray(c.read_data(offset=self._position, length=count), dtype=np.float64)
            for c in self._channels
        )
        chunk = Chunk(self._position, v_in, v_out)
        self._position += count
        return [chunk]

    def rewind(self) -> None:
        self._position = 0

    def end_index(self) -> int:
        return self._position

    def describe(self) -> dict[str, Any]:
        start = self._channels[0].properties.get("wf_start_time")
        return {
            "format": "tdms",
            "channels": [f"{c.group_name}/{c.name}" for c in self._channels],
            "file_start": str(start) if start is not None else None,
        }

    def close(self) -> None:
        self._file.close()


# --- WAV --------------------------------------------------------------------------------------
PCM_BITS = {"PCM_S8": 8, "PCM_U8": 8, "PCM_16": 16, "PCM_24": 24, "PCM_32": 32}


class WavReader:
    """A WAV file (soundfile), read in blocks of frames."""

    def __init__(self, spec: FileSpec) -> None:
        import soundfile

        self.path = spec.path
        self.rejected: Counter[str] = Counter()
        self._file = soundfile.SoundFile(spec.path)
        try:
            channels = self._file.channels
            self._columns = []
            for name, role in zip(spec.channels, ("v_in", "v_out"), strict=True):
                if not name.isdigit() or int(name) >= channels:
                    raise ConfigError(
                        f"--input {spec.path}: --channel {role}={name}: a WAV channel is an index"
                        f" 0..{channels - 1}"
                    )
                self._columns.append(int(name))
            self.rate_hz: float | None = float(self._file.samplerate)
            self.n_samples: int | None = int(self._file.frames)
            bits = PCM_BITS.get(self._file.subtype)
            # libsndfile reads a b-bit code c as c / 2^(b-1): the rails are -1 and 1 - 2^(1-b).
            self._rails = None if bits is None else (-1.0, 1.0 - 2.0 ** (1 - bits))
            self._position = 0
        except BaseException:
            self._file.close()
            raise

    def read(self, n: int) -> list[Chunk]:
        block = self._file.read(n, dtype="float64", always_2d=True)
        count = int(block.shape[0])
        if count == 0:
            return []
        v_in = np.ascontiguousarray(block[:, self._columns[0]])
        v_out = np.ascontiguousarray(block[:, self._columns[1]])
        rail = None
        if self._rails is not None:
            low, high = self._rails
            mask = (v_in <= low) | (v_in >= high) | (v_out <= low) | (v_out >= high)
            rail = mask if mask.any() else None
        chunk = Chunk(self._position, v_in, v_out, rail)
        self._position += count
        return [chunk]

    def rewind(self) -> None:
        self._file.seek(0)
        self._position = 0

    def end_index(self) -> int:
        return self._position

    def describe(self) -> dict[str, Any]:
        return {"format": "wav", "channels": self._columns, "subtype": self._file.subtype}

    def close(self) -> None:
        self._file.close()


# --- timelines of CSV and NPZ -----------------------------------------------------------------
class TimeIndex:
    """Sample numbers from a time column: ``round((t - t_first) / period)``."""

    def __init__(self, unit_s: float) -> None:
        self.unit_s = unit_s
        self.period: float | None = None  # in the column's unit
        self._first: float | int | None = None
        self._last_index = -1

    def learn(self, t: npt.NDArray[Any]) -> float | None:
        """The rate (Hz) the first block states, or None if it is too short or irregular."""
        if t.shape[0] < 2:
            return None
        steps = np.diff(t)
        period = float(np.median(steps))
        if not period > 0:
            return None
        regular = np.abs(steps - period) <= 1e-3 * period
        gaps = steps > 1.5 * period
        if not np.all(regular | gaps):
            return None
        self.period = period
        return 1.0 / (period * self.unit_s)

    def indices(self, t: npt.NDArray[Any]) -> npt.NDArray[np.int64]:
        assert self.period is not None
        if self._first is None:
            self._first = t[0].item()
        offset = t - self._first  # int64 stays exact for t_ns
        indices: npt.NDArray[np.int64] = np.rint(offset / self.period).astype(np.int64)
        return indices

    def rewind(self) -> None:
        self._first = None
        self._last_index = -1


def chunks_from_indices(
    index: npt.NDArray[np.int64], v_in: FloatArray, v_out: FloatArray, rejected: Counter[str]
) -> tuple[list[Chunk], int]:
    """Cut samples with explicit sample numbers into consecutive chunks; a sample whose number
    does not advance is rejected (reason "time"). Returns the chunks and the next index."""
    if index.shape[0] == 0:
        return [], 0
    keep = np.ones(index.shape[0], dtype=bool)
    running = np.maximum.accumulate(index)
    keep[1:] = index[1:] > running[:-1]
    bad = int(np.count_nonzero(~keep))
    if bad:
        rejected["time"] += bad
        index, v_in, v_out = index[keep], v_in[keep], v_out[keep]
    cuts = np.flatnonzero(np.diff(index) != 1) + 1
    chunks = []
    for a, b in itertools.pairwise([0, *cuts.tolist(), index.shape[0]]):
        chunks.append(Chunk(int(index[a]), v_in[a:b].copy(), v_out[a:b].copy()))
    return chunks, int(index[-1]) + 1


# --- CSV --------------------------------------------------------------------------------------
CSV_READ_BYTES = 1 << 16


class CsvReader:
    """A CSV file with a header row, read a block of lines at a time (bytes buffered, so the
    file is never held whole)."""

    def __init__(self, spec: FileSpec) -> None:
        self.path = spec.path
        self.rejected: Counter[str] = Counter()
        self.n_samples: int | None = None
        self._file: IO[bytes] = open(spec.path, "rb")  # noqa: SIM115 (closed by close())
        self._buffer = b""
        self._eof = False
        try:
            header = self._header()
            self._delimiter = next((d for d in (",", ";", "\t") if d in header), ",")
            columns = [c.strip().strip('"') for c in header.split(self._delimiter)]
            self._columns = columns
            self._use = tuple(
                self._column(name, role)
                for name, role in zip(spec.channels, ("v_in", "v_out"), strict=True)
            )
            self._time: tuple[int, TimeIndex] | None = None
            self.rate_hz: float | None = None
            self._index = 0
            self._data_start = self._file.tell()
            if spec.rate_hz is None:
                self._learn_rate(columns)
        except BaseException:
            self._file.close()
            raise

    def _header(self) -> str:
        while line := self._file.readline():
            text = line.decode("utf-8", "replace").strip()
            if text and not text.startswith("#"):
                return text
        raise ConfigError(f"--input {self.path}: empty CSV file (no header row)")

    def _column(self, name: str, role: str) -> int:
        if name in self._columns:
            return self._columns.index(name)
        if name.isdigit() and int(name) < len(self._columns):
            return int(name)
        raise ConfigError(
            f"--input {self.path}: no column {name!r} for {role} (columns: "
            f"{', '.join(self._columns)}); use --channel {role}=COLUMN"
        )

    def _learn_rate(self, columns: list[str]) -> None:
        for name, unit in TIME_COLUMNS.items():
            if name in columns:
                timeline = TimeIndex(unit)
                lines = self._lines(2048)
                try:
                    t = self._time_values(lines, columns.index(name), unit)
                except ValueError as error:
                    raise ConfigError(f"--input {self.path}: column {name}: {error}") from None
                self._seek_data()
                self.rate_hz = timeline.learn(t)
                if self.rate_hz is None:
                    raise ConfigError(
                        f"--input {self.path}: column {name} is not a regular time base; "
                        "pass --rate-hz"
                    )
                self._time = (columns.index(name), timeline)
                return

    def _seek_data(self) -> None:
        self._file.seek(self._data_start)
        self._buffer, self._eof = b"", False

    def _lines(self, n: int) -> list[str]:
        """Up to `n` further lines (blank and comment lines included: loadtxt skips them)."""
        while self._buffer.count(b"\n") < n and not self._eof:
            data = self._file.read(CSV_READ_BYTES)
            if not data:
                self._eof = True
                if self._buffer and not self._buffer.endswith(b"\n"):
                    self._buffer += b"\n"
            self._buffer += data
        parts = self._buffer.split(b"\n", n)
        if len(parts) > n:
            block, self._buffer = b"\n".join(parts[:n]), parts[n]
        else:
            block, self._buffer = self._buffer, b""
        return block.decode("utf-8", "replace").splitlines()

    def _time_values(self, lines: list[str], column: int, unit: float) -> npt.NDArray[Any]:
        dtype = np.int64 if unit == 1e-9 else np.float64
        values: npt.NDArray[Any] = np.loadtxt(
            lines, delimiter=self._delimiter, usecols=(column,), dtype=dtype, ndmin=1
        )
        return values

    def read(self, n: int) -> list[Chunk]:
        lines = self._lines(n)
        if not lines:
            return []
        try:
            values = np.loadtxt(
                lines, delimiter=self._delimiter, usecols=self._use, dtype=np.float64, ndmin=2
            )
            t = None
            if self._time is not None:
                column, timeline = self._time
                t = self._time_values(lines, column, timeline.unit_s)
        except ValueError:
            return self._read_slowly(lines)
        if values.shape[0] == 0:
            return self.read(n)  # only blank or comment lines: read on
        return self._emit(values[:, 0].copy(), values[:, 1].copy(), t)

    def _read_slowly(self, lines: list[str]) -> list[Chunk]:
        """A block with a malformed row: parse row by row, rejecting the bad ones."""
        rows: list[tuple[float, float]] = []
        times: list[Any] = []
        wanted = [*self._use, *([self._time[0]] if self._time else [])]
        in_ns = self._time is not None and self._time[1].unit_s == 1e-9
        chunks: list[Chunk] = []
        for line in lines:
            if not line.strip() or line.startswith("#"):
                continue
            cells = line.split(self._delimiter)
            try:
                picked = [cells[i] for i in wanted]
                row = (float(picked[0]), float(picked[1]))
                stamp = (int(picked[2]) if in_ns else float(picked[2])) if self._time else None
            except (ValueError, IndexError):
                self.rejected["parse"] += 1
                if self._time is None:
                    # No time column: the bad row still held a sample's place (a gap).
                    chunks.extend(self._flush_rows(rows, None))
                    rows = []
                    self._index += 1
                continue
            rows.append(row)
            times.append(stamp)
        chunks.extend(self._flush_rows(rows, times if self._time else None))
        return chunks

    def _flush_rows(self, rows: list[tuple[float, float]], times: list[Any] | None) -> list[Chunk]:
        if not rows:
            return []
        values = np.asarray(rows, dtype=np.float64)
        t = None if times is None else np.asarray(times)
        return self._emit(values[:, 0].copy(), values[:, 1].copy(), t)

    def _emit(self, v_in: FloatArray, v_out: FloatArray, t: npt.NDArray[Any] | None) -> list[Chunk]:
        if t is None or self._time is None:
            chunk = Chunk(self._index, v_in, v_out)
            self._index += v_in.shape[0]
            return [chunk]
        chunks, self._index = chunks_from_indices(
            self._time[1].indices(t), v_in, v_out, self.rejected
        )
        return chunks

    def rewind(self) -> None:
        self._seek_data()
        self._index = 0
        if self._time is not None:
            self._time[1].rewind()

    def end_index(self) -> int:
        return self._index

    def describe(self) -> dict[str, Any]:
        return {
            "format": "csv",
            "channels": [self._columns[i] for i in self._use],
            "time_column": self._columns[self._time[0]] if self._time else None,
        }

    def close(self) -> None:
        self._file.close()


# --- NPZ --------------------------------------------------------------------------------------
class _NpyStream:
    """One 1-D array inside an NPZ, read sequentially from its zip member."""

    def __init__(self, archive: zipfile.ZipFile, member: str, path: Path) -> None:
        from numpy.lib import format as npy

        self._archive, self._member, self.path = archive, member, path
        self._handle = archive.open(member)
        version = npy.read_magic(self._handle)
        reader = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
        shape, _fortran, dtype = reader(self._handle)
        name = member.removesuffix(".npy")
        if len(shape) != 1:
            raise ConfigError(f"--input {path}: array {name} has shape {shape}, not 1-D")
        if dtype.kind not in "iuf" or dtype.hasobject:
            raise ConfigError(f"--input {path}: array {name} is {dtype}, not numeric")
        self.dtype: np.dtype[Any] = dtype
        self.length = int(shape[0])
        self._offset = self._handle.tell()

    def read(self, n: int) -> npt.NDArray[Any]:
        raw = self._handle.read(n * self.dtype.itemsize)
        return np.frombuffer(raw, dtype=self.dtype, count=len(raw) // self.dtype.itemsize)

    def rewind(self) -> None:
        self._handle.close()
        self._handle = self._archive.open(self._member)
        self._handle.seek(self._offset)

    def close(self) -> None:
        self._handle.close()


class NpzReader:
    """An NPZ archive (plain or compressed), its arrays streamed from the zip members."""

    def __init__(self, spec: FileSpec) -> None:
        self.path = spec.path
        self.rejected: Counter[str] = Counter()
        self._archive = zipfile.ZipFile(spec.path)
        self._streams: list[_NpyStream] = []
        try:
            names = {m.removesuffix(".npy") for m in self._archive.namelist() if m.endswith(".npy")}
            chosen = [
                self._find(names, name, role)
                for name, role in zip(spec.channels, ("v_in", "v_out"), strict=True)
            ]
            self._names = chosen
            self._streams = [_NpyStream(self._archive, f"{n}.npy", spec.path) for n in chosen]
            if self._streams[0].length != self._streams[1].length:
                raise ConfigError(
                    f"--input {spec.path}: {chosen[0]} has {self._streams[0].length} samples, "
                    f"{chosen[1]} {self._streams[1].length}: they must be sampled together"
                )
            self.n_samples: int | None = self._streams[0].length
            self.rate_hz: float | None = None
            self._time: tuple[_NpyStream, TimeIndex] | None = None
            if spec.rate_hz is None:
                self._learn_rate(names, chosen[0])
            self._index = 0
        except BaseException:
            self.close()
            raise

    def _find(self, names: set[str], spec: str, role: str) -> str:
        if spec in names:
            return spec
        found = sorted(n for n in names if n.endswith("/" + spec))
        if len(found) == 1:
            return found[0]
        detail = (
            f"several match: {', '.join(found)}"
            if found
            else f"has: {', '.join(sorted(names)) or 'none'}"
        )
        raise ConfigError(
            f"--input {self.path}: no array {spec!r} for {role} ({detail}); use --channel "
            f"{role}=NAME"
        )

    def _learn_rate(self, names: set[str], v_in_name: str) -> None:
        prefix = v_in_name.rpartition("/")[0]
        for column, unit in TIME_COLUMNS.items():
            name = f"{prefix}/{column}" if prefix else column
            if name not in names:
                continue
            stream = _NpyStream(self._archive, f"{name}.npy", self.path)
            timeline = TimeIndex(unit)
            self.rate_hz = timeline.learn(stream.read(2048))
            stream.rewind()
            if self.rate_hz is None:
                stream.close()
                raise ConfigError(
                    f"--input {self.path}: {name} is not a regular time base; pass --rate-hz"
                )
            self._time = (stream, timeline)
            return

    def read(self, n: int) -> list[Chunk]:
        v_in, v_out = (np.asarray(s.read(n), dtype=np.float64) for s in self._streams)
        count = min(v_in.shape[0], v_out.shape[0])
        if count == 0:
            return []
        v_in, v_out = v_in[:count].copy(), v_out[:count].copy()
        if self._time is None:
            chunk = Chunk(self._index, v_in, v_out)
            self._index += count
            return [chunk]
        stream, timeline = self._time
        t = stream.read(count)
        chunks, self._index = chunks_from_indices(
            timeline.indices(t[:count]), v_in[: t.shape[0]], v_out[: t.shape[0]], self.rejected
        )
        return chunks

    def rewind(self) -> None:
        for stream in self._streams:
            stream.rewind()
        if self._time is not None:
            self._time[0].rewind()
            self._time[1].rewind()
        self._index = 0

    def end_index(self) -> int:
        return self._index

    def describe(self) -> dict[str, Any]:
        return {"format": "npz", "channels": self._names, "time_array": self._time is not None}

    def close(self) -> None:
        for stream in self._streams:
            stream.close()
        if getattr(self, "_time", None) is not None:
            assert self._time is not None
            self._time[0].close()
        self._archive.close()
