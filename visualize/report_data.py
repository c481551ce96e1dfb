"""The numbers of `microforce report`, apart from their rendering: the re-estimation of a
session, each series' figures of merit, the trade-off against low-pass filters, the table.

How each number is computed is in docs/calibration.md and in `compute`'s docstring;
`visualize.report_figures` draws them, `visualize.report` is the command.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError, ModelError
from microforce.bus.model import Model

FloatArray = npt.NDArray[np.float64]
DEFAULT_CUTOFFS_HZ = (100.0, 200.0, 300.0, 500.0, 1000.0, 2000.0, 3000.0)
TRANSIENT_SECS = 0.05
RINGING_WINDOW_SECS = (0.005, 0.1)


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
    """A causal 2nd-order Butterworth low-pass, started at rest at x[0] (its gain at DC is
    1: the filter of x − x[0] from rest, plus x[0])."""
    from microforce.estimate import filters

    b, a = filters.butter2_lowpass(cutoff_hz, rate_hz)
    return np.asarray(x[0] + filters.lfilter(b, a, x - x[0]), dtype=np.float64)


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
class PaperData:
    """The measurement, the paper's filter and the truth: what every figure but the
    trade-off shows (`measure`; `complete` adds the force mode)."""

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
    truth: Series | None

    @property
    def noise_reduction(self) -> float:
        return self.measured.static_noise_m / self.kalman.static_noise_m

    def noise(self, series: Series) -> FloatArray:
        """The series' static-window error (against truth, else against its own mean)."""
        x = series.deflection_m[self.static]
        if self.truth_m is not None:
            return np.asarray(x - self.truth_m[self.static], dtype=np.float64)
        return np.asarray(x - np.mean(x), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class ReportData(PaperData):
    """Everything the figures and the table show."""

    force_mode: Series
    tradeoff: list[dict[str, Any]] = field(default_factory=list)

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


class _Scorer:
    """Each series' figures of merit over one session's windows (see `compute`)."""

    def __init__(
        self,
        model: Model,
        *,
        n: int,
        step: int | None,
        static: slice,
        truth_m: FloatArray | None,
        truth_force_n: FloatArray | None,
    ) -> None:
        self.rate_hz = 1.0 / model.period_s
        self.k1 = model.k1_m_per_n
        try:
            f_res = model.resonance().frequency_hz
        except ModelError:
            f_res = 1000.0
        self.period_samples = round(self.rate_hz / f_res)
        self.step, self.static = step, static
        self.truth_m, self.truth_force_n = truth_m, truth_force_n
        self.transient = (
            slice(step, min(n, step + round(TRANSIENT_SECS * self.rate_hz)))
            if step is not None
            else None
        )

    def series(
        self, name: str, x: FloatArray, f: FloatArray | None = None, *, shape: bool = True
    ) -> Series:
        static, truth_m, truth_force_n = self.static, self.truth_m, self.truth_force_n
        transient, k1 = self.transient, self.k1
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
        step = self.step if shape else None
        return Series(
            name=name,
            deflection_m=x,
            static_noise_m=float(np.std(err)),
            worst_force_error_n=worst,
            first_peak_m=first_peak(x, step, self.period_samples) if step is not None else None,
            ringing_hz=ringing_frequency(x, step, self.rate_hz) if step is not None else None,
            transient_rms_n=trans,
            force_n=f,
        )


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
    In two steps: `measure` (all but the force mode), then `complete`.
    """
    part = measure(
        model,
        v_in_v,
        v_out_v,
        truth_deflection_m=truth_deflection_m,
        step_at_s=step_at_s,
        static_window_s=static_window_s,
        recording=recording,
        sensor=sensor,
    )
    return complete(
        part, model, v_in_v, v_out_v, truth_force_n=truth_force_n, cutoffs_hz=cutoffs_hz
    )


def measure(
    model: Model,
    v_in_v: FloatArray,
    v_out_v: FloatArray,
    *,
    truth_deflection_m: FloatArray | None = None,
    step_at_s: float | None = None,
    static_window_s: tuple[float, float] | None = None,
    recording: str = "",
    sensor: str = "",
) -> PaperData:
    """`compute`'s first step: the step, the windows, the measurement, the paper's filter
    (the offline deflection-mode estimate) and the truth."""
    from microforce.estimate.offline import estimate_arrays

    rate_hz = 1.0 / model.period_s
    n = int(v_in_v.size)
    step = round(step_at_s * rate_hz) if step_at_s is not None else _detect_step(v_in_v)
    if step is not None and not 0 <= step < n:
        raise ConfigError(f"--step-at {step_at_s} s is outside the recording")
    static = _static_window(n, model.period_s, step, static_window_s)
    paper = estimate_arrays(model, v_in_v, v_out_v, mode="deflection")
    truth_m = truth_deflection_m
    score = _Scorer(model, n=n, step=step, static=static, truth_m=truth_m, truth_force_n=None)
    return PaperData(
        recording=recording,
        sensor=sensor,
        model_name=model.name,
        period_s=model.period_s,
        t_s=np.arange(n, dtype=np.float64) * model.period_s,
        step=step,
        static=static,
        truth_m=truth_m,
        measured=score.series("measured", paper["measured_m"]),
        kalman=score.series("Kalman (paper's filter)", paper["deflection_m"]),
        truth=score.series("truth", truth_m) if truth_m is not None else None,
    )


def complete(
    part: PaperData,
    model: Model,
    v_in_v: FloatArray,
    v_out_v: FloatArray,
    *,
    truth_force_n: FloatArray | None = None,
    cutoffs_hz: tuple[float, ...] = DEFAULT_CUTOFFS_HZ,
    force_estimate: Mapping[str, FloatArray] | None = None,
) -> ReportData:
    """`compute`'s second step: the force mode (the offline estimate with the estimator's
    default force model: its ``deflection_m`` and ``force_n``, computed here unless given
    as `force_estimate`) and the trade-off against the low-pass filters."""
    rate_hz = 1.0 / model.period_s
    if force_estimate is None:
        from microforce.estimate.offline import estimate_arrays

        force_estimate = estimate_arrays(model, v_in_v, v_out_v, mode="force")
    force = force_estimate
    score = _Scorer(
        model,
        n=part.t_s.size,
        step=part.step,
        static=part.static,
        truth_m=part.truth_m,
        truth_force_n=truth_force_n,
    )
    k1, static, measured, kalman = score.k1, part.static, part.measured, part.kalman
    force_mode = score.series("Kalman, force mode", force["deflection_m"], force["force_n"])
    tradeoff: list[dict[str, Any]] = []
    if score.transient is not None and part.truth_m is not None:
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
            # Only its noise and transient error are shown: no peak nor ringing (a 2²⁰-point
            # FFT each).
            lp = score.series(
                f"low-pass {cutoff:g} Hz",
                butterworth(measured.deflection_m, cutoff, rate_hz),
                shape=False,
            )
            tradeoff.append(
                {
                    "filter": lp.name,
                    "cutoff_hz": cutoff,
                    "static_noise_n": lp.static_noise_m / k1,
                    "transient_rms_error_n": lp.transient_rms_n,
                }
            )
    fields = {f.name: getattr(part, f.name) for f in dataclasses.fields(PaperData)}
    return ReportData(**fields, force_mode=force_mode, tradeoff=tradeoff)


# --- the table -----------------------------------------------------------------------------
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
