"""The `acquire --source sim|file|serial` flags, parsed once into a frozen `SourceSpec`.

Each flag belongs to one source; a flag given for another source is a usage error (exit 2),
so nothing a user asked for is silently ignored. `open_source` then opens the file or port
(a missing file, an unknown channel, a wrong sample rate, a port that cannot be opened: a
one-line ConfigError) before any Zenoh session exists.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

from microforce.acquire.channels import Scaling, parse_assignments
from microforce.acquire.filesource import FileSource, max_samples_for
from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.readers import FileSpec
from microforce.acquire.serialproto import PROTOCOLS
from microforce.acquire.serialsource import SerialSource, SerialSpec
from microforce.acquire.source import SOURCES, FrameSource, SimSource
from microforce.bus.errors import ConfigError

SIM_ONLY = (
    "voltage",
    "force",
    "seed",
    "noise_scale",
    "noise_shape",
    "noise_corner_hz",
    "mismatch_gain",
    "mismatch_resonance",
    "mismatch_damping",
    "vout_adc_bits",
    "vout_range_v",
    "vin_adc_bits",
    "vin_range_v",
)
REAL_ONLY = ("channel", "scale", "offset")
FILE_ONLY = ("input", "rate_hz", "loop")
SERIAL_ONLY = ("port", "baud", "protocol", "clock_tolerance_ms")


@dataclass(frozen=True)
class SourceSpec:
    """Which source, and its settings (None for the ones that do not apply)."""

    kind: str = "sim"
    file: FileSpec | None = None
    serial: SerialSpec | None = None
    scaling: Scaling = field(default_factory=Scaling)
    loop: bool = False

    def __post_init__(self) -> None:
        if self.kind not in SOURCES:
            raise ConfigError(f"--source must be one of {', '.join(SOURCES)}, got {self.kind!r}")
        if (self.kind == "file") != (self.file is not None):
            raise ConfigError("--source file needs --input PATH")
        if (self.kind == "serial") != (self.serial is not None):
            raise ConfigError("--source serial needs --port DEVICE")


def add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of the file and serial sources (acquire only; `up` simulates)."""
    group = parser.add_argument_group("source")
    group.add_argument(
        "--source",
        choices=SOURCES,
        default="sim",
        help="where the adc samples come from: the simulator (default), a file or a serial board",
    )
    group.add_argument(
        "--input",
        type=Path,
        default=None,
        metavar="PATH",
        help="file source: a .tdms, .wav, .csv or .npz file",
    )
    group.add_argument(
        "--channel",
        action="append",
        default=[],
        metavar="v_in=SPEC",
        help="where a channel is in the file: TDMS GROUP/CHANNEL, WAV index, CSV column, NPZ "
        "array (repeat for v_in and v_out; defaults: v_in_v/v_out_v, WAV 0/1)",
    )
    group.add_argument(
        "--scale",
        action="append",
        default=[],
        metavar="v_in=X",
        help="volts per file or board unit for a channel (default 1): volts = raw*X + offset",
    )
    group.add_argument(
        "--offset",
        action="append",
        default=[],
        metavar="v_in=X",
        help="volts added after --scale (default 0)",
    )
    group.add_argument(
        "--rate-hz",
        type=float,
        default=None,
        help="file source: the sample rate, for files that do not state it (overrides the file)",
    )
    group.add_argument(
        "--loop", action="store_true", help="file source: start again at the end, forever"
    )
    group.add_argument("--port", default=None, metavar="DEVICE", help="serial source: the port")
    group.add_argument(
        "--baud", type=int, default=115_200, help="serial source: bit rate (default 115200)"
    )
    group.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="binary",
        help="serial source: the board's protocol (docs/serial-protocol.md; default binary)",
    )
    group.add_argument(
        "--clock-tolerance-ms",
        type=float,
        default=5.0,
        help="serial source: how far the board's clock may disagree with the host's before "
        "t0 is re-anchored (default 5)",
    )


def _given(
    parser: argparse.ArgumentParser, args: argparse.Namespace, names: tuple[str, ...]
) -> list[str]:
    """The flags among `names` whose value differs from their default."""
    return [
        "--" + name.replace("_", "-")
        for name in names
        if getattr(args, name, None) != parser.get_default(name)
    ]


def source_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> SourceSpec:
    """The SourceSpec the flags describe; a flag that does not apply to the source is an
    error."""
    kind = args.source
    owners = {
        "sim": SIM_ONLY,
        "file": REAL_ONLY + FILE_ONLY,
        "serial": REAL_ONLY + SERIAL_ONLY,
    }
    allowed = set(owners[kind])
    for owner, names in owners.items():
        if owner == kind:
            continue
        wrong = _given(parser, args, tuple(n for n in names if n not in allowed))
        if wrong:
            raise ConfigError(f"{', '.join(wrong)}: only for --source {owner}, not {kind}")
    if kind == "serial" and args.pace != "realtime":
        raise ConfigError("--pace: not for --source serial (the board sets the pace)")
    if kind == "sim":
        return SourceSpec()
    channels = parse_assignments("--channel", args.channel, numeric=False)
    scaling = Scaling.from_flags(args.scale, args.offset)
    if kind == "file":
        if args.input is None:
            raise ConfigError("--source file needs --input PATH (.tdms, .wav, .csv or .npz)")
        spec = FileSpec(
            path=args.input,
            v_in=str(channels["v_in"]) if "v_in" in channels else None,
            v_out=str(channels["v_out"]) if "v_out" in channels else None,
            rate_hz=args.rate_hz,
        )
        return SourceSpec(kind="file", file=spec, scaling=scaling, loop=args.loop)
    if channels:
        raise ConfigError("--channel does not apply to --source serial (the protocol fixes them)")
    if args.port is None:
        raise ConfigError("--source serial needs --port DEVICE (e.g. /dev/ttyACM0)")
    serial_spec = SerialSpec(
        port=args.port,
        baud=args.baud,
        protocol=args.protocol,
        clock_tolerance_ms=args.clock_tolerance_ms,
    )
    return SourceSpec(kind="serial", serial=serial_spec, scaling=scaling)


def open_source(
    spec: SourceSpec,
    front_end: FrontEndConfig,
    *,
    n_frames: int | None,
    duration_secs: float | None,
    start_ns: int,
) -> FrameSource:
    """Open the source the spec names (its file or port): ConfigError if it cannot be."""
    model = front_end.model
    max_samples = max_samples_for(duration_secs, front_end.frame_samples, model.period_s)
    if spec.kind == "file":
        assert spec.file is not None
        return FileSource(
            spec.file,
            sensor=front_end.sensor,
            frame_samples=front_end.frame_samples,
            period_ns=model.period_ns,
            model_name=model.name,
            scaling=spec.scaling,
            loop=spec.loop,
            max_samples=max_samples,
        )
    if spec.kind == "serial":
        assert spec.serial is not None
        return SerialSource(
            spec.serial,
            sensor=front_end.sensor,
            frame_samples=front_end.frame_samples,
            period_ns=model.period_ns,
            scaling=spec.scaling,
            max_samples=max_samples,
        )
    return SimSource(FrontEnd(front_end, start_ns=start_ns), n_frames=n_frames)
