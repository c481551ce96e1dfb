"""Noise characterisation, the paper's section 5.2, as a pure core (arrays in, a report out).

From a recording with no input:
- the measurement noise v: v_out_v − its mean, divided by volts_per_m (metres on δ);
- the voltage generator's noise w: v_in_v − its mean (volts). The simulator, like a
  generator whose output is measured, puts it on the V reading (acquire/frontend.py), which is
  where the estimator sees it and where it can be measured.

For each: mean, variance, skewness and excess kurtosis; normality by D'Agostino–Pearson's K²
(with Jarque–Bera alongside); whiteness by the autocorrelation bounds and Ljung–Box; the
spectrum by Welch's method. A flag is raised only when a test rejects at `alpha` *and* the
departure is material, so that a long recording does not flag a departure too small to
matter for the filter:

    non_gaussian = p_K² < α  and  (|skewness| > 0.1  or  |excess kurtosis| > 0.2)
    coloured     = p_LB < α  and  max_k |ρ_k| > 0.05        (k = 1..lags)

The estimator may call `characterize_arrays` on a block of live samples (re-characterising
periodically, as the paper proposes); `microforce characterize` calls it on a recording.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError
from microforce.estimate.sysid import Whiteness, whiteness_test

FloatArray = npt.NDArray[np.float64]
SKEWNESS_MATERIAL = 0.1
KURTOSIS_MATERIAL = 0.2
AUTOCORRELATION_MATERIAL = 0.05
MIN_SAMPLES = 1000


@dataclass(frozen=True, eq=False)
class Spectrum:
    """One-sided Welch power spectral density."""

    frequency_hz: FloatArray
    psd: FloatArray  # unit²/Hz
    nperseg: int
    white_level: float  # 2 σ² T_s: the PSD of white noise of the same variance

    @property
    def flatness(self) -> float:
        """Geometric over arithmetic mean of the PSD (DC and Nyquist left out); ≈1 if white."""
        inner = self.psd[1:-1]
        inner = inner[inner > 0]
        if inner.size == 0:
            return 0.0
        return float(np.exp(np.mean(np.log(inner))) / np.mean(inner))

    @property
    def low_to_high_ratio(self) -> float:
        """Mean PSD over the lowest quarter of the band over that of the highest quarter."""
        n = self.psd.size
        q = max(1, n // 4)
        high = float(np.mean(self.psd[n - q :]))
        return float(np.mean(self.psd[1 : q + 1]) / high) if high > 0 else math.inf


@dataclass(frozen=True, eq=False)
class ChannelNoise:
    """The statistics of one noise sequence (in `unit`)."""

    unit: str
    n_samples: int
    mean: float
    var: float
    skewness: float
    excess_kurtosis: float
    normal_k2: float
    normal_p: float
    jarque_bera: float
    jarque_bera_p: float
    whiteness: Whiteness
    spectrum: Spectrum
    resolution: float  # the smallest step between distinct values (the ADC step, seen)
    distinct_values: int
    alpha: float

    @property
    def std(self) -> float:
        return math.sqrt(self.var)

    @property
    def non_gaussian(self) -> bool:
        material = (
            abs(self.skewness) > SKEWNESS_MATERIAL or abs(self.excess_kurtosis) > KURTOSIS_MATERIAL
        )
        return self.normal_p < self.alpha and material

    @property
    def coloured(self) -> bool:
        material = self.whiteness.max_abs_autocorrelation > AUTOCORRELATION_MATERIAL
        return self.whiteness.ljung_box_p < self.alpha and material

    @property
    def resolution_limited(self) -> bool:
        """Fewer than ~4 ADC steps per σ: the variance is mostly quantisation."""
        return self.resolution > 0 and self.std < 4 * self.resolution

    def to_dict(self) -> dict[str, Any]:
        u = self.unit
        return {
            "n_samples": self.n_samples,
            f"mean_{u}": self.mean,
            f"var_{u}2": self.var,
            f"std_{u}": self.std,
            "skewness": self.skewness,
            "excess_kurtosis": self.excess_kurtosis,
            "normality": {
                "test": "dagostino-pearson",
                "k2": self.normal_k2,
                "p": self.normal_p,
                "jarque_bera": self.jarque_bera,
                "jarque_bera_p": self.jarque_bera_p,
            },
            "whiteness": self.whiteness.to_dict(self.alpha),
            "spectrum": {
                "method": "welch",
                "nperseg": self.spectrum.nperseg,
                "resolution_hz": float(self.spectrum.frequency_hz[1]),
                f"white_level_{u}2_per_hz": self.spectrum.white_level,
                f"mean_psd_{u}2_per_hz": float(np.mean(self.spectrum.psd[1:-1])),
                "flatness": self.spectrum.flatness,
                "low_to_high_ratio": self.spectrum.low_to_high_ratio,
            },
            f"adc_step_{u}": self.resolution,
            "resolution_limited": self.resolution_limited,
            "non_gaussian": self.non_gaussian,
            "coloured": self.coloured,
        }


def _resolution(x: FloatArray) -> tuple[float, int]:
    values = np.unique(x)
    if values.size < 2:
        return 0.0, int(values.size)
    steps = np.diff(values)
    return float(np.min(steps)), int(values.size)


def channel_noise(
    x: FloatArray, *, period_s: float, unit: str, alpha: float = 0.001, lags: int = 25
) -> ChannelNoise:
    """Statistics of the noise sequence x (its mean is part of the result, not removed)."""
    x = np.asarray(x, dtype=np.float64)
    n = int(x.size)
    if n < MIN_SAMPLES:
        raise ConfigError(f"noise characterisation needs at least {MIN_SAMPLES} samples, got {n}")
    if not np.all(np.isfinite(x)):
        raise ConfigError("noise data has non-finite samples")
    var = float(np.var(x))
    if var == 0:
        raise ConfigError(
            f"the noise is exactly constant over {n} samples (no noise, or below "
            "the ADC's resolution): nothing to characterise"
        )
    # Imported here: scipy.signal (and the scipy.stats it imports) is a second of start-up
    # that every estimate, identify and report process would pay through this module.
    from scipy import signal, stats

    k2, p_k2 = stats.normaltest(x)
    jb = stats.jarque_bera(x)
    nperseg = min(2048, 1 << ((n // 8).bit_length() - 1))  # ≥ 8 segments
    freq, psd = signal.welch(x, fs=1.0 / period_s, nperseg=nperseg, detrend="constant")
    resolution, distinct = _resolution(x)
    return ChannelNoise(
        unit=unit,
        n_samples=n,
        mean=float(np.mean(x)),
        var=var,
        skewness=float(stats.skew(x)),
        excess_kurtosis=float(stats.kurtosis(x)),
        normal_k2=float(k2),
        normal_p=float(p_k2),
        jarque_bera=float(jb.statistic),
        jarque_bera_p=float(jb.pvalue),
        whiteness=whiteness_test(x, lags=lags, alpha=alpha),
        spectrum=Spectrum(
            frequency_hz=np.asarray(freq, dtype=np.float64),
            psd=np.asarray(psd, dtype=np.float64),
            nperseg=nperseg,
            white_level=2 * var * period_s,
        ),
        resolution=resolution,
        distinct_values=distinct,
        alpha=alpha,
    )


@dataclass(frozen=True, eq=False)
class NoiseReport:
    """The measurement noise (metres on δ) and the generator noise (volts on V)."""

    measurement: ChannelNoise
    input: ChannelNoise
    volts_per_m: float

    @property
    def measurement_var_m2(self) -> float:
        return self.measurement.var

    @property
    def input_var_v2(self) -> float:
        return self.input.var

    def to_dict(self) -> dict[str, Any]:
        return {
            "measurement_noise_var_m2": self.measurement.var,
            "input_noise_var_v2": self.input.var,
            "measurement_noise_std_m": self.measurement.std,
            "input_noise_std_v": self.input.std,
            "output_offset_v": self.measurement.mean * self.volts_per_m,
            "non_gaussian": self.measurement.non_gaussian or self.input.non_gaussian,
            "coloured": self.measurement.coloured or self.input.coloured,
            "measurement": self.measurement.to_dict(),
            "input": self.input.to_dict(),
        }


INPUT_AUTOCORRELATION = 0.8


def input_moves(v_in_v: FloatArray, *, robust_sigmas: float = 10.0) -> bool:
    """True if the actuator voltage carries an input (a step, a PRBS, a sine, a chirp).

    Either of two signs: more than 0.1 % of the samples farther than `robust_sigmas` noise σ
    from the median, σ estimated robustly from the first differences (1.4826 × their median
    absolute value / √2, which the few jumps of a step or a PRBS do not move); or a lag-1
    autocorrelation above 0.8, which a smooth input has and white generator noise has not
    (a fast chirp moves the differences' median, but not that).
    """
    v = np.asarray(v_in_v, dtype=np.float64)
    sigma = noise_sigma(v)
    far = np.abs(v - np.median(v)) > robust_sigmas * max(sigma, 1e-12)
    return bool(np.mean(far) > 1e-3) or lag1_autocorrelation(v) > INPUT_AUTOCORRELATION


def lag1_autocorrelation(x: FloatArray) -> float:
    d = np.asarray(x, dtype=np.float64) - np.mean(x)
    energy = float(d @ d)
    return float(d[1:] @ d[:-1]) / energy if energy > 0 else 0.0


def noise_sigma(x: FloatArray) -> float:
    """A robust estimate of the white-noise σ of x, from its first differences."""
    return 1.4826 * float(np.median(np.abs(np.diff(x)))) / math.sqrt(2)


def check_no_input(v_in_v: FloatArray) -> None:
    """Raise ConfigError if the actuator voltage carries an input (see `input_moves`)."""
    if input_moves(v_in_v):
        raise ConfigError(
            f"the actuator voltage moves over {float(np.ptp(v_in_v)):.4g} V (noise σ about "
            f"{noise_sigma(v_in_v):.3g} V, lag-1 autocorrelation "
            f"{lag1_autocorrelation(v_in_v):.2f}): characterize needs a recording (or a "
            "--start/--duration window) with no input"
        )


def characterize_arrays(
    v_in_v: FloatArray,
    v_out_v: FloatArray,
    *,
    volts_per_m: float,
    period_s: float,
    alpha: float = 0.001,
    lags: int = 25,
) -> NoiseReport:
    """Characterise both noises from raw samples of a no-input stretch."""
    v_in_v = np.asarray(v_in_v, dtype=np.float64)
    v_out_v = np.asarray(v_out_v, dtype=np.float64)
    if v_in_v.shape != v_out_v.shape or v_in_v.ndim != 1:
        raise ConfigError("v_in_v and v_out_v must be 1-D arrays of equal length")
    if not (math.isfinite(volts_per_m) and volts_per_m > 0):
        raise ConfigError(f"volts_per_m must be positive, got {volts_per_m!r}")
    check_no_input(v_in_v)
    return NoiseReport(
        measurement=channel_noise(
            v_out_v / volts_per_m, period_s=period_s, unit="m", alpha=alpha, lags=lags
        ),
        input=channel_noise(v_in_v, period_s=period_s, unit="v", alpha=alpha, lags=lags),
        volts_per_m=volts_per_m,
    )
