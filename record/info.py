"""`microforce info FILE.mcap [--json]`: what a recording holds, like `ros2 bag info`.

Per frame stream: frames, samples, gaps and lost frames, acquisition-time span, the real rate
(samples over that span) and the nominal one (from the sample period); the sensors, their
recorded models, the run's metadata (command, host, start), the segment (a rotated
recording's index and its predecessor) and the status keys. One streaming pass over the
file (frame headers only): bounded memory whatever the file's size.

``--json`` prints one object::

    {"file": ..., "size_bytes": n, "messages": n, "duration_s": x,
     "start_ns": n, "end_ns": n, "log_start_ns": n, "log_end_ns": n,
     "streams": {"microforce/s1/adc": {"frames": n, "samples": n, "gaps": n,
                 "lost_frames": n, "rate_hz": x, "nominal_rate_hz": x, "channels": [...],
                 "span_s": x, ...}},
     "status": {"microforce/s1/status/acquire": n}, "foreign": {"/other/key": n},
     "sensors": ["s1"],
     "models": {"s1": {"name": ..., "period_s": x, ...}}, "run": {...},
     "segment": {"index": 0, "previous": ""}}
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.process import run_main
from microforce.bus.progress import Progress
from microforce.record.layout import RUN_METADATA
from microforce.record.models import recorded_models
from microforce.record.reader import read_info, read_messages, read_metadata
from microforce.record.summary import Summary, summarise


@dataclass(frozen=True)
class InfoConfig:
    source: Path
    as_json: bool = False
    progress: bool = True


def parse_args(argv: list[str] | None) -> InfoConfig:
    parser = parser_for("info", "what a recording holds: streams, counts, rates, gaps, models")
    parser.add_argument("source", type=Path, metavar="FILE.mcap")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--no-progress", action="store_true", help="no progress on stderr")
    args = parser.parse_args(argv)
    if not args.source.is_file():
        raise ConfigError(f"{args.source}: no such file")
    return InfoConfig(args.source, as_json=args.json, progress=not args.no_progress)


def _decoded(value: str) -> Any:
    try:
        return json.loads(value)
    except ValueError:
        return value


def describe(path: Path, *, progress: bool = False) -> dict[str, Any]:
    """The recording's description (the ``--json`` object)."""
    total = sum(read_info(path).counts.values())
    with Progress("info", total=total, unit="msg", enabled=progress) as shown:
        summary: Summary = summarise(shown.track(read_messages(path)))
    metadata = read_metadata(path)
    run = {k: _decoded(v) for k, v in metadata.get(RUN_METADATA, {}).items()}
    models = {
        sensor: {
            "name": model.name,
            "period_s": model.period_s,
            "k1_m_per_n": model.k1_m_per_n,
            "k2_m_per_v": model.k2_m_per_v,
            "measurement_var_m2": model.measurement_var_m2,
            "input_var_v2": model.input_var_v2,
        }
        for sensor, model in recorded_models(metadata, source=path).items()
    }
    return {
        "file": str(path),
        "size_bytes": path.stat().st_size,
        "messages": summary.messages,
        "duration_s": round(summary.duration_s, 9),
        "start_ns": summary.start_ns,
        "end_ns": summary.end_ns,
        "log_start_ns": summary.first_log_ns,
        "log_end_ns": summary.last_log_ns,
        "streams": {key: count.to_dict() for key, count in sorted(summary.streams.items())},
        "status": dict(sorted(summary.status.items())),
        "foreign": dict(sorted(summary.foreign.items())),
        "sensors": summary.sensors,
        "models": models,
        "run": run,
        "segment": {
            "index": run.get("segment", 0),
            "previous": run.get("previous_segment", ""),
        },
    }


def render(info: dict[str, Any]) -> str:
    """The description as a few lines for a person."""
    lines = [
        f"file:      {info['file']} ({info['size_bytes'] / 1e6:.2f} MB, "
        f"{info['messages']} messages)",
        f"duration:  {info['duration_s']:.3f} s of acquisition time",
        f"sensors:   {', '.join(info['sensors']) or '-'}",
    ]
    run = info["run"]
    if run:
        command = run.get("command")
        if isinstance(command, list):
            lines.append(f"command:   {' '.join(map(str, command))}")
        if "host" in run:
            lines.append(f"host:      {run['host']}")
    segment = info["segment"]
    if segment["index"] or segment["previous"]:
        lines.append(f"segment:   {segment['index']} (after {segment['previous'] or '-'})")
    for sensor, model in info["models"].items():
        lines.append(f"model:     {sensor}: {model['name']}")
    lines.append("streams:")
    width = max((len(k) for k in info["streams"]), default=10)
    for key, s in info["streams"].items():
        lines.append(
            f"  {key:<{width}}  {s['frames']:>8} frames {s['samples']:>11} samples "
            f"{s['rate_hz']:>10.1f} Hz  {s['span_s']:>9.3f} s  "
            f"{s['gaps']} gap(s), {s['lost_frames']} lost  [{', '.join(s['channels'])}]"
        )
    if info["status"]:
        lines.append("status:")
        for key, n in info["status"].items():
            lines.append(f"  {key}  {n} messages")
    for key, n in info["foreign"].items():
        lines.append(f"other:     {key}  {n} JSON messages (not microforce)")
    return "\n".join(lines)


def run(config: InfoConfig) -> int:
    info = describe(config.source, progress=config.progress)
    if not info["streams"] and not info["status"]:
        raise RecordingError(
            f"{config.source}: no microforce data (no frame stream or status channel)"
        )
    if config.as_json:
        print(json.dumps(info, sort_keys=False))
    else:
        print(render(info))
    sys.stdout.flush()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("info", lambda: run(parse_args(argv)))
