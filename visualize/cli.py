"""`microforce visualize`: the Rerun visualiser, live from Zenoh or from --input FILE.mcap.

A thin shell around `visualize.core.SessionView` on the process kit (`bus.node.Node`): one
ring inbox on the sensor's keys (a slow viewer can never slow the pipeline: under load the
oldest frames are dropped, counted from the seq gaps and said in the status and in the
view) hands frames to the core on the main thread, and the core's columns go to Rerun with
one ``send_columns`` call per entity per batch (about every 50 ms live). It publishes its own
status and shows everyone's.

Where it shows (any combination): a local viewer (spawned when a display exists and neither
--connect-viewer nor --serve is given), --connect-viewer URL, --serve (a gRPC server on
--serve-bind, 127.0.0.1 by default), --save FILE.rrd. --screenshot FILE.png renders the saved
recording in a headless viewer (Mesa's Vulkan driver where there is no GPU).
"""

from __future__ import annotations

import logging
import math
import os
import resource
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, MessageError
from microforce.bus.frame import FLAG_CLIPPED, Frame
from microforce.bus.intake import Intake
from microforce.bus.messages import Status
from microforce.bus.model import Model, load_model
from microforce.bus.node import Node
from microforce.bus.process import Stopper, has_display, run_main
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    zenoh_options_from_args,
)
from microforce.bus.status import StatusBoard
from microforce.visualize.core import STREAM_CHANNELS, SessionView, ViewConfig
from microforce.visualize.viewer import RerunOutput, Sinks

log = logging.getLogger("microforce")
NAME = "visualize"
DEFAULT_DECIMATE = 25
DEFAULT_WINDOW_SECS = 10.0
MAX_STATUSES = 1000  # the newest status of this many (sensor, process): bounded, whatever arrives


@dataclass(frozen=True)
class VisualizeConfig:
    """Everything `microforce visualize` was asked to do."""

    sensor: str = "*"
    input: Path | None = None
    sinks: Sinks = field(default_factory=Sinks)
    view: ViewConfig = field(default_factory=ViewConfig)
    window_secs: float | None = 10.0
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    model_path: Path | None = None
    ring_frames: int = 512
    flush_secs: float = 0.05
    idle_secs: float = 0.005
    duration_secs: float | None = None
    status_interval_secs: float = 1.0
    screenshot: Path | None = None
    screenshot_size: tuple[int, int] = (1600, 1000)
    screenshot_settle_secs: float = 12.0

    def __post_init__(self) -> None:
        if self.window_secs is not None and not (
            math.isfinite(self.window_secs) and self.window_secs > 0
        ):
            raise ConfigError("--window-secs must be a positive number of seconds")
        if not 4 <= self.ring_frames <= 1_000_000:
            raise ConfigError("--ring-frames must be 4..1000000")
        if self.duration_secs is not None and not (
            math.isfinite(self.duration_secs) and self.duration_secs > 0
        ):
            raise ConfigError("--duration must be a positive number of seconds")


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError as error:
        raise ConfigError(f"--screenshot-size {text!r}: expected WIDTHxHEIGHT") from error
    if not (200 <= width <= 8000 and 200 <= height <= 8000):
        raise ConfigError(f"--screenshot-size {text!r}: 200..8000 pixels each way")
    return width, height


