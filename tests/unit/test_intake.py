"""Taking frames in (microforce.bus.intake): one set of reject reasons, one continuity rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from microforce.bus.frame import FLAG_CLIPPED, Frame, encode_frame
from microforce.bus.intake import REASONS, Intake, Link
from microforce.bus.status import StatusBoard
from microforce.bus.window import Window

pytestmark = pytest.mark.unit

N = 250
PERIOD_NS = 40_000
T0_NS = 1_700_000_000_000_000_000


def adc(seq: int, *, t0_ns: int | None = None, sensor: str = "s1", n: int = N) -> Frame:
    start = T0_NS + seq * N * PERIOD_NS if t0_ns is None else t0_ns
    return Frame(
        sensor=sensor,
        seq=seq,
        t0_ns=start,
        period_ns=PERIOD_NS,
        channels={"v_in_v": np.zeros(n), "v_out_v": np.full(n, 0.1)},
    )


def intake(**checks: object) -> Intake:
    stats = StatusBoard("test").sensor("s1").stream("adc", "in")
    return Intake(stats, sensor="s1", require=("v_in_v", "v_out_v"), **checks)  # type: ignore[arg-type]


def links(take: Intake, frames: list[Frame]) -> list[tuple[str, int]]:
    out = []
    for frame in frames:
        accepted = take.accept(encode_frame(frame))
        out.append(
            ("rejected", 0)
            if accepted is None
            else (accepted.continuity.link.value, accepted.continuity.missing_samples)
        )
    return out


def test_consecutive_frames_follow_each_other() -> None:
    take = intake()
    assert links(take, [adc(0), adc(1), adc(2)]) == [("first", 0), ("next", 0), ("next", 0)]
    assert take.stats.frames == 3 and take.stats.gaps == 0


def test_t0_jitter_below_half_a_frame_is_no_discontinuity() -> None:
    """Each t0 is judged against where the previous frame ended: jitter of up to a quarter
    frame either way keeps every step below half a frame."""
    take = intake()
    quarter = N * PERIOD_NS // 4
    frames = [
        adc(0),
        adc(1, t0_ns=adc(1).t0_ns + quarter),
        adc(2, t0_ns=adc(2).t0_ns - quarter + 1),
    ]
    assert links(take, frames) == [("first", 0), ("next", 0), ("next", 0)]
    assert take.stats.clock_steps == 0


def test_t0_off_by_half_a_frame_is_a_clock_step() -> None:
    take = intake()
    frames = [adc(0), adc(1, t0_ns=adc(1).t0_ns + N * PERIOD_NS // 2)]
    assert links(take, frames)[1][0] == "clock"
    assert take.stats.clock_steps == 1


def test_a_seq_gap_counts_the_lost_samples() -> None:
    take = intake()
    assert links(take, [adc(0), adc(1), adc(5)]) == [("first", 0), ("next", 0), ("gap", 3 * N)]
    assert (take.stats.gaps, take.stats.lost_frames) == (1, 3)


def test_rejected_frames_are_missing_samples_but_not_lost_frames() -> None:
    take = intake(reject_clipped=True)
    clipped = dataclasses.replace(adc(1), flags=FLAG_CLIPPED)
    assert links(take, [adc(0), clipped, adc(2)]) == [("first", 0), ("rejected", 0), ("gap", N)]
    assert take.stats.lost_frames == 0
    assert take.stats.rejected_reasons == {"clipped": 1}


def test_a_seq_going_back_restarts_the_stream() -> None:
    take = intake()
    assert links(take, [adc(5), adc(6), adc(0)])[2] == ("back", 0)
    assert take.stats.out_of_order == 1


def test_restart_makes_the_next_frame_first_without_counting_anything() -> None:
    take = intake()
    links(take, [adc(5), adc(6)])
    take.restart()
    assert links(take, [adc(0)]) == [("first", 0)]
    assert take.stats.out_of_order == 0


@pytest.mark.parametrize(
    ("frame_or_payload", "reason"),
    [
        (b"not a frame", "malformed"),
        (adc(0, sensor="s2"), "sensor"),
        (adc(0, t0_ns=-1), "time"),
        (adc(0, t0_ns=(1 << 63) - 1000), "time"),
        (Frame("s1", 0, T0_NS, PERIOD_NS, {"v_out_v": np.zeros(3)}), "channels"),
        (dataclasses.replace(adc(0), period_ns=PERIOD_NS + 1), "period"),
        (
            Frame("s1", 0, T0_NS, PERIOD_NS, {"v_in_v": [0.0, np.nan], "v_out_v": [0, 0]}),
            "non_finite",
        ),
    ],
)
def test_each_defect_is_rejected_under_its_reason(
    frame_or_payload: Frame | bytes, reason: str
) -> None:
    take = intake(period_ns=PERIOD_NS, require_finite=True)
    payload = (
        frame_or_payload if isinstance(frame_or_payload, bytes) else encode_frame(frame_or_payload)
    )
    assert take.accept(payload) is None
    assert take.stats.rejected_reasons == {reason: 1}
    assert reason in REASONS
    assert take.stats.frames == 0


def test_accepted_frames_are_counted_once() -> None:
    take = intake()
    links(take, [adc(0), adc(1)])
    assert (take.stats.frames, take.stats.samples) == (2, 2 * N)
    assert Link.NEXT.value == "next"


def test_a_window_keeps_only_the_latest_values() -> None:
    window = Window(size=4)
    assert window.percentile(50) is None
    for value in (100.0, 1.0, 2.0, 3.0, 4.0):
        window.add(value)
    np.testing.assert_allclose(window.values(), [1.0, 2.0, 3.0, 4.0])
    assert window.percentile(100) == 4.0
    assert window.maximum == 100.0  # the maximum is over the whole run
    assert window.summary(scale=1e3)["p50"] == 2500.0
