"""`microforce export FILE.mcap -o OUT.npz|OUT.csv|OUT.mcap`: recorded frame streams as
arrays, or as a recording Foxglove plots.

NPZ: one array per name, for every frame stream K (its key, e.g. ``microforce/s1/adc``):
``K/t_ns`` (int64, one per sample), ``K/<channel>`` (float64, one per sample) and
``K/frame_seq`` (uint64, one per frame). Load it with ``numpy.load(OUT.npz)[name]``.

CSV: one file per stream, ``OUT.<key with '/' as '.'>.csv`` (e.g.
``out.microforce.s1.adc.csv``), with a header row and the columns ``t_ns``, ``t_s`` (seconds
since the recording's first acquisition time, the same origin for every stream and the
positions `replay` and `filter` take), each channel, and ``frame_seq`` (the frame each
sample came from); floats are written with 17 significant digits, so they read back bit for
bit.

MCAP (``--format foxglove``, the default for ``.mcap``): `record.foxglove_export`, one
protobuf message per sample on the acquisition timeline.

Every format is written in one streaming pass over the recording, in bounded memory: NPZ
arrays go to temporary files as they come and are then copied into the archive behind
their .npy headers; CSV rows are formatted in blocks of `CSV_BLOCK` samples.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, OutputError, RecordingError
from microforce.bus.frame import Frame
from microforce.bus.process import run_main
from microforce.bus.progress import Progress
from microforce.record.arrays import Recording, StreamArrays
from microforce.record.reader import RecordedMessage, read_info, read_messages
from microforce.record.summary import Summary
from microforce.record.timeline import publish_span

log = logging.getLogger("microforce")
FORMATS = {".npz": "npz", ".csv": "csv", ".mcap": "foxglove"}
CSV_BLOCK = 16384


@dataclass(frozen=True)
class ExportConfig:
    source: Path
    output: Path
    keys: tuple[str, ...] = ()
    compress: bool = False
    format: str = "npz"
    max_rate_hz: float = 0.0
    overwrite: bool = False
    progress: bool = True


def parse_args(argv: list[str] | None) -> ExportConfig:
    parser = parser_for("export", "recorded streams as NPZ or CSV arrays, or a Foxglove MCAP")
    parser.add_argument("source", type=Path, metavar="FILE.mcap")
    parser.add_argument(
        "-o", "--output", type=Path, required=True, metavar="OUT.npz|OUT.csv|OUT.mcap"
    )
    parser.add_argument(
        "--format",
        choices=("npz", "csv", "foxglove"),
        default=None,
        help="default: from -o's suffix (.npz, .csv, .mcap = foxglove)",
    )
    parser.add_argument(
        "--key", action="append", default=[], metavar="KEY", help="export only this key"
    )
    parser.add_argument("--compress", action="store_true", help="zip-compress the NPZ")
    parser.add_argument(
        "--max-rate-hz",
        type=float,
        default=0.0,
        metavar="HZ",
        help="foxglove: keep one sample in N so that at most HZ remain per stream "
        "(default 0: every sample)",
    )
    parser.add_argument("--overwrite", action="store_true", help="foxglove: replace -o")
    parser.add_argument("--no-progress", action="store_true", help="no progress on stderr")
    args = parser.parse_args(argv)
    output: Path = args.output
    implied = FORMATS.get(output.suffix)
    if implied is None:
        raise ConfigError(f"-o {output}: must end in .npz, .csv or .mcap")
    fmt = args.format or implied
    if FORMATS.get(output.suffix) != fmt:
        wanted = next(s for s, f in FORMATS.items() if f == fmt)
        raise ConfigError(f"-o {output}: --format {fmt} writes a {wanted} file")
    if not args.source.is_file():
        raise ConfigError(f"{args.source}: no such file")
    if not output.parent.is_dir():
        raise ConfigError(f"-o {output}: directory {output.parent} does not exist")
    if not (np.isfinite(args.max_rate_hz) and args.max_rate_hz >= 0):
        raise ConfigError("--max-rate-hz must be >= 0 (0: every sample)")
    if args.max_rate_hz and fmt != "foxglove":
        raise ConfigError("--max-rate-hz goes with --format foxglove (arrays keep every sample)")
    if fmt == "foxglove":
        if output.exists() and not args.overwrite:
            raise ConfigError(f"-o {output}: exists; give --overwrite to replace it")
        if output.resolve() == args.source.resolve():
            raise ConfigError(f"-o {output}: is the input")
    return ExportConfig(
        args.source,
        output,
        tuple(args.key),
        args.compress,
        fmt,
        args.max_rate_hz,
        args.overwrite,
        progress=not args.no_progress,
    )


def csv_path(output: Path, key: str) -> Path:
    """The CSV file of stream `key` for ``-o output``."""
    return output.with_name(f"{output.stem}.{key.replace('/', '.')}.csv")


def _csv_block(
    t_ns: npt.NDArray[np.int64],
    origin_ns: int,
    channels: list[npt.NDArray[np.float64]],
    frame_seq: npt.NDArray[np.uint64],
) -> str:
    t_s = (t_ns - origin_ns) / 1e9
    columns = [t_ns.astype(str), np.char.mod("%.9f", t_s)]
    columns += [np.char.mod("%.17g", values) for values in channels]
    columns.append(frame_seq.astype(str))
    rows = columns[0]
    for column in columns[1:]:
        rows = np.char.add(np.char.add(rows, ","), column)
    return "\n".join(rows.tolist()) + "\n"


def csv_header(channels: Iterable[str]) -> str:
    return ",".join(["t_ns", "t_s", *channels, "frame_seq"]) + "\n"


def write_csv(stream: StreamArrays, path: Path, *, origin_ns: int | None = None) -> None:
    """One loaded stream as CSV (`t_s` from `origin_ns`, default the stream's first sample)."""
    names = list(stream.channels)
    origin = int(stream.t_ns[0]) if origin_ns is None and stream.n_samples else origin_ns or 0
    frame_of_sample = np.repeat(stream.frame_seq, stream.frame_samples)
    with open(path, "w", encoding="ascii", newline="\n") as handle:
        handle.write(csv_header(names))
        for start in range(0, stream.n_samples, CSV_BLOCK):
            end = min(start + CSV_BLOCK, stream.n_samples)
            handle.write(
                _csv_block(
                    stream.t_ns[start:end],
                    origin,
                    [stream.channels[n][start:end] for n in names],
                    frame_of_sample[start:end],
                )
            )


def write_npz(recording: Recording, output: Path, *, compress: bool = False) -> None:
    """A loaded recording as NPZ (the command itself streams: `NpzStreams`)."""
    arrays = recording.arrays()
    save = np.savez_compressed if compress else np.savez
    with open(output, "wb") as handle:
        save(handle, allow_pickle=False, **arrays)


class _Spool:
    """One array's bytes, appended as they come, in a temporary file."""

    def __init__(self, directory: Path, dtype: str) -> None:
        self.dtype = np.dtype(dtype)
        # closed by copy_into or by the owner's close(), whatever happens
        self.handle: IO[bytes] = tempfile.TemporaryFile(dir=directory)  # noqa: SIM115
        self.length = 0

    def append(self, values: npt.NDArray[Any]) -> None:
        self.handle.write(np.ascontiguousarray(values, dtype=self.dtype).tobytes())
        self.length += int(values.shape[0])

    def copy_into(self, archive: zipfile.ZipFile, name: str) -> None:
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False}
        with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(member, {**header, "shape": (self.length,)})
            self.handle.seek(0)
            shutil.copyfileobj(self.handle, member, 1 << 20)
        self.handle.close()


