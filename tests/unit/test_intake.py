"""Taking frames in (microforce.bus.intake): one set of reject reasons, one continuity rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from microforce.bus.frame import FLAG_CLIPPED, Frame, FrameError, decode_frame, encode_frame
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


def mixed_payloads(seed: int, count: int = 3000) -> list[bytes]:
    """A seeded mix of next frames, gaps, repeats, clock jitter and steps, length changes,
    foreign sensors, garbage, bad times, clipped frames and NaN samples."""
    rng = np.random.default_rng(seed)
    payloads: list[bytes] = []
    seq, t0 = 0, T0_NS
    n = N
    for _ in range(count):
        event = rng.choice(
            14, p=[0.66, 0.04, 0.03, 0.04, 0.03, 0.03, 0.03, 0.02, 0.02, 0.02, 0.02, 0.02, 0.02,
                   0.02]
        )  # fmt: skip
        if event == 1:  # a gap
            lost = int(rng.integers(1, 4))
            seq, t0 = seq + lost, t0 + lost * n * PERIOD_NS
        elif event == 2:  # the publisher restarted
            seq = max(0, seq - int(rng.integers(1, 5)))
        elif event == 3:  # clock jitter below half a frame
            t0 += int(rng.integers(-n * PERIOD_NS // 3, n * PERIOD_NS // 3))
        elif event == 4:  # a clock step
            t0 += int(rng.choice([-1, 1])) * n * PERIOD_NS
        elif event == 5:  # the frame length changes
            n = int(rng.choice([N, N // 2, 2 * N]))
        frame = adc(seq, t0_ns=t0, n=n)
        payload = encode_frame(frame)
        if event == 6:
            payload = encode_frame(adc(seq, t0_ns=t0, n=n, sensor="s2"))
        elif event == 7:
            payload = payload[:-8]  # truncated: malformed
        elif event == 8:
            payload = encode_frame(dataclasses.replace(frame, t0_ns=-5))
        elif event == 9:
            payload = encode_frame(dataclasses.replace(frame, t0_ns=(1 << 63) - 1000))
        elif event == 10:
            payload = bytes(payload[:10]) + bytes(8) + bytes(payload[18:])  # seq 0 in place
        elif event == 12:
            payload = encode_frame(dataclasses.replace(frame, flags=FLAG_CLIPPED))
        elif event == 13:
            channels = dict(frame.channels)
            channels["v_out_v" if rng.random() < 0.5 else "v_in_v"] = np.full(n, np.nan)
            payload = encode_frame(dataclasses.replace(frame, channels=channels))
        payloads.append(payload)
        seq, t0 = seq + 1, t0 + n * PERIOD_NS
    return payloads


def test_accept_times_counts_and_places_every_frame_as_accept_header_does() -> None:
    """The recorder's short path (`accept_times`: the very next frame of an unchanged header
    judged from seq and t0 alone) accepts, rejects, counts and places a seeded mix of frames
    (`mixed_payloads`) exactly as `accept_header`, and returns the same (seq, t0, end)."""
    payloads = mixed_payloads(21)
    reference = Intake(StatusBoard("a").sensor("s1").stream("adc", "in"), sensor="s1")
    short = Intake(StatusBoard("b").sensor("s1").stream("adc", "in"), sensor="s1")
    accepted = 0
    for payload in payloads:
        expected = reference.accept_header(payload)
        got = short.accept_times(payload)
        if expected is None:
            assert got is None
            continue
        header = expected[0]
        assert got == (header.seq, header.t0_ns, header.t0_ns + header.duration_ns)
        assert vars(short.tracker) == vars(reference.tracker)
        accepted += 1
    assert 2000 < accepted < len(payloads)
    a, b = reference.stats.snapshot().to_dict(), short.stats.snapshot().to_dict()
    a.pop("rate_hz"), b.pop("rate_hz")
    assert a == b
    assert a["gaps"] > 0 and a["out_of_order"] > 0 and a["clock_steps"] > 0 and a["rejected"] > 0


@pytest.mark.parametrize("checks", [{}, {"reject_clipped": True, "require_finite": True}])
def test_accept_judges_counts_and_places_every_payload_as_a_decoded_frame_is(
    checks: dict[str, bool],
) -> None:
    """`accept`'s short path (a payload shaped like the last accepted one, judged on its
    flags, seq, t0 and samples) accepts, rejects, counts and places a seeded mix of payloads
    exactly as `accept_frame` does their decoded frames, with the same frames and
    continuity, whichever checks are on."""
    payloads = mixed_payloads(22)
    board = StatusBoard("test")
    reference = Intake(board.sensor("s1").stream("a", "in"), sensor="s1", period_ns=PERIOD_NS,
                       require=("v_out_v",), **checks)  # fmt: skip
    short = Intake(board.sensor("s1").stream("b", "in"), sensor="s1", period_ns=PERIOD_NS,
                   require=("v_out_v",), **checks)  # fmt: skip
    accepted = 0
    for payload in payloads:
        try:
            expected = reference.accept_frame(decode_frame(payload))
        except FrameError:
            expected = None
            reference.stats.reject("malformed", "")
        got = short.accept(payload)
        assert (got is None) == (expected is None)
        if got is None or expected is None:
            continue
        assert got.continuity == expected.continuity
        assert repr(got.frame) == repr(expected.frame)
        for name, values in expected.frame.channels.items():
            np.testing.assert_array_equal(got.frame.channels[name], values)
        assert vars(short.tracker) == vars(reference.tracker)
        accepted += 1
    assert 1500 < accepted < len(payloads)
    a, b = reference.stats.snapshot().to_dict(), short.stats.snapshot().to_dict()
    a.pop("rate_hz"), b.pop("rate_hz")
    assert a == b
    assert a["gaps"] > 0 and a["out_of_order"] > 0 and a["clock_steps"] > 0
    assert set(a["rejected_reasons"]) >= {"malformed", "sensor", "time"} | (
        {"clipped", "non_finite"} if checks else set()
    )


def test_repeats_last_says_whether_accept_takes_a_payload_on_its_short_path() -> None:
    """A payload repeats the last accepted one when only its flags, seq and t0 differ (what
    an offline reader checks before handing a recorded payload over undecoded); another
    length, sensor or channel layout, or nothing accepted yet, does not."""
    take = intake()
    first = encode_frame(adc(0))
    assert not take.repeats_last(first)
    assert take.accept(first) is not None
    assert take.repeats_last(encode_frame(adc(1)))
    assert take.repeats_last(encode_frame(dataclasses.replace(adc(7), flags=FLAG_CLIPPED)))
    assert not take.repeats_last(encode_frame(adc(1, n=N - 1)))
    assert not take.repeats_last(encode_frame(adc(1, sensor="s2")))
    other_layout = Frame(sensor="s1", seq=1, t0_ns=T0_NS + N * PERIOD_NS, period_ns=PERIOD_NS,
                         channels={"v_out_v": np.full(N, 0.1), "v_in_v": np.zeros(N)})  # fmt: skip
    assert not take.repeats_last(encode_frame(other_layout))
    assert not take.repeats_last(first[:-8])
