"""The visualiser's core turns frames into display columns: units, decimation, noise, bounds."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from microforce.bus.frame import Frame
from microforce.bus.model import paper_model
from microforce.visualize.core import (
    PENDING_FRAMES,
    SessionView,
    ViewConfig,
    decimate_minmax,
    noise_histogram,
    noise_spectrum,
)
from microforce.visualize.synthetic import StandInSession

pytestmark = pytest.mark.unit
PERIOD_NS = 40_000


def _frame(stream_channels: dict[str, np.ndarray], seq: int, sensor: str = "s1") -> Frame:
    n = next(iter(stream_channels.values())).shape[0]
    return Frame(
        sensor=sensor,
        seq=seq,
        t0_ns=1_000_000_000 + seq * n * PERIOD_NS,
        period_ns=PERIOD_NS,
        channels=stream_channels,
    )


def test_minmax_decimation_keeps_each_buckets_extremes_in_time_order() -> None:
    rng = np.random.default_rng(1)
    values = rng.standard_normal(1003)
    t_ns = np.arange(1003, dtype=np.int64) * PERIOD_NS
    t_d, v_d = decimate_minmax(t_ns, values, 25)
    assert np.all(np.diff(t_d) > 0)
    expected = []
    for start in range(0, 1003, 25):
        bucket = values[start : start + 25]
        expected.append(sorted([int(np.argmin(bucket)) + start, int(np.argmax(bucket)) + start]))
    index = np.array([i for pair in expected for i in pair])
    assert_array_equal(t_d, t_ns[index])
    assert_array_equal(v_d, values[index])


def test_decimation_by_one_is_the_identity_and_a_constant_bucket_gives_one_point() -> None:
    t_ns = np.arange(50, dtype=np.int64)
    values = np.arange(50, dtype=np.float64)
    _, v_d = decimate_minmax(t_ns, values, 1)
    assert_array_equal(v_d, values)
    t_c, v_c = decimate_minmax(t_ns, np.zeros(50), 25)
    assert_array_equal(t_c, [0, 25])
    assert_array_equal(v_c, [0.0, 0.0])


def test_frames_become_columns_in_display_units_and_pair_into_a_residual() -> None:
    model = paper_model()
    view = SessionView(ViewConfig(decimate=1))
    n = 250
    deflection_m = np.linspace(0, 1e-5, n)
    noise_m = 3e-7 * np.random.default_rng(2).standard_normal(n)
    v_out = (deflection_m + noise_m) * model.volts_per_m
    view.add_frame("adc", _frame({"v_in_v": np.full(n, 15.0), "v_out_v": v_out}, seq=0))
    view.add_frame(
        "deflection", _frame({"deflection_m": deflection_m, "sigma_m": np.full(n, 1e-10)}, 0)
    )
    view.add_frame("force", _frame({"force_n": np.full(n, 1e-3), "sigma_n": np.full(n, 5e-5)}, 0))
    columns = {c.entity: c for c in view.take_columns()}
    assert set(columns) == {
        "s1/deflection/measured",
        "s1/voltage/actuator",
        "s1/deflection/estimated",
        "s1/noise/residual",
        "s1/force/estimated",
        "s1/force/upper",
        "s1/force/lower",
    }
    assert_allclose(columns["s1/deflection/measured"].values, (deflection_m + noise_m) * 1e6)
    assert_allclose(columns["s1/deflection/estimated"].values, deflection_m * 1e6)
    assert_allclose(columns["s1/noise/residual"].values, noise_m * 1e6, atol=1e-12)
    assert_allclose(columns["s1/force/estimated"].values, 1.0)
    assert_allclose(columns["s1/force/upper"].values, 1.05)
    assert_allclose(columns["s1/force/lower"].values, 0.95)
    assert_allclose(columns["s1/voltage/actuator"].values, 15.0)
    assert_array_equal(columns["s1/force/upper"].t_ns, 1_000_000_000 + np.arange(n) * PERIOD_NS)
    assert view.take_columns() == []


def test_the_estimate_may_arrive_before_its_adc_frame() -> None:
    view = SessionView(ViewConfig(decimate=1))
    session = StandInSession(seed=3)
    frames = session.next()
    view.add_frame("deflection", frames.deflection)
    view.add_frame("adc", frames.adc)
    entities = {c.entity for c in view.take_columns()}
    assert "s1/noise/residual" in entities


def test_unpaired_frames_are_bounded_and_counted() -> None:
    view = SessionView(ViewConfig())
    session = StandInSession(seed=4)
    for _ in range(PENDING_FRAMES + 10):
        view.add_frame("adc", session.next().adc)  # no estimate ever arrives
    state = view.sensors["s1"]
    assert len(state.measured) == PENDING_FRAMES
    assert state.unpaired_frames == 10


def test_white_noise_histogram_and_spectrum_match_their_sigma() -> None:
    rng = np.random.default_rng(5)
    sigma_um = 0.3
    x = sigma_um * rng.standard_normal(8192)
    counts, centres = noise_histogram(x, 41)
    assert counts.sum() > 0.999 * x.shape[0]  # ±4σ holds all but a few
    assert abs(centres[np.argmax(counts)]) < 0.1 * sigma_um * 4
    asd, freqs = noise_spectrum(x, PERIOD_NS, 1024)
    assert freqs[-1] == pytest.approx(12_500.0)
    # White noise: ASD = σ / sqrt(fs / 2) everywhere (one-sided).
    assert np.median(asd[1:-1]) == pytest.approx(sigma_um / np.sqrt(12_500.0), rel=0.1)


def test_noise_updates_come_at_the_configured_acquisition_interval() -> None:
    config = ViewConfig(noise_window_samples=4096, noise_update_ns=100_000_000)
    view = SessionView(config)
    session = StandInSession(seed=6)
    for _ in range(100):  # 1 s of 10 ms frames
        for stream, frame in session.next().items():
            view.add_frame(stream, frame)
    bars = view.take_bars()
    histograms = [b for b in bars if b.entity == "s1/noise/histogram"]
    spectra = [b for b in bars if b.entity == "s1/noise/spectrum"]
    # The first needs 1024 samples (at 50 ms), then one every 100 ms: 50, 150, ..., 950 ms.
    assert len(histograms) == len(spectra) == 10
    assert all(h.values.shape == (41,) for h in histograms)
    assert view.sensors["s1"].summary is not None


def test_bad_view_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="decimate"):
        ViewConfig(decimate=0)
    with pytest.raises(ValueError, match="spectrum"):
        ViewConfig(noise_window_samples=100, spectrum_segment=1024)


def test_a_frame_of_huge_values_updates_no_noise_figure_and_raises_nothing() -> None:
    """Found by tests/fuzz (live): a frame of 1e308 V overflowed the noise window's spread
    to inf and np.histogram raised, which stopped the visualiser."""
    view = SessionView(ViewConfig(decimate=1, spectrum_segment=256, noise_window_samples=512))
    n = 512
    huge = np.full(n, 1e308)
    view.add_frame("adc", _frame({"v_in_v": np.zeros(n), "v_out_v": huge}, seq=0))
    view.add_frame("deflection", _frame({"deflection_m": -huge, "sigma_m": np.ones(n)}, seq=0))
    assert view.take_bars() == []  # no histogram nor spectrum from an overflowed window
