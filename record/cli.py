"""`microforce record -o FILE.mcap`: record microforce keys to MCAP, losslessly.

A thin Zenoh shell around `microforce.record.recorder`, on the process kit
(`microforce.bus.node`): one FIFO subscription for the first ``--key`` (default: every
microforce key), further ones forwarded into it; received on the main thread, which alone
writes, so rotation (SIGHUP, --rotate-size, --rotate-secs) happens between two messages and
loses none. A full FIFO pushes back on the BLOCK publishers instead of dropping.

The main loop validates, stamps the receive time (log_time) and appends to the open chunk;
chunks are compressed and written on `microforce.record.reader`'s helper threads (zstd,
crc32 and write release the GIL). Its timers flush the open chunk (``--flush-secs``: what a
crash can lose), check rotation and ask the estimator for the models of new sensors.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh
from mcap.writer import CompressionType

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.clock import SteadyWallClock
from microforce.bus.errors import ConfigError, OutputError
from microforce.bus.node import Node
from microforce.bus.process import host_name, run_main, stop_child
from microforce.bus.progress import Progress
from microforce.bus.session import ZenohOptions, add_zenoh_arguments, zenoh_options_from_args
from microforce.record.recorder import (
    Recorder,
    Rotation,
    SegmentedWriter,
    parse_size,
    previous_run_losses,
    refuse_existing,
)

log = logging.getLogger("microforce")
PROCESS = "record"
COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
BATCH = 512  # messages taken from the FIFO at once, before the loop looks at the clock
HOUSEKEEPING_SECS = 0.1  # rotation by size or age, SIGHUP, models of new sensors
MODEL_QUERY_SECS = 1.0


@dataclass(frozen=True)
class RecordConfig:
    output: Path
    key_exprs: tuple[str, ...] = (keys.ALL_KEYS,)
    sensors: tuple[str, ...] = ()  # reported in status from the start
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    flush_secs: float = 1.0
    rotation: Rotation = field(default_factory=Rotation)
    queue_depth: int = 16384
    # Chunks are compressed on a helper thread; 256 KiB costs zstd level 1 the least CPU per
    # byte on sensor frames, at about the same ratio as larger chunks.
    chunk_size: int = 256 << 10
    compression: str = "zstd"
    argv: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.flush_secs) and 0 < self.flush_secs <= 60):
            raise ConfigError("--flush-secs must be in (0, 60]")
        secs = self.rotation.max_secs
        if secs is not None and not (math.isfinite(secs) and secs > 0):
            raise ConfigError("--rotate-secs must be a positive number of seconds")
        if self.queue_depth < 16:
            raise ConfigError("--queue-depth must be at least 16")


def parse_args(argv: list[str] | None) -> RecordConfig:
    parser = parser_for(PROCESS, "record microforce keys to an MCAP file")
    parser.add_argument(
        "-o", "--output", type=Path, required=True, metavar="FILE.mcap", help="the recording"
    )
    parser.add_argument(
        "--key",
        action="append",
        default=[],
        metavar="KEYEXPR",
        help=f"key expression to record, repeatable (default: {keys.ALL_KEYS})",
    )
    parser.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="ID",
        help="record every key of this sensor (microforce/ID/**), repeatable; its status is "
        "published from the start, before any data arrives",
    )
    parser.add_argument(
        "--flush-secs",
        type=float,
        default=1.0,
        help="close the open chunk this often: what a crash can lose (default 1)",
    )
    parser.add_argument(
        "--rotate-size",
        default=None,
        metavar="BYTES",
        help="start a new file when this one reaches this size (e.g. 500M, 2G)",
    )
    parser.add_argument(
        "--rotate-secs",
        type=float,
        default=None,
        metavar="SECS",
        help="start a new file this often (SIGHUP also starts one)",
    )
    parser.add_argument(
        "--compression",
        choices=sorted(COMPRESSIONS),
        default="zstd",
        help="chunk compression (default zstd; none writes faster, about 4x bigger)",
    )
    parser.add_argument(
        "--queue-depth",
        type=int,
        default=16384,
        help="messages buffered per subscription before publishers are slowed (default 16384)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing recording at -o (default: refuse, exit 2)",
    )
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    output: Path = args.output
    if output.suffix != ".mcap":
        raise ConfigError(f"-o {output}: the recording must end in .mcap")
    if output.is_dir():
        raise ConfigError(f"-o {output}: is a directory")
    if not output.parent.is_dir():
        raise ConfigError(f"-o {output}: directory {output.parent} does not exist")
    if not args.overwrite:
        refuse_existing(output)
    sensors = tuple(keys.check_sensor(sensor) for sensor in args.sensor)
    key_exprs = tuple(keys.sensor_keys(sensor) for sensor in sensors) + tuple(args.key)
    key_exprs = distinct_key_exprs(key_exprs or (keys.ALL_KEYS,))
    rotation = Rotation(
        max_bytes=parse_size(args.rotate_size) if args.rotate_size is not None else None,
        max_secs=args.rotate_secs,
    )
    return RecordConfig(
        output=output,
        key_exprs=key_exprs,
        sensors=sensors,
        zenoh=zenoh_options_from_args(args),
        flush_secs=args.flush_secs,
        rotation=rotation,
        queue_depth=args.queue_depth,
        compression=args.compression,
        argv=tuple(sys.argv[1:] if argv is None else argv),
    )


def distinct_key_exprs(exprs: tuple[str, ...]) -> tuple[str, ...]:
    """The expressions to subscribe to, none of them overlapping another.

    Each is one subscription, so a key matched by two would be recorded twice. One included
    in another (``--sensor s1 --key microforce/s1/adc``) is dropped, the wider one records it;
    two that only partly overlap (``microforce/*/adc`` and ``microforce/s1/**``) are refused.
    """
    parsed: list[tuple[str, zenoh.KeyExpr]] = []
    for expr in exprs:
        try:
            parsed.append((expr, zenoh.KeyExpr(expr)))
        except zenoh.ZError as error:
            raise ConfigError(f"--key {expr!r}: not a valid key expression ({error})") from None
    kept: list[tuple[str, zenoh.KeyExpr]] = []
    for index, (expr, key_expr) in enumerate(parsed):
        wider = next(
            (
                other
                for j, (other, other_expr) in enumerate(parsed)
                if j != index
                and other_expr.includes(key_expr)
                and (not key_expr.includes(other_expr) or j < index)  # equal: keep the first
            ),
            None,
        )
        if wider is not None:
            log.info("--key %s: already recorded by %s", expr, wider)
            continue
        for other, other_expr in kept:
            if other_expr.intersects(key_expr):
                raise ConfigError(
                    f"--key {expr!r} overlaps {other!r}: the keys both match would be "
                    "recorded twice; give one expression that covers both, or ones that "
                    "do not overlap"
                )
        kept.append((expr, key_expr))
    return tuple(expr for expr, _ in kept)


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for package in ("microforce", "eclipse-zenoh", "mcap", "numpy"):
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            out[package] = "unknown"
    return out


class ModelQueries:
    """Asks the estimator for the model of each sensor; stores each reply as it comes (on
    the main thread), without waiting for it."""

    def __init__(self, node: Node, writer: SegmentedWriter) -> None:
        self.node = node
        self.writer = writer

    def ask(self, sensor: str) -> None:
        self.node.get(keys.model_key(sensor), self._store, timeout_secs=MODEL_QUERY_SECS)

    def _store(self, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            error = reply.err.payload.to_string() if reply.err is not None else "?"
            if error != "Timeout":  # Zenoh's word for "no (more) replies"
                log.warning("model query failed: %s", error)
            return
        sample = reply.ok
        try:
            info = keys.parse_key(str(sample.key_expr))
            text = sample.payload.to_string()
        except (ConfigError, ValueError) as error:
            log.error("ignored a model reply on %s: %s", sample.key_expr, error)
            return
        if info.kind == "model":
            self.writer.write_model(info.sensor, text)
            log.info("stored the model of sensor %s", info.sensor)


# The chunk writer compresses and writes on helper threads (chunks.py); each chunk needs
# the GIL a few times between its GIL-free zstd and write calls. With the main thread busy
# on small frames, the interpreter's default 5 ms switch interval made each of those waits
# up to 5 ms: the helpers, not the CPU, capped recording at ~35 MB/s (profile of bench
# recorder --frame-samples 250). 0.5 ms keeps them fed.
SWITCH_INTERVAL_SECS = 0.0005


class Salvage:
    """What a recorder that died left here: `microforce recover` on it, in a child process
    (its work never competes with recording for the GIL), into ``<stem>.recovered-<time>``,
    and then what the outage lost between that file and this run, per stream, in the status
    (``info.previous_run``) and the log. The unfinished file itself is kept."""

    def __init__(self, node: Node, recorder: Recorder, kept: Path) -> None:
        self.node = node
        self.recorder = recorder
        self.kept = kept
        self.output = kept.with_name(kept.name.replace(".unfinished-", ".recovered-", 1))
        self.report: dict[str, Any] | None = None
        self.logged: set[str] = set()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "microforce", "recover", str(kept), "-o", str(self.output),
             "--json"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        threading.Thread(target=self._wait, name="salvage", daemon=True).start()

    def _wait(self) -> None:
        out, _ = self.proc.communicate()
        self.node.post(lambda: self._done(self.proc.returncode, out))

    def _done(self, code: int, out: bytes) -> None:
        try:
            self.report = json.loads(out) if code == 0 else None
        except ValueError:
            self.report = None
        if self.report is None:
            log.error("could not salvage %s (recover exited %d)", self.kept, code)
            return
        log.info(
            "salvaged %d messages of the previous run from %s into %s",
            self.report["messages"],
            self.kept,
            self.output,
        )

    def losses(self) -> dict[str, Any] | None:
        """The previous run's file and, per stream seen since, what the outage lost."""
        if self.report is None:
            return None
        streams = previous_run_losses(
            {k: int(v) for k, v in self.report["last_end_ns_per_key"].items()},
            {k: int(v) for k, v in self.report["last_seq_per_key"].items()},
            self.recorder.first_frames(),
        )
        for key, loss in streams.items():
            if key not in self.logged:
                self.logged.add(key)
                log.warning(
                    "%s: %s frames (%.3f s) lost between the previous run (%s, last seq %d) "
                    "and this one (first seq %d)",
                    key,
                    "?" if loss["lost_frames"] is None else loss["lost_frames"],
                    loss["lost_secs"],
                    self.output.name,
                    loss["previous_last_seq"],
                    loss["first_seq"],
                )
        return {"file": str(self.output), "streams": streams}

    def close(self) -> None:
        stop_child(self.proc, 10.0, name="the salvage of the previous run")


def run(config: RecordConfig) -> int:
    rotate_requested = threading.Event()
    sys.setswitchinterval(SWITCH_INTERVAL_SECS)

    def on_hup(_signum: int, _frame: FrameType | None) -> None:
        rotate_requested.set()

    previous_hup = signal.signal(signal.SIGHUP, on_hup)
    try:
        with Node(PROCESS, config.zenoh, sensors=config.sensors) as node:
            board = node.board
            run_metadata: dict[str, Any] = {
                "command": ["microforce", "record", *config.argv],
                "keys": list(config.key_exprs),
                "host": host_name(),
                "started_ns": time.time_ns(),
                "flush_secs": config.flush_secs,
                "rotate_size_bytes": config.rotation.max_bytes,
                "rotate_secs": config.rotation.max_secs,
                "compression": config.compression,
                "versions": versions(),
                "zenoh": {"mode": config.zenoh.mode, "connect": list(config.zenoh.connect)},
            }
            writer = SegmentedWriter(
                config.output,
                run_metadata=run_metadata,
                rotation=config.rotation,
                chunk_size=config.chunk_size,
                compression=COMPRESSIONS[config.compression],
            )
            recorder = Recorder(writer, board)
            clock = SteadyWallClock()  # log times stay monotonic if the system clock steps
            salvages = [Salvage(node, recorder, kept) for kept in writer.unfinished]
            models = ModelQueries(node, writer)
            first, *others = config.key_exprs
            inbox = node.inbox(first, depth=config.queue_depth)
            for expr in others:
                inbox.also(expr)

            # Live counts on a terminal (a service's log gets the status, not a line a second).
            counts = Progress("record", unit="msg", enabled=sys.stderr.isatty())

            def refresh() -> None:
                messages = writer.messages_total + writer.current.messages_written
                board.info.update(
                    file=str(writer.path),
                    segments=len(writer.paths),
                    messages=messages,
                    rejected_messages=recorder.rejected_keys,
                )
                clock.check()
                board.info.update(clock.info())
                previous = [found for s in salvages if (found := s.losses()) is not None]
                if previous:
                    board.info["previous_run"] = previous[-1]
                if counts.is_bar:
                    gaps = sum(
                        stats.gaps
                        for status in list(board.sensors.values())
                        for stats in list(status.streams.values())
                    )
                    counts.note(
                        f"{writer.path.name}, {writer.current.bytes_on_disk / 1e6:.1f} MB, "
                        f"{gaps} gap(s), {recorder.rejected_keys} rejected"
                    )
                    counts.set(messages)

            def housekeeping() -> None:
                if rotate_requested.is_set() or writer.due():
                    rotate_requested.clear()
                    writer.rotate()
                for sensor in recorder.new_sensors:
                    if sensor not in writer.models:
                        models.ask(sensor)
                recorder.new_sensors.clear()

            refresh()
            node.every(config.flush_secs, lambda: writer.current.flush(sync=True))
            node.every(HOUSEKEEPING_SECS, housekeeping)
            node.every(0.5, refresh)
            node.forget_idle_sensors(recorder.forget)
            models.ask("*")
            node.running()
            log.info("recording %s to %s", ", ".join(config.key_exprs), config.output)
            try:
                for batch in inbox.batches(BATCH):
                    log_time_ns = clock.now_ns()
                    for sample in batch:
                        recorder.handle(
                            str(sample.key_expr), sample.payload.to_bytes(), log_time_ns
                        )
                    if recorder.new_sensors:
                        housekeeping()
                refresh()
            finally:
                for salvage in salvages:
                    salvage.close()
                counts.close()
                try:
                    writer.finish()  # also after an unexpected error: keep the file readable
                except OutputError:
                    if sys.exc_info()[0] is None:
                        raise
                    # else the write failure already on its way out says what became of it
            log.info(
                "recorded %d messages to %s",
                writer.messages_total,
                ", ".join(map(str, writer.paths)),
            )
    finally:
        signal.signal(signal.SIGHUP, previous_hup)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(PROCESS, lambda: run(parse_args(argv)))