class NpzStreams:
    """The NPZ export, fed frame by frame; `finish` writes the archive."""

    def __init__(self, output: Path, *, compress: bool) -> None:
        self.output = output
        self.compress = compress
        self._tmp = tempfile.TemporaryDirectory(dir=output.parent, prefix=".export-")
        self.spools: dict[str, _Spool] = {}
        self.channels: dict[str, tuple[str, ...]] = {}

    def _spool(self, name: str, dtype: str) -> _Spool:
        spool = self.spools.get(name)
        if spool is None:
            member = f"{name}.npy"
            if zipfile.ZipInfo(member).filename != member:  # zip rewrites it (e.g. at a NUL)
                raise RecordingError(f"{name!r} cannot name an NPZ member (a damaged key?)")
            spool = self.spools[name] = _Spool(Path(self._tmp.name), dtype)
        return spool

    def add(self, key: str, frame: Frame) -> None:
        names = tuple(frame.channels)
        known = self.channels.setdefault(key, names)
        if names != known:
            raise RecordingError(
                f"{key}: channels changed from {list(known)} to {list(names)} at seq {frame.seq}"
            )
        self._spool(f"{key}/t_ns", "<i8").append(frame.t_ns())
        for name in names:
            self._spool(f"{key}/{name}", "<f8").append(frame.channels[name])
        self._spool(f"{key}/frame_seq", "<u8").append(np.array([frame.seq], dtype=np.uint64))

    def finish(self) -> None:
        method = zipfile.ZIP_DEFLATED if self.compress else zipfile.ZIP_STORED
        try:
            with zipfile.ZipFile(self.output, "w", compression=method, allowZip64=True) as zf:
                for name, spool in self.spools.items():
                    spool.copy_into(zf, name)
        finally:
            self._tmp.cleanup()

    def close(self) -> None:
        for spool in self.spools.values():
            spool.handle.close()
        self._tmp.cleanup()


