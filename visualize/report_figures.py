"""The figures of `microforce report`, drawn from `visualize.report_data.ReportData`.

Each figure is written twice: as SVG (vector, for a paper) and as PNG at `PNG_DPI` dpi (for a
page or a slide), with times counted from the input step (ms in the zooms, s over the whole
session), units on every axis, and a caption (`CAPTIONS`) that says what it shows.
"""

from __future__ import annotations

import math
import os
import re
import signal
import sys
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import OutputError
from microforce.visualize.report_data import TRANSIENT_SECS, PaperData, ReportData

PNG_DPI = 150
FONT_PT = 10
PNG_COMPRESSION = 3
"""zlib level of the PNGs (PIL's default is 6: a fifth larger files, twice the encoding time)."""
BOTTOM_IN = 0.6
"""Below the axes: a line of tick labels and the axis label (inches)."""
TITLE_IN = 0.38
"""Above an axes: its title (inches)."""
RIGHT_IN = 0.25
TITLE_PAD_PT = 6.0
OFFSET_PT = 1.4 * (FONT_PT - 1)
"""A title above its axis's offset text is raised by this much (points)."""
LEGEND_IN = 0.48
"""Below the trade-off plot's axis label: its legend, two rows."""
CHAR_EM = 0.65
"""Width of a tick label's character (em): DejaVu Sans's digits are 0.64 em, its minus 0.84."""
VECTOR_SUFFIX = ".svg"
DYNAMIC_ZOOM_SECS = (-0.002, 0.025)
STATIC_ZOOM_SECS = 0.02
FIGURES = (
    "step_response.png",
    "step_dynamic.png",
    "step_static.png",
    "noise_time.png",
    "noise_histogram.png",
    "noise_spectrum.png",
    "tradeoff.png",
)
"""The PNG of each figure, in order; the SVG has the same stem."""
CAPTIONS = {
    "step_response.png": "Deflection over the whole session: the raw gauge measurement, the "
    "Kalman estimate and (in simulation) the true deflection; time from the input step.",
    "step_dynamic.png": "The first 25 ms after the step: the estimate keeps the cantilever's "
    "ringing (its resonance) while the measurement's noise is gone.",
    "step_static.png": "20 ms of the static window, long after the step: the measurement's noise "
    "against the estimate.",
    "noise_time.png": "The measurement noise (measured minus true deflection) and the Kalman "
    "estimate's error over the static window, each with its standard deviation.",
    "noise_histogram.png": "Histogram of the measurement noise against a Gaussian of the same "
    "standard deviation.",
    "noise_spectrum.png": "Power spectral density (Welch) of the measurement noise and of the "
    "estimate's error over the static window.",
    "tradeoff.png": "Static noise against the RMS error over the 50 ms after the step, in force "
    "units: the Kalman estimators against 2nd-order Butterworth low-pass filters of the raw "
    "deflection at several cut-offs (lower left is better).",
}


COLOURS = {"measured": "#9a9a9a", "kalman": "#1f5fbf", "force": "#d97a00", "truth": "#000000"}


_BOTTOMS: weakref.WeakKeyDictionary[Any, float] = weakref.WeakKeyDictionary()
"""Each figure's bottom margin (inches), for `_fit`."""


