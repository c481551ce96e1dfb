"""`microforce record -o FILE.mcap`: record microforce keys to MCAP, losslessly.

A thin Zenoh shell around `record.recorder`: one FIFO subscription per ``--key`` (default:
every microforce key), drained in the main loop (never in a Zenoh callback; a full FIFO
pushes back on the BLOCK publishers instead of dropping). The main loop alone writes, so
rotation (SIGHUP, --rotate-size, --rotate-secs) happens between two messages and loses none.

Receiving: one `Receiver` thread per subscription blocks in ``recv()``, stamps each
sample's receive time (log_time) and hands batches to the main loop through a bounded queue;
it never decodes or writes. The main loop validates and appends to the open chunk; chunks
are compressed and written on `record.mcapio`'s helper threads (zstd, crc32 and write
release the GIL), so receive times stay precise and the loop is not stalled by them. The
main loop waits on that queue at most ``WAKE_SECS``, so the flush (about once a second),
rotation by age, model queries and a stop request are handled on time even when no data
arrives, without a busy spin. No blocking
wait sits inside ``stopper.waiting()``: a signal raised just as ``recv()`` returned would
drop the sample it returned; the signal sets the stop flag, the main loop wakes the
receivers (an empty session-local put, never recorded), and they hand over what is queued.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import signal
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
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.process import Deadline, Stopper, host_name, liveliness_token, run_main
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    open_session,
    zenoh_options_from_args,
)
from microforce.bus.status import StatusBoard, StatusPublisher
from microforce.record.recorder import Recorder, Rotation, SegmentedWriter, parse_size

log = logging.getLogger("microforce")
PROCESS = "record"
COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
IDLE_WAIT_SECS = 0.002
WAKE_SECS = 0.1
DRAIN_SECS = 10.0
BATCH = 512  # messages drained from one FIFO before the loop looks at the clock again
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
    # Chunks are compressed on a helper thread; at 256 KiB zstd level 1 costs the least CPU
    # on sensor frames (measured 380 MB/s per core, 325 at 1 and 4 MiB; ratio 3.68 vs 3.76).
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
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    output: Path = args.output
    if output.suffix != ".mcap":
        raise ConfigError(f"-o {output}: the recording must end in .mcap")
    if output.is_dir():
        raise ConfigError(f"-o {output}: is a directory")
    if not output.parent.is_dir():
        raise ConfigError(f"-o {output}: directory {output.parent} does not exist")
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
    for sensor in config.sensors:
        board.sensor(sensor)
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

            stop_receiving = threading.Event()
            inbox: queue.Queue[list[Received]] = queue.Queue(
                maxsize=max(4, config.queue_depth // BATCH)
            )
            receivers = [
                Receiver(sub, expr, inbox, stop_receiving)
                for sub, expr in zip(subs, config.key_exprs, strict=True)
            ]
            failed = True
            try:
                with StatusPublisher(session, board, on_tick=refresh) as status:
                    models.ask("*")
                    board.state = "running"
                    log.info("recording %s to %s", ", ".join(config.key_exprs), config.output)
                    for receiver in receivers:
                        receiver.start()
                    loop(
                        config,
                        stopper=stopper,
                        inbox=inbox,
                        receivers=receivers,
                        stop_receiving=stop_receiving,
                        session=session,
                        recorder=recorder,
                        models=models,
                        rotate_requested=rotate_requested,
                    )
                    failed = False
                    board.state = "stopped"
                    refresh()
                    status.close()
            finally:
                if stop_receivers(session, receivers, inbox, stop_receiving):
                    for sub in subs:
                        sub.undeclare()
                try:
                    writer.finish()  # also after an unexpected error: keep the file readable
                except RecordingError:
                    if not failed:
                        raise
                    # else the write failure already on its way out says what became of it
            log.info(
                "recorded %d messages to %s",
                writer.messages_total,
                ", ".join(map(str, writer.paths)),
            )
    finally:
        signal.signal(signal.SIGHUP, previous_hup)
        stopper.restore()
    return 0


WAKE_ATTACHMENT = b"microforce-record-wake"
Received = tuple[str, bytes, int]  # key, payload, receive time (ns since the epoch)


def wake_key(expr: str) -> str | None:
    """A concrete key inside `expr`, for the local wake-up puts (None if none is found)."""
    chunks = []
    for chunk in expr.split("/"):
        concrete = "_wake" if chunk in ("*", "**") else chunk.replace("$*", "")
        chunks.append(concrete or "_wake")
    key = "/".join(chunks)
    try:
        if zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key)):
            return key
    except zenoh.ZError:
        pass
    return None


def is_wake(sample: Any) -> bool:
    attachment = sample.attachment
    return (
        attachment is not None
        and len(sample.payload) == 0
        and attachment.to_bytes() == WAKE_ATTACHMENT
    )


class Receiver(threading.Thread):
    """Takes samples off one subscription's FIFO, stamps their receive time, and hands them
    to the main loop in batches. It does nothing else with them (no decoding, no writing).

    Blocks in ``recv()``; `wake()` ends that wait with an empty session-local put (never
    recorded) on a key of the subscription. A full inbox blocks it, which fills the FIFO,
    which slows the BLOCK publishers: nothing is dropped."""

    def __init__(
        self,
        sub: Any,
        expr: str,
        inbox: queue.Queue[list[Received]],
        stop: threading.Event,
    ) -> None:
        super().__init__(name=f"receive {expr}", daemon=True)
        self.sub = sub
        self.wake_key = wake_key(expr)
        self.inbox = inbox
        self.stop = stop
        self.error: BaseException | None = None

    def wake(self, session: zenoh.Session) -> None:
        if self.wake_key is not None:
            session.put(
                self.wake_key,
                b"",
                attachment=WAKE_ATTACHMENT,
                allowed_destination=zenoh.Locality.SESSION_LOCAL,
                congestion_control=zenoh.CongestionControl.DROP,
            )

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                if self.wake_key is not None:
                    first = self.sub.recv()
                else:  # no key to wake it with: poll
                    first = self.sub.try_recv()
                    if first is None:
                        self.stop.wait(IDLE_WAIT_SECS)
                        continue
                self._take(first)
            # Stopping: hand over what is queued already, then end.
            self._take(None)
        except zenoh.ZError as error:  # the session went away under us
            self.error = error

    def _take(self, first: Any) -> None:
        """Batch `first` and whatever else is queued (all of it, when `first` is None)."""
        sub = self.sub
        while True:
            batch: list[Received] = []
            sample = first if first is not None else sub.try_recv()
            first = None
            while sample is not None:
                if not is_wake(sample):
                    batch.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
                if len(batch) >= BATCH:
                    break
                sample = sub.try_recv()
            if batch:
                self.inbox.put(batch)
            if sample is None:
                return


def stop_receivers(
    session: zenoh.Session,
    receivers: list[Receiver],
    inbox: queue.Queue[list[Received]],
    stop: threading.Event,
) -> bool:
    """Stop the receiver threads (after the main loop has stored what it wanted: anything
    still handed over now is discarded, which only happens on a write failure). True once
    they have all ended, so that the subscriptions can be undeclared (undeclaring one a
    thread is blocked on fails)."""
    stop.set()
    deadline = Deadline(5.0)
    for receiver in receivers:
        if receiver.is_alive():
            try:
                receiver.wake(session)
            except zenoh.ZError as error:
                log.warning("could not wake a receiver: %s", error)
    while any(r.is_alive() for r in receivers) and not deadline.expired():
        with contextlib.suppress(queue.Empty):  # discarded: see the docstring
            inbox.get(timeout=0.05)
    return not any(r.is_alive() for r in receivers)


def loop(
    config: RecordConfig,
    *,
    stopper: Stopper,
    inbox: queue.Queue[list[Received]],
    receivers: list[Receiver],
    stop_receiving: threading.Event,
    session: zenoh.Session,
    recorder: Recorder,
    models: ModelQueries,
    rotate_requested: threading.Event,
) -> None:
    """Store what the receivers hand over until stopped, then until they have handed over
    everything queued. Waits at most WAKE_SECS at a time, so the flush (about once a
    second), rotation, model queries and a stop request are handled on time without data."""
    writer = recorder.writer
    next_flush = time.monotonic() + config.flush_secs
    drain_deadline: Deadline | None = None
    drained = 0
    while True:
        try:
            batch: list[Received] | None = inbox.get(timeout=WAKE_SECS)
        except queue.Empty:
            batch = None
        if batch is not None:
            for key, payload, log_time_ns in batch:
                recorder.handle(key, payload, log_time_ns)
            if drain_deadline is not None:
                drained += len(batch)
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
        if stopper.requested and drain_deadline is None:
            drain_deadline = Deadline(DRAIN_SECS)
            stop_receiving.set()
            for receiver in receivers:
                receiver.wake(session)
        if drain_deadline is not None:
            if not any(r.is_alive() for r in receivers) and inbox.empty():
                log.info("stored %d messages queued at the stop", drained)
                return
            if drain_deadline.expired():
                log.error("receivers still busy %.0f s after the stop; finishing", DRAIN_SECS)
                return


def main(argv: list[str] | None = None) -> int:
    return run_main(PROCESS, lambda: run(parse_args(argv)))
