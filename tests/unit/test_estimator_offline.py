"""Offline re-estimation cuts a recording at gaps and rejected frames, estimates each run from a
reset, and writes no derived frame for a rejected adc frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus import keys
from microforce.bus.errors import RecordingError
from microforce.bus.frame import FLAG_CLIPPED, Frame, encode_frame
from microforce.bus.model import paper_model
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.recording import reestimate
from microforce.record.reader import read_messages, read_metadata
from microforce.record.writer import SessionWriter

pytestmark = pytest.mark.unit


def clipped(frame: Frame) -> Frame:
    return Frame(
        sensor=frame.sensor,
        seq=frame.seq,
        t0_ns=frame.t0_ns,
        period_ns=frame.period_ns,
        channels=dict(frame.channels),
        flags=FLAG_CLIPPED,
    )


def test_runs_are_cut_at_gaps_and_rejections_and_estimated_from_a_reset(tmp_path: Path) -> None:
    front = FrontEnd(FrontEndConfig(voltage=parse_profile("step:10@0.02"), seed=8))
    adc = [front.next_frames()[0] for _ in range(30)]
    stored = [f for f in adc if f.seq != 10]  # seq 10 lost
    stored = [clipped(f) if f.seq == 20 else f for f in stored]  # seq 20 clipped
    source, target = tmp_path / "in.mcap", tmp_path / "out.mcap"
    with SessionWriter(source) as writer:
        for frame in stored:
            writer.write_frame(
                keys.stream_key("s1", "adc"),
                encode_frame(frame),
                log_time_ns=frame.t0_ns,
                frame=frame,
            )
    summary = reestimate(source, target, mode="force", smoother=True)
    assert summary.sensors["s1"]["runs"] == 3
    assert summary.sensors["s1"]["rejected"] == {"clipped": 1}
    out = [m.frame() for m in read_messages(target) if m.key.endswith("/deflection")]
    assert [f.seq for f in out] == [f.seq for f in stored if f.seq != 20]
    model = paper_model()
    for run in ([f for f in adc if f.seq < 10], [f for f in adc if 10 < f.seq < 20]):
        u = np.concatenate([f.channels["v_in_v"] for f in run])
        v = np.concatenate([f.channels["v_out_v"] for f in run])
        expected = estimate_arrays(model, u, v, mode="force", smoother=True)
        got = np.concatenate(
            [f.channels["deflection_m"] for f in out if f.seq in {r.seq for r in run}]
        )
        # To rounding of the signal's scale: matrix products sum in another order with
        # another BLAS thread count (the recording path uses one), near-zero samples differ.
        scale = float(np.max(np.abs(expected["deflection_m"])))
        assert_allclose(got, expected["deflection_m"], rtol=1e-12, atol=1e-12 * scale)
    assert "microforce.estimate" in read_metadata(target)


def test_a_recording_whose_every_adc_frame_is_rejected_is_an_error(tmp_path: Path) -> None:
    front = FrontEnd(FrontEndConfig(seed=1))
    source = tmp_path / "in.mcap"
    with SessionWriter(source) as writer:
        for _ in range(3):
            frame = clipped(front.next_frames()[0])
            writer.write_frame(
                keys.stream_key("s1", "adc"), encode_frame(frame), log_time_ns=1, frame=frame
            )
    with pytest.raises(RecordingError, match="every adc frame was rejected"):
        reestimate(source, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


def test_a_run_longer_than_the_smoothing_window_is_smoothed_window_by_window(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With a window of 0.2 s (and the default 0.5 s margins), a 1.5 s run is smoothed
    window by window, each over its margins: within 1e-4 σ of the whole run smoothed at once,
    which would hold the whole run in memory. (With 0.02 s margins the filter had not
    forgotten its start at the next window: errors of 100 σ there.)"""
    from microforce.estimate import recording

    monkeypatch.setattr(recording, "SMOOTH_WINDOW_SECS", 0.2)
    front = FrontEnd(FrontEndConfig(voltage=parse_profile("prbs:5"), seed=9))
    adc = [front.next_frames()[0] for _ in range(150)]
    source, target = tmp_path / "in.mcap", tmp_path / "out.mcap"
    with SessionWriter(source) as writer:
        for frame in adc:
            writer.write_frame(
                keys.stream_key("s1", "adc"), encode_frame(frame), log_time_ns=frame.t0_ns,
                frame=frame,
            )  # fmt: skip
    summary = reestimate(source, target, mode="deflection", smoother=True)
    assert summary.sensors["s1"]["runs"] == 1
    out = [m.frame() for m in read_messages(target) if m.key.endswith("/deflection")]
    assert [f.seq for f in out] == [f.seq for f in adc]
    got = np.concatenate([f.channels["deflection_m"] for f in out])
    u = np.concatenate([f.channels["v_in_v"] for f in adc])
    v = np.concatenate([f.channels["v_out_v"] for f in adc])
    whole = estimate_arrays(paper_model(), u, v, mode="deflection", smoother=True)
    sigma = whole["sigma_m"]
    assert np.max(np.abs(got - whole["deflection_m"]) / sigma) < 1e-4  # far below its σ