def _figure(width: float = 7.0, height: float = 3.8, *, bottom_in: float = BOTTOM_IN) -> Any:
    """A figure without a layout engine: its margins are set in `_save` (`_fit`)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=PNG_DPI)
    _BOTTOMS[fig] = bottom_in
    return fig


def _fit(fig: Any) -> None:
    """Margins for the figure's labels, in inches, without measuring its artists: the left
    one from the longest y tick label's characters (at `CHAR_EM` em each), the others fixed
    (one line of tick labels and an axis label below, a title above). Matplotlib's
    constrained layout measured every label of a figure to do the same, and drawing each
    figure once more for it was a third of the report's drawing time."""
    width, height = fig.get_size_inches()
    axes = [ax for ax in fig.axes if ax.axison]
    chars = 1
    for ax in axes:
        axis = ax.yaxis
        low, high = sorted(ax.get_ylim())
        ticks = [t for t in axis.get_major_locator()() if low <= t <= high]
        formatter = axis.get_major_formatter()
        labels = formatter.format_ticks(ticks)
        chars = max(chars, *(len(label) for label in labels), 1)
        if ax.get_title() and formatter.get_offset():
            # The axis's offset (``1e-5``, ``−1.225e3``) is drawn over its top left corner:
            # the title goes a line higher.
            size = ax.title.get_fontsize()
            ax.set_title(ax.get_title(), y=1.0, pad=TITLE_PAD_PT + OFFSET_PT, fontsize=size)
    tick_pt = FONT_PT - 1
    left_pt = 3.5 + 3.5 + chars * CHAR_EM * tick_pt + 4.0 + 1.3 * FONT_PT + 6.0
    raised = [ax.title.get_text() != "" and ax.yaxis.get_major_formatter().get_offset() != ""
              for ax in axes]  # fmt: skip
    tops = [(TITLE_IN if ax.get_title() else 0.15) + (OFFSET_PT / 72 if up else 0.0)
            for ax, up in zip(axes, raised, strict=True)]  # fmt: skip
    top_in = tops[0] if tops else TITLE_IN
    gap_in = max(tops[1:], default=0.15)
    bottom_in = _BOTTOMS.get(fig, BOTTOM_IN)
    fig.subplots_adjust(
        left=left_pt / 72 / width,
        right=1 - RIGHT_IN / width,
        bottom=bottom_in / height,
        top=1 - top_in / height,
        hspace=gap_in / ((height - bottom_in - top_in) / max(1, len(axes))),
    )


def _title(ax: Any, text: str) -> None:
    """The axes' title, at its top (y=1: matplotlib does not search for a place above the
    axes' decorations, which measured them again at every draw; none is above the axes)."""
    ax.set_title(text, y=1.0, pad=TITLE_PAD_PT)


def _style(ax: Any) -> None:
    ax.grid(True, which="both", alpha=0.3)
    ax.tick_params(labelsize=FONT_PT - 1)
    ax.xaxis.label.set_size(FONT_PT)
    ax.yaxis.label.set_size(FONT_PT)
    ax.title.set_size(FONT_PT + 1)


def _save(fig: Any, path: Path) -> None:
    """The PNG at `PNG_DPI` dpi and, beside it, the SVG (text kept as text), both with the
    margins of `_fit` (in figure fractions: the same in both)."""
    import matplotlib

    _fit(fig)
    fig.savefig(path, format="png", dpi=PNG_DPI, pil_kwargs={"compress_level": PNG_COMPRESSION})
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        fig.savefig(path.with_suffix(VECTOR_SUFFIX), format="svg")


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")
_MATHTEXT_POWER = re.compile(r"\$\\mathdefault\{(-?)(?:([0-9.e+]+)\\times)?10\^\{(-?[0-9]+)\}\}\$")


def _plain_power(label: str) -> str:
    """A log axis's mathtext label (``$\\mathdefault{2\\times10^{-3}}$``) as plain text
    (``2×10⁻³``): it reads the same, and mathtext's parser took a third of the report's
    drawing time. A label of another form is kept."""
    found = _MATHTEXT_POWER.fullmatch(label)
    if found is None:
        return label
    sign, factor, power = found.groups()
    return f"{'−' if sign else ''}{factor + '×' if factor else ''}10{power.translate(_SUPERSCRIPT)}"


SPARSE_MINOR_DECADES = 2.0
"""A log axis spanning at least this many decades has minor ticks at 2 and 5 only (not 2-9:
each tick, with its grid line, is a dozen artists to draw; the trade-off plot's eight decades
made it the report's slowest figure)."""


