"""The Rerun side of the visualiser: where the data goes, how it looks, the default layout.

Timeline: ``acquisition_time``, a timestamp timeline of int64 ns since the Unix epoch (the
frames' own acquisition times; the sensor clock starts at the host's wall time). Nothing is
placed on receive time: ``log_time`` and ``log_tick`` are switched off.

Default layout, one tab per sensor (the same for live and recorded sessions)::

    ┌ Deflection (µm): measured, estimated, truth ┐┌ Noise = measured − estimated (µm)┐
    ├ Force (mN): estimated, ±1σ band, truth      ┤├ Noise histogram (counts per µm bin)┤
    ├ Actuator voltage (V)                         ┤├ Noise spectrum (µm/√Hz vs Hz)    ┤
    └ Status of every process (rates, gaps, rejected frames, viewer drops) and notes ┘

Live, the time-series views scroll: they show the last ``window_secs`` before the time
cursor (the noise view a tenth of it); a recording is shown whole.
"""

from __future__ import annotations

import logging
import shutil
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from microforce.bus.errors import ConfigError
from microforce.visualize.core import BarUpdate, Column

log = logging.getLogger("microforce")

TIMELINE = "acquisition_time"
APPLICATION_ID = "microforce"

# (entity suffix) -> (legend name, RGB colour, line width); units are in the views' titles.
SERIES: dict[str, tuple[str, tuple[int, int, int], float]] = {
    "deflection/measured": ("measured", (150, 150, 150), 1.0),
    "deflection/estimated": ("estimated", (31, 119, 180), 1.5),
    "deflection/truth": ("truth", (44, 160, 44), 1.0),
    "force/upper": ("estimate + σ", (240, 160, 160), 1.0),
    "force/lower": ("estimate − σ", (240, 160, 160), 1.0),
    "force/estimated": ("estimate", (214, 39, 40), 1.5),
    "force/truth": ("truth", (44, 160, 44), 1.0),
    "voltage/actuator": ("actuator voltage", (255, 127, 14), 1.0),
    "noise/residual": ("measured − estimated", (148, 103, 189), 1.0),
}
BAR_COLOUR = (148, 103, 189)


def rerun_executable() -> str:
    """The `rerun` viewer binary itself (rerun-sdk ships it in rerun_cli), else PATH's.

    Not the venv's ``bin/rerun`` Python launcher: that one runs the binary as a child, so
    stopping the launcher's PID would leave the viewer running.
    """
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).parent / "rerun"
        if binary.is_file():
            return str(binary)
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun") or "rerun"


