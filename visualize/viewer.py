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

import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from visualize.core import BarUpdate, Column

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
    """One Rerun recording with its sinks; every call is on the main thread."""

    def __init__(
        self, sinks: Sinks, *, window_secs: float | None, recording_id: str | None = None
    ) -> None:
        self.window_secs = window_secs
        self.rec = rr.RecordingStream(
            APPLICATION_ID, recording_id=recording_id, send_properties=False
        )
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        targets: list[Any] = []
        if sinks.save is not None:
            targets.append(rr.FileSink(str(sinks.save)))
        if sinks.spawn:
            rr.spawn(
                port=sinks.spawn_port,
                connect=False,
                memory_limit=sinks.memory_limit,
                hide_welcome_screen=True,
            )
            targets.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{sinks.spawn_port}/proxy"))
        if sinks.connect_url is not None:
            targets.append(rr.GrpcSink(sinks.connect_url))
        if sinks.serve_bind is not None:
            server = rr.GrpcServerSink(
                sinks.serve_bind,
                sinks.serve_port,
                server_memory_limit=sinks.server_memory_limit,
            )
            self.serve_uri: str | None = server.uri
            targets.append(server)
        else:
            self.serve_uri = None
        self.rec.set_sinks(*targets)
        self.sensors: list[str] = []
        self.decimation = ""
        self.send_layout()

    def send_layout(self) -> None:
        self.rec.send_blueprint(
            layout(self.sensors, window_secs=self.window_secs, decimation=self.decimation)
        )

    def add_sensor(self, sensor: str, *, about: str, decimation: str) -> None:
        """Styles for a new sensor's series (static), its notes, and the layout again."""
        for suffix, (name, colour, width) in SERIES.items():
            self.rec.log(
                f"{sensor}/{suffix}",
                rr.SeriesLines(colors=[colour], widths=[width], names=[name]),
                static=True,
            )
        self.decimation = decimation
        self.text(f"{sensor}/about", about, t_ns=None)
        self.sensors.append(sensor)
        self.send_layout()

    def send(self, columns: list[Column]) -> int:
        """One send_columns call per entity; returns the number of points sent."""
        points = 0
        for column in columns:
            order = np.argsort(column.t_ns, kind="stable")
            t_ns = column.t_ns[order]
            self.rec.send_columns(
                column.entity,
                indexes=[rr.TimeColumn(TIMELINE, timestamp=t_ns.astype("datetime64[ns]"))],
                columns=rr.Scalars.columns(scalars=column.values[order]),
            )
            points += column.values.shape[0]
        return points

    def send_bars(self, bars: list[BarUpdate]) -> None:
        for bar in bars:
            self.rec.set_time(TIMELINE, timestamp=np.datetime64(bar.t_ns, "ns"))
            self.rec.log(
                bar.entity,
                rr.BarChart(
                    bar.values,
                    abscissa=bar.abscissa,
                    widths=np.full(bar.values.shape[0], bar.width, dtype=np.float32),
                    color=BAR_COLOUR,
                ),
            )

    def text(self, entity: str, markdown: str, *, t_ns: int | None) -> None:
        """A text document, on the timeline at `t_ns` (or static when None)."""
        if t_ns is None:
            self.rec.log(entity, rr.TextDocument(markdown, media_type="text/markdown"), static=True)
            return
        self.rec.set_time(TIMELINE, timestamp=np.datetime64(t_ns, "ns"))
        self.rec.log(entity, rr.TextDocument(markdown, media_type="text/markdown"))

    def close(self) -> None:
        """Flush everything to every sink (bounded) and end the recording cleanly."""
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()
