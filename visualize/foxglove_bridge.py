"""`microforce foxglove [--port N]`: the live streams on a Foxglove WebSocket server.

Foxglove (the app, or its web version at app.foxglove.dev) opens ``ws://127.0.0.1:8765``
and plots every stream live: each frame key (``microforce/<s>/adc``, ``truth``,
``deflection``, ``force``) is a channel whose schema is the protobuf message of
`record.foxglove_messages` (``t_ns``, ``frame_seq``, one double per channel: ``force_n``,
``sigma_n``...), one message per sample, stamped with its acquisition time; each status key
is a JSON channel. The server is foxglove-sdk's (subprotocol ``foxglove.sdk.v1``), bound to
127.0.0.1 unless ``--host`` says otherwise.

A viewer must never slow the pipeline: frames come through a ring (the newest are kept;
what it drops shows as gaps, counted in this process's status), and a stream faster than
``--max-rate-hz`` (default 1000) is shown one sample in N, each a real sample with its own
time; ``--max-rate-hz 0`` sends every sample. The server drops the oldest messages for a
client that reads too slowly (``--backlog`` messages per client).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, RecordingError, ServeError
from microforce.bus.intake import Intake
from microforce.bus.node import Node
from microforce.bus.process import run_main
from microforce.bus.session import ZenohOptions, add_zenoh_arguments, zenoh_options_from_args
from microforce.record.foxglove_export import FoxgloveChannels

log = logging.getLogger("microforce")
NAME = "foxglove"
DEFAULT_PORT = 8765  # Foxglove's own default


@dataclass(frozen=True)
class FoxgloveConfig:
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    sensor: str = "*"
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    max_rate_hz: float = 1000.0
    ring_frames: int = 256
    backlog: int = 16384
    duration_secs: float | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"--port {self.port}: must be 0..65535 (0: any free port)")
        if not (math.isfinite(self.max_rate_hz) and self.max_rate_hz >= 0):
            raise ConfigError("--max-rate-hz must be >= 0 (0: every sample)")
        if self.ring_frames < 4:
            raise ConfigError("--ring-frames must be at least 4")
        if self.backlog < 16:
            raise ConfigError("--backlog must be at least 16")
        if self.duration_secs is not None and not self.duration_secs > 0:
            raise ConfigError("--duration must be a positive number of seconds")


def parse_args(argv: list[str] | None) -> FoxgloveConfig:
    parser = parser_for(NAME, "the live streams on a Foxglove WebSocket server")
    parser.add_argument("--sensor", default="*", help="one sensor id (default: every sensor)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)"
    )
    parser.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help=f"WebSocket port (default {DEFAULT_PORT}; 0: any free port, logged)",
    )
    parser.add_argument(
        "--max-rate-hz",
        type=float,
        default=1000.0,
        metavar="HZ",
        help="at most this many samples per second per stream (default 1000; 0: every one)",
    )
    parser.add_argument(
        "--ring-frames",
        type=int,
        default=256,
        metavar="N",
        help="frames kept per stream when the bridge falls behind (default 256)",
    )
    parser.add_argument(
        "--backlog",
        type=int,
        default=16384,
        metavar="N",
        help="messages buffered per slow client before its oldest are dropped (default 16384)",
    )
    parser.add_argument(
        "--duration", type=float, default=None, metavar="SECS", help="stop after this long"
    )
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    if args.sensor != "*":
        keys.check_sensor(args.sensor)
    return FoxgloveConfig(
        zenoh=zenoh_options_from_args(args),
        sensor=args.sensor,
        host=args.host,
        port=args.port,
        max_rate_hz=args.max_rate_hz,
        ring_frames=args.ring_frames,
        backlog=args.backlog,
        duration_secs=args.duration,
    )


def start_server(config: FoxgloveConfig, context: Any) -> Any:
    """foxglove-sdk's WebSocket server on --host/--port; a one-line error if it cannot bind."""
    import foxglove

    from microforce.bus.localrouter import ensure_can_listen

    ensure_can_listen(
        config.host,
        config.port,
        port_flag="--port, or --port 0 for any free one",
        host_flag="--host",
    )
    try:
        return foxglove.start_server(
            name="microforce",
            host=config.host,
            port=config.port,
            context=context,
            message_backlog_size=config.backlog,
        )
    except Exception as error:  # foxglove's own error types; one line for a user
        text = " ".join(str(error).split())
        where = f"{config.host}:{config.port}"
        if "in use" in text.lower() or "addrinuse" in text.lower():
            raise ServeError(
                f"cannot serve Foxglove on {where}: the port is in use (give another with "
                "--port, or --port 0 for any free one)"
            ) from error
        raise ServeError(
            f"cannot serve Foxglove on {where}: {text} (check --host and --port)"
        ) from error


class Bridge:
    """Frames and status in, Foxglove messages out; single-threaded (the main loop)."""

    def __init__(self, node: Node, channels: FoxgloveChannels) -> None:
        self.node = node
        self.channels = channels
        self.intakes: dict[str, Intake | None] = {}
        self.samples_out = 0

    def handle(self, key: str, payload: bytes) -> None:
        if key not in self.intakes:
            self.intakes[key] = self._intake(key)
        intake = self.intakes[key]
        if intake is None:
            if _is_status(key):
                self.channels.json_channel(key).log(payload, log_time=time.time_ns())
            return
        accepted = intake.accept(payload)  # None: rejected, counted and logged
        if accepted is None:
            return
        try:
            self.samples_out += self.channels.log_frame(key, accepted.frame)
        except RecordingError as error:  # its channels are not the ones its schema has
            intake.stats.reject("channels", str(error))

    def _intake(self, key: str) -> Intake | None:
        try:
            info = keys.parse_key(key)
        except ConfigError:
            return None
        if info.kind not in keys.STREAMS or info.prefix:
            return None
        stats = self.node.board.sensor(info.sensor).stream(info.kind, "in")
        return Intake(stats, sensor=info.sensor)


def _is_status(key: str) -> bool:
    try:
        info = keys.parse_key(key)
    except ConfigError:
        return False
    return info.kind == "status" and not info.prefix


def run(config: FoxgloveConfig) -> int:
    import foxglove

    context = foxglove.Context()
    server = start_server(config, context)  # before the session: a busy port fails first
    try:
        url = f"ws://{config.host}:{server.port}"
        sensors = [] if config.sensor == "*" else [config.sensor]
        with Node(NAME, config.zenoh, sensors=sensors) as node:
            bridge = Bridge(node, FoxgloveChannels(context, max_rate_hz=config.max_rate_hz))
            inbox = node.inbox(
                keys.sensor_keys(config.sensor),
                depth=config.ring_frames * len(keys.STREAMS),
                ring=True,
            )

            def refresh() -> None:
                node.board.info.update(
                    url=url,
                    port=server.port,
                    samples_out=bridge.samples_out,
                    one_sample_in=bridge.channels.decimation(),
                )

            refresh()
            node.every(0.5, refresh)
            if config.duration_secs is not None:
                node.every(config.duration_secs, lambda: node.stopper.request("--duration"))
            node.running()
            log.info(
                "Foxglove WebSocket server at %s (open it in Foxglove: Open connection > "
                "Foxglove WebSocket); %s",
                url,
                f"at most {config.max_rate_hz:g} samples/s per stream"
                if config.max_rate_hz
                else "every sample",
            )
            for sample in inbox:
                bridge.handle(str(sample.key_expr), sample.payload.to_bytes())
            refresh()
    finally:
        server.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(NAME, lambda: run(parse_args(argv)))
