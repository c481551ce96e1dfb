"""`microforce report FILE.mcap -o DIR`: the paper's figures and table for one session.

Re-estimates the recording offline with the estimator's own filter
(`estimate.offline.estimate_arrays`: the paper's filter, ``deflection`` mode, and the
``force`` mode), then writes into DIR:

- ``step_response.png``, ``step_dynamic.png``, ``step_static.png``: measured, estimated and
  true deflection over the whole session, the 25 ms after the step, and 20 ms of the static
  window;
- ``noise_time.png``, ``noise_histogram.png``, ``noise_spectrum.png``: the measurement noise
  over the static window (measured − true deflection, or minus its mean without truth) and
  the estimator's error: time series, histogram against the Gaussian of the same variance,
  Welch spectrum;
- ``tradeoff.png``: static noise against transient error (force units) for the Kalman
  estimator and 2nd-order Butterworth low-pass filters of the raw deflection at several
  cut-offs;
- ``index.html`` (the table and every figure) and ``report.json`` (the same numbers).

How each number is computed is in docs/calibration.md, and in `compute`'s docstring.
"""

from __future__ import annotations

import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import signal

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, ModelError
from microforce.bus.model import Model, load_model, paper_model
from microforce.bus.process import run_main

FloatArray = npt.NDArray[np.float64]
DEFAULT_CUTOFFS_HZ = (100.0, 200.0, 300.0, 500.0, 1000.0, 2000.0, 3000.0)
TRANSIENT_SECS = 0.05
RINGING_WINDOW_SECS = (0.005, 0.1)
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


@dataclass(frozen=True)
class ReportConfig:
    recording: Path
    output_dir: Path
    sensor: str | None = None
    model: Path | None = None
    step_at_s: float | None = None
    static_window_s: tuple[float, float] | None = None
    cutoffs_hz: tuple[float, ...] = DEFAULT_CUTOFFS_HZ
    as_json: bool = False

    def __post_init__(self) -> None:
        if self.step_at_s is not None and not (
            math.isfinite(self.step_at_s) and self.step_at_s >= 0
        ):
            raise ConfigError("--step-at must be a non-negative number of seconds")
        if self.static_window_s is not None:
            start, end = self.static_window_s
            if not (math.isfinite(start) and math.isfinite(end) and 0 <= start < end):
                raise ConfigError("--static must be START:END seconds with START < END")
        if not self.cutoffs_hz or not all(c > 0 and math.isfinite(c) for c in self.cutoffs_hz):
            raise ConfigError("--cutoffs must be positive frequencies in Hz, e.g. 100,300,1000")


def _window(text: str) -> tuple[float, float]:
    try:
        start, end = (float(x) for x in text.split(":"))
    except ValueError:
        raise ConfigError(f"--static {text!r}: expected START:END in seconds") from None
    return start, end


def _cutoffs(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--cutoffs {text!r}: expected Hz values separated by commas") from None


def parse_args(argv: list[str] | None) -> ReportConfig:
    parser = parser_for("report", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("recording", type=Path, metavar="FILE.mcap")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="DIR")
    parser.add_argument("--sensor", default=None, help="sensor id (default: the only one)")
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="the estimator's model (default: the recording's, else the paper's)",
    )
    parser.add_argument(
        "--step-at",
        type=float,
        default=None,
        metavar="SECS",
        help="time of the input step (default: where the input first moves half its range)",
    )
    parser.add_argument(
        "--static",
        type=_window,
        default=None,
        metavar="START:END",
        help="the static window, seconds (default: the last 40 %% after the step)",
    )
    parser.add_argument(
        "--cutoffs",
        type=_cutoffs,
        default=DEFAULT_CUTOFFS_HZ,
        metavar="HZ,HZ,...",
        help="low-pass cut-offs compared with the Kalman estimator",
    )
    parser.add_argument("--json", action="store_true", help="print the numbers as one JSON object")
    args = parser.parse_args(argv)
    return ReportConfig(
        recording=args.recording,
        output_dir=args.output,
        sensor=args.sensor,
        model=args.model,
        step_at_s=args.step_at,
        static_window_s=args.static,
        cutoffs_hz=args.cutoffs,
        as_json=args.json,
    )