class CsvStreams:
    """The CSV export, fed frame by frame: one file per stream, rows written in blocks."""

    def __init__(self, output: Path, origin_ns: int) -> None:
        self.output = output
        self.origin_ns = origin_ns
        self.files: dict[str, IO[str]] = {}
        self.pending: dict[str, list[Frame]] = {}
        self.counts: dict[str, int] = {}
        self.paths: list[Path] = []

    def add(self, key: str, frame: Frame) -> None:
        handle = self.files.get(key)
        if handle is None:
            path = csv_path(self.output, key)
            # closed in close(), whatever happens
            handle = self.files[key] = open(path, "w", encoding="ascii", newline="\n")  # noqa: SIM115
            self.paths.append(path)
            handle.write(csv_header(frame.channels))
            self.pending[key], self.counts[key] = [], 0
        self.pending[key].append(frame)
        self.counts[key] += frame.n_samples
        if self.counts[key] >= CSV_BLOCK:
            self._write(key)

    def _write(self, key: str) -> None:
        frames = self.pending[key]
        if not frames:
            return
        names = list(frames[0].channels)
        self.files[key].write(
            _csv_block(
                np.concatenate([f.t_ns() for f in frames]),
                self.origin_ns,
                [np.concatenate([f.channels[n] for f in frames]) for n in names],
                np.concatenate([np.full(f.n_samples, f.seq, dtype=np.uint64) for f in frames]),
            )
        )
        self.pending[key], self.counts[key] = [], 0

    def finish(self) -> None:
        for key in self.files:
            self._write(key)
        self.close()

    def close(self) -> None:
        for handle in self.files.values():
            handle.close()


def _frames(messages: Iterable[RecordedMessage], summary: Summary) -> Iterable[tuple[str, Frame]]:
    for message in messages:
        if message.is_frame:
            summary.add(message)
            yield message.key, message.frame()


def run(config: ExportConfig) -> int:
    info = read_info(config.source)
    wanted = list(config.keys) or None
    info.check_keys(config.keys, config.source)
    if config.format == "foxglove":
        from microforce.record.foxglove_export import export_foxglove

        return export_foxglove(
            config.source,
            config.output,
            keys=config.keys,
            max_rate_hz=config.max_rate_hz,
            overwrite=config.overwrite,
            progress=config.progress,
        )
    origin_ns, _log, _end = publish_span(config.source, info)
    total = sum(n for k, n in info.counts.items() if wanted is None or k in wanted)
    summary = Summary()
    sink: NpzStreams | CsvStreams = (
        NpzStreams(config.output, compress=config.compress)
        if config.format == "npz"
        else CsvStreams(config.output, origin_ns)
    )
    try:
        with Progress("export", total=total, unit="msg", enabled=config.progress) as progress:
            messages = progress.track(read_messages(config.source, keys=wanted))
            for key, frame in _frames(messages, summary):
                sink.add(key, frame)
        if not summary.streams:
            raise RecordingError(f"{config.source}: no frame streams to export")
        sink.finish()
    except OSError as error:
        raise OutputError(f"cannot write {config.output}: {error.strerror}") from error
    finally:
        sink.close()
    for key, count in summary.streams.items():
        log.info(
            "%s: %d frames, %d samples, %d gap(s)", key, count.frames, count.samples, count.gaps
        )
    written = [config.output] if isinstance(sink, NpzStreams) else sink.paths
    log.info("wrote %s", ", ".join(map(str, written)))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("export", lambda: run(parse_args(argv)))
