"""--adapt: the plant re-identified from the estimator's own window (ARMAX, the paper's
orders, the gauge low-pass known) and the noise re-read without bias; refused without
excitation; run in a worker process off the data path; swapped in without a reset."""

from __future__ import annotations

import time

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.frame import Frame
from microforce.bus.model import paper_model
from microforce.estimate.adapt import AdaptSettings, excites, identify_job
from microforce.estimate.core import Batch, SensorEstimator
from microforce.estimate.pipeline import Settings

pytestmark = pytest.mark.unit
MISMATCH = {"resonance_factor": 1.02, "gain_factor": 1.05}


def adc_frames(seconds: float, *, voltage: str, seed: int, **plant: float) -> list[Frame]:
    front = FrontEnd(FrontEndConfig(voltage=parse_profile(voltage), seed=seed, **plant))  # type: ignore[arg-type]
    return [adc for adc, _truth in front.next_block(round(seconds / 0.01))]


def window(frames: list[Frame]) -> tuple[np.ndarray, np.ndarray]:
    model = paper_model()
    u = np.concatenate([f.channels["v_in_v"] for f in frames])
    z = np.concatenate([f.channels["v_out_v"] for f in frames]) / model.volts_per_m
    return u, z


def test_a_prbs_window_identifies_the_mismatched_plant_and_its_noise() -> None:
    model = paper_model()
    plant = model.with_mismatch(**MISMATCH)
    u, z = window(adc_frames(2.0, voltage="prbs:5", seed=61, **MISMATCH))
    assert excites(u, model.rate_hz, model.resonance().frequency_hz)
    found, facts = identify_job(u, z, model.to_json())
    assert found is not None, facts
    assert_allclose(facts["resonance_hz"], plant.resonance().frequency_hz, rtol=0.003)
    assert_allclose(facts["static_gain_m_per_v"], plant.static_gain_m_per_v, rtol=0.005)
    assert_allclose(facts["measurement_noise_var_m2"], model.measurement_var_m2, rtol=0.03)


def test_no_fit_is_tried_without_excitation_and_an_implausible_one_is_refused() -> None:
    model = paper_model()
    u, z = window(adc_frames(1.0, voltage="zero", seed=62))
    assert not excites(u, model.rate_hz, model.resonance().frequency_hz)
    u, z = window(adc_frames(1.0, voltage="prbs:5", seed=63))
    wrong = model.with_mismatch(resonance_factor=1.5)  # the plant is 33 % off this model
    found, facts = identify_job(u, z, wrong.to_json())
    assert found is None and "resonance" in facts["refused"]


def test_the_worker_process_fits_off_the_data_path_and_the_swap_keeps_the_estimate() -> None:
    """Live: the fit runs in a worker process while frames keep being estimated; the model is
    swapped in at a frame boundary, the deflection estimate continuous across it."""
    model = paper_model()
    settings = AdaptSettings(window_s=1.0, period_s=1.0)
    est = SensorEstimator("s1", model, Settings(mode="deflection"), adapt=settings)
    assert est.adapter is not None
    front = FrontEnd(FrontEndConfig(voltage=parse_profile("prbs:5"), seed=64, **MISMATCH))  # type: ignore[arg-type]
    deflection: list[np.ndarray] = []
    swapped_at = None
    deadline = time.monotonic() + 120  # a spawned worker imports numpy and scipy first
    try:
        while swapped_at is None:
            assert time.monotonic() < deadline, est.adapter.info()
            frame, _truth = front.next_frames()
            result = est.process_frame(frame)
            assert isinstance(result, Batch)
            deflection += [e.deflection.channels["deflection_m"] for e in result.estimates]
            if est.adapter.swaps:
                swapped_at = sum(d.size for d in deflection) - frame.n_samples
            elif est.adapter.info()["adaptation_running"]:
                time.sleep(0.01)  # a frame's worth: the data keep coming while it fits
        for _ in range(5):
            result = est.process_frame(front.next_frames()[0])
            assert isinstance(result, Batch)
            deflection += [e.deflection.channels["deflection_m"] for e in result.estimates]
        assert est.resets == 0
        assert est.pipeline.model.name.endswith("+adapted")
        d = np.concatenate(deflection)
        jump = abs(d[swapped_at] - d[swapped_at - 1])
        typical = np.percentile(np.abs(np.diff(d[swapped_at - 2000 : swapped_at - 5])), 99)
        assert jump < 2 * typical, (jump, typical)
    finally:
        est.close()
