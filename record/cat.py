"""`microforce cat FILE.mcap [--key K]... [--json] [--limit N]`: a recording's messages as
lines, in file order, streamed (bounded memory).

Text, one line per message: the acquisition time in seconds since the first frame, the key,
and for a frame its seq, sample count, period and each channel's first value; for a status
message its process and state. ``--json``, one object per line: a frame as ``{"key", "seq",
"t0_ns", "period_ns", "log_time_ns", "flags", "t_ns": [...], "<channel>": [...]}`` (every
sample, its acquisition time in ``t_ns``), any other message as ``{"key", "log_time_ns",
"message": {...}}``.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.process import run_main
from microforce.record.reader import RecordedMessage, read_info, read_messages
from microforce.record.timeline import publish_span


@dataclass(frozen=True)
class CatConfig:
    source: Path
    keys: tuple[str, ...] = ()
    as_json: bool = False
    limit: int | None = None


def parse_args(argv: list[str] | None) -> CatConfig:
    parser = parser_for("cat", "a recording's messages as lines (frames, status)")
    parser.add_argument("source", type=Path, metavar="FILE.mcap")
    parser.add_argument(
        "--key", action="append", default=[], metavar="KEY", help="only this key (repeatable)"
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="the first N only")
    args = parser.parse_args(argv)
    if args.limit is not None and args.limit < 1:
        raise ConfigError("--limit must be at least 1")
    if not args.source.is_file():
        raise ConfigError(f"{args.source}: no such file")
    return CatConfig(args.source, tuple(args.key), args.json, args.limit)


def frame_json(message: RecordedMessage) -> dict[str, Any]:
    frame = message.frame()
    out: dict[str, Any] = {
        "key": message.key,
        "seq": frame.seq,
        "t0_ns": frame.t0_ns,
        "period_ns": frame.period_ns,
        "log_time_ns": message.log_time_ns,
        "flags": frame.flags,
        "t_ns": frame.t_ns().tolist(),
    }
    for name, values in frame.channels.items():
        out[name] = values.tolist()
    return out


def line(message: RecordedMessage, origin_ns: int) -> str:
    if message.is_frame:
        frame = message.frame()
        values = " ".join(f"{n}={v[0]:.6g}" for n, v in frame.channels.items())
        return (
            f"{(frame.t0_ns - origin_ns) / 1e9:12.6f} {message.key} seq={frame.seq} "
            f"n={frame.n_samples} period_ns={frame.period_ns} {values}"
        )
    try:
        body = message.json()
    except ValueError:
        body = None
    what = (
        f"process={body.get('process')} state={body.get('state')}"
        if isinstance(body, dict)
        else f"{len(message.payload)} bytes"
    )
    return f"{(message.publish_time_ns - origin_ns) / 1e9:12.6f} {message.key} {what}"


def write(config: CatConfig, out: TextIO) -> int:
    info = read_info(config.source)
    info.check_keys(config.keys, config.source)
    try:
        origin: int | None = publish_span(config.source, info)[0]
    except RecordingError:  # no frames: times from the first message
        origin = None
    count = 0
    for message in read_messages(config.source, keys=config.keys or None):
        if origin is None:
            origin = message.publish_time_ns
        if config.as_json:
            if message.is_frame:
                record: dict[str, Any] = frame_json(message)
            else:
                try:
                    body = message.json()
                except ValueError:
                    body = None
                record = {"key": message.key, "log_time_ns": message.log_time_ns, "message": body}
            out.write(json.dumps(record) + "\n")
        else:
            out.write(line(message, origin) + "\n")
        count += 1
        if config.limit is not None and count >= config.limit:
            break
    out.flush()
    return count


def run(config: CatConfig) -> int:
    write(config, sys.stdout)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("cat", lambda: run(parse_args(argv)))