def parse_args(argv: list[str] | None) -> VisualizeConfig:
    parser = parser_for(NAME, __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument(
        "--sensor", default="*", help="sensor id to show, or '*' for every sensor (default)"
    )
    parser.add_argument(
        "--input", type=Path, default=None, metavar="FILE.mcap", help="show a recording"
    )
    out = parser.add_argument_group("where it shows")
    out.add_argument("--save", type=Path, default=None, metavar="FILE.rrd", help="save a .rrd")
    out.add_argument(
        "--connect-viewer",
        default=None,
        metavar="URL",
        help="stream to a viewer elsewhere, e.g. rerun+http://HOST:9876/proxy",
    )
    out.add_argument(
        "--serve", action="store_true", help="host a gRPC server that viewers connect to"
    )
    out.add_argument(
        "--serve-bind",
        default="127.0.0.1",
        metavar="ADDR",
        help="address --serve binds (default 127.0.0.1; give the LAN address to share)",
    )
    out.add_argument("--serve-port", type=int, default=9876, help="--serve port (default 9876)")
    out.add_argument(
        "--server-memory-limit",
        default="256MiB",
        help="what --serve keeps for late viewers (default 256MiB; oldest dropped)",
    )
    out.add_argument(
        "--memory-limit",
        default="1GiB",
        help="memory limit of a spawned viewer (default 1GiB; it drops the oldest data)",
    )
    out.add_argument("--viewer-port", type=int, default=9876, help="spawned viewer's port")
    out.add_argument(
        "--screenshot",
        type=Path,
        default=None,
        metavar="FILE.png",
        help="afterwards, render the recording headless and save a screenshot",
    )
    out.add_argument("--screenshot-size", default="1600x1000", metavar="WxH")
    out.add_argument(
        "--screenshot-settle-secs",
        type=float,
        default=12.0,
        help="wait before the screenshot, for the viewer's start-up notices to fade (12)",
    )
    view = parser.add_argument_group("view")
    view.add_argument(
        "--window-secs",
        type=float,
        default=None,
        help="the scrolling time window before the cursor (live default 10 s; a recording "
        "is shown whole unless this is given)",
    )
    view.add_argument(
        "--decimate",
        type=int,
        default=None,
        metavar="N",
        help=f"min/max per N samples for display (default {DEFAULT_DECIMATE}; 1 = every sample)",
    )
    view.add_argument(
        "--noise-window",
        type=int,
        default=8192,
        metavar="SAMPLES",
        help="samples in the noise histogram and spectrum (default 8192)",
    )
    view.add_argument(
        "--noise-update-secs",
        type=float,
        default=0.5,
        help="acquisition seconds between noise updates (default 0.5)",
    )
    view.add_argument("--model", type=Path, default=None, metavar="MODEL.toml")
    live = parser.add_argument_group("live")
    live.add_argument(
        "--ring-frames",
        type=int,
        default=512,
        help="frames buffered per stream before the oldest are dropped (default 512)",
    )
    live.add_argument(
        "--duration", type=float, default=None, metavar="SECS", help="stop after SECS (live)"
    )
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)

    sensor = args.sensor if args.sensor == "*" else keys.check_sensor(args.sensor)
    if args.input is not None and not args.input.is_file():
        raise ConfigError(f"--input {args.input}: no such file")
    if args.save is not None and args.save.suffix != ".rrd":
        raise ConfigError(f"--save {args.save}: the file must end in .rrd")
    if args.connect_viewer is not None and not args.connect_viewer.startswith(
        ("rerun://", "rerun+http://", "rerun+https://")
    ):
        raise ConfigError(
            f"--connect-viewer {args.connect_viewer!r}: expected rerun+http://HOST:PORT/proxy"
        )
    for flag, port in (("--serve-port", args.serve_port), ("--viewer-port", args.viewer_port)):
        if not 1 <= port <= 65535:
            raise ConfigError(f"{flag} {port}: not a TCP port")
    if not (math.isfinite(args.noise_update_secs) and args.noise_update_secs > 0):
        raise ConfigError("--noise-update-secs must be positive")
    screenshot_size = _size(args.screenshot_size)
    if args.screenshot is not None and args.screenshot.suffix != ".png":
        raise ConfigError(f"--screenshot {args.screenshot}: the file must end in .png")
    if not (math.isfinite(args.screenshot_settle_secs) and 0 <= args.screenshot_settle_secs <= 120):
        raise ConfigError("--screenshot-settle-secs must be 0..120")
    elsewhere = args.connect_viewer is not None or args.serve
    spawn = has_display() and not elsewhere and args.screenshot is None
    if not (spawn or elsewhere or args.save or args.screenshot):
        raise ConfigError(
            "no display to spawn a viewer on: give --save FILE.rrd, --connect-viewer URL or --serve"
        )
    decimate = DEFAULT_DECIMATE if args.decimate is None else args.decimate
    view_config = ViewConfig(
        decimate=decimate,
        noise_window_samples=args.noise_window,
        noise_update_ns=round(args.noise_update_secs * 1e9),
        spectrum_segment=min(1024, args.noise_window),
    )
    if args.model is not None:
        load_model(args.model)  # a bad model file exits 2 here, before any session
    return VisualizeConfig(
        sensor=sensor,
        input=args.input,
        sinks=Sinks(
            save=args.save,
            connect_url=args.connect_viewer,
            serve_bind=args.serve_bind if args.serve else None,
            serve_port=args.serve_port,
            server_memory_limit=args.server_memory_limit,
            spawn=spawn,
            spawn_port=args.viewer_port,
            memory_limit=args.memory_limit,
        ),
        view=view_config,
        window_secs=args.window_secs
        if args.window_secs is not None or args.input is not None
        else DEFAULT_WINDOW_SECS,
        zenoh=zenoh_options_from_args(args),
        model_path=args.model,
        ring_frames=args.ring_frames,
        duration_secs=args.duration,
        screenshot=args.screenshot,
        screenshot_size=screenshot_size,
        screenshot_settle_secs=args.screenshot_settle_secs,
    )


