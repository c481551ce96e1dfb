"""estimate.filters against scipy.signal: the same results to rounding."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from microforce.estimate import filters

pytestmark = pytest.mark.unit


@pytest.mark.parametrize(
    ("b", "a"),
    [
        ([1.0], [1.0, -2.69, 2.45, -0.77, 0.021]),  # an ARMAX fit's 1/C
        ([0.0, 3.4e-8, -6.5e-8, 3.6e-8], [1.0, -2.77, 2.55, -0.744, -0.03]),  # its B/A
        ([1.0, -2.77, 2.55, -0.744, -0.03], [1.0]),  # an FIR
        ([0.0, 0.2], [1.0, -0.8]),  # the gauge's first-order low-pass
        ([2.0, 1.0], [2.0, -1.0]),  # a[0] ≠ 1
    ],
)
def test_lfilter_is_scipys(b: list[float], a: list[float]) -> None:
    x = np.random.default_rng(3).standard_normal(20_000)
    expected = signal.lfilter(b, a, x)
    assert_allclose(
        filters.lfilter(b, a, x), expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max()
    )
    rows = np.stack([x, -2 * x])
    assert_allclose(filters.lfilter(b, a, rows), signal.lfilter(b, a, rows, axis=1), rtol=1e-9,
                    atol=1e-9 * np.abs(expected).max())  # fmt: skip


@pytest.mark.parametrize("cutoff", [100.0, 1000.0, 3000.0, 12_000.0])
def test_butter2_lowpass_is_scipys(cutoff: float) -> None:
    b, a = filters.butter2_lowpass(cutoff, 25_000.0)
    b0, a0 = signal.butter(2, cutoff, fs=25_000.0)
    assert_allclose(b, b0, rtol=1e-12)
    assert_allclose(a, a0, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(("n", "nperseg"), [(200_000, 2048), (10_001, 1024), (3_000, 255)])
def test_welch_is_scipys(n: int, nperseg: int) -> None:
    x = np.random.default_rng(4).standard_normal(n) * 1e-6 + 3e-6
    f, p = filters.welch(x, fs=25_000.0, nperseg=nperseg)
    f0, p0 = signal.welch(x, fs=25_000.0, nperseg=nperseg)
    assert_allclose(f, f0)
    assert_allclose(p, p0, rtol=1e-10)
