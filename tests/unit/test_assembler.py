"""Frames from real front ends' samples: contiguous on the clock, every discontinuity seen."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from microforce.acquire.assembler import (
    Chunk,
    DisciplinedClock,
    FixedClock,
    FrameAssembler,
)
from microforce.acquire.channels import Scaling
from microforce.bus.frame import FLAG_CLIPPED, Frame
from microforce.bus.intake import Intake, Link
from microforce.bus.status import StatusBoard

pytestmark = pytest.mark.unit
P = 40_000
N = 250
START_NS = 1_700_000_000_000_000_000


def assembler(
    clock: FixedClock | DisciplinedClock | None = None, **scaling: float
) -> FrameAssembler:
    return FrameAssembler(
        sensor="s1",
        frame_samples=N,
        period_ns=P,
        scaling=Scaling(**scaling),
        clock=clock or FixedClock(P, START_NS),
    )


def chunk(index: int, n: int, rail: np.ndarray | None = None) -> Chunk:
    values = np.arange(index, index + n, dtype=np.float64)
    return Chunk(index, values, -values, rail)


def test_chunks_of_any_size_become_contiguous_frames_of_the_model_period() -> None:
    """Cut at random sizes, the samples come out as 250-sample frames, seq and t0 contiguous."""
    rng = np.random.default_rng(4)
    sizes = rng.integers(1, 700, 200)
    asm, frames, index = assembler(), [], 0
    for size in sizes:
        frames += asm.push([chunk(index, int(size))])
        index += int(size)
    frames += asm.flush()
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert all(f.n_samples == N for f in frames[:-1])
    t0 = np.array([f.t0_ns for f in frames])
    assert_array_equal(np.diff(t0), N * P)
    assert t0[0] == START_NS
    assert_array_equal(np.concatenate([f.channels["v_in_v"] for f in frames]), np.arange(index))
    assert asm.lost_samples == 0 and asm.gaps == 0


def test_a_gap_of_37_samples_is_counted_exactly_and_the_seq_skips() -> None:
    """The frame before the gap is published short, the next one starts at its own sample's
    time, one seq later than contiguous, and exactly 37 samples are counted lost."""
    asm = assembler()
    frames = asm.push([chunk(0, 400)])
    frames += asm.push([chunk(437, 600)])
    frames += asm.flush()
    assert [(f.seq, f.n_samples) for f in frames] == [
        (0, 250),
        (1, 150),
        (3, 250),
        (4, 250),
        (5, 100),
    ]
    assert frames[2].t0_ns == START_NS + 437 * P
    assert asm.lost_samples == 37 and asm.gaps == 1 and asm.restarts == 0


def test_a_long_gap_skips_the_frames_it_would_have_filled() -> None:
    asm = assembler()
    frames = asm.push([chunk(0, 250), chunk(850, 250)])
    assert [f.seq for f in frames] == [0, 4]  # 600 missing samples: ceil(600 / 250) = 3 frames
    assert asm.lost_samples == 600


def test_rails_flag_the_frame_and_scaling_gives_volts() -> None:
    rail = np.zeros(500, dtype=bool)
    rail[300] = True
    asm = assembler(v_in_scale=2.0, v_in_offset_v=1.0, v_out_scale=0.5)
    frames = asm.push([chunk(0, 500, rail)])
    assert [f.flags for f in frames] == [0, FLAG_CLIPPED]
    assert_array_equal(frames[0].channels["v_in_v"], 2.0 * np.arange(250) + 1.0)
    assert_array_equal(frames[0].channels["v_out_v"], -0.5 * np.arange(250))
    assert asm.clipped_frames == 1


def serial_frames(
    asm: FrameAssembler,
    *,
    n_samples: int,
    read_samples: int,
    origin_ns: int,
    rng: np.random.Generator,
    latency_ns: int = 200_000,
    jitter_ns: int = 3_000_000,
    board_period_ns: float = P,
    skip: tuple[int, int] | None = None,
    start: int = 0,
) -> list[Frame]:
    """Reads of `read_samples` arriving after their last sample was taken (on the board's
    clock), late by the latency plus a random jitter."""
    frames: list[Frame] = []
    for first in range(start, n_samples, read_samples):
        last = min(first + read_samples, n_samples) - 1
        arrival = round(
            origin_ns + last * board_period_ns + latency_ns + rng.exponential(jitter_ns / 5)
        )
        index = np.arange(first, last + 1)
        if skip is not None:
            index = index[(index < skip[0]) | (index >= skip[0] + skip[1])]
        if index.size == 0:
            continue
        frames += asm.push([chunk(int(index[0]), int(index.size))], arrival)
    return frames


def test_the_disciplined_clock_stamps_on_the_counter_late_by_the_least_latency() -> None:
    """With 3 ms of arrival jitter, every frame is stamped exactly on the board's sample
    grid, offset from the true time only by the link's smallest latency, and frames wait
    for the anchor to settle."""
    rng = np.random.default_rng(5)
    clock = DisciplinedClock(P)
    asm = assembler(clock)
    assert asm.push([chunk(0, 300)], START_NS + 299 * P + 300_000) == []  # held: not anchored
    frames = serial_frames(
        asm, n_samples=250_000, read_samples=100, origin_ns=START_NS, rng=rng, start=300
    )
    frames += asm.flush()
    t0 = np.array([f.t0_ns for f in frames])
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert_array_equal(np.diff(t0), N * P)  # no jitter, no drift: exactly the counter
    error_ns = t0[0] - START_NS
    assert 200_000 <= error_ns < 400_000  # late by the least latency seen while settling
    assert clock.steps == 0
    info = clock.info()
    assert float(str(info["clock_residual_p99_us"])) > 1000  # what arrival stamps would jitter


def test_a_fast_board_clock_is_re_anchored_in_bounded_steps() -> None:
    """A crystal 500 ppm fast drifts 2.5 ms in 5 s: the clock steps by less than the
    tolerance whenever the stamps fall behind, so the t0 error stays bounded."""
    rng = np.random.default_rng(6)
    clock = DisciplinedClock(P, tolerance_ns=1_000_000)
    asm = assembler(clock)
    frames = serial_frames(
        asm,
        n_samples=500_000,
        read_samples=250,
        origin_ns=START_NS,
        rng=rng,
        jitter_ns=200_000,
        board_period_ns=P * (1 - 500e-6),
    )
    assert clock.steps >= 5
    t0 = np.array([f.t0_ns for f in frames])
    index = np.arange(len(frames)) * N
    true = START_NS + index * P * (1 - 500e-6)
    assert np.max(np.abs(t0 - true)) < 2_000_000  # within twice the tolerance


def test_a_counter_jump_on_a_serial_board_is_an_exact_gap() -> None:
    rng = np.random.default_rng(7)
    asm = assembler(DisciplinedClock(P))
    frames = serial_frames(
        asm, n_samples=50_000, read_samples=25, origin_ns=START_NS, rng=rng, skip=(20_000, 37)
    )
    assert asm.lost_samples == 37 and asm.gaps == 1 and asm.restarts == 0
    after = next(f for f in frames if f.t0_ns - frames[0].t0_ns >= 20_037 * P)
    assert after.t0_ns - frames[0].t0_ns == 20_037 * P


def test_a_board_reset_restarts_the_run_with_a_new_anchor() -> None:
    """The counter goes back to 0 after 1 s of silence: a restart, the seq skips the frames
    the host clock says were lost, and the new run is stamped from its own arrivals."""
    rng = np.random.default_rng(8)
    clock = DisciplinedClock(P)
    asm = assembler(clock)
    before = serial_frames(asm, n_samples=25_000, read_samples=25, origin_ns=START_NS, rng=rng)
    before += asm.flush()
    resume_ns = START_NS + 2 * 10**9
    after = serial_frames(asm, n_samples=25_000, read_samples=25, origin_ns=resume_ns, rng=rng)
    after += asm.flush()
    assert asm.restarts == 1
    # 1 s of silence plus the first read's 24 samples and jitter: 100 or 101 frames skipped.
    assert 100 <= after[0].seq - before[-1].seq - 1 <= 101
    assert 0 <= after[0].t0_ns - resume_ns < 1_000_000


def test_a_break_without_a_counter_restarts_the_run() -> None:
    """A reopened line-protocol port starts its indices again at 0: a restart, and no sample
    is counted lost (without a counter nobody can tell how many were)."""
    asm = assembler(DisciplinedClock(P))
    asm.push([chunk(0, 5000)], START_NS + 5000 * P)
    asm.break_run()
    asm.push([chunk(0, 250)], START_NS + 6000 * P)
    assert asm.restarts == 1 and asm.lost_samples == 0


def test_a_slow_board_clock_is_re_anchored_after_a_late_window() -> None:
    """A crystal 500 ppm slow: the stamps run ahead of the arrivals; the origin moves only
    after a whole window of reads beyond the tolerance, so the error stays within the
    tolerance plus one window's drift (1 ms + 10 s × 500 ppm)."""
    rng = np.random.default_rng(9)
    clock = DisciplinedClock(P, tolerance_ns=1_000_000)
    asm = assembler(clock)
    frames = serial_frames(
        asm,
        n_samples=1_000_000,
        read_samples=250,
        origin_ns=START_NS,
        rng=rng,
        jitter_ns=200_000,
        board_period_ns=P * (1 + 500e-6),
    )
    assert clock.steps >= 2
    t0 = np.array([f.t0_ns for f in frames])
    true = START_NS + np.arange(len(frames)) * N * P * (1 + 500e-6)
    assert np.max(np.abs(t0 - true)) < 1_000_000 + 10 * 500e-6 * 1e9 + 1_500_000  # + 1 s, jitter


@pytest.mark.parametrize("missing", [37, 600, 250])
def test_every_consumer_counts_a_real_sources_gap_exactly(missing: int) -> None:
    """Through the consumers' intake (bus.intake), the short frame before a gap and the seq
    skip after it make one gap of exactly the missing samples, not a clock step."""
    asm = assembler()
    v = np.zeros(400)
    frames = asm.push([Chunk(0, v, v)]) + asm.push([Chunk(400 + missing, v, v)]) + asm.flush()
    stats = StatusBoard("test").sensor("s1").stream("adc", "in")
    take = Intake(stats, sensor="s1")
    continuity = []
    for frame in frames:
        accepted = take.accept_frame(frame)
        assert accepted is not None
        continuity.append((accepted.continuity.link, accepted.continuity.missing_samples))
    assert continuity.count((Link.GAP, missing)) == 1
    assert all(link in (Link.FIRST, Link.NEXT, Link.GAP) for link, _ in continuity)
    assert stats.gaps == 1 and stats.clock_steps == 0
