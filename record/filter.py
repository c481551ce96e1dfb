"""`microforce filter IN.mcap -o OUT.mcap [--start S] [--end S] [--key K]...`: a part of a
recording, as a recording.

A frame is kept when its acquisition time (its first sample's, the message's publish_time)
lies in [start, end), counted in seconds from the recording's first acquisition time, the
same positions as `replay --start/--end`: exactly the frames in the window, whole, unchanged.
A status message is stamped with its receive time, so it is kept when that time lies in the
same window counted from the recording's first receive time. ``--key`` keeps only those
keys (repeatable). One streaming pass, bounded memory; the metadata (run, models) is carried
over, with a ``microforce.derived`` record of the window.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.process import run_main
from microforce.bus.progress import Progress
from microforce.record.reader import read_info, read_messages, read_metadata
from microforce.record.rewrite import check_output, copy_message, copy_metadata, write_derived
from microforce.record.summary import Summary
from microforce.record.timeline import publish_span
from microforce.record.writer import SessionWriter

log = logging.getLogger("microforce")


@dataclass(frozen=True)
class FilterConfig:
    source: Path
    output: Path
    start_secs: float = 0.0
    end_secs: float | None = None
    keys: tuple[str, ...] = ()
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_secs) and self.start_secs >= 0):
            raise ConfigError("--start must be a number of seconds >= 0")
        if self.end_secs is not None and not (
            math.isfinite(self.end_secs) and self.end_secs > self.start_secs
        ):
            raise ConfigError("--end must be a number of seconds after --start")


def parse_args(argv: list[str] | None) -> FilterConfig:
    parser = parser_for("filter", "a time window or some keys of a recording, as a recording")
    parser.add_argument("source", type=Path, metavar="IN.mcap")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.mcap")
    parser.add_argument(
        "--start", type=float, default=0.0, metavar="SECS", help="from this acquisition time"
    )
    parser.add_argument(
        "--end", type=float, default=None, metavar="SECS", help="up to (not including) this one"
    )
    parser.add_argument(
        "--key", action="append", default=[], metavar="KEY", help="keep this key (repeatable)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing -o")
    parser.add_argument("--no-progress", action="store_true", help="no progress on stderr")
    args = parser.parse_args(argv)
    config = FilterConfig(
        source=args.source,
        output=args.output,
        start_secs=args.start,
        end_secs=args.end,
        keys=tuple(args.key),
        overwrite=args.overwrite,
        progress=not args.no_progress,
    )
    check_output(config.output, [config.source], overwrite=config.overwrite)
    return config


def run(config: FilterConfig) -> int:
    info = read_info(config.source)
    info.check_keys(config.keys, config.source)
    origin, _origin_log, _end = publish_span(config.source, info)
    first_log = info.start_log_ns or 0
    start_ns = round(config.start_secs * 1e9)
    end_ns = None if config.end_secs is None else round(config.end_secs * 1e9)

    def inside(position_ns: int) -> bool:
        return position_ns >= start_ns and (end_ns is None or position_ns < end_ns)

    wanted = set(config.keys) if config.keys else None
    total = sum(n for k, n in info.counts.items() if wanted is None or k in wanted)
    kept = Summary()
    with (
        SessionWriter(config.output) as writer,
        Progress("filter", total=total, unit="msg", enabled=config.progress) as progress,
    ):
        copy_metadata(writer, read_metadata(config.source))
        write_derived(
            writer,
            "filter",
            source=str(config.source),
            start_s=config.start_secs,
            end_s=config.end_secs,
            keys=list(config.keys),
        )
        for message in progress.track(read_messages(config.source, keys=wanted)):
            if message.is_frame:
                keep = inside(message.publish_time_ns - origin)
            else:
                keep = inside(message.log_time_ns - first_log)
            if keep:
                copy_message(writer, message)
                kept.add(message)
    frames = sum(s.frames for s in kept.streams.values())
    if not kept.messages:
        log.warning("the window [%g, %s) s holds no message", config.start_secs, config.end_secs)
    log.info(
        "wrote %s: %d frames of %d stream(s) and %d status messages",
        config.output,
        frames,
        len(kept.streams),
        sum(kept.status.values()) + sum(kept.foreign.values()),
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("filter", lambda: run(parse_args(argv)))
