"""The estimator core rejects every kind of bad adc frame, counts it, resets across it, and
keeps filtering the good frames; tare and characterize work on the next N samples."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.frame import FLAG_CLIPPED, Frame, decode_frame, encode_frame
from microforce.bus.model import paper_model
from microforce.bus.status import StatusBoard, StreamStats
from microforce.estimate.core import Estimates, SensorEstimator, new_estimator

pytestmark = pytest.mark.unit


class Feeder:
    """A sensor's adc frames through its intake, then the estimator: what the shell does."""

    def __init__(self, est: SensorEstimator) -> None:
        self.est = est
        self.stats: StreamStats = StatusBoard("test").sensor("s1").stream("adc", "in")
        self.intake = est.intake(self.stats)

    def process(self, frame: Frame) -> Estimates | None:
        accepted = self.intake.accept_frame(frame)
        return None if accepted is None else self.est.process(accepted)


def frames(n: int, *, force: str = "zero", seed: int = 1, noise_scale: float = 1.0) -> list[Frame]:
    config = FrontEndConfig(force=parse_profile(force), seed=seed, noise_scale=noise_scale)
    front = FrontEnd(config)
    return [front.next_frames()[0] for _ in range(n)]


def test_every_bad_frame_is_rejected_with_its_reason_and_good_ones_keep_flowing() -> None:
    est = new_estimator("s1", paper_model(), "force")
    good = frames(12)
    nan_channels = dict(good[2].channels)
    nan_channels["v_out_v"] = nan_channels["v_out_v"].copy()
    nan_channels["v_out_v"][5] = np.nan
    inf_channels = dict(good[4].channels)
    inf_channels["v_in_v"] = inf_channels["v_in_v"].copy()
    inf_channels["v_in_v"][0] = np.inf
    stream = [
        good[0],
        good[1],
        replace(good[2], channels=nan_channels),
        good[3],
        replace(good[4], channels=inf_channels),
        good[5],
        replace(good[6], flags=FLAG_CLIPPED),
        good[7],
        replace(good[8], period_ns=50_000),
        good[9],
        replace(good[10], channels={"v_out_v": good[10].channels["v_out_v"]}),
        good[11],
    ]
    feed = Feeder(est)
    results = [feed.process(frame) for frame in stream]
    assert feed.stats.rejected_reasons == {
        "non_finite": 2,
        "clipped": 1,
        "period": 1,
        "channels": 1,
    }
    accepted = [r for r in results if r is not None]
    assert [r.deflection.seq for r in accepted] == [0, 1, 3, 5, 7, 9, 11]
    # After each rejected frame the next accepted one restarts the filter.
    assert [r.reset for r in accepted] == [True, False, True, True, True, True, True]
    assert est.resets == 5
    for r in accepted:
        assert r.force is not None
        assert (r.force.seq, r.force.t0_ns, r.force.period_ns) == (
            r.deflection.seq,
            r.deflection.t0_ns,
            r.deflection.period_ns,
        )
        assert np.all(np.isfinite(r.deflection.channels["deflection_m"]))
    assert feed.stats.lost_frames == 0  # rejected frames arrived: no gap


def test_a_seq_gap_or_clock_step_resets_and_jitter_does_not() -> None:
    est = new_estimator("s1", paper_model(), "deflection")
    feed = Feeder(est)
    good = frames(7)
    half_frame_ns = good[0].duration_ns // 2
    results = [
        feed.process(good[0]),
        feed.process(good[1]),
        feed.process(good[3]),  # seq 2 lost
        feed.process(replace(good[4], t0_ns=good[4].t0_ns + 20_000)),  # clock jitter
        # a clock step: half a frame beyond where the jittered frame before it ended
        feed.process(replace(good[5], t0_ns=good[5].t0_ns + 20_000 + half_frame_ns)),
        feed.process(replace(good[6], t0_ns=good[6].t0_ns + 20_000 + half_frame_ns)),
    ]
    flags = [r.reset for r in results if r is not None]
    assert flags == [True, False, True, False, True, False]
    last = results[-1]
    assert last is not None and last.force is None  # deflection mode: no force frame


def test_tare_averages_the_next_samples_and_subtracts_them() -> None:
    est = new_estimator("s1", paper_model(), "force")
    stream = frames(60, force="step:2e-3@0")
    feed = Feeder(est)
    for frame in stream[:20]:
        feed.process(frame)
    est.start("tare", 5000)
    outputs = []
    replies = []
    for frame in stream[20:]:
        result = feed.process(frame)
        assert result is not None and result.force is not None
        outputs.append(result.force.channels["force_n"])
        replies += est.finished()
    assert len(replies) == 1
    reply = replies[0][1]
    assert reply["ok"] is True and reply["samples"] == 5000
    assert_allclose(reply["offset_n"], 2e-3, atol=20e-6)  # F̂ static noise ≈ 34 µN, correlated
    after = np.concatenate(outputs[-10:])
    assert abs(after.mean()) < 20e-6


def test_characterize_re_estimates_the_measurement_noise_and_applies_it() -> None:
    model = paper_model()
    est = new_estimator("s1", model, "force")
    stream = frames(60, noise_scale=1.2)  # the sensor got noisier than its model says
    feed = Feeder(est)
    for frame in stream[:10]:
        feed.process(frame)
    est.start("characterize", 50 * 250)
    replies = []
    for frame in stream[10:]:
        feed.process(frame)
        replies += est.finished()
    reply = replies[0][1]
    assert reply["ok"] is True
    assert_allclose(reply["measurement_noise_var_m2"], 1.44 * 9.02e-14, rtol=0.05)
    assert_allclose(est.design.R, reply["measurement_noise_var_m2"])
    assert est.model().measurement_var_m2 == est.design.R


def test_derived_frames_equal_validated_frames() -> None:
    feed = Feeder(new_estimator("s1", paper_model(), "force"))
    for frame in frames(8):
        result = feed.process(frame)
        assert result is not None and result.force is not None
        for derived in (result.deflection, result.force):
            again = decode_frame(encode_frame(derived))
            checked = Frame(
                sensor=derived.sensor,
                seq=derived.seq,
                t0_ns=derived.t0_ns,
                period_ns=derived.period_ns,
                channels=dict(derived.channels),
            )
            assert repr(checked) == repr(derived) == repr(again)
            assert (derived.seq, derived.t0_ns, derived.n_samples) == (
                frame.seq,
                frame.t0_ns,
                frame.n_samples,
            )
            for name, values in derived.channels.items():
                assert_allclose(again.channels[name], values, rtol=0, atol=0)
