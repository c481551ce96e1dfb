"""identify recovers the simulated cantilever from a 15 V step; its model serves the estimator."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus import keys
from microforce.bus.errors import ConfigError
from microforce.bus.frame import encode_frame
from microforce.bus.model import load_model, paper_model
from microforce.estimate.identify import IdentifyConfig, run_identification
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.sysid import Orders, fit_armax, fit_arx, modal_realisation, read_session
from microforce.record.writer import SessionWriter

pytestmark = pytest.mark.unit
STEP_AT_S = 0.05
START_NS = 1_700_000_000_000_000_000


def write_recording(path: Path, seconds: float, **config: Any) -> Path:
    """Simulate the front end in-process and record its adc and truth frames to real MCAP."""
    front = FrontEnd(FrontEndConfig(**config), start_ns=START_NS)
    frame_s = front.config.frame_samples * front.config.model.period_s
    with SessionWriter(path) as writer:
        writer.write_model(front.config.sensor, front.config.model.to_json())
        for _ in range(round(seconds / frame_s)):
            adc, truth = front.next_frames()
            for stream, frame in ((keys.ADC, adc), (keys.TRUTH, truth)):
                writer.write_frame(
                    keys.stream_key(frame.sensor, stream),
                    encode_frame(frame),
                    log_time_ns=frame.t0_ns,
                    frame=frame,
                )
    return path


def step_recording(path: Path, seed: int, **config: Any) -> Path:
    return write_recording(
        path, 0.6, voltage=parse_profile(f"step:15@{STEP_AT_S}"), seed=seed, **config
    )


@pytest.fixture(scope="module")
def paper_step(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return step_recording(tmp_path_factory.mktemp("identify") / "step.mcap", seed=11)


MISMATCH = {"gain_factor": 0.9, "resonance_factor": 1.1, "damping_factor": 2.0}


@pytest.fixture(scope="module")
def mismatched_step(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return step_recording(tmp_path_factory.mktemp("identify") / "mm.mcap", seed=12, **MISMATCH)


def first_peak_and_frequency(x: np.ndarray, step_index: int, rate_hz: float) -> tuple[float, float]:
    """Max over the first ringing period after the step; ringing frequency from the
    zero-padded spectrum of 5..100 ms after it (the report's method)."""
    first = x[step_index : step_index + round(rate_hz / 700)]
    ringing = x[step_index + round(0.005 * rate_hz) : step_index + round(0.1 * rate_hz)]
    ringing = ringing - ringing.mean()
    spectrum = np.abs(np.fft.rfft(ringing * np.hanning(ringing.size), 1 << 20))
    return float(first.max()), float(np.argmax(spectrum) * rate_hz / (1 << 20))


def test_armax_on_a_15v_step_recovers_resonance_within_1_percent_and_gain_within_2(
    paper_step: Path,
) -> None:
    result = run_identification(IdentifyConfig(recording=paper_step, gauge_lowpass="include"))
    truth = paper_model()
    resonance = result.fit.resonance()
    assert resonance is not None
    assert_allclose(resonance.frequency_hz, truth.resonance().frequency_hz, rtol=0.01)
    assert_allclose(result.fit.static_gain, truth.static_gain_m_per_v, rtol=0.02)
    assert_allclose(resonance.damping_ratio, truth.resonance().damping_ratio, rtol=0.1)
    assert result.fit.fit_percent > 85  # the rest is the 0.3 µm white measurement noise
    assert result.fit.whiteness(alpha=0.001).white(0.001)
    assert result.model.lowpass_hz == 0  # G includes the gauge chain's low-pass


def test_on_a_mismatched_plant_it_recovers_that_plant_not_the_nominal_one(
    mismatched_step: Path,
) -> None:
    result = run_identification(IdentifyConfig(recording=mismatched_step))
    plant = FrontEndConfig(**MISMATCH).plant  # type: ignore[arg-type]
    nominal = paper_model()
    resonance = result.fit.resonance()
    assert resonance is not None
    assert_allclose(resonance.frequency_hz, plant.resonance().frequency_hz, rtol=0.01)
    assert_allclose(result.fit.static_gain, plant.static_gain_m_per_v, rtol=0.02)
    assert_allclose(resonance.damping_ratio, plant.resonance().damping_ratio, rtol=0.1)
    assert abs(resonance.frequency_hz / nominal.resonance().frequency_hz - 1) > 0.05
    assert abs(result.fit.static_gain / nominal.static_gain_m_per_v - 1) > 0.05


def test_the_identified_model_meets_the_paper_figures_in_the_estimator(
    paper_step: Path, tmp_path: Path
) -> None:
    # The model goes through its file, as the estimator would load it.
    path = tmp_path / "identified.toml"
    run_identification(IdentifyConfig(recording=paper_step)).model.save(path)
    model = load_model(path)
    session = read_session(paper_step)
    out = estimate_arrays(model, session.v_in_v, session.v_out_v, mode="deflection")
    truth = session.truth_deflection_m
    assert truth is not None
    static = slice(round(0.3 / session.period_s), None)  # 0.25 s after the step: settled
    raw_noise = np.std(out["measured_m"][static] - truth[static])
    est_noise = np.std(out["deflection_m"][static] - truth[static])
    assert raw_noise / est_noise >= 40
    worst_force_n = np.max(np.abs(out["deflection_m"][static] - truth[static])) / model.k1_m_per_n
    assert worst_force_n <= 50e-6
    step = round(STEP_AT_S / session.period_s)
    rate = 1 / session.period_s
    est_peak, est_hz = first_peak_and_frequency(out["deflection_m"], step, rate)
    true_peak, true_hz = first_peak_and_frequency(truth, step, rate)
    assert_allclose(est_peak, true_peak, rtol=0.02)
    assert_allclose(est_hz, true_hz, rtol=0.02)


def test_a_known_gauge_lowpass_leaves_the_cantilever_alone_in_g(paper_step: Path) -> None:
    """Known is the default for a base model with a low-pass (the paper's has 3100 Hz)."""
    default = run_identification(IdentifyConfig(recording=paper_step))
    assert default.gauge_lowpass == "known" and default.model.lowpass_hz == 3100.0
    result = run_identification(IdentifyConfig(recording=paper_step, gauge_lowpass="known"))
    truth = paper_model()
    assert result.model.lowpass_hz == truth.lowpass_hz
    resonance = result.fit.resonance()
    assert resonance is not None
    assert_allclose(resonance.frequency_hz, truth.resonance().frequency_hz, rtol=0.005)
    assert_allclose(result.fit.static_gain, truth.static_gain_m_per_v, rtol=0.01)


def paper_g_response(n: int, seed: int, noise_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The paper's G (no gauge low-pass) driven by a ±1 V random binary input, plus white
    output noise: data whose true model is exactly na=4, nb=3, nk=1."""
    model = paper_model()
    num, den = model.transfer_function()
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.choice([-1.0, 1.0], n // 10), 10)
    y = signal.lfilter(num, den, u) + noise_m * rng.standard_normal(u.size)
    return u, y


def test_arx_recovers_the_papers_polynomials_exactly_from_noise_free_data() -> None:
    u, y = paper_g_response(20_000, seed=1, noise_m=0.0)
    fit = fit_arx(u, y, Orders(4, 3, 1), period_s=4e-5)
    num, den = paper_model().transfer_function()
    got_num, got_den = fit.transfer_function()
    assert_allclose(got_den, den, atol=1e-9)
    assert_allclose(got_num, num, rtol=1e-7, atol=1e-15)
    assert_allclose(fit.fit_percent, 100, atol=1e-6)


def test_under_output_noise_armax_is_unbiased_where_arx_is_not() -> None:
    u, y = paper_g_response(20_000, seed=2, noise_m=3e-7)
    truth = paper_model()
    armax = fit_armax(u, y, Orders(4, 3, 1, 4), period_s=4e-5)
    arx = fit_arx(u, y, Orders(4, 3, 1), period_s=4e-5)
    res = armax.resonance()
    assert res is not None
    assert_allclose(res.frequency_hz, truth.resonance().frequency_hz, rtol=0.002)
    assert_allclose(armax.static_gain, truth.static_gain_m_per_v, rtol=0.005)
    assert armax.whiteness(alpha=0.001).white(0.001)
    assert not arx.whiteness(alpha=0.001).white(0.001)  # C = 1 cannot whiten output noise
    assert armax.fit_percent > arx.fit_percent


def test_the_order_is_selectable_and_checked(paper_step: Path) -> None:
    result = run_identification(
        IdentifyConfig(recording=paper_step, orders=Orders(na=2, nb=1, nk=1, nc=2))
    )
    assert result.fit.poles().size == 2
    assert result.model.n_states == 2
    with pytest.raises(ConfigError, match="nk"):
        Orders(nk=0)


def test_the_model_file_keeps_the_fit_in_a_well_conditioned_realisation(
    paper_step: Path, tmp_path: Path
) -> None:
    result = run_identification(IdentifyConfig(recording=paper_step))
    result.model.save(tmp_path / "m.toml")
    model = load_model(tmp_path / "m.toml")
    assert_allclose(model.static_gain_m_per_v, result.fit.static_gain, rtol=1e-9)
    resonance = result.fit.resonance()
    assert resonance is not None
    assert_allclose(model.resonance().frequency_hz, resonance.frequency_hz, rtol=1e-9)
    assert_allclose(np.sort(np.abs(model.poles())), np.sort(np.abs(result.fit.poles())), rtol=1e-9)
    A, B, C = result.fit.state_space()
    assert np.linalg.cond(modal_realisation(A, B, C)[0]) < np.linalg.cond(A)
    assert "low-pass" in model.description
    assert model.extra["identified_method"] == "armax"
    assert_allclose(model.offset_v, result.fit.offset * model.volts_per_m)


@pytest.mark.parametrize("profile", ["prbs:5", "chirp:5:100:2000"])
def test_a_prbs_or_a_chirp_identifies_the_cantilever_too(tmp_path: Path, profile: str) -> None:
    recording = write_recording(tmp_path / "x.mcap", 0.6, voltage=parse_profile(profile), seed=13)
    result = run_identification(IdentifyConfig(recording=recording))
    truth = paper_model()
    resonance = result.fit.resonance()
    assert resonance is not None
    assert_allclose(resonance.frequency_hz, truth.resonance().frequency_hz, rtol=0.01)
    assert_allclose(result.fit.static_gain, truth.static_gain_m_per_v, rtol=0.02)


def test_under_mismatch_only_the_identified_model_keeps_the_force_error_within_50_un(
    mismatched_step: Path,
) -> None:
    from microforce.visualize.report import compute

    session = read_session(mismatched_step)
    identified = run_identification(IdentifyConfig(recording=mismatched_step)).model
    worst = {}
    for name, model in (("nominal", paper_model()), ("identified", identified)):
        data = compute(
            model, session.v_in_v, session.v_out_v, truth_deflection_m=session.truth_deflection_m
        )
        assert data.noise_reduction >= 40
        worst[name] = data.kalman.worst_force_error_n
    assert worst["identified"] <= 50e-6
    assert worst["nominal"] > 500e-6  # a 10 % gain error on 15 V: ~1.1 µm of bias, ~1 mN