# --- the numbers ---------------------------------------------------------------------------
def first_peak(x: FloatArray, step: int, period_samples: int) -> float:
    """The maximum over the first ringing period after the step."""
    return float(np.max(x[step : step + max(2, period_samples)]))


def ringing_frequency(x: FloatArray, step: int, rate_hz: float) -> float:
    """Frequency of the largest peak of the Hann-windowed, zero-padded spectrum of the ringing
    (5..100 ms after the step, its mean removed); 0.02 Hz resolution at 25 kHz."""
    lo = step + round(RINGING_WINDOW_SECS[0] * rate_hz)
    hi = min(x.size, step + round(RINGING_WINDOW_SECS[1] * rate_hz))
    if hi - lo < 64:
        return math.nan
    ringing = x[lo:hi] - np.mean(x[lo:hi])
    size = 1 << 20
    spectrum = np.abs(np.fft.rfft(ringing * np.hanning(ringing.size), size))
    spectrum[0] = 0.0
    return float(np.argmax(spectrum) * rate_hz / size)


def butterworth(x: FloatArray, cutoff_hz: float, rate_hz: float) -> FloatArray:
    """A causal 2nd-order Butterworth low-pass, started at rest at x[0]."""
    b, a = signal.butter(2, cutoff_hz, fs=rate_hz)
    zi = signal.lfilter_zi(b, a) * x[0]
    y, _ = signal.lfilter(b, a, x, zi=zi)
    return np.asarray(y, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Series:
    """One way of reading the deflection (or force), with its figures of merit."""

    name: str
    deflection_m: FloatArray
    static_noise_m: float
    worst_force_error_n: float
    first_peak_m: float | None
    ringing_hz: float | None
    transient_rms_n: float | None = None
    force_n: FloatArray | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "static_noise_m": self.static_noise_m,
            "worst_case_force_error_n": self.worst_force_error_n,
            "first_peak_m": self.first_peak_m,
            "ringing_hz": self.ringing_hz,
            "transient_rms_error_n": self.transient_rms_n,
        }


