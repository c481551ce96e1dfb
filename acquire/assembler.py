"""Frames from a real front end's samples: the pure core shared by the file and serial sources.

A source reads *chunks*: runs of consecutive samples, each chunk with the index of its first
sample on the source's own timeline (a board's sample counter, a file's row number). The
`FrameAssembler` cuts them into adc frames of ``frame_samples`` samples, stamps each with
``t0_ns`` from a clock, and turns every discontinuity into something a consumer can see:

- **A gap** (the index jumps forward by g samples: a board's overrun, a CRC-rejected packet,
  an unparsable line): the frame in progress is published short (it ends at the last sample
  before the gap), the missing samples are counted exactly (``lost_samples``), and the next
  frame's ``seq`` skips ``ceil(g / frame_samples)`` numbers, the frames the missing samples
  would have filled, so every consumer counts a gap; its ``t0_ns`` is its first sample's true
  time, so nothing after the gap is mistimed.
- **A restart** (the index goes back, e.g. a board reset, or jumps further than the host clock
  allows): the timeline is re-anchored (see `DisciplinedClock`), and ``seq`` skips at least
  one number.

Nothing here touches a clock, a file or a port: time comes in as arguments.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from microforce.acquire.channels import Scaling
from microforce.bus.frame import FLAG_CLIPPED, Frame

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class Chunk:
    """Consecutive raw samples; sample i is number ``index + i`` on the source's timeline.

    ``rail`` marks samples that sat on an ADC rail, where the source knows its range (None:
    it does not know, or none did).
    """

    index: int
    v_in: FloatArray
    v_out: FloatArray
    rail: BoolArray | None = None

    def __post_init__(self) -> None:
        if self.v_in.shape != self.v_out.shape or self.v_in.ndim != 1:
            raise ValueError("chunk: v_in and v_out must be 1-D arrays of one length")

    @property
    def n_samples(self) -> int:
        return int(self.v_in.shape[0])

    @property
    def end(self) -> int:
        """The index after the last sample."""
        return self.index + self.n_samples


class Clock(Protocol):
    """Maps sample indices of the current run to acquisition times."""

    def t0_ns(self, index: int) -> int | None:
        """The time of sample `index`, or None while the clock is not anchored yet."""

    def start(self, index: int, arrival_ns: int | None) -> None:
        """A run begins at sample `index` (the first, or after a restart)."""

    def observe(self, last_index: int, arrival_ns: int | None) -> None:
        """Samples up to `last_index` have been read at host time `arrival_ns`."""

    def gap_is_plausible(self, last_index: int, arrival_ns: int | None) -> bool:
        """Whether a jump to `last_index` read at `arrival_ns` fits the host clock."""

    def samples_since(self, next_index: int, arrival_ns: int | None) -> int:
        """Samples the host clock says were taken after `next_index - 1` (for a restart)."""

    def settle_now(self) -> None:
        """Fix the anchor now from what has been seen (a run ends before it settled)."""

    def info(self) -> dict[str, object]:
        """Figures for the status message."""


@dataclass
class FixedClock:
    """A file's clock: sample k of the timeline is at ``start_ns + k * period_ns``.

    (The shell sets ``start_ns`` to the host's wall time when publishing begins, as the
    simulator does.)
    """

    period_ns: int
    start_ns: int = 0

    def t0_ns(self, index: int) -> int | None:
        return self.start_ns + index * self.period_ns

    def start(self, index: int, arrival_ns: int | None) -> None:
        pass

    def observe(self, last_index: int, arrival_ns: int | None) -> None:
        pass

    def gap_is_plausible(self, last_index: int, arrival_ns: int | None) -> bool:
        return True

    def samples_since(self, next_index: int, arrival_ns: int | None) -> int:
        return 0

    def settle_now(self) -> None:
        pass

    def info(self) -> dict[str, object]:
        return {}


SETTLE_NS = 250_000_000
"""How long a serial run's first arrivals are watched before its anchor is fixed."""
WINDOW_NS = 10_000_000_000
"""The window over which the lower envelope of late residuals must stay beyond the tolerance
before the origin moves (long: a crystal's drift is slow, a loaded host's delays are not)."""
SUBWINDOW_NS = WINDOW_NS // 10
"""The envelope is kept as the minimum of each second of the window (a rolling window)."""
LATE_LIMIT_NS = 2_000_000_000
"""A jump whose samples would have been read more than this late is a restart, not a gap."""


