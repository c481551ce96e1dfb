"""Offline tare: the force offset averaged over N samples goes into the model file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.profiles import parse_profile
from microforce.bus.errors import ConfigError
from microforce.bus.model import load_model, paper_model
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.sysid import read_session
from microforce.estimate.tare import TareConfig, run
from tests.unit.test_identify import write_recording

pytestmark = pytest.mark.unit
OFFSET_N = 1e-4  # a constant 100 µN on the tip from the first sample on


def test_offline_tare_stores_the_mean_force_and_zeroes_it(tmp_path: Path) -> None:
    recording = write_recording(
        tmp_path / "loaded.mcap", 0.5, seed=41, force=parse_profile(f"step:{OFFSET_N}@0")
    )
    model_file = tmp_path / "m.toml"
    paper_model().save(model_file)
    config = TareConfig(recording=recording, model=model_file, samples=5000, start_s=0.1)
    assert run(config) == 0
    tared = load_model(model_file)
    # 5000 samples of a force estimate whose noise is ~35 µN but correlated over ~1 ms
    assert_allclose(tared.offset_n, OFFSET_N, atol=10e-6)
    session = read_session(recording)
    force = estimate_arrays(tared, session.v_in_v, session.v_out_v)["force_n"]
    assert abs(np.mean(force[2500:])) < 10e-6
    # Taring again changes (almost) nothing: the offset is absolute, not incremental.
    assert run(config) == 0
    assert_allclose(load_model(model_file).offset_n, tared.offset_n, atol=1e-9)


def test_offline_tare_needs_a_model_and_enough_samples(tmp_path: Path) -> None:
    recording = write_recording(tmp_path / "short.mcap", 0.1, seed=42)
    with pytest.raises(ConfigError, match="--model"):
        TareConfig(recording=recording)
    model_file = tmp_path / "m.toml"
    paper_model().save(model_file)
    with pytest.raises(ConfigError, match="cannot average"):
        run(TareConfig(recording=recording, model=model_file, samples=5000))
