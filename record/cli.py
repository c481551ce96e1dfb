"""`microforce record -o FILE.mcap`: record microforce keys to MCAP, losslessly.

A thin Zenoh shell around `record.recorder`: one FIFO subscription per ``--key`` (default:
every microforce key), drained in the main loop (never in a Zenoh callback; a full FIFO
pushes back on the BLOCK publishers instead of dropping). The main loop alone writes, so
rotation (SIGHUP, --rotate-size, --rotate-secs) happens between two messages and loses none.

Waiting: when every FIFO is empty the loop sleeps at most ``IDLE_WAIT_SECS`` (a stop signal
cuts the sleep short), then looks again. The flush (about once a second), rotation by age and
the model queries therefore happen on time even when no data arrives, for well under 1 % of a
core, and no sample can be lost to a signal arriving as a blocking ``recv()`` returns (which
would raise between the return and the assignment, dropping the sample it returned).
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from bus import keys
from bus.cli import parser_for
from bus.errors import ConfigError
from bus.process import Stopper, host_name, liveliness_token, run_main
from bus.session import ZenohOptions, add_zenoh_arguments, open_session, zenoh_options_from_args
from bus.status import StatusBoard, StatusPublisher
from record.recorder import Recorder, Rotation, SegmentedWriter, parse_size

log = logging.getLogger("microforce")
PROCESS = "record"
IDLE_WAIT_SECS = 0.002
BATCH = 512  # messages drained from one FIFO before the loop looks at the clock again
MODEL_QUERY_SECS = 1.0


@dataclass(frozen=True)
class RecordConfig:
    output: Path
    key_exprs: tuple[str, ...] = (keys.ALL_KEYS,)
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    flush_secs: float = 1.0
    rotation: Rotation = field(default_factory=Rotation)
    queue_depth: int = 16384
    chunk_size: int = 1 << 20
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
        "--queue-depth",
        type=int,
        default=16384,
        help="messages buffered per subscription before publishers are slowed (default 16384)",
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
    key_exprs = tuple(args.key) or (keys.ALL_KEYS,)
    for expr in key_exprs:
        try:
            zenoh.KeyExpr(expr)
        except zenoh.ZError as error:
            raise ConfigError(f"--key {expr!r}: not a valid key expression ({error})") from None
    rotation = Rotation(
        max_bytes=parse_size(args.rotate_size) if args.rotate_size is not None else None,
        max_secs=args.rotate_secs,
    )
    return RecordConfig(
        output=output,
        key_exprs=key_exprs,
        zenoh=zenoh_options_from_args(args),
        flush_secs=args.flush_secs,
        rotation=rotation,
        queue_depth=args.queue_depth,
        argv=tuple(sys.argv[1:] if argv is None else argv),
    )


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
    """Asks the estimator for the model of each sensor, without blocking the main loop."""

    def __init__(self, session: zenoh.Session, writer: SegmentedWriter) -> None:
        self.session = session
        self.writer = writer
        self.pending: list[tuple[str, Any, float]] = []

    def ask(self, sensor: str) -> None:
        key = keys.model_key(sensor)
        replies = self.session.get(
            key, handler=zenoh.handlers.FifoChannel(64), timeout=MODEL_QUERY_SECS
        )
        self.pending.append((sensor, replies, time.monotonic() + MODEL_QUERY_SECS + 0.5))

    def poll(self) -> None:
        still: list[tuple[str, Any, float]] = []
        for sensor, replies, deadline in self.pending:
            done = False
            while True:
                try:
                    reply = replies.try_recv()
                except zenoh.ZError:  # the query is over and its channel closed
                    done = True
                    break
                if reply is None:
                    break
                self._store(reply)
            if not done and time.monotonic() < deadline:
                still.append((sensor, replies, deadline))
            elif sensor != "*" and sensor not in self.writer.models:
                log.info("no model served for sensor %s (no estimator live)", sensor)
        self.pending = still

    def _store(self, reply: Any) -> None:
        if reply.ok is None:
            log.warning("model query failed: %s", reply.err.payload.to_string())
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


def run(config: RecordConfig) -> int:
    stopper = Stopper().install()
    rotate_requested = threading.Event()

    def on_hup(_signum: int, _frame: FrameType | None) -> None:
        rotate_requested.set()

    previous_hup = signal.signal(signal.SIGHUP, on_hup)
    board = StatusBoard(PROCESS)
    try:
        with open_session(config.zenoh) as session, liveliness_token(session, PROCESS):
            run_metadata: dict[str, Any] = {
                "command": ["microforce", "record", *config.argv],
                "keys": list(config.key_exprs),
                "host": host_name(),
                "started_ns": time.time_ns(),
                "flush_secs": config.flush_secs,
                "rotate_size_bytes": config.rotation.max_bytes,
                "rotate_secs": config.rotation.max_secs,
                "versions": versions(),
                "zenoh": {"mode": config.zenoh.mode, "connect": list(config.zenoh.connect)},
            }
            writer = SegmentedWriter(
                config.output,
                run_metadata=run_metadata,
                rotation=config.rotation,
                chunk_size=config.chunk_size,
            )
            recorder = Recorder(writer, board)
            board.info["file"] = str(writer.path)
            models = ModelQueries(session, writer)
            subs = [
                session.declare_subscriber(expr, zenoh.handlers.FifoChannel(config.queue_depth))
                for expr in config.key_exprs
            ]

            def refresh() -> None:
                board.info.update(
                    file=str(writer.path),
                    segments=len(writer.paths),
                    messages=writer.messages_total + writer.current.messages_written,
                    rejected_messages=recorder.rejected_keys,
                )

            failed = True
            try:
                with StatusPublisher(session, board, on_tick=refresh) as status:
                    models.ask("*")
                    board.state = "running"
                    log.info("recording %s to %s", ", ".join(config.key_exprs), config.output)
                    loop(
                        config,
                        stopper=stopper,
                        subs=subs,
                        recorder=recorder,
                        models=models,
                        rotate_requested=rotate_requested,
                    )
                    drained = drain(subs, recorder)
                    log.info("drained %d queued messages", drained)
                    failed = False
                    board.state = "stopped"
                    refresh()
                    status.close()
            finally:
                for sub in subs:
                    sub.undeclare()
                if not failed:
                    writer.finish()
            log.info(
                "recorded %d messages to %s",
                writer.messages_total,
                ", ".join(map(str, writer.paths)),
            )
    finally:
        signal.signal(signal.SIGHUP, previous_hup)
        stopper.restore()
    return 0


def loop(
    config: RecordConfig,
    *,
    stopper: Stopper,
    subs: list[Any],
    recorder: Recorder,
    models: ModelQueries,
    rotate_requested: threading.Event,
) -> None:
    writer = recorder.writer
    next_flush = time.monotonic() + config.flush_secs
    while not stopper.requested:
        received = 0
        for sub in subs:
            for _ in range(BATCH):
                sample = sub.try_recv()
                if sample is None:
                    break
                recorder.handle(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
                received += 1
        now = time.monotonic()
        if now >= next_flush:
            writer.current.flush(sync=True)
            next_flush = now + config.flush_secs
        if rotate_requested.is_set() or writer.due():
            rotate_requested.clear()
            writer.rotate()
            next_flush = time.monotonic() + config.flush_secs
        if recorder.new_sensors:
            for sensor in recorder.new_sensors:
                if sensor not in writer.models:
                    models.ask(sensor)
            recorder.new_sensors.clear()
        if models.pending:
            models.poll()
        if not received:
            stopper.sleep(IDLE_WAIT_SECS)


def drain(subs: list[Any], recorder: Recorder, *, max_messages: int = 1_000_000) -> int:
    """After a stop: store what is already queued (bounded), so nothing received is lost."""
    count = 0
    for sub in subs:
        while count < max_messages:
            sample = sub.try_recv()
            if sample is None:
                break
            recorder.handle(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            count += 1
    return count


def main(argv: list[str] | None = None) -> int:
    return run_main(PROCESS, lambda: run(parse_args(argv)))