def rss_mib() -> float:
    """Resident memory of this process now (Linux /proc), in MiB."""
    try:
        with open("/proc/self/statm") as statm:
            pages = int(statm.read().split()[1])
        return pages * resource.getpagesize() / 2**20
    except (OSError, ValueError, IndexError):  # not Linux: report the peak instead
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Visualiser:
    """Feeds frames to the core and the core's output to Rerun; counts everything."""

    def __init__(
        self,
        config: VisualizeConfig,
        output: RerunOutput,
        board: StatusBoard,
        models: dict[str, Model],
        *,
        live: bool,
    ) -> None:
        self.config = config
        self.output = output
        self.board = board
        self.view = SessionView(config.view, models=models)
        self.live = live
        self.statuses: dict[tuple[str, str], Status] = {}
        self._intakes: dict[tuple[str, str], Intake] = {}
        self.clipped: dict[str, int] = {}  # frames with a sample on an ADC rail, per sensor
        self.points_sent = 0
        self.send_calls = 0
        self.last_flush = time.monotonic()
        self.last_status_text = 0.0
        self.rss_start_mib = rss_mib()
        self.rss_max_mib = self.rss_start_mib

    def wants(self, sensor: str) -> bool:
        return self.config.sensor in ("*", sensor)

    def intake(self, sensor: str, stream: str) -> Intake:
        """The intake of one stream of one sensor: the frames with the channels it shows."""
        found = self._intakes.get((sensor, stream))
        if found is None:
            stats = self.board.sensor(sensor).stream(stream, "in")
            found = Intake(stats, sensor=sensor, require=keys.STREAMS[stream].channels)
            self._intakes[(sensor, stream)] = found
        return found

    def frame(self, stream: str, key_sensor: str, payload: bytes) -> None:
        """One received frame: accepted (gaps = drops, counted), handed to the core."""
        accepted = self.intake(key_sensor, stream).accept(payload)
        if accepted is not None:
            self._add(stream, accepted.frame, self.intake(key_sensor, stream).stats)

    def recorded_frame(self, stream: str, frame: Frame) -> None:
        intake = self.intake(frame.sensor, stream)
        if intake.accept_frame(frame) is not None:
            self._add(stream, frame, intake.stats)

    def _add(self, stream: str, frame: Frame, stats: Any) -> None:
        if frame.flags & FLAG_CLIPPED:
            self.clipped[frame.sensor] = self.clipped.get(frame.sensor, 0) + 1
        new = frame.sensor not in self.view.sensors
        try:
            self.view.add_frame(stream, frame)
        except KeyError as error:
            stats.reject("channels", str(error.args[0]))
            return
        if new:
            self.output.add_sensor(
                frame.sensor,
                about=self.about(frame.sensor, frame.period_ns),
                decimation=self.config.view.decimation_note(frame.period_ns),
            )

    def status(self, payload: bytes, key: str) -> None:
        try:
            message = Status.from_json(payload)
        except MessageError as error:
            log.error("ignored a malformed status message on %s: %s", key, error)
            return
        if self.wants(message.sensor):
            ident = (message.sensor, message.process)
            self.statuses.pop(ident, None)  # re-inserted: the dict's order is by arrival
            self.statuses[ident] = message
            while len(self.statuses) > MAX_STATUSES:  # statuses of sensors not shown
                del self.statuses[next(iter(self.statuses))]

    def forget(self, sensor: str) -> None:
        """Drop a sensor that went away (`Node.forget_idle_sensors`) from the view, the
        layout and the tables (what was logged of it stays in the viewer and the file)."""
        for ident in [i for i in self.statuses if i[0] == sensor]:
            del self.statuses[ident]
        for ident in [i for i in self._intakes if i[0] == sensor]:
            del self._intakes[ident]
        self.clipped.pop(sensor, None)
        if self.view.forget(sensor):
            self.output.remove_sensor(sensor)

    def flush(self, *, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last_flush < self.config.flush_secs:
            return
        self.last_flush = now
        self.output.check_viewer()
        columns = self.view.take_columns()
        self.points_sent += self.output.send(columns)
        self.send_calls += len(columns)
        self.output.send_bars(self.view.take_bars())
        if force or now - self.last_status_text >= self.config.status_interval_secs:
            self.last_status_text = now
            self.rss_max_mib = max(self.rss_max_mib, rss_mib())
            # On the acquisition timeline, so before the first frame there is nowhere to put
            # it; never static: static data would hide every later status.
            t_ns = self.latest_t_ns()
            if t_ns is not None:
                self.output.text("status", self.status_markdown(), t_ns=t_ns)

    def latest_t_ns(self) -> int | None:
        times = [v.last_t_ns for v in self.view.sensors.values() if v.last_t_ns is not None]
        return max(times) if times else None

    def dropped_frames(self) -> int:
        return sum(
            s.lost_frames for sensor in self.board.sensors.values() for s in sensor.streams.values()
        )

    def about(self, sensor: str, period_ns: int) -> str:
        decimation = self.config.view.decimation_note(period_ns)
        rate_hz = 1e9 / period_ns
        window_ms = self.config.view.noise_window_samples * period_ns / 1e6
        window = self.config.window_secs
        scroll = (
            f"the last {window:g} s before the cursor (noise: a tenth of it)"
            if window is not None
            else "the whole recording"
        )
        return (
            f"### {sensor} at {rate_hz:g} Hz\n"
            f"- **Decimated for display: {decimation}.** A screen cannot show "
            f"{rate_hz:g} points/s; each bucket keeps its minimum and maximum sample, so "
            "every extreme is shown. The recording (MCAP) keeps every sample.\n"
            f"- Time axis: acquisition time (sensor clock); the plots show {scroll}.\n"
            "- Deflection in µm: *measured* = gauge output / calibration, *estimated* = "
            "the Kalman estimate, *truth* = the simulation (when it exists).\n"
            "- Force in mN: the estimate with its ±1σ band (F̂ ± σ) and the truth.\n"
            "- Actuator voltage in V (the V channel of the ADC).\n"
            f"- Noise = measured − estimated deflection; histogram and spectrum of its last "
            f"{self.config.view.noise_window_samples} samples ({window_ms:g} ms, every sample, "
            f"not decimated), updated every {self.config.view.noise_update_ns / 1e9:g} s of "
            "acquisition time (Welch ASD, Hann, 1024-sample segments).\n"
        )

    def status_markdown(self) -> str:
        lines = []
        dropped = self.dropped_frames()
        if self.live:
            lines.append(
                f"**viewer feed: {dropped} frame(s) dropped** (ring channel of "
                f"{self.config.ring_frames} frames per stream keeps the newest: under load "
                "the oldest go, by design; the pipeline is never slowed)"
            )
        else:
            lines.append(f"recording: {dropped} frame(s) missing (seq gaps)")
        for sensor, count in sorted(self.clipped.items()):
            lines.append(f"- **{sensor}: {count} adc frame(s) clipped** (a sample on an ADC rail)")
        for sensor, view in sorted(self.view.sensors.items()):
            if view.summary is not None:
                n = view.summary
                lines.append(
                    f"- {sensor} noise over {n.samples} samples: mean {n.mean_um:.4f} µm, "
                    f"σ {n.std_um:.4f} µm, peak |{n.peak_um:.4f}| µm"
                )
        lines.append("")
        lines.append(
            "| sensor | process | state | stream | rate (Hz) | frames | gaps | lost | rejected |"
        )
        lines.append("|---|---|---|---|---:|---:|---:|---:|---:|")
        rows: dict[tuple[str, str], Status] = dict(self.statuses)
        for _key, message in self.board.messages():
            rows[(message.sensor, NAME)] = message
        for (sensor, process), message in sorted(rows.items()):
            if not message.streams:
                lines.append(f"| {sensor} | {process} | {message.state} | - | | | | | |")
            for name, s in sorted(message.streams.items()):
                lines.append(
                    f"| {sensor} | {process} | {message.state} | {name} {s.direction} | "
                    f"{s.rate_hz:.0f} | {s.frames} | {s.gaps} | {s.lost_frames} | "
                    f"{s.rejected} |"
                )
        return "\n".join(lines)

    def info(self) -> dict[str, Any]:
        rss = rss_mib()
        self.rss_max_mib = max(self.rss_max_mib, rss)
        return {
            "dropped_frames": self.dropped_frames(),
            "decimate": self.config.view.decimate,
            "samples_in": self.view.samples_in,
            "points_sent": self.points_sent,
            "send_columns_calls": self.send_calls,
            "rss_mib": round(rss, 1),
            "rss_start_mib": round(self.rss_start_mib, 1),
            "rss_max_mib": round(self.rss_max_mib, 1),
            "ring_frames": self.config.ring_frames,
            **(
                {
                    "viewer_connected": remote.stream is not None,
                    "viewer_outages": remote.outages,
                    "viewer_dropped_points": remote.dropped_points,
                }
                if (remote := self.output.remote) is not None
                else {}
            ),
        }


def run_recording(config: VisualizeConfig, output: RerunOutput, stopper: Stopper) -> Visualiser:
    from microforce.record.models import recorded_models
    from microforce.record.reader import read_messages, read_metadata
    from microforce.record.summary import require_frames

    assert config.input is not None
    require_frames(config.input)
    models = recorded_models(read_metadata(config.input), source=config.input)
    if config.model_path is not None:
        models = {"*": load_model(config.model_path)}
    board = StatusBoard(NAME)
    vis = Visualiser(config, output, board, models, live=False)
    board.state = "running"
    batch = 0
    for message in read_messages(config.input):
        if stopper.requested:
            break
        try:
            info = keys.parse_key(message.key)
        except ConfigError:
            continue
        if not vis.wants(info.sensor):
            continue
        if info.kind in STREAM_CHANNELS and message.is_frame:
            vis.recorded_frame(info.kind, message.frame())
            batch += 1
        elif info.kind == "status":
            vis.status(message.payload, message.key)
        if batch >= 200:  # big batches: fewer, larger send_columns calls
            batch = 0
            vis.flush(force=True)
    board.state = "finished" if not stopper.requested else "stopped"
    vis.flush(force=True)
    return vis


def run_live(config: VisualizeConfig, output: RerunOutput) -> Visualiser:
    sensors = [] if config.sensor == "*" else [config.sensor]
    with Node(NAME, config.zenoh, sensors=sensors) as node:
        vis = Visualiser(
            config, output, node.board, {"*": load_model(config.model_path)}, live=True
        )

        def refresh() -> None:
            node.board.info.update(vis.info())

        # One ring for the sensor's streams and statuses: it keeps the newest, so a slow
        # viewer never slows the pipeline (what it drops shows as seq gaps, counted).
        inbox = node.inbox(
            keys.sensor_keys(config.sensor),
            depth=config.ring_frames * len(STREAM_CHANNELS),
            ring=True,
        )
        refresh()
        node.every(config.flush_secs, vis.flush)
        node.every(0.5, refresh)
        node.forget_idle_sensors(vis.forget)
        if config.duration_secs is not None:
            node.every(config.duration_secs, lambda: node.stopper.request("--duration"))
        node.running()
        log.info(
            "showing %s, %s; ring %d frames per stream",
            "every sensor" if config.sensor == "*" else f"sensor {config.sensor}",
            config.view.decimation_note(40_000),
            config.ring_frames,
        )
        for sample in inbox:
            key = str(sample.key_expr)
            try:
                info = keys.parse_key(key)
            except ConfigError:
                continue  # model and control are queries, never samples; nothing else is ours
            if info.kind in STREAM_CHANNELS and not info.prefix:
                vis.frame(info.kind, info.sensor, sample.payload.to_bytes())
            elif info.kind == "status":
                vis.status(sample.payload.to_bytes(), key)
        vis.flush(force=True)
        refresh()
    return vis


def run(config: VisualizeConfig) -> int:
    stopper: Stopper | None = None
    sinks = config.sinks
    temp_rrd: Path | None = None
    if config.screenshot is not None and sinks.save is None:
        handle, name = tempfile.mkstemp(suffix=".rrd", prefix="microforce-")
        os.close(handle)
        temp_rrd = Path(name)
        sinks = Sinks(**{**sinks.__dict__, "save": temp_rrd})
    try:
        output = RerunOutput(sinks, window_secs=config.window_secs)
        if output.serve_uri:
            log.info("serving the recording at %s", output.serve_uri)
        try:
            if config.input is not None:
                stopper = Stopper().install()
                vis = run_recording(config, output, stopper)
                if output.serve_uri:
                    # A served recording is for viewers that connect later: keep serving.
                    log.info("recording sent; serving %s until stopped", output.serve_uri)
                    while stopper.sleep(0.5):
                        pass
            else:
                vis = run_live(config, output)
        finally:
            problems = output.close()
        if problems:
            raise ConfigError(f"not everything reached Rerun: {'; '.join(problems)}")
        info = vis.info()
        log.info(
            "logged %d samples as %d points in %d send_columns calls; %d frame(s) dropped; "
            "RSS %.0f MiB (max %.0f)",
            info["samples_in"],
            info["points_sent"],
            info["send_columns_calls"],
            info["dropped_frames"],
            info["rss_mib"],
            info["rss_max_mib"],
        )
        if sinks.save is not None and temp_rrd is None:
            log.info("saved %s", sinks.save)
        if config.screenshot is not None:
            from microforce.visualize.screenshot import screenshot

            assert sinks.save is not None
            screenshot(
                sinks.save,
                config.screenshot,
                size=config.screenshot_size,
                settle_secs=config.screenshot_settle_secs,
            )
            log.info("screenshot saved to %s", config.screenshot)
    finally:
        if temp_rrd is not None:
            temp_rrd.unlink(missing_ok=True)
        if stopper is not None:
            stopper.restore()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(NAME, lambda: run(parse_args(argv)))
