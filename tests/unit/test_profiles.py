"""Voltage and force profiles parse as INTERFACE.md spells them and reject anything else."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.profiles import parse_profile
from microforce.bus.errors import ConfigError

pytestmark = pytest.mark.unit
T = np.arange(0, 0.2, 4e-5)


def test_step() -> None:
    values = parse_profile("step:15@0.05")(T)
    assert np.all(values[T < 0.05] == 0) and np.all(values[T >= 0.05] == 15)


def test_step_in_newtons_with_exponent() -> None:
    assert parse_profile("step:1e-3@0.1")(np.array([0.0999, 0.1]))[1] == 1e-3


def test_sine_square_chirp_prbs_pulse() -> None:
    assert_allclose(parse_profile("sine:2:10")(np.array([0.025])), [2.0])
    square = parse_profile("square:1:10")(np.array([0.01, 0.06]))
    assert list(square) == [1.0, -1.0]
    chirp = parse_profile("chirp:1:10:1000:0.1")(T)
    assert np.max(np.abs(chirp)) <= 1.0 and np.std(chirp) > 0.5
    prbs = parse_profile("prbs:2:2500")(T)
    assert set(np.unique(prbs)) == {-2.0, 2.0}
    assert np.all(prbs[:10] == prbs[0])  # 10 samples per bit at 2500 bit/s
    pulse = parse_profile("pulse:1e-3@0.05:0.01")(np.array([0.049, 0.05, 0.059, 0.0601]))
    assert list(pulse) == [0.0, 1e-3, 1e-3, 0.0]


def test_file_profile_interpolates_and_holds(tmp_path: Path) -> None:
    path = tmp_path / "v.csv"
    path.write_text("time_s,value\n0,0\n0.1,10\n")
    values = parse_profile(f"file:{path}")(np.array([0.05, 0.1, 1.0]))
    assert_allclose(values, [5.0, 10.0, 10.0])


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "ramp:1",
        "step:x@1",
        "sine:1",
        "sine:1:2:3",
        "square:1:0",
        "chirp:1:2",
        "zero:1",
        "prbs:1:-5",
        "step:nan@0",
        "file:/nonexistent.csv",
        "pulse:1",
    ],
)
def test_invalid_profiles_are_rejected_with_a_message(spec: str) -> None:
    with pytest.raises(ConfigError, match="profile"):
        parse_profile(spec)
