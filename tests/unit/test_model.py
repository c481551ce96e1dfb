"""The model file loads the paper's sensor and rejects invalid models with clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.bus.errors import ModelError
from microforce.bus.model import load_model, model_from_dict, paper_model

pytestmark = pytest.mark.unit


def test_paper_model_matches_model_md() -> None:
    model = paper_model()
    assert_allclose(model.A[-1], [0.04258, 0.70475, -2.50860, 2.75595])
    assert_allclose(model.C[0], [0, 3.6139e-8, -6.60332e-8, 3.47543e-8], rtol=1e-4)
    poles = sorted(model.poles(), key=lambda p: -abs(p))
    assert_allclose(abs(poles[0]), 0.99836, atol=1e-5)
    assert_allclose(sorted(abs(p) for p in poles), [0.05074, 0.84201, 0.99836, 0.99836], atol=1e-5)
    resonance = model.resonance()
    assert_allclose(resonance.frequency_hz, 713.8, rtol=1e-3)
    assert_allclose(resonance.damping_ratio, 0.0091, rtol=0.01)
    assert_allclose(model.static_gain_m_per_v, 9.1355e-7, rtol=1e-4)
    assert_allclose(model.volts_per_newton, 1341.3, rtol=1e-4)


def test_model_round_trips_through_toml(tmp_path: Path) -> None:
    model = paper_model()
    path = tmp_path / "m.toml"
    model.save(path)
    again = load_model(path)
    assert_allclose(again.A, model.A)
    assert_allclose(again.C, model.C)
    assert again.lowpass_hz == model.lowpass_hz
    assert again.measurement_var_m2 == model.measurement_var_m2


def test_measured_plant_adds_the_gauge_lowpass_state() -> None:
    model = paper_model()
    A, B, C_meas, _ = model.measured_plant()
    assert A.shape == (5, 5) and B.shape == (5, 1)
    dc_meas = (C_meas @ np.linalg.solve(np.eye(5) - A, B))[0, 0]
    assert_allclose(dc_meas, model.static_gain_m_per_v, rtol=1e-12)
    bare = model.with_values(lowpass_hz=0.0).measured_plant()
    assert bare[0].shape == (4, 4)


def base() -> dict[str, object]:
    return paper_model().to_dict()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["cantilever"].update(A=[[0.5, 0.1]]), "square"),
        (lambda d: d["cantilever"].update(B=[0, 0, 1]), "B must have 4 rows"),
        (lambda d: d["cantilever"].update(C=[1, 2]), "C must have 4 columns"),
        (lambda d: d["cantilever"].update(A=np.diag([1.2, 0.1, 0.1, 0.1]).tolist()), "unstable"),
        (lambda d: d["noise"].update(measurement_var_m2=-1.0), "positive"),
        (lambda d: d["noise"].update(input_var_v2=0.0), "positive"),
        (lambda d: d["sampling"].update(period_s="fast"), "number"),
        (lambda d: d["gauge"].update(lowpass_hz=20000.0), "Nyquist"),
        (lambda d: d.pop("noise"), r"missing \[noise\]"),
        (lambda d: d["cantilever"].pop("k1_m_per_n"), "missing cantilever.k1_m_per_n"),
        (lambda d: d.update(schema="other.v9"), "schema"),
        (lambda d: d.update(bogus=1), "unknown top-level"),
    ],
)
def test_invalid_models_are_rejected(change: object, message: str) -> None:
    data = base()
    change(data)  # type: ignore[operator]
    with pytest.raises(ModelError, match=message):
        model_from_dict(data, "test.toml")


def test_unreadable_and_non_toml_files(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="cannot read"):
        load_model(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml")
    with pytest.raises(ModelError, match="not a valid TOML"):
        load_model(bad)


def test_transfer_function_form_equals_state_space_form() -> None:
    model = paper_model()
    num, den = model.transfer_function()
    assert_allclose(den, [1.0, -2.75595, 2.50860, -0.70475, -0.04258], atol=1e-10)
    assert_allclose(num[1:] / model.k2_m_per_v, [0.03790, -0.07201, 0.03941, 0.0], atol=1e-10)


def test_mismatch_scales_gain_resonance_and_damping() -> None:
    model = paper_model()
    other = model.with_mismatch(gain_factor=0.9, resonance_factor=0.95, damping_factor=3.0)
    assert_allclose(other.static_gain_m_per_v / model.static_gain_m_per_v, 0.9, rtol=1e-9)
    assert_allclose(
        other.resonance().frequency_hz / model.resonance().frequency_hz, 0.95, rtol=1e-6
    )
    assert_allclose(
        other.resonance().damping_ratio / model.resonance().damping_ratio, 3.0, rtol=1e-6
    )
