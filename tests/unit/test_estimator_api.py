"""`microforce.estimate.Estimator` gives, frame for frame, what filtering one frame at a time
gives, however many frames it is fed at once: same seqs, times, values and step flags, for
every force model, with and without a lag; a gap still restarts or bridges where it would."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.model import paper_model
from microforce.estimate import Estimator
from microforce.estimate.core import Estimates, new_estimator
from microforce.estimate.estimator import runs

pytestmark = pytest.mark.unit


def adc_frames(n_frames: int, *, frame_samples: int = 5, sensor: str = "s1") -> list[Frame]:
    config = FrontEndConfig(sensor=sensor, voltage=parse_profile("step:5@0.01"),
                            force=parse_profile("step:1e-3@0.2"), seed=4,
                            frame_samples=frame_samples)  # fmt: skip
    return [adc for adc, _ in FrontEnd(config, start_ns=10**18).next_block(n_frames)]


def one_at_a_time(frames: list[Frame], **settings: object) -> list[Estimates]:
    """The reference: a bare SensorEstimator, each frame through its own intake alone."""
    lag_ms = float(settings.pop("lag_ms", 0.0))  # type: ignore[arg-type]
    mode = str(settings.pop("mode", "force"))
    est = new_estimator("s1", paper_model(), mode, lag_samples=round(lag_ms / 0.04),
                        **settings)  # type: ignore[arg-type]  # fmt: skip
    out: list[Estimates] = []
    for frame in frames:
        result = est.process_frame(frame)
        out += result.estimates  # type: ignore[union-attr]
    return out + list(est.flush().estimates)


def in_groups(frames: list[Frame], group: int, **settings: object) -> list[Estimates]:
    estimator = Estimator(**settings)  # type: ignore[arg-type]
    out: list[Estimates] = []
    for start in range(0, len(frames), group):
        out += estimator.feed_many(frames[start : start + group])
    return out + estimator.flush()


def assert_same(got: list[Estimates], want: list[Estimates]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert (g.deflection.seq, g.deflection.t0_ns) == (w.deflection.seq, w.deflection.t0_ns)
        for name in ("deflection_m", "sigma_m"):
            assert_allclose(g.deflection.channels[name], w.deflection.channels[name],
                            rtol=1e-9, atol=1e-18)  # fmt: skip
        if w.force is None:  # deflection mode
            assert g.force is None
            continue
        assert g.force is not None and g.force.flags == w.force.flags
        for name in ("force_n", "sigma_n"):
            assert_allclose(g.force.channels[name], w.force.channels[name],
                            rtol=1e-9, atol=1e-15)  # fmt: skip


@pytest.mark.parametrize(
    "settings",
    [
        {"force_model": "random-walk"},
        {"force_model": "random-walk", "lag_ms": 2.0},
        {"force_model": "switch"},
        {"force_model": "piecewise", "lag_ms": 2.0},
        {"mode": "deflection"},
    ],
    ids=lambda s: "-".join(str(v) for v in s.values()),
)
def test_frames_fed_together_give_what_one_at_a_time_gives(settings: dict[str, object]) -> None:
    # 0.3 s of 1 ms frames: the start-up, a 5 V step and a 1 mN force step at 0.2 s.
    frames = adc_frames(300, frame_samples=25)
    want = one_at_a_time(frames, **dict(settings))
    assert len(want) == 300
    if settings.get("force_model") in ("switch", "piecewise"):
        assert any(e.force is not None and e.force.flags for e in want)  # a step was flagged
    for group in (1, 7, 64):
        assert_same(in_groups(frames, group, **settings), want)


def test_payloads_and_frames_alike_and_a_rejected_payload_is_counted_not_raised() -> None:
    frames = adc_frames(20)
    estimator = Estimator(force_model="random-walk")
    got = estimator.feed_many([encode_frame(f) for f in frames[:10]])
    got += estimator.feed(b"not a frame")
    got += estimator.feed(encode_frame(frames[10]), sensor="s2")  # its key names another
    got += estimator.feed_many(frames[11:])
    assert [e.deflection.seq for e in got] == [*range(10), *range(11, 20)]
    assert estimator.malformed == 1
    assert estimator.stats_of["s2"].rejected_reasons["sensor"] == 1
    assert estimator.stats_of["s1"].frames == 19


def test_a_gap_cuts_a_run_so_the_filter_restarts_or_bridges_where_it_would_have() -> None:
    frames = [f for i, f in enumerate(adc_frames(12)) if i not in (4, 5)]
    estimator = Estimator(force_model="random-walk")
    accepted = [estimator.accept(f) for f in frames]
    cut = runs([a for a in accepted if a is not None])
    assert [[a.frame.seq for a in run] for run in cut] == [[0, 1, 2, 3], [6, 7, 8, 9, 10, 11]]
    assert all(sum(a.frame.n_samples for a in run) <= 10 for run in runs(
        [a for a in accepted if a is not None], max_samples=10))  # fmt: skip
    assert_same(in_groups(frames, 12, force_model="random-walk"),
                one_at_a_time(frames, force_model="random-walk"))  # fmt: skip


def test_each_sensor_keeps_its_own_state() -> None:
    a, b = adc_frames(50, sensor="a1"), adc_frames(50, sensor="b2")
    mixed = [f for pair in zip(a, b, strict=True) for f in pair]
    estimator = Estimator(force_model="random-walk")
    got = estimator.feed_many(mixed)
    by_sensor = {s: [e for e in got if e.deflection.sensor == s] for s in ("a1", "b2")}
    alone = Estimator(force_model="random-walk").feed_many(a)
    assert len(by_sensor["a1"]) == len(by_sensor["b2"]) == 50
    for g, w in zip(by_sensor["a1"], alone, strict=True):
        assert np.array_equal(g.deflection.channels["deflection_m"],
                              w.deflection.channels["deflection_m"])  # fmt: skip
    estimator.forget("a1")
    assert "a1" not in estimator.sensors and "b2" in estimator.sensors