@dataclass(frozen=True, eq=False)
class ReportData:
    """Everything the figures and the table show."""

    recording: str
    sensor: str
    model_name: str
    period_s: float
    t_s: FloatArray
    step: int | None
    static: slice
    truth_m: FloatArray | None
    measured: Series
    kalman: Series
    force_mode: Series
    truth: Series | None
    tradeoff: list[dict[str, Any]] = field(default_factory=list)

    @property
    def noise_reduction(self) -> float:
        return self.measured.static_noise_m / self.kalman.static_noise_m

    def noise(self, series: Series) -> FloatArray:
        """The series' static-window error (against truth, else against its own mean)."""
        x = series.deflection_m[self.static]
        if self.truth_m is not None:
            return np.asarray(x - self.truth_m[self.static], dtype=np.float64)
        return np.asarray(x - np.mean(x), dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        columns = {"measured": self.measured, "kalman": self.kalman, "force_mode": self.force_mode}
        if self.truth is not None:
            columns["truth"] = self.truth
        return {
            "recording": self.recording,
            "sensor": self.sensor,
            "model": self.model_name,
            "n_samples": int(self.t_s.size),
            "period_s": self.period_s,
            "step_at_s": None if self.step is None else self.step * self.period_s,
            "static_window_s": [
                self.static.start * self.period_s,
                self.static.stop * self.period_s,
            ],
            "has_truth": self.truth_m is not None,
            "noise_reduction": self.noise_reduction,
            "noise_reduction_force_mode": self.measured.static_noise_m
            / self.force_mode.static_noise_m,
            "worst_case_force_error_n": {
                name: s.worst_force_error_n for name, s in columns.items() if name != "truth"
            },
            "series": {name: s.to_dict() for name, s in columns.items()},
            "tradeoff": self.tradeoff,
        }


def _static_window(
    n: int, period_s: float, step: int | None, given: tuple[float, float] | None
) -> slice:
    if given is not None:
        first, last = round(given[0] / period_s), min(n, round(given[1] / period_s))
    else:
        begin = step if step is not None else 0
        first, last = begin + round(0.6 * (n - begin)), n
    if last - first < 100:
        raise ConfigError(
            f"the static window has {max(0, last - first)} samples; it needs 100 (see --static)"
        )
    return slice(first, last)


def _detect_step(v_in_v: FloatArray) -> int | None:
    from microforce.estimate.noise import input_moves

    if not input_moves(v_in_v):
        return None
    moved = np.abs(v_in_v - v_in_v[0]) > 0.5 * float(np.ptp(v_in_v))
    return int(np.argmax(moved))


def compute(
    model: Model,
    v_in_v: FloatArray,
    v_out_v: FloatArray,
    *,
    truth_deflection_m: FloatArray | None = None,
    truth_force_n: FloatArray | None = None,
    step_at_s: float | None = None,
    static_window_s: tuple[float, float] | None = None,
    cutoffs_hz: tuple[float, ...] = DEFAULT_CUTOFFS_HZ,
    recording: str = "",
    sensor: str = "",
) -> ReportData:
    """The report's numbers. For each series x (measured, Kalman, force-mode Kalman, truth):

    - static noise: std of x − δ over the static window (x − mean x without truth);
    - worst-case force error: max |x − δ| / k1 over the static window (the paper quotes its
      force error as a deflection error over k1); for the force mode, max |F̂ − F|;
    - first peak: max of x over the first ringing period (1/f_res) after the step;
    - ringing frequency: `ringing_frequency`;
    - transient error: RMS of (x − δ)/k1 over the 50 ms after the step (F̂ − F for the force
      mode); the trade-off plot sets it against the static noise / k1.

    Noise reduction = static noise of the measurement / static noise of the Kalman estimate.
    """
    from microforce.estimate.offline import estimate_arrays

    rate_hz = 1.0 / model.period_s
    n = int(v_in_v.size)
    step = round(step_at_s * rate_hz) if step_at_s is not None else _detect_step(v_in_v)
    if step is not None and not 0 <= step < n:
        raise ConfigError(f"--step-at {step_at_s} s is outside the recording")
    static = _static_window(n, model.period_s, step, static_window_s)
    paper = estimate_arrays(model, v_in_v, v_out_v, mode="deflection")
    force = estimate_arrays(model, v_in_v, v_out_v, mode="force")
    k1 = model.k1_m_per_n
    try:
        f_res = model.resonance().frequency_hz
    except ModelError:
        f_res = 1000.0
    period_samples = round(rate_hz / f_res)
    truth_m = truth_deflection_m
    transient = (
        slice(step, min(n, step + round(TRANSIENT_SECS * rate_hz))) if step is not None else None
    )

    def series(name: str, x: FloatArray, f: FloatArray | None = None) -> Series:
        err = x[static] - (truth_m[static] if truth_m is not None else np.mean(x[static]))
        if f is not None and truth_force_n is not None:
            worst = float(np.max(np.abs(f[static] - truth_force_n[static])))
        else:
            worst = float(np.max(np.abs(err))) / k1
        trans = None
        if transient is not None and truth_m is not None:
            if f is not None and truth_force_n is not None:
                e = f[transient] - truth_force_n[transient]
            else:
                e = (x[transient] - truth_m[transient]) / k1
            trans = float(np.sqrt(np.mean(e**2)))
        return Series(
            name=name,
            deflection_m=x,
            static_noise_m=float(np.std(err)),
            worst_force_error_n=worst,
            first_peak_m=first_peak(x, step, period_samples) if step is not None else None,
            ringing_hz=ringing_frequency(x, step, rate_hz) if step is not None else None,
            transient_rms_n=trans,
            force_n=f,
        )

    measured = series("measured", paper["measured_m"])
    kalman = series("Kalman (paper's filter)", paper["deflection_m"])
    force_mode = series("Kalman, force mode", force["deflection_m"], force["force_n"])
    truth = series("truth", truth_m) if truth_m is not None else None
    tradeoff: list[dict[str, Any]] = []
    if transient is not None and truth_m is not None:
        for s in (kalman, force_mode, measured):
            tradeoff.append(
                {
                    "filter": s.name,
                    "cutoff_hz": None,
                    "static_noise_n": (
                        float(np.std(s.force_n[static]))
                        if s.force_n is not None
                        else s.static_noise_m / k1
                    ),
                    "transient_rms_error_n": s.transient_rms_n,
                }
            )
        for cutoff in cutoffs_hz:
            if cutoff >= 0.5 * rate_hz:
                raise ConfigError(f"--cutoffs: {cutoff:g} Hz is not below Nyquist")
            lp = series(
                f"low-pass {cutoff:g} Hz", butterworth(paper["measured_m"], cutoff, rate_hz)
            )
            tradeoff.append(
                {
                    "filter": lp.name,
                    "cutoff_hz": cutoff,
                    "static_noise_n": lp.static_noise_m / k1,
                    "transient_rms_error_n": lp.transient_rms_n,
                }
            )
    return ReportData(
        recording=recording,
        sensor=sensor,
        model_name=model.name,
        period_s=model.period_s,
        t_s=np.arange(n, dtype=np.float64) * model.period_s,
        step=step,
        static=static,
        truth_m=truth_m,
        measured=measured,
        kalman=kalman,
        force_mode=force_mode,
        truth=truth,
        tradeoff=tradeoff,
    )


# --- the figures -----------------------------------------------------------------------------
COLOURS = {"measured": "#9a9a9a", "kalman": "#1f5fbf", "force": "#d97a00", "truth": "#000000"}


def _figure(width: float = 8.0, height: float = 4.0) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100, layout="constrained")