def check_reachable(url: str, *, timeout_secs: float = 3.0) -> None:
    """Refuse a viewer URL nothing listens at: Rerun would buffer for it without bound."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(url.replace("rerun+http", "http", 1).replace("rerun://", "http://", 1))
    host, port = parts.hostname, parts.port or 9876
    if host is None:
        raise ConfigError(f"--connect-viewer {url!r}: no host in it")
    try:
        with socket.create_connection((host, port), timeout=timeout_secs):
            pass
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise ConfigError(
            f"--connect-viewer {url}: no viewer answers at {host}:{port} ({reason}); "
            "start it first (`rerun`, or `rerun --serve-grpc` on that host)"
        ) from error


def _reachable(url: str, timeout_secs: float) -> bool:
    try:
        check_reachable(url, timeout_secs=timeout_secs)
    except ConfigError:
        return False
    return True


class RemoteViewer:
    """The --connect-viewer stream, cut off while its viewer is gone.

    Rerun's GrpcSink buffers without bound while it cannot reach its server (rerun-sdk 0.41
    has no limit for it; a viewer that went away for an hour would cost the visualiser its
    memory). A helper thread probes the viewer's port every `PROBE_SECS`; once it has not
    answered for `DETACH_SECS` the stream is dropped (its pending data with it, on the helper:
    Rerun blocks ~12 s trying to flush it) and what is logged meanwhile is counted as
    dropped, not kept. When the viewer answers again a new stream with the same recording id
    is attached and given the layout and the static entities again.
    """

    PROBE_SECS = 1.0
    DETACH_SECS = 3.0

    def __init__(self, url: str, recording_id: str) -> None:
        self.url = url
        self.recording_id = recording_id
        self.stream: rr.RecordingStream | None = None
        self.dropped_points = 0  # logged while the viewer was gone
        self.outages = 0
        self._last_answer = time.monotonic()
        self._stop = threading.Event()
        self._attach()
        self._prober = threading.Thread(target=self._probe, name="viewer probe", daemon=True)
        self._prober.start()

    def _attach(self) -> None:
        self.stream = _stream(self.recording_id)
        self.stream.set_sinks(rr.GrpcSink(self.url))

    def _probe(self) -> None:
        while not self._stop.wait(self.PROBE_SECS):
            if _reachable(self.url, timeout_secs=self.PROBE_SECS):
                self._last_answer = time.monotonic()

    def check(self) -> bool:
        """Detach or re-attach as the viewer went or came back (main thread); True when it
        was re-attached (the caller sends the layout and static entities again)."""
        gone = time.monotonic() - self._last_answer >= self.DETACH_SECS
        if gone and self.stream is not None:
            old, self.stream = self.stream, None
            self.outages += 1
            log.warning(
                "viewer at %s: no answer for %.0f s: no longer sent to (what is logged while "
                "it is gone is dropped and counted; it is sent to again when it is back)",
                self.url,
                self.DETACH_SECS,
            )
            threading.Thread(target=old.set_sinks, name="viewer drop", daemon=True).start()
        elif not gone and self.stream is None:
            self._attach()
            log.warning(
                "viewer at %s is back: sending to it again (%d points dropped while it was gone)",
                self.url,
                self.dropped_points,
            )
            return True
        return False

    def close(self) -> None:
        self._stop.set()


@dataclass(frozen=True)
class Sinks:
    """Where the recording goes; any combination."""

    save: Path | None = None
    connect_url: str | None = None
    serve_bind: str | None = None  # host a gRPC server for viewers elsewhere
    serve_port: int = 9876
    server_memory_limit: str = "256MiB"
    spawn: bool = False
    spawn_port: int = 9876
    memory_limit: str = "1GiB"


def sensor_panel(sensor: str, *, window_secs: float | None, decimation: str) -> rrb.Container:
    """The default layout of one sensor; the titles say the units and the decimation."""

    def ranges(secs: float | None) -> Any:
        if secs is None:
            return None
        return rrb.VisibleTimeRange(
            TIMELINE,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-secs),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )

    def series(origin: str, title: str, secs: float | None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            origin=f"/{sensor}/{origin}",
            name=f"{sensor}: {title} · {decimation}",
            time_ranges=ranges(secs),
            plot_legend=rrb.PlotLegend(rrb.Corner2D.RightBottom),
        )

    noise_secs = None if window_secs is None else max(window_secs / 10, 0.01)
    left = rrb.Vertical(
        series("deflection", "deflection (µm), measured vs estimated", window_secs),
        series("force", "force (mN), estimate ±1σ and truth", window_secs),
        series("voltage", "actuator voltage (V)", window_secs),
    )
    right = rrb.Vertical(
        series("noise/residual", "noise = measured − estimated (µm)", noise_secs),
        rrb.BarChartView(
            origin=f"/{sensor}/noise/histogram",
            name=f"{sensor}: noise histogram (counts per µm bin, recent window)",
            plot_legend=rrb.PlotLegend(visible=False),
        ),
        rrb.BarChartView(
            origin=f"/{sensor}/noise/spectrum",
            name=f"{sensor}: noise spectrum (µm/√Hz vs Hz, recent window)",
            plot_legend=rrb.PlotLegend(visible=False),
        ),
    )
    bottom = rrb.Horizontal(
        rrb.TextDocumentView(origin="/status", name="status of every process"),
        rrb.TextDocumentView(origin=f"/{sensor}/about", name=f"{sensor}: what is shown"),
        column_shares=[3, 2],
    )
    return rrb.Vertical(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        bottom,
        row_shares=[3, 1],
        name=sensor,
    )


def layout(sensors: list[str], *, window_secs: float | None, decimation: str = "") -> rrb.Blueprint:
    """The default blueprint: one tab per sensor (just the panel when there is one)."""
    panels = [sensor_panel(s, window_secs=window_secs, decimation=decimation) for s in sensors]
    if not panels:
        root: rrb.Container | rrb.View = rrb.TextDocumentView(
            origin="/status", name="status (waiting for frames)"
        )
    elif len(panels) == 1:
        root = panels[0]
    else:
        root = rrb.Tabs(*panels)
    return rrb.Blueprint(
        root,
        rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"),
        collapse_panels=True,
    )


class RerunOutput:
    """One Rerun recording, sent to a viewer stream and/or a file stream; main thread only.

    Viewers (spawned, --connect-viewer, --serve) get every batch as it comes (about every
    50 ms live). The file gets the same data in batches of `file_batch_secs` (wall time):
    Rerun's file sink keeps an index entry per chunk in memory until the footer is written
    (about 0.75 KB each), so fewer, larger chunks keep a long --save run's memory small.
    Both streams share one recording id: a saved file and a live view are the same recording.
    """

    def __init__(
        self,
        sinks: Sinks,
        *,
        window_secs: float | None,
        recording_id: str | None = None,
        file_batch_secs: float = 5.0,
    ) -> None:
        self.window_secs = window_secs
        self.file_batch_secs = file_batch_secs
        recording_id = recording_id or str(uuid.uuid4())
        targets: list[Any] = []
        if sinks.spawn:
            rr.spawn(
                executable_path=rerun_executable(),
                port=sinks.spawn_port,
                connect=False,
                memory_limit=sinks.memory_limit,
                hide_welcome_screen=True,
            )
            targets.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{sinks.spawn_port}/proxy"))
        self.remote: RemoteViewer | None = None
        if sinks.connect_url is not None:
            check_reachable(sinks.connect_url)
            self.remote = RemoteViewer(sinks.connect_url, recording_id)
        self.serve_uri: str | None = None
        if sinks.serve_bind is not None:
            from microforce.bus.localrouter import ensure_can_listen

            # Checked first: Rerun's server would fail on its own thread, after "serving".
            ensure_can_listen(
                sinks.serve_bind,
                sinks.serve_port,
                port_flag="--serve-port",
                host_flag="--serve-bind",
            )
            server = rr.GrpcServerSink(
                sinks.serve_bind,
                sinks.serve_port,
                server_memory_limit=sinks.server_memory_limit,
            )
            self.serve_uri = server.uri
            targets.append(server)
        self.live: rr.RecordingStream | None = None
        self.file: rr.RecordingStream | None = None
        if targets:
            self.live = _stream(recording_id)
            self.live.set_sinks(*targets)
        if sinks.save is not None:
            self.file = _stream(recording_id, rr.ChunkBatcherConfig(flush_tick=file_batch_secs))
            self.file.set_sinks(rr.FileSink(str(sinks.save)))
        if self.live is None and self.file is None and self.remote is None:
            raise ConfigError("nowhere to show: no viewer, server or file")
        self._statics: dict[str, Any] = {}  # entity -> static archetype, for a new viewer
        self._file_pending: dict[str, list[tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]]]
        self._file_pending = {}
        self._file_flushed = time.monotonic()
        self.sensors: list[str] = []
        self.decimation = ""
        self.send_layout()

    @property
    def streams(self) -> list[rr.RecordingStream]:
        """Every stream being written now (the remote viewer's only while it answers)."""
        remote = self.remote.stream if self.remote is not None else None
        return [r for r in (self.live, remote, self.file) if r is not None]

    def _log_static(self, entity: str, archetype: Any) -> None:
        self._statics[entity] = archetype
        for rec in self.streams:
            rec.log(entity, archetype, static=True)

    def check_viewer(self) -> None:
        """Follow the remote viewer going and coming back (about every flush)."""
        if self.remote is not None and self.remote.check() and self.remote.stream is not None:
            for entity, archetype in self._statics.items():
                self.remote.stream.log(entity, archetype, static=True)
            self.remote.stream.send_blueprint(
                layout(self.sensors, window_secs=self.window_secs, decimation=self.decimation)
            )

    def send_layout(self) -> None:
        blueprint = layout(self.sensors, window_secs=self.window_secs, decimation=self.decimation)
        for rec in self.streams:
            rec.send_blueprint(blueprint)

    def add_sensor(self, sensor: str, *, about: str, decimation: str) -> None:
        """Styles for a new sensor's series (static), its notes, and the layout again."""
        for suffix, (name, colour, width) in SERIES.items():
            self._log_static(
                f"{sensor}/{suffix}", rr.SeriesLines(colors=[colour], widths=[width], names=[name])
            )
        self.decimation = decimation
        self.text(f"{sensor}/about", about, t_ns=None)
        self.sensors.append(sensor)
        self.send_layout()

    def remove_sensor(self, sensor: str) -> None:
        """A sensor that went away leaves the layout (its data stays where it was logged)."""
        if sensor in self.sensors:
            self.sensors.remove(sensor)
            prefix = f"{sensor}/"
            for entity in [e for e in self._file_pending if e.startswith(prefix)]:
                del self._file_pending[entity]
            for entity in [e for e in self._statics if e.startswith(prefix)]:
                del self._statics[entity]
            self.send_layout()

    def send(self, columns: list[Column]) -> int:
        """One send_columns call per entity (to the viewers now, to the file in batches);
        returns the number of points."""
        points = 0
        for column in columns:
            if self.live is not None:
                _send_column(self.live, column.entity, column.t_ns, column.values)
            if self.remote is not None:
                if self.remote.stream is not None:
                    _send_column(self.remote.stream, column.entity, column.t_ns, column.values)
                else:
                    self.remote.dropped_points += column.values.shape[0]
            if self.file is not None:
                self._file_pending.setdefault(column.entity, []).append(
                    (column.t_ns, column.values)
                )
            points += column.values.shape[0]
        if self.file is not None and time.monotonic() - self._file_flushed >= self.file_batch_secs:
            self.flush_file()
        return points

    def flush_file(self) -> None:
        """Send the file's pending columns: one send_columns call per entity."""
        self._file_flushed = time.monotonic()
        if self.file is None:
            return
        for entity, parts in self._file_pending.items():
            t_ns = np.concatenate([p[0] for p in parts])
            values = np.concatenate([p[1] for p in parts])
            _send_column(self.file, entity, t_ns, values)
        self._file_pending.clear()

    def send_bars(self, bars: list[BarUpdate]) -> None:
        for bar in bars:
            chart = rr.BarChart(
                bar.values,
                abscissa=bar.abscissa,
                widths=np.full(bar.values.shape[0], bar.width, dtype=np.float32),
                color=BAR_COLOUR,
            )
            for rec in self.streams:
                rec.set_time(TIMELINE, timestamp=np.datetime64(bar.t_ns, "ns"))
                rec.log(bar.entity, chart)

    def text(self, entity: str, markdown: str, *, t_ns: int | None) -> None:
        """A text document, on the timeline at `t_ns` (or static when None)."""
        document = rr.TextDocument(markdown, media_type="text/markdown")
        if t_ns is None:
            self._log_static(entity, document)
            return
        for rec in self.streams:
            rec.set_time(TIMELINE, timestamp=np.datetime64(t_ns, "ns"))
            rec.log(entity, document)

    def close(self) -> list[str]:
        """Send what is pending, flush every sink (bounded), end the recording; return what
        could not be delivered (one line each), for the caller to report as an error."""
        self.flush_file()
        problems = []
        if self.remote is not None:
            self.remote.close()
            if self.remote.outages:  # by design (the viewer feed drops), said, not failed
                log.warning(
                    "the viewer at %s was gone %d time(s): %d points were not sent to it",
                    self.remote.url,
                    self.remote.outages,
                    self.remote.dropped_points,
                )
        for rec in self.streams:
            try:
                rec.flush(timeout_sec=10.0)
            except RuntimeError as error:  # rerun: a viewer that never answered, a full disk
                problems.append(" ".join(str(error).split()))
            rec.disconnect()
        return problems


def _stream(recording_id: str, batcher: rr.ChunkBatcherConfig | None = None) -> rr.RecordingStream:
    rec = rr.RecordingStream(
        APPLICATION_ID, recording_id=recording_id, send_properties=False, batcher_config=batcher
    )
    rec.set_log_time_enabled(False)  # nothing on receive time: acquisition time only
    rec.set_log_tick_enabled(False)
    return rec


def _send_column(
    rec: rr.RecordingStream,
    entity: str,
    t_ns: npt.NDArray[np.int64],
    values: npt.NDArray[np.float64],
) -> None:
    order = np.argsort(t_ns, kind="stable")
    rec.send_columns(
        entity,
        indexes=[rr.TimeColumn(TIMELINE, timestamp=t_ns[order].astype("datetime64[ns]"))],
        columns=rr.Scalars.columns(scalars=values[order]),
    )
