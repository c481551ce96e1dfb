"""Frames fed together to the in-process estimator (`Estimator.feed_many`, as the live shell
does: several sensors', several of a sensor's) give each sensor the estimates its own
frame-by-frame pass gives, to rounding, whatever mix of force models, lags, gaps and start-ups
arrives together."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.frame import Frame
from microforce.bus.model import paper_model
from microforce.estimate import Estimator
from microforce.estimate.core import Estimates, new_estimator

pytestmark = pytest.mark.unit

SENSORS = 6
FRAMES = 40


def sensor_frames(i: int) -> list[Frame]:
    config = FrontEndConfig(sensor=f"s{i}", voltage=parse_profile("step:5@0.02"),
                            force=parse_profile(f"step:{(i + 1) * 2e-4}@0.15"), seed=10 + i,
                            frame_samples=250)  # fmt: skip
    return [adc for adc, _ in FrontEnd(config, start_ns=10**18).next_block(FRAMES)]


def settings_of(i: int) -> dict[str, object]:
    """Four random-walk sensors (two lags: two stacks), one smooth, one switch (alone)."""
    if i == 4:
        return {"force_model": "smooth", "lag_samples": 50}
    if i == 5:
        return {"force_model": "switch", "lag_samples": 50}
    return {"force_model": "random-walk", "lag_samples": 50 if i < 2 else 0}


def dropped(i: int, k: int) -> bool:
    """Sensor 1 loses two frames mid-run (a bridged gap); the others none."""
    return i == 1 and k in (25, 26)


def test_a_mix_of_models_lags_and_gaps_fed_together_gives_each_sensor_its_own_estimates() -> None:
    frames = [sensor_frames(i) for i in range(SENSORS)]
    reference: list[list[Estimates]] = []
    for i in range(SENSORS):
        est = new_estimator(f"s{i}", paper_model(), "force", **settings_of(i))  # type: ignore[arg-type]
        got: list[Estimates] = []
        for k, frame in enumerate(frames[i]):
            if not dropped(i, k):
                got += est.process_frame(frame).estimates  # type: ignore[union-attr]
        reference.append(got + list(est.flush().estimates))

    estimators = {}
    for i in range(SENSORS):
        options = settings_of(i)
        estimators[f"s{i}"] = Estimator(force_model=str(options["force_model"]),
                                        lag_ms=int(options["lag_samples"]) * 0.04)  # type: ignore[call-overload]  # fmt: skip
    together: dict[str, list[Estimates]] = {f"s{i}": [] for i in range(SENSORS)}
    for k in range(0, FRAMES, 3):  # three frames of each sensor at a time
        for i in range(SENSORS):
            kept = [frames[i][j] for j in range(k, min(k + 3, FRAMES)) if not dropped(i, j)]
            together[f"s{i}"] += estimators[f"s{i}"].feed_many(kept)
    for name, estimator in estimators.items():
        together[name] += estimator.flush()
    for i in range(SENSORS):
        ours, ref = together[f"s{i}"], reference[i]
        assert [e.deflection.seq for e in ours] == [e.deflection.seq for e in ref]
        for name, key in (("deflection", "deflection_m"), ("force", "force_n")):
            a = np.concatenate([getattr(e, name).channels[key] for e in ours])
            b = np.concatenate([getattr(e, name).channels[key] for e in ref])
            assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.max(np.abs(b)))
        a = np.concatenate([e.force.channels["sigma_n"] for e in ours])  # type: ignore[union-attr]
        b = np.concatenate([e.force.channels["sigma_n"] for e in ref])  # type: ignore[union-attr]
        assert_allclose(a, b, rtol=1e-9)


def test_the_estimator_fed_many_sensors_at_once_gives_each_its_own_frames() -> None:
    frames = [sensor_frames(i) for i in range(4)]
    reference: list[list[Estimates]] = []
    for i in range(4):
        est = new_estimator(f"s{i}", paper_model(), "force", force_model="random-walk",
                            lag_samples=50)  # fmt: skip
        got: list[Estimates] = []
        for frame in frames[i]:
            got += est.process_frame(frame).estimates  # type: ignore[union-attr]
        reference.append(got + list(est.flush().estimates))
    estimator = Estimator(force_model="random-walk", lag_ms=2.0)
    together: dict[str, list[Estimates]] = {f"s{i}": [] for i in range(4)}
    for k in range(FRAMES):
        for estimates in estimator.feed_many([frames[i][k] for i in range(4)]):
            together[estimates.deflection.sensor].append(estimates)
    for estimates in estimator.flush():
        together[estimates.deflection.sensor].append(estimates)
    for i in range(4):
        a = np.concatenate([e.force.channels["force_n"] for e in together[f"s{i}"]])  # type: ignore[union-attr]
        b = np.concatenate([e.force.channels["force_n"] for e in reference[i]])  # type: ignore[union-attr]
        assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.max(np.abs(b)))
