"""The estimator core rejects every kind of bad adc frame, counts it, bridges short gaps and
restarts after long ones, tolerates clock jitter, holds frames back by the lag and releases
them all, and runs tare and characterize on the next N samples."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.frame import FLAG_CLIPPED, FLAG_FORCE_STEP, Frame, decode_frame, encode_frame
from microforce.bus.model import paper_model
from microforce.bus.status import StatusBoard, StreamStats
from microforce.estimate.core import Batch, Rejection, SensorEstimator, new_estimator
from microforce.estimate.offline import estimate_arrays

pytestmark = pytest.mark.unit


def frames(
    n: int,
    *,
    force: str = "zero",
    seed: int = 1,
    noise_scale: float = 1.0,
    frame_samples: int = 250,
) -> list[Frame]:
    config = FrontEndConfig(
        force=parse_profile(force),
        seed=seed,
        noise_scale=noise_scale,
        frame_samples=frame_samples,
    )
    front = FrontEnd(config)
    return [front.next_frames()[0] for _ in range(n)]


class Feeder:
    """A sensor's adc frames through an intake of its own stats, then the estimator: what
    the live shell does."""

    def __init__(self, est: SensorEstimator) -> None:
        self.est = est
        self.stats: StreamStats = StatusBoard("test").sensor("s1").stream("adc", "in")
        self.intake = est.intake(self.stats)

    def process(self, frame: Frame) -> Batch | None:
        accepted = self.intake.accept_frame(frame)
        return None if accepted is None else self.est.process(accepted)


def test_through_the_shells_intake_bad_frames_are_counted_and_good_ones_bridged() -> None:
    est = new_estimator("s1", paper_model(), "force", force_model="random-walk")
    feed = Feeder(est)
    good = frames(6)
    stream = [good[0], replace(good[1], flags=FLAG_CLIPPED), good[2], good[4], good[5]]
    results = [feed.process(frame) for frame in stream]
    assert feed.stats.rejected_reasons == {"clipped": 1} and feed.stats.lost_frames == 1
    batches = [b for b in results if b is not None]
    assert [e.deflection.seq for b in batches for e in b.estimates] == [0, 2, 4, 5]
    assert [b.bridged_samples for b in batches] == [0, 250, 250, 0]
    est.reset()  # the control command: the next frame restarts, the counters go on
    restarted = feed.process(frames(7)[6])
    assert restarted is not None and restarted.reset and feed.stats.gaps == 1


def test_every_bad_frame_is_rejected_with_its_reason_and_good_ones_keep_flowing() -> None:
    est = new_estimator("s1", paper_model(), "force", force_model="random-walk")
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
    results = [est.process_frame(frame) for frame in stream]
    reasons = [r.reason for r in results if isinstance(r, Rejection)]
    assert reasons == ["non_finite", "non_finite", "clipped", "period", "channels"]
    batches = [r for r in results if isinstance(r, Batch)]
    published = [e.deflection.seq for b in batches for e in b.estimates]
    assert published == [0, 1, 3, 5, 7, 9, 11]
    # A rejected frame is a one-frame gap: bridged, not a restart.
    assert [b.reset for b in batches] == [True] + [False] * 6
    assert [b.bridged_samples for b in batches] == [0, 0, 250, 250, 250, 250, 250]
    assert est.resets == 0 and est.pipeline.bridged_gaps == 5
    assert est.own_intake.stats.rejected == 5
    for b in batches:
        for e in b.estimates:
            assert e.force is not None
            assert (e.force.seq, e.force.t0_ns, e.force.period_ns) == (
                e.deflection.seq,
                e.deflection.t0_ns,
                e.deflection.period_ns,
            )
            assert np.all(np.isfinite(e.deflection.channels["deflection_m"]))
    assert "50000 ns is not the expected 40000 ns" in next(
        r.detail for r in results if isinstance(r, Rejection) and r.reason == "period"
    )


def test_a_long_gap_or_a_seq_going_back_restarts_and_jitter_does_not() -> None:
    est = new_estimator("s1", paper_model(), "deflection")
    good = frames(80)
    half = good[0].duration_ns // 2
    jittered = [  # a measured clock: each t0 off by a third of a frame, either way
        replace(f, t0_ns=f.t0_ns + half + (half // 3) * (1 if f.seq % 2 else -1)) for f in good[:10]
    ]
    out = [est.process_frame(f) for f in jittered]
    assert all(isinstance(b, Batch) for b in out)
    assert [b.reset for b in out if isinstance(b, Batch)] == [True] + [False] * 9
    # 0.6 s missing: longer than the 0.5 s bridged, so a restart.
    restarted = est.process_frame(replace(good[10 + 60], t0_ns=good[70].t0_ns + half))
    assert isinstance(restarted, Batch) and restarted.reset and restarted.bridged_samples == 0
    back = est.process_frame(replace(good[3], t0_ns=good[3].t0_ns + half))
    assert isinstance(back, Batch) and back.reset
    step = est.process_frame(replace(good[4], t0_ns=good[4].t0_ns + 2 * half))  # the clock stepped
    assert isinstance(step, Batch) and step.reset
    assert est.resets == 3


def test_the_frame_path_equals_estimate_arrays_for_every_force_model_and_lag() -> None:
    model = paper_model()
    stream = frames(24, force="step:1e-3@0.12", seed=5)
    u = np.concatenate([f.channels["v_in_v"] for f in stream])
    v = np.concatenate([f.channels["v_out_v"] for f in stream])
    for force_model in ("random-walk", "switch"):
        for lag in (0, 50):
            est = new_estimator("s1", model, "force", force_model=force_model, lag_samples=lag)
            got = [e for f in stream for e in _batch(est.process_frame(f)).estimates]
            got += est.flush().estimates
            assert [e.deflection.seq for e in got] == [f.seq for f in stream]
            expected = estimate_arrays(model, u, v, force_model=force_model, lag_samples=lag)
            force = np.concatenate([e.force.channels["force_n"] for e in got if e.force])
            assert_allclose(force, expected["force_n"], rtol=0, atol=1e-15)


def _batch(result: Batch | Rejection) -> Batch:
    assert isinstance(result, Batch), result
    return result


@pytest.mark.parametrize(("frame_samples", "delay_frames"), [(250, 1), (25, 2), (50, 1)])
def test_a_lag_holds_each_frame_until_its_look_ahead_has_arrived(
    frame_samples: int, delay_frames: int
) -> None:
    """With a lag of 50 samples, frame k's estimates come out with frame k + ⌈50/N⌉; the
    stream's end releases the rest, each frame exactly once and in order."""
    est = new_estimator("s1", paper_model(), "force", force_model="random-walk", lag_samples=50)
    stream = frames(12, frame_samples=frame_samples)
    released: list[tuple[int, int]] = []
    for frame in stream:
        released += [
            (frame.seq, e.deflection.seq) for e in _batch(est.process_frame(frame)).estimates
        ]
    assert all(arrived - seq == delay_frames for arrived, seq in released)
    tail = [e.deflection.seq for e in est.flush().estimates]
    assert [s for _, s in released] + tail == list(range(12))