def _log_axes(ax: Any) -> None:
    """Both axes logarithmic, their powers of ten labelled as plain text (`_plain_power`),
    minor ticks at 2 and 5 over a wide span (`SPARSE_MINOR_DECADES`)."""
    from matplotlib import ticker

    class PlainPowers(ticker.LogFormatterSciNotation):
        def __call__(self, x: float, pos: int | None = None) -> str:
            return _plain_power(super().__call__(x, pos))

    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis, limits in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
        axis.set_major_formatter(PlainPowers(10.0))
        axis.set_minor_formatter(PlainPowers(10.0, labelOnlyBase=False))
        low, high = sorted(limits)
        if low > 0 and math.log10(high / low) >= SPARSE_MINOR_DECADES:
            axis.set_minor_locator(ticker.LogLocator(10.0, subs=(2.0, 5.0)))


MAX_LINE_POINTS = 8000
"""Points drawn per line at most (`envelope`): a 7-inch figure at 150 dpi is 1050 pixels."""


def envelope(
    t: npt.NDArray[np.float64], y: npt.NDArray[np.float64], max_points: int = MAX_LINE_POINTS
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """What a line plot of (t, y) shows, in at most about `max_points` points: each bucket
    of consecutive samples as its minimum and maximum, in time order. The drawing is the
    same (every extreme kept, a bucket is under a pixel wide); drawing every sample of a 20 s
    window (500 000 per line) was three quarters of the report's time."""
    n = y.size
    if n <= max_points:
        return t, y
    k = -(-n // (max_points // 2))  # samples per bucket
    m = n // k
    yb, tb = y[: m * k].reshape(m, k), t[: m * k].reshape(m, k)
    lo, hi = yb.argmin(axis=1), yb.argmax(axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    rows = np.arange(m)
    tt = np.column_stack([tb[rows, first], tb[rows, second]]).ravel()
    yy = np.column_stack([yb[rows, first], yb[rows, second]]).ravel()
    return np.concatenate([tt, t[m * k :]]), np.concatenate([yy, y[m * k :]])


def _origin_s(data: PaperData) -> float:
    """Times are shown from the input step (from the session's start without one)."""
    return 0.0 if data.step is None else data.step * data.period_s


def time_label(data: PaperData, unit: str) -> str:
    return f"time from the step ({unit})" if data.step is not None else f"time ({unit})"


BUSY_PX = 3.0
"""A trace whose samples, bucketed one per pixel column, span at least this many pixels in
the median column is drawn as the band of each column's range (`band`), not as a line."""


def band(
    t: npt.NDArray[np.float64], y: npt.NDArray[np.float64], columns: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(t, lo, hi) of a band over `columns` buckets of consecutive samples: each bucket's
    minimum and maximum, held from its first sample's time to its last's."""
    k = max(1, -(-y.size // max(1, columns)))
    starts = np.arange(0, y.size, k)
    lo, hi = np.minimum.reduceat(y, starts), np.maximum.reduceat(y, starts)
    ends = np.minimum(starts + k, y.size) - 1
    return (
        np.column_stack([t[starts], t[ends]]).ravel(),
        np.repeat(lo, 2),
        np.repeat(hi, 2),
    )


def _traces(ax: Any, t: npt.NDArray[np.float64], traces: list[tuple[Any, dict[str, Any]]]) -> None:
    """Plot each (y, line style) over t on ax, in order. A trace with several samples per
    pixel column that fills a band anyway (`BUSY_PX`) is drawn as that band (a filled
    polygon edged with the line's width, and a legend entry of the line's style): the
    picture is the line's, and stroking hundreds of thousands of near-vertical segments was
    most of the report's drawing time; a smoother or sparser trace is a line (`envelope`)."""
    fig = ax.get_figure()
    columns = round(fig.get_figwidth() * PNG_DPI)
    height_px = fig.get_figheight() * PNG_DPI * ax.get_position().height
    lows = [float(np.min(y)) for y, _style in traces if y.size]
    highs = [float(np.max(y)) for y, _style in traces if y.size]
    span = (max(highs) - min(lows)) if lows else 0.0
    for y, style in traces:
        if y.size > 2 * columns and span > 0:
            tt, lo, hi = band(t, y, columns)
            if np.median(hi - lo) * height_px / span >= BUSY_PX:
                ax.plot([], [], **style)  # the legend's entry
                colour, width = style.get("color"), style.get("lw", 1.0)
                ax.fill_between(tt, lo, hi, facecolor=colour, edgecolor=colour, lw=width)
                continue
        ax.plot(*envelope(t, y), **style)


def _deflection_axes(
    ax: Any, data: PaperData, index: slice, *, title: str, scale: float = 1e3, unit: str = "ms"
) -> None:
    t = (data.t_s[index] - _origin_s(data)) * scale
    traces: list[tuple[Any, dict[str, Any]]] = [
        (
            data.measured.deflection_m[index] * 1e6,
            {"color": COLOURS["measured"], "lw": 0.6, "label": "measured (raw gauge)"},
        ),
        (
            data.kalman.deflection_m[index] * 1e6,
            {"color": COLOURS["kalman"], "lw": 1.2, "label": "estimated (Kalman)"},
        ),
    ]
    if data.truth_m is not None:
        traces.append(
            (
                data.truth_m[index] * 1e6,
                {"color": COLOURS["truth"], "lw": 0.9, "ls": "--", "label": "true (simulation)"},
            )
        )
    _traces(ax, t, traces)
    ax.set_xlabel(time_label(data, unit))
    ax.set_ylabel("deflection δ (µm)")
    _title(ax, title)
    ax.margins(x=0)
    _style(ax)
    ax.legend(loc="best", fontsize=FONT_PT - 2, framealpha=0.9)


def _nothing(fig: Any, text: str) -> None:
    ax = fig.add_subplot()
    ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=FONT_PT)
    ax.set_axis_off()


def _step_response(data: PaperData) -> Any:
    fig = _figure()
    _deflection_axes(
        fig.add_subplot(), data, slice(0, data.t_s.size), title="Step response", scale=1.0,
        unit="s"
    )  # fmt: skip
    return fig


def _step_dynamic(data: PaperData) -> Any:
    rate, n = 1.0 / data.period_s, data.t_s.size
    fig = _figure()
    if data.step is not None:
        lo = max(0, data.step + round(DYNAMIC_ZOOM_SECS[0] * rate))
        hi = min(n, data.step + round(DYNAMIC_ZOOM_SECS[1] * rate))
        _deflection_axes(fig.add_subplot(), data, slice(lo, hi), title="The step, zoomed")
    else:
        _nothing(fig, "no input step in this session")
    return fig


def _step_static(data: PaperData) -> Any:
    rate = 1.0 / data.period_s
    fig = _figure()
    lo = data.static.start
    hi = min(data.static.stop, lo + round(STATIC_ZOOM_SECS * rate))
    _deflection_axes(fig.add_subplot(), data, slice(lo, hi), title="Static window, zoomed")
    return fig


def _noise_time(data: PaperData) -> Any:
    raw_noise = data.noise(data.measured)
    est_noise = data.noise(data.kalman)
    t_ms = (data.t_s[data.static] - _origin_s(data)) * 1e3
    fig = _figure(7.0, 5.0)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    _traces(ax1, t_ms, [(raw_noise * 1e6, {"color": COLOURS["measured"], "lw": 0.5})])
    ax1.set_ylabel("measured − true (µm)")
    _title(ax1, f"Measurement noise (σ = {np.std(raw_noise) * 1e9:.1f} nm)")
    _traces(ax2, t_ms, [(est_noise * 1e9, {"color": COLOURS["kalman"], "lw": 0.8})])
    ax2.set_ylabel("estimated − true (nm)")
    ax2.set_xlabel(time_label(data, "ms"))
    _title(ax2, f"Kalman estimate's error (σ = {np.std(est_noise) * 1e9:.3g} nm)")
    for ax in (ax1, ax2):
        ax.margins(x=0)
        _style(ax)
    return fig


def _noise_histogram(data: PaperData) -> Any:
    raw_noise = data.noise(data.measured)
    fig = _figure(6.0, 4.0)
    ax = fig.add_subplot()
    sigma = float(np.std(raw_noise))
    ax.hist(
        raw_noise * 1e6,
        bins=80,
        histtype="stepfilled",  # the bars as one polygon, not 80 patches
        density=True,
        color=COLOURS["measured"],
        alpha=0.7,
        label="measured noise",
    )
    grid = np.linspace(-5 * sigma, 5 * sigma, 400) + float(np.mean(raw_noise))
    pdf = np.exp(-0.5 * ((grid - np.mean(raw_noise)) / sigma) ** 2) / (
        sigma * math.sqrt(2 * math.pi)
    )
    ax.plot(grid * 1e6, pdf * 1e-6, color="#b00000", lw=1.2, label="Gaussian, same σ")
    ax.set_xlabel("noise (µm)")
    ax.set_ylabel("probability density (1/µm)")
    _title(ax, "Measurement noise: histogram")
    ax.legend(fontsize=FONT_PT - 2)
    _style(ax)
    return fig


def _noise_spectrum(data: PaperData) -> Any:
    from microforce.estimate import filters  # numba's: not for `report --help`

    raw_noise = data.noise(data.measured)
    est_noise = data.noise(data.kalman)
    fig = _figure()
    ax = fig.add_subplot()
    nperseg = min(2048, 1 << ((raw_noise.size // 8).bit_length() - 1))
    for noise, colour, label in (
        (raw_noise, COLOURS["measured"], "measured − true"),
        (est_noise, COLOURS["kalman"], "estimated − true"),
    ):
        freq, psd = filters.welch(noise, fs=1.0 / data.period_s, nperseg=nperseg)
        ax.plot(freq[1:], psd[1:], color=colour, lw=1.0, label=label)
    _log_axes(ax)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("power spectral density (m²/Hz)")
    _title(ax, "Noise spectrum (Welch)")
    ax.legend(fontsize=FONT_PT - 2)
    _style(ax)
    return fig


def _tradeoff(data: ReportData) -> Any:
    fig = _figure(6.5, 4.8, bottom_in=BOTTOM_IN + LEGEND_IN)
    ax = fig.add_subplot()
    if data.tradeoff:
        lows = [p for p in data.tradeoff if p["cutoff_hz"] is not None]
        ax.plot(
            [p["static_noise_n"] * 1e6 for p in lows],
            [p["transient_rms_error_n"] * 1e6 for p in lows],
            "o-",
            color=COLOURS["measured"],
            label="2nd-order Butterworth low-pass",
        )
        for index, p in enumerate(lows):
            # Neighbouring cut-offs sit close on a log scale: stagger their labels.
            ax.annotate(
                f"{p['cutoff_hz']:g} Hz",
                (p["static_noise_n"] * 1e6, p["transient_rms_error_n"] * 1e6),
                fontsize=FONT_PT - 3,
                textcoords="offset points",
                xytext=(0, -14 - 9 * (index % 3)),
                ha="center",
                arrowprops={"arrowstyle": "-", "color": "#bbbbbb", "lw": 0.5},
            )
        marks = {
            "Kalman (paper's filter)": ("*", COLOURS["kalman"]),
            "Kalman, force mode": ("D", COLOURS["force"]),
            "measured": ("s", COLOURS["truth"]),
        }
        for p in data.tradeoff:
            if p["cutoff_hz"] is None:
                marker, colour = marks[p["filter"]]
                ax.plot(
                    p["static_noise_n"] * 1e6,
                    p["transient_rms_error_n"] * 1e6,
                    marker,
                    color=colour,
                    ms=9,
                    ls="none",
                    label=p["filter"],
                )
        _log_axes(ax)
        ax.set_xlabel("static noise σ (µN)")
        ax.set_ylabel(f"RMS error, {TRANSIENT_SECS * 1e3:g} ms after the step (µN)")
        fig.legend(fontsize=FONT_PT - 2, loc="lower center", ncols=2, bbox_to_anchor=(0.5, 0.01))
        _style(ax)
    else:
        _nothing(fig, "needs a step and the simulation's truth")
    _title(ax, "Static noise against transient error")
    return fig


PAPER_DRAWINGS: dict[str, Callable[[PaperData], Any]] = {
    "step_response.png": _step_response,
    "step_dynamic.png": _step_dynamic,
    "step_static.png": _step_static,
    "noise_time.png": _noise_time,
    "noise_histogram.png": _noise_histogram,
    "noise_spectrum.png": _noise_spectrum,
}
"""The figures drawn without the force mode."""
DRAWINGS: dict[str, Callable[[ReportData], Any]] = {**PAPER_DRAWINGS, "tradeoff.png": _tradeoff}
"""Each figure of `FIGURES` from the data."""
CHILD_SHARE = (
    "step_response.png",
    "step_dynamic.png",
    "step_static.png",
    "noise_time.png",
)
"""The figures a second process draws when `render_while` has two (about half the drawing,
none needing the force mode)."""


def render(data: ReportData, output_dir: Path, *, processes: int = 1) -> list[Path]:
    """Write every figure (PNG and SVG) into output_dir; return the PNGs (FIGURES order)."""
    return render_while(data, output_dir, lambda: data, processes=processes)[1]


def render_while(
    part: PaperData,
    output_dir: Path,
    finish: Callable[[], ReportData],
    *,
    processes: int = 1,
) -> tuple[ReportData, list[Path]]:
    """`finish()` (the rest of the numbers: the force mode) and every figure (PNG and SVG)
    into output_dir; return its data and the PNGs (FIGURES order).

    With ``processes=2`` a forked child draws `CHILD_SHARE` from `part` while this process
    draws the rest of the figures `part` has, then finishes the numbers (`finish` may wait
    for a force mode computed elsewhere) and draws the trade-off (matplotlib draws on one
    core; the figures are independent and the data is already in memory): on two free
    cores that takes about half as long. The child only draws and writes its files (its
    signals at their defaults, stopped and reaped if this process is interrupted); if it
    fails, so does this (OutputError).
    """
    paths = [output_dir / name for name in FIGURES]
    if processes < 2:
        data = finish()
        for path in paths:
            _save(DRAWINGS[path.name](data), path)
        return data, paths
    import matplotlib.figure  # noqa: F401 - imported once, before the fork, for both

    child = os.fork()
    if child == 0:  # pragma: no cover - the child; coverage does not follow a fork
        status = 1
        try:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            for name in CHILD_SHARE:
                _save(PAPER_DRAWINGS[name](part), output_dir / name)
            status = 0
        except BaseException as error:
            print(f"report: drawing failed: {error}", file=sys.stderr, flush=True)
        finally:
            os._exit(status)
    reaped = False
    try:
        # This process's share: first what needs no force mode (`finish` may wait for it).
        own = [path for path in paths if path.name not in CHILD_SHARE]
        for path in own:
            if path.name in PAPER_DRAWINGS:
                _save(PAPER_DRAWINGS[path.name](part), path)
        data = finish()
        for path in own:
            if path.name not in PAPER_DRAWINGS:
                _save(DRAWINGS[path.name](data), path)
        _pid, status = os.waitpid(child, 0)
        reaped = True
    finally:
        if not reaped:
            os.kill(child, signal.SIGTERM)
            os.waitpid(child, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise OutputError(f"{output_dir}: drawing {', '.join(CHILD_SHARE)} failed (status {code})")
    return data, paths
