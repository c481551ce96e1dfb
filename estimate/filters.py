"""The few signal-processing routines the offline tools need, without scipy.signal.

``import scipy.signal`` (which imports scipy.stats) is about a second of CPU at start-up, more
than `identify` or `report` then spend filtering; these are the same computations:

- `lfilter`: scipy.signal.lfilter's direct form II transposed recursion (zero initial
  state), as one compiled loop (numba, cached beside this file);
- `butter2_lowpass`: scipy.signal.butter(2, cutoff, fs=rate), in closed form (the bilinear
  transform of the analogue prototype, its frequency prewarped);
- `welch`: scipy.signal.welch's defaults (periodic Hann window, half-overlapping segments,
  each's mean removed, one-sided density), in numpy.

They equal scipy's to rounding (tests/unit/test_filters.py).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]


@njit(cache=True, nogil=True)
def _df2t(b: FloatArray, a: FloatArray, x: FloatArray, y: FloatArray) -> None:  # pragma: no cover
    """y = (b/a) x from rest; b and a normalised (a[0] = 1) and of one length."""
    order = b.size - 1
    z = np.zeros(max(order, 1))
    for k in range(x.size):
        xk = x[k]
        yk = b[0] * xk + z[0] if order > 0 else b[0] * xk
        for i in range(order - 1):
            z[i] = b[i + 1] * xk + z[i + 1] - a[i + 1] * yk
        if order > 0:
            z[order - 1] = b[order] * xk - a[order] * yk
        y[k] = yk


def lfilter(b: npt.ArrayLike, a: npt.ArrayLike, x: npt.ArrayLike) -> FloatArray:
    """x (1-D, or each row of a 2-D array) through b(q⁻¹)/a(q⁻¹), from rest."""
    bb = np.asarray(b, dtype=np.float64)
    aa = np.asarray(a, dtype=np.float64)
    if aa[0] == 0:
        raise ValueError("a[0] must not be zero")
    size = max(bb.size, aa.size)
    bn = np.zeros(size)
    an = np.zeros(size)
    bn[: bb.size] = bb / aa[0]
    an[: aa.size] = aa / aa[0]
    xs = np.ascontiguousarray(x, dtype=np.float64)
    y = np.empty_like(xs)
    if xs.ndim == 1:
        _df2t(bn, an, xs, y)
    else:
        for row in range(xs.shape[0]):
            _df2t(bn, an, xs[row], y[row])
    return y


def butter2_lowpass(cutoff_hz: float, rate_hz: float) -> tuple[FloatArray, FloatArray]:
    """(b, a) of the digital 2nd-order Butterworth low-pass at cutoff_hz."""
    k = math.tan(math.pi * cutoff_hz / rate_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b = np.array([k * k, 2.0 * k * k, k * k]) * norm
    a = np.array([1.0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm])
    return b, a


def welch(x: FloatArray, *, fs: float, nperseg: int) -> tuple[FloatArray, FloatArray]:
    """(frequencies, one-sided power spectral density) of x: the mean of the periodograms
    of half-overlapping segments of `nperseg` samples, each Hann-windowed after its mean is
    removed."""
    x = np.asarray(x, dtype=np.float64)
    nperseg = min(nperseg, x.size)
    step = nperseg - nperseg // 2
    count = (x.size - nperseg) // step + 1
    segments = np.lib.stride_tricks.as_strided(
        x, shape=(count, nperseg), strides=(x.strides[0] * step, x.strides[0]), writeable=False
    )
    window = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(nperseg) / nperseg)
    spectra = np.fft.rfft((segments - segments.mean(axis=1, keepdims=True)) * window, axis=1)
    psd = np.mean(spectra.real**2 + spectra.imag**2, axis=0) / (fs * float(window @ window))
    if nperseg % 2:
        psd[1:] *= 2.0
    else:
        psd[1:-1] *= 2.0
    freq = np.asarray(np.fft.rfftfreq(nperseg, 1.0 / fs), dtype=np.float64)
    return freq, np.asarray(psd, dtype=np.float64)


def warm_up() -> None:
    """Compile the kernel (or load it from the cache)."""
    lfilter([1.0, 0.5], [1.0, -0.5], np.ones(4))


if __name__ == "__main__":
    warm_up()