def _save(fig: Any, path: Path) -> None:
    fig.savefig(path, format="png")


def _deflection_axes(ax: Any, data: ReportData, index: slice, *, title: str) -> None:
    t_ms = data.t_s[index] * 1e3
    ax.plot(
        t_ms,
        data.measured.deflection_m[index] * 1e6,
        color=COLOURS["measured"],
        lw=0.6,
        label="measured (raw gauge)",
    )
    ax.plot(
        t_ms,
        data.kalman.deflection_m[index] * 1e6,
        color=COLOURS["kalman"],
        lw=1.2,
        label="estimated (Kalman)",
    )
    if data.truth_m is not None:
        ax.plot(
            t_ms,
            data.truth_m[index] * 1e6,
            color=COLOURS["truth"],
            lw=0.9,
            ls="--",
            label="truth (simulation)",
        )
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("deflection (µm)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def render(data: ReportData, output_dir: Path) -> list[Path]:
    """Write every figure as PNG into output_dir; return their paths (in FIGURES order)."""
    rate = 1.0 / data.period_s
    n = data.t_s.size
    paths = [output_dir / name for name in FIGURES]
    by_name = dict(zip(FIGURES, paths, strict=True))

    fig = _figure()
    _deflection_axes(fig.add_subplot(), data, slice(0, n), title="Step response")
    _save(fig, by_name["step_response.png"])

    fig = _figure()
    if data.step is not None:
        lo = max(0, data.step + round(DYNAMIC_ZOOM_SECS[0] * rate))
        hi = min(n, data.step + round(DYNAMIC_ZOOM_SECS[1] * rate))
        _deflection_axes(fig.add_subplot(), data, slice(lo, hi), title="Dynamic zoom: the step")
    else:
        ax = fig.add_subplot()
        ax.text(0.5, 0.5, "no input step in this session", ha="center", va="center")
        ax.set_axis_off()
    _save(fig, by_name["step_dynamic.png"])

    fig = _figure()
    lo = data.static.start
    hi = min(data.static.stop, lo + round(STATIC_ZOOM_SECS * rate))
    _deflection_axes(fig.add_subplot(), data, slice(lo, hi), title="Static zoom")
    _save(fig, by_name["step_static.png"])

    raw_noise = data.noise(data.measured)
    est_noise = data.noise(data.kalman)
    t_ms = data.t_s[data.static] * 1e3
    fig = _figure(8.0, 5.0)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(t_ms, raw_noise * 1e6, color=COLOURS["measured"], lw=0.5)
    ax1.set_ylabel("measured − true (µm)")
    ax1.set_title(
        f"Measurement noise over the static window (σ = {np.std(raw_noise) * 1e9:.1f} nm)"
    )
    ax2.plot(t_ms, est_noise * 1e9, color=COLOURS["kalman"], lw=0.8)
    ax2.set_ylabel("estimated − true (nm)")
    ax2.set_xlabel("time (ms)")
    ax2.set_title(f"Kalman estimate's error (σ = {np.std(est_noise) * 1e9:.3g} nm)")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    _save(fig, by_name["noise_time.png"])

    fig = _figure(6.0, 4.0)
    ax = fig.add_subplot()
    sigma = float(np.std(raw_noise))
    ax.hist(
        raw_noise * 1e6,
        bins=80,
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
    ax.set_ylabel("density (1/µm)")
    ax.set_title("Measurement noise: histogram")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    _save(fig, by_name["noise_histogram.png"])

    fig = _figure()
    ax = fig.add_subplot()
    nperseg = min(2048, 1 << ((raw_noise.size // 8).bit_length() - 1))
    for noise, colour, label in (
        (raw_noise, COLOURS["measured"], "measured − true"),
        (est_noise, COLOURS["kalman"], "estimated − true"),
    ):
        freq, psd = signal.welch(noise, fs=rate, nperseg=nperseg)
        ax.loglog(freq[1:], psd[1:], color=colour, lw=1.0, label=label)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("PSD (m²/Hz)")
    ax.set_title("Noise spectrum (Welch)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, by_name["noise_spectrum.png"])

    fig = _figure(6.5, 4.5)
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
        for p in lows:
            ax.annotate(
                f"{p['cutoff_hz']:g} Hz",
                (p["static_noise_n"] * 1e6, p["transient_rms_error_n"] * 1e6),
                fontsize=7,
                textcoords="offset points",
                xytext=(4, 4),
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
                    ms=10,
                    ls="none",
                    label=p["filter"],
                )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("static noise σ (µN)")
        ax.set_ylabel(f"RMS error over the {TRANSIENT_SECS * 1e3:g} ms after the step (µN)")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    else:
        ax.text(0.5, 0.5, "needs a step and the simulation's truth", ha="center", va="center")
        ax.set_axis_off()
    ax.set_title("Static noise against transient error")
    _save(fig, by_name["tradeoff.png"])
    return paths


# --- the page --------------------------------------------------------------------------------
def _fmt(value: float | None, scale: float, digits: int = 4) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value * scale:.{digits}g}"


def table_rows(data: ReportData) -> list[tuple[str, list[str]]]:
    """The table: one row per figure of merit, one column per series."""
    columns = [data.measured, data.kalman, data.force_mode]
    if data.truth is not None:
        columns.append(data.truth)
    reduction = [
        "1",
        _fmt(data.noise_reduction, 1.0, 4),
        _fmt(data.measured.static_noise_m / data.force_mode.static_noise_m, 1.0, 4),
    ]
    rows = [
        ("static noise σ (nm)", [_fmt(c.static_noise_m, 1e9) for c in columns]),
        ("noise-reduction factor (×)", reduction + (["—"] if data.truth else [])),
        ("worst-case force error (µN)", [_fmt(c.worst_force_error_n, 1e6) for c in columns]),
        ("step first peak (µm)", [_fmt(c.first_peak_m, 1e6, 5) for c in columns]),
        ("ringing frequency (Hz)", [_fmt(c.ringing_hz, 1.0, 5) for c in columns]),
        (
            f"RMS error, {TRANSIENT_SECS * 1e3:g} ms after the step (µN)",
            [_fmt(c.transient_rms_n, 1e6) for c in columns],
        ),
    ]
    if data.truth is not None:
        rows[2][1][-1] = "0"
        rows[5][1][-1] = "0"
    return rows


def write_html(data: ReportData, output_dir: Path, figures: list[Path]) -> Path:
    columns = ["measured", "estimated (Kalman, paper's filter)", "estimated (force mode)"]
    if data.truth is not None:
        columns.append("truth")
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join(
        f"<tr><th>{html.escape(label)}</th>{''.join(f'<td>{v}</td>' for v in values)}</tr>"
        for label, values in table_rows(data)
    )
    images = "".join(
        f'<figure><img src="{p.name}" alt="{p.stem}"><figcaption>{p.stem}</figcaption></figure>'
        for p in figures
    )
    step = "none" if data.step is None else f"{data.step * data.period_s:g} s"
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>microforce report: {html.escape(Path(data.recording).name)}</title>
<style>
body {{ font-family: sans-serif; max-width: 980px; margin: 2em auto; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #bbb; padding: 4px 8px; }}
td {{ text-align: right; }} figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }}
</style></head><body>
<h1>microforce report</h1>
<p>Recording <code>{html.escape(data.recording)}</code>,
sensor <code>{html.escape(data.sensor)}</code>,
model <code>{html.escape(data.model_name)}</code>; {data.t_s.size} samples at
{1 / data.period_s:g} Hz; step at {step}; static window
{data.static.start * data.period_s:g}–{data.static.stop * data.period_s:g} s.
Estimates are recomputed offline with the estimator's filter; the definitions are in
docs/calibration.md.</p>
<table><tr><th></th>{head}</tr>{body}</table>
{images}
</body></html>
"""
    path = output_dir / "index.html"
    path.write_text(page, encoding="utf-8")
    return path


# --- the command -----------------------------------------------------------------------------
def recording_model(path: Path, sensor: str) -> Model | None:
    """The model stored in the recording's metadata for `sensor`, if any."""
    from microforce.record.models import recorded_model
    from microforce.record.reader import read_metadata

    return recorded_model(read_metadata(path), sensor, source=path)


def run(config: ReportConfig) -> int:
    from microforce.estimate.sysid import read_session

    session = read_session(config.recording, config.sensor)
    if session.clipped_frames:
        raise ConfigError(f"{config.recording}: {session.clipped_frames} adc frames clipped")
    if config.model is not None:
        model = load_model(config.model)
    else:
        model = recording_model(config.recording, session.sensor) or paper_model()
    if abs(model.period_s - session.period_s) > 1e-9 * session.period_s:
        raise ConfigError(
            f"the model samples at {model.period_s:g} s, the recording at {session.period_s:g} s"
        )
    data = compute(
        model,
        session.v_in_v,
        session.v_out_v,
        truth_deflection_m=session.truth_deflection_m,
        truth_force_n=session.truth_force_n,
        step_at_s=config.step_at_s,
        static_window_s=config.static_window_s,
        cutoffs_hz=config.cutoffs_hz,
        recording=str(config.recording),
        sensor=session.sensor,
    )
    try:
        config.output_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f"-o {config.output_dir}: {error.strerror}") from error
    figures = render(data, config.output_dir)
    page = write_html(data, config.output_dir, figures)
    numbers = data.to_dict()
    numbers["figures"] = [p.name for p in figures]
    numbers["html"] = page.name
    (config.output_dir / "report.json").write_text(
        json.dumps(numbers, allow_nan=False, indent=1), encoding="utf-8"
    )
    if config.as_json:
        print(json.dumps(numbers, allow_nan=False))
    else:
        print(
            f"noise reduction {data.noise_reduction:.1f}x, worst-case force error "
            f"{data.kalman.worst_force_error_n * 1e6:.2f} µN (raw "
            f"{data.measured.worst_force_error_n * 1e6:.0f} µN); report in {page}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("report", lambda: run(parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover - `python -m microforce.visualize.report`
    raise SystemExit(main())
