"""characterize recovers the simulated noise variances and flags coloured or non-Gaussian noise."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.profiles import parse_profile
from microforce.bus.errors import ConfigError
from microforce.bus.model import load_model, paper_model
from microforce.estimate.characterize import CharacterizeConfig, characterize_recording, run
from microforce.estimate.noise import channel_noise, characterize_arrays
from tests.unit.test_identify import write_recording

pytestmark = pytest.mark.unit
PAPER = paper_model()


def quiet(tmp_path: Path, name: str, seed: int, **config: Any) -> Path:
    return write_recording(tmp_path / f"{name}.mcap", 1.0, seed=seed, **config)


def characterize(path: Path, **options: Any) -> dict[str, Any]:
    report, _sensor = characterize_recording(CharacterizeConfig(recording=path, **options))
    return report.to_dict()


def test_white_gaussian_noise_gives_the_simulated_variances_within_5_percent(
    tmp_path: Path,
) -> None:
    found = characterize(quiet(tmp_path, "white", seed=21))
    assert_allclose(found["measurement_noise_var_m2"], PAPER.measurement_var_m2, rtol=0.05)
    assert_allclose(found["input_noise_var_v2"], PAPER.input_var_v2, rtol=0.05)
    assert not found["non_gaussian"]
    assert not found["coloured"]
    assert abs(found["measurement"]["mean_m"]) < 1e-8
    assert not found["input"]["resolution_limited"]


def test_scaled_noise_is_measured_as_scaled(tmp_path: Path) -> None:
    found = characterize(quiet(tmp_path, "loud", seed=22, noise_scale=2.0))
    assert_allclose(found["measurement_noise_var_m2"], 4 * PAPER.measurement_var_m2, rtol=0.05)
    assert_allclose(found["input_noise_var_v2"], 4 * PAPER.input_var_v2, rtol=0.05)


@pytest.mark.parametrize("shape", ["laplace", "uniform"])
def test_non_gaussian_measurement_noise_is_flagged_with_its_variance_right(
    tmp_path: Path, shape: str
) -> None:
    found = characterize(quiet(tmp_path, shape, seed=23, measurement_noise_shape=shape))
    assert found["non_gaussian"]
    assert found["measurement"]["non_gaussian"]
    assert not found["input"]["non_gaussian"]  # the generator noise stays Gaussian
    assert not found["coloured"]
    assert_allclose(found["measurement_noise_var_m2"], PAPER.measurement_var_m2, rtol=0.05)
    expected_kurtosis = 3.0 if shape == "laplace" else -1.2
    assert_allclose(found["measurement"]["excess_kurtosis"], expected_kurtosis, atol=0.3)


def test_coloured_measurement_noise_is_flagged(tmp_path: Path) -> None:
    found = characterize(quiet(tmp_path, "coloured", seed=24, measurement_noise_corner_hz=2000))
    assert found["coloured"]
    assert found["measurement"]["coloured"]
    assert not found["non_gaussian"]
    # AR(1) at a 2 kHz corner: ρ1 = exp(-2π 2000 T) = 0.605, and a red spectrum
    c = np.exp(-2 * np.pi * 2000 * 4e-5)
    assert_allclose(found["measurement"]["whiteness"]["max_abs_autocorrelation"], c, atol=0.02)
    assert found["measurement"]["spectrum"]["low_to_high_ratio"] > 3
    assert_allclose(found["measurement_noise_var_m2"], PAPER.measurement_var_m2, rtol=0.05)


def test_update_writes_r_and_q_into_the_model_file(tmp_path: Path) -> None:
    recording = quiet(tmp_path, "white", seed=25, noise_scale=1.5)
    model_file = tmp_path / "m.toml"
    PAPER.save(model_file)
    assert run(CharacterizeConfig(recording=recording, update=model_file, as_json=True)) == 0
    updated = load_model(model_file)
    assert_allclose(updated.measurement_var_m2, 2.25 * PAPER.measurement_var_m2, rtol=0.05)
    assert_allclose(updated.input_var_v2, 2.25 * PAPER.input_var_v2, rtol=0.05)
    assert_allclose(updated.A, PAPER.A)  # the rest is unchanged
    assert updated.volts_per_m == PAPER.volts_per_m


def test_a_recording_with_an_input_is_refused_but_its_quiet_window_is_used(
    tmp_path: Path,
) -> None:
    path = write_recording(
        tmp_path / "step.mcap", 0.2, voltage=parse_profile("step:15@0.08"), seed=26
    )
    with pytest.raises(ConfigError, match="no input"):
        characterize(path)
    found = characterize(path, duration_s=0.07)  # the 1750 samples before the step
    assert_allclose(found["measurement_noise_var_m2"], PAPER.measurement_var_m2, rtol=0.15)
    for profile in ("chirp:5:100:2000", "prbs:1", "sine:0.01:50"):
        moving = write_recording(tmp_path / "m.mcap", 0.1, voltage=parse_profile(profile), seed=28)
        with pytest.raises(ConfigError, match="no input"):
            characterize(moving)


def test_the_pure_core_sees_what_the_noise_is() -> None:
    rng = np.random.default_rng(27)
    white = channel_noise(rng.standard_normal(50_000), period_s=4e-5, unit="v")
    assert not white.coloured and not white.non_gaussian
    assert_allclose(white.spectrum.white_level, 2 * white.var * 4e-5)
    assert_allclose(np.mean(white.spectrum.psd[1:-1]), white.spectrum.white_level, rtol=0.05)
    assert white.spectrum.flatness > 0.95
    skewed = channel_noise(rng.exponential(1.0, 50_000), period_s=4e-5, unit="v")
    assert skewed.non_gaussian
    with pytest.raises(ConfigError, match="constant"):
        channel_noise(np.zeros(5000), period_s=4e-5, unit="v")
    with pytest.raises(ConfigError, match="equal length"):
        characterize_arrays(np.zeros(5000), np.zeros(4000), volts_per_m=1.0, period_s=4e-5)