@dataclass
class DisciplinedClock:
    """A serial board's clock: the sample counter sets the spacing, the host clock the origin.

    Sample i of a run that began at index i0 is stamped ``origin + (i - i0) * period_ns``:
    consecutive frames are exactly one period apart whatever the scheduling (no jitter, no
    drift against the board's sample clock). The origin is the lower envelope of the host's
    arrival times: a read at host time a that ends with sample i proves ``origin <= a - (i -
    i0) * period``, so the origin is the minimum of that bound over the first ``SETTLE_NS`` of
    a run (frames wait until then). The stamps are therefore late by the link's smallest
    latency, never early.

    Afterwards the residual ``r = a - stamp(i)`` of every read is watched: a read that arrived
    more than ``tolerance_ns`` before its stamp (r < -tolerance: impossible unless the origin
    is late), or a whole ``WINDOW_NS`` in which every read was more than ``tolerance_ns``
    late (the board's crystal runs slow against the host's, or the host's clock was
    stepped), re-anchors the origin by that residual: a *clock step*, counted, after which
    the frames' t0 jumps by the step while their seq goes on (the estimator restarts its
    filter on it).
    """

    period_ns: int
    tolerance_ns: int = 5_000_000
    origin_ns: int | None = None
    run_index: int = 0
    steps: int = 0
    _settle_until_ns: int | None = None
    _window_start_ns: int | None = None
    _window_min_ns: int | None = None
    _minima_ns: deque[int] = field(default_factory=lambda: deque(maxlen=WINDOW_NS // SUBWINDOW_NS))
    _residuals_ns: deque[int] = field(default_factory=lambda: deque(maxlen=4096))
    _first_origin_ns: int | None = None
    _stepped_ns: int = 0

    def t0_ns(self, index: int) -> int | None:
        if self.origin_ns is None or self._settle_until_ns is not None:
            return None
        return self.origin_ns + (index - self.run_index) * self.period_ns

    def start(self, index: int, arrival_ns: int | None) -> None:
        self.run_index = index
        self.origin_ns = None
        self._settle_until_ns = None
        self._window_start_ns = None
        self._window_min_ns = None
        self._minima_ns.clear()

    def _bound(self, last_index: int, arrival_ns: int) -> int:
        return arrival_ns - (last_index - self.run_index) * self.period_ns

    def observe(self, last_index: int, arrival_ns: int | None) -> None:
        if arrival_ns is None:
            return
        bound = self._bound(last_index, arrival_ns)
        if self.origin_ns is None:
            self.origin_ns = bound
            self._settle_until_ns = arrival_ns + SETTLE_NS
            return
        if self._settle_until_ns is not None:
            self.origin_ns = min(self.origin_ns, bound)
            if arrival_ns >= self._settle_until_ns:
                self._settle_until_ns = None
                if self._first_origin_ns is None:
                    self._first_origin_ns = self.origin_ns
                self._window_start_ns = arrival_ns
            return
        residual = bound - self.origin_ns
        self._residuals_ns.append(residual)
        if residual < -self.tolerance_ns:
            self._step(residual)
            return
        if self._window_start_ns is None or self._window_min_ns is None:
            self._window_start_ns, self._window_min_ns = arrival_ns, residual
        else:
            self._window_min_ns = min(self._window_min_ns, residual)
        if arrival_ns - self._window_start_ns >= SUBWINDOW_NS:
            latest = self._window_min_ns
            self._minima_ns.append(latest)
            self._window_start_ns, self._window_min_ns = arrival_ns, None
            full = len(self._minima_ns) == self._minima_ns.maxlen
            if full and min(self._minima_ns) > self.tolerance_ns:
                self._step(latest)  # late for a whole window: move to the current lateness

    def _step(self, residual_ns: int) -> None:
        assert self.origin_ns is not None
        self.origin_ns += residual_ns
        self._stepped_ns += residual_ns
        self.steps += 1
        self._window_start_ns, self._window_min_ns = None, None
        self._minima_ns.clear()

    def gap_is_plausible(self, last_index: int, arrival_ns: int | None) -> bool:
        if arrival_ns is None or self.origin_ns is None:
            return True
        residual = self._bound(last_index, arrival_ns) - self.origin_ns
        return -self.tolerance_ns <= residual <= LATE_LIMIT_NS

    def settle_now(self) -> None:
        if self.origin_ns is not None and self._settle_until_ns is not None:
            self._settle_until_ns = None
            if self._first_origin_ns is None:
                self._first_origin_ns = self.origin_ns

    def samples_since(self, next_index: int, arrival_ns: int | None) -> int:
        stamp = self.t0_ns(next_index)
        if stamp is None or arrival_ns is None:
            return 0
        return max(0, (arrival_ns - stamp) // self.period_ns)

    def info(self) -> dict[str, object]:
        residuals = np.asarray(self._residuals_ns, dtype=np.float64)
        out: dict[str, object] = {
            "clock_steps": self.steps,
            "clock_stepped_us": round(self._stepped_ns / 1e3, 3),
            "clock_anchored": self.t0_ns(self.run_index) is not None,
        }
        if residuals.size:
            out.update(
                clock_residual_min_us=round(float(residuals.min()) / 1e3, 3),
                clock_residual_p50_us=round(float(np.percentile(residuals, 50)) / 1e3, 3),
                clock_residual_p99_us=round(float(np.percentile(residuals, 99)) / 1e3, 3),
            )
        return out


@dataclass
class _Pending:
    """Samples of the frame being filled."""

    index: int | None = None
    v_in: list[FloatArray] = field(default_factory=list)
    v_out: list[FloatArray] = field(default_factory=list)
    rail: bool = False
    n: int = 0


class FrameAssembler:
    """Chunks in, adc frames out (see the module docstring for gaps and restarts)."""

    def __init__(
        self,
        *,
        sensor: str,
        frame_samples: int,
        period_ns: int,
        scaling: Scaling,
        clock: Clock,
    ) -> None:
        self.sensor = sensor
        self.frame_samples = frame_samples
        self.period_ns = period_ns
        self.scaling = scaling
        self.clock = clock
        self.seq = 0
        self.next_index: int | None = None
        self.samples = 0
        self.lost_samples = 0
        self.gaps = 0
        self.restarts = 0
        self.clipped_frames = 0
        self._broken = False
        self._pending = _Pending()
        # Complete frames waiting for the clock to anchor: (seq, index, v_in, v_out, rail).
        self._held: deque[tuple[int, int, FloatArray, FloatArray, bool]] = deque()

    # --- input ------------------------------------------------------------------------------
    def push(self, chunks: list[Chunk], arrival_ns: int | None = None) -> list[Frame]:
        """Take the chunks of one read (all read by host time `arrival_ns`, if known)."""
        out: list[Frame] = []
        last_index: int | None = None
        for chunk in chunks:
            if chunk.n_samples == 0:
                continue
            self._continuity(chunk, arrival_ns, out)
            self._append(chunk, out)
            last_index = chunk.end - 1
        if last_index is not None:
            self.clock.observe(last_index, arrival_ns)
        out.extend(self._release())
        return out

    def break_run(self) -> None:
        """The next chunk starts a new run whatever its index (a reopened port whose
        protocol has no counter)."""
        self._broken = self.next_index is not None

    def flush(self) -> list[Frame]:
        """Publish the frame in progress, short (at a stop, a gap or a lost port)."""
        out: list[Frame] = []
        self._close_pending(out)
        self.clock.settle_now()
        out.extend(self._release())
        return out

    # --- internals --------------------------------------------------------------------------
    def _continuity(self, chunk: Chunk, arrival_ns: int | None, out: list[Frame]) -> None:
        expected = self.next_index
        if expected is None:
            self.clock.start(chunk.index, arrival_ns)
            return
        broken, self._broken = self._broken, False
        if chunk.index == expected and not broken:
            return
        if (
            not broken
            and chunk.index > expected
            and self.clock.gap_is_plausible(chunk.end - 1, arrival_ns)
        ):
            missing = chunk.index - expected
            self._close_pending(out)
            self.lost_samples += missing
            self.gaps += 1
            self.seq += math.ceil(missing / self.frame_samples)
            return
        # A restart: the index went back, or jumped further than the host clock allows.
        self._close_pending(out)
        self.clock.settle_now()
        out.extend(self._release())
        since = self.clock.samples_since(expected, arrival_ns)
        self.restarts += 1
        self.seq += max(1, math.ceil(since / self.frame_samples))
        self.clock.start(chunk.index, arrival_ns)

    def _append(self, chunk: Chunk, out: list[Frame]) -> None:
        rail = chunk.rail
        position = 0
        n = chunk.n_samples
        while position < n:
            pending = self._pending  # a new one after each frame closes
            if pending.index is None:
                pending.index = chunk.index + position
            take = min(n - position, self.frame_samples - pending.n)
            part = slice(position, position + take)
            pending.v_in.append(chunk.v_in[part])
            pending.v_out.append(chunk.v_out[part])
            if rail is not None and bool(rail[part].any()):
                pending.rail = True
            pending.n += take
            position += take
            if pending.n == self.frame_samples:
                self._close_pending(out)
        self.samples += n
        self.next_index = chunk.end

    def _close_pending(self, out: list[Frame]) -> None:
        pending = self._pending
        if pending.index is None or pending.n == 0:
            self._pending = _Pending()
            return
        v_in = np.concatenate(pending.v_in) if len(pending.v_in) > 1 else pending.v_in[0]
        v_out = np.concatenate(pending.v_out) if len(pending.v_out) > 1 else pending.v_out[0]
        self._held.append((self.seq, pending.index, v_in, v_out, pending.rail))
        self.seq += 1
        self._pending = _Pending()
        out.extend(self._release())

    def _release(self) -> list[Frame]:
        """Stamp and return the held frames, once the clock can stamp them."""
        out: list[Frame] = []
        while self._held:
            seq, index, v_in, v_out, rail = self._held[0]
            t0 = self.clock.t0_ns(index)
            if t0 is None:
                break
            self._held.popleft()
            if rail:
                self.clipped_frames += 1
            out.append(
                Frame(
                    sensor=self.sensor,
                    seq=seq,
                    t0_ns=t0,
                    period_ns=self.period_ns,
                    channels={
                        "v_in_v": self.scaling.v_in(v_in),
                        "v_out_v": self.scaling.v_out(v_out),
                    },
                    flags=FLAG_CLIPPED if rail else 0,
                )
            )
        return out

    def info(self) -> dict[str, object]:
        return {
            "samples_read": self.samples,
            "lost_samples": self.lost_samples,
            "sample_gaps": self.gaps,
            "restarts": self.restarts,
            "clipped_frames": self.clipped_frames,
            **self.clock.info(),
        }