def test_a_detected_step_flags_the_force_frame_holding_its_onset() -> None:
    est = new_estimator("s1", paper_model(), "force", force_model="piecewise", lag_samples=50)
    stream = frames(40, force="step:1e-3@0.2012", seed=7)  # onset: sample 5030, frame 20
    flagged = [
        e.force.seq
        for f in stream
        for e in _batch(est.process_frame(f)).estimates
        if e.force is not None and e.force.flags & FLAG_FORCE_STEP
    ]
    assert flagged == [20]
    assert est.info()["force_steps"] == 1


def test_tare_averages_the_next_samples_and_subtracts_them() -> None:
    est = new_estimator("s1", paper_model(), "force")
    stream = frames(60, force="step:2e-3@0")
    for frame in stream[:20]:
        est.process_frame(frame)
    est.start("tare", 5000)
    outputs = []
    replies = []
    for frame in stream[20:]:
        for e in _batch(est.process_frame(frame)).estimates:
            assert e.force is not None
            outputs.append(e.force.channels["force_n"])
        replies += est.finished()
    assert len(replies) == 1
    reply = replies[0][1]
    assert reply["ok"] is True and reply["samples"] == 5000
    assert_allclose(reply["offset_n"], 2e-3, atol=20e-6)
    after = np.concatenate(outputs[-10:])
    assert abs(after.mean()) < 20e-6


@pytest.mark.parametrize(
    ("mode", "force_model"),
    [("force", "random-walk"), ("force", "switch"), ("deflection", None)],
)
def test_characterize_re_estimates_the_measurement_noise_unbiased_and_applies_it(
    mode: str, force_model: str | None
) -> None:
    model = paper_model()
    est = new_estimator("s1", model, mode, force_model=force_model)
    stream = frames(240, noise_scale=1.2, seed=3)  # the sensor got noisier than its model says
    for frame in stream[:60]:  # past the start-up (deflection mode's is 47 frames)
        est.process_frame(frame)
    est.start("characterize", 160 * 250)
    replies = []
    deflection = []
    for frame in stream[60:]:
        for e in _batch(est.process_frame(frame)).estimates:
            deflection.append(e.deflection.channels["deflection_m"])
        replies += est.finished()
    reply = replies[0][1]
    assert reply["ok"] is True
    # Unbiased in every mode: within 3 % (the variance of 40 000 samples is known to 0.7 %).
    assert_allclose(reply["measurement_noise_var_m2"], 1.44 * 9.02e-14, rtol=0.03)
    assert_allclose(est.design.R, reply["measurement_noise_var_m2"])
    assert est.model().measurement_var_m2 == est.design.R
    # The design swapped without a jump: the deflection estimate is continuous there.
    d = np.concatenate(deflection)
    swap = 160 * 250
    jump = abs(d[swap] - d[swap - 1])
    typical = np.median(np.abs(np.diff(d[swap - 2000 : swap - 10])))
    assert jump < 10 * typical + 1e-10, (jump, typical)


def test_derived_frames_equal_validated_frames() -> None:
    est = new_estimator("s1", paper_model(), "force")
    for frame in frames(8):
        for result in _batch(est.process_frame(frame)).estimates:
            assert result.force is not None
            for derived in (result.deflection, result.force):
                again = decode_frame(encode_frame(derived))
                checked = Frame(
                    sensor=derived.sensor,
                    seq=derived.seq,
                    t0_ns=derived.t0_ns,
                    period_ns=derived.period_ns,
                    channels=dict(derived.channels),
                    flags=derived.flags,
                )
                assert repr(checked) == repr(derived) == repr(again)
                assert (derived.seq, derived.t0_ns, derived.n_samples) == (
                    frame.seq,
                    frame.t0_ns,
                    frame.n_samples,
                )
                for name, values in derived.channels.items():
                    assert_allclose(again.channels[name], values, rtol=0, atol=0)
