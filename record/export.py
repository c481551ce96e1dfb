"""`microforce export FILE.mcap -o OUT.npz|OUT.csv`: recorded frame streams as arrays.

NPZ: one array per name, for every frame stream K (its key, e.g. ``microforce/s1/adc``):
``K/t_ns`` (int64, one per sample), ``K/<channel>`` (float64, one per sample) and
``K/frame_seq`` (uint64, one per frame). Load it with ``numpy.load(OUT.npz)[name]``.

CSV: one file per stream, ``OUT.<key with '/' as '.'>.csv`` (e.g.
``out.microforce.s1.adc.csv``), with a header row and the columns ``t_ns``, each channel, and
``frame_seq`` (the frame each sample came from); floats are written with 17 significant
digits, so they read back bit for bit.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, OutputError, RecordingError
from microforce.bus.process import run_main
from microforce.record.arrays import Recording, StreamArrays, load

FORMATS = (".npz", ".csv")


@dataclass(frozen=True)
class ExportConfig:
    source: Path
    output: Path
    keys: tuple[str, ...] = ()
    compress: bool = False


def parse_args(argv: list[str] | None) -> ExportConfig:
    parser = parser_for("export", "recorded streams as NPZ or CSV arrays")
    parser.add_argument("source", type=Path, metavar="FILE.mcap")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.npz|OUT.csv")
    parser.add_argument(
        "--key", action="append", default=[], metavar="KEY", help="export only this key"
    )
    parser.add_argument("--compress", action="store_true", help="zip-compress the NPZ")
    args = parser.parse_args(argv)
    if args.output.suffix not in FORMATS:
        raise ConfigError(f"-o {args.output}: must end in .npz or .csv")
    if not args.source.is_file():
        raise ConfigError(f"{args.source}: no such file")
    if not args.output.parent.is_dir():
        raise ConfigError(f"-o {args.output}: directory {args.output.parent} does not exist")
    return ExportConfig(args.source, args.output, tuple(args.key), args.compress)


def csv_path(output: Path, key: str) -> Path:
    """The CSV file of stream `key` for ``-o output``."""
    return output.with_name(f"{output.stem}.{key.replace('/', '.')}.csv")


def write_npz(recording: Recording, output: Path, *, compress: bool = False) -> None:
    arrays = recording.arrays()
    save = np.savez_compressed if compress else np.savez
    with open(output, "wb") as handle:
        save(handle, allow_pickle=False, **arrays)


def write_csv(stream: StreamArrays, path: Path) -> None:
    names = list(stream.channels)
    frame_of_sample = np.repeat(stream.frame_seq, stream.frame_samples)
    with open(path, "w", encoding="ascii", newline="\n") as handle:
        handle.write(",".join(["t_ns", *names, "frame_seq"]) + "\n")
        block = 65536
        for start in range(0, stream.n_samples, block):
            end = min(start + block, stream.n_samples)
            columns = [stream.t_ns[start:end].astype(str)]
            columns += [np.char.mod("%.17g", stream.channels[name][start:end]) for name in names]
            columns.append(frame_of_sample[start:end].astype(str))
            rows = np.char.add(columns[0], "")
            for column in columns[1:]:
                rows = np.char.add(np.char.add(rows, ","), column)
            handle.write("\n".join(rows.tolist()))
            handle.write("\n")


def run(config: ExportConfig) -> int:
    recording = load(config.source, keys=config.keys or None)
    if not recording.streams:
        raise RecordingError(f"{config.source}: no frame streams to export")
    try:
        if config.output.suffix == ".npz":
            write_npz(recording, config.output, compress=config.compress)
            written = [config.output]
        else:
            written = []
            for key, stream in recording.streams.items():
                path = csv_path(config.output, key)
                write_csv(stream, path)
                written.append(path)
    except OSError as error:
        raise OutputError(f"cannot write {config.output}: {error.strerror}") from error
    for key, stream in recording.streams.items():
        print(
            f"{key}: {stream.frame_seq.shape[0]} frames, {stream.n_samples} samples, "
            f"{stream.gaps} gap(s)",
            file=sys.stderr,
        )
    print("wrote " + ", ".join(map(str, written)), file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("export", lambda: run(parse_args(argv)))
