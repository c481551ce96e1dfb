"""Frames that arrived together and are filtered in one pass give the derived frames of frame
by frame filtering: same seqs and times, same values; a gap still restarts the filter there."""

from __future__ import annotations

import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.intake import Accepted
from microforce.bus.model import paper_model
from microforce.bus.status import StatusBoard
from microforce.estimate import batch
from microforce.estimate.core import new_estimator

pytestmark = pytest.mark.unit


def adc_payloads(n_frames: int, frame_samples: int = 5) -> list[bytes]:
    config = FrontEndConfig(voltage=parse_profile("step:15@0.01"),
                            force=parse_profile("step:1e-3@0.02"), seed=4,
                            frame_samples=frame_samples)  # fmt: skip
    return [encode_frame(adc) for adc, _ in FrontEnd(config, start_ns=10**18).next_block(n_frames)]


def estimate(payloads: list[bytes], group: int) -> list[tuple[Frame, Frame]]:
    """Every payload through an intake, then filtered `group` frames per pass."""
    est = new_estimator("s1", paper_model(), "force", force_model="random-walk")
    intake = est.intake(StatusBoard("estimate").sensor("s1").stream("adc", "in"))
    out = []
    accepted = [a for a in (intake.accept(p) for p in payloads) if a is not None]
    for start in range(0, len(accepted), group):
        for run in batch.runs(accepted[start : start + group]):
            (result,) = est.process(batch.merged(run)).estimates
            assert result.force is not None
            out += list(zip(batch.split(result.deflection, run), batch.split(result.force, run),
                            strict=True))  # fmt: skip
    return out


@pytest.mark.parametrize("group", [3, 10, 64])
def test_a_pass_over_frames_that_arrived_together_equals_frame_by_frame(group: int) -> None:
    # 2000 frames of 5 samples: through the start-up (time-varying gains) into steady state.
    payloads = adc_payloads(2000)
    one_by_one = estimate(payloads, 1)
    together = estimate(payloads, group)
    assert len(together) == len(one_by_one) == 2000
    for (d1, f1), (d2, f2) in zip(one_by_one, together, strict=True):
        assert (d2.seq, d2.t0_ns, d2.period_ns, d2.n_samples) == (d1.seq, d1.t0_ns,
                                                                  d1.period_ns, 5)  # fmt: skip
        assert (f2.seq, f2.t0_ns) == (f1.seq, f1.t0_ns)
        for name in ("deflection_m", "sigma_m"):
            assert_allclose(d2.channels[name], d1.channels[name], rtol=1e-9, atol=1e-18)
        for name in ("force_n", "sigma_n"):
            assert_allclose(f2.channels[name], f1.channels[name], rtol=1e-9, atol=1e-15)


def test_a_gap_cuts_a_run_so_the_filter_restarts_where_it_would_have() -> None:
    payloads = adc_payloads(12)
    est = new_estimator("s1", paper_model(), "force", force_model="random-walk")
    intake = est.intake(StatusBoard("estimate").sensor("s1").stream("adc", "in"))
    kept = [intake.accept(p) for i, p in enumerate(payloads) if i not in (4, 5)]
    accepted = [a for a in kept if a is not None]
    cut = batch.runs(accepted)
    assert [[a.frame.seq for a in run] for run in cut] == [[0, 1, 2, 3], [6, 7, 8, 9, 10, 11]]
    assert isinstance(batch.merged(cut[1]), Accepted)
    assert batch.merged(cut[1]).frame.n_samples == 30 and batch.merged(cut[1]).frame.seq == 6
    long_runs = batch.runs(accepted, max_samples=10)
    assert all(sum(a.frame.n_samples for a in run) <= 10 for run in long_runs)
