"""Taking a frame in: decode it, check it against its key, place it in its stream, count it.

Every consumer of frames (the estimator, the recorder, the visualiser, offline re-estimation,
identification) takes each payload through the `Intake` of its stream, so a frame is judged
the same way everywhere and every rejection is counted under one of the `REASONS`::

    intake = Intake(board.sensor("s1").stream("adc", "in"), sensor="s1", require=ADC_CHANNELS)
    accepted = intake.accept(payload)   # None: rejected, counted and logged
    if accepted is not None:
        accepted.frame, accepted.continuity.link, accepted.continuity.missing_samples

The continuity rule (`Continuity`), by seq first: a frame follows the last one when its seq
is the next and its t0 lies within half a frame of where the last one ended (a real front
end stamps frames with a measured clock, so t0 jitters; a discrepancy of half a frame or more
is a clock step, not jitter). A seq jump is a *gap*: its `missing_samples` counts the samples
lost on the wire (frames × the last frame's length; or, when that disagrees with t0 by half
a frame or more, what t0 says, if that fits the frames lost: a real front end publishes the
frame before a gap short and stamps the next one exactly) and those of frames rejected in
between, so a consumer can bridge a short gap or restart after a long one. A seq at or below
the last one means the publisher restarted (or a replay looped): the stream starts afresh.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import FrameError
from microforce.bus.frame import (
    FLAG_CLIPPED,
    VARYING,
    Frame,
    FrameHeader,
    HeaderDecoder,
    frame_of,
    repeats_header,
    trusted_frame,
)
from microforce.bus.status import StreamStats

log = logging.getLogger("microforce")

REASONS: dict[str, str] = {
    "malformed": "the payload is not a valid microforce frame",
    "sensor": "the frame's sensor is not the one its key names",
    "time": "t0 is negative, or the frame's last sample lies beyond int64 ns",
    "channels": "a channel this consumer needs is missing",
    "period": "the sample period is not the model's",
    "clipped": "FLAG_CLIPPED: a sample sat on an ADC rail (the values there are not the signal)",
    "non_finite": "a NaN or infinite sample",
}
"""Every reason a frame can be rejected for, as counted in status (``rejected_reasons``)."""

INT64_MAX = (1 << 63) - 1


class Timed(Protocol):
    """What the continuity rule reads of a frame (a `Frame` or a `FrameHeader`)."""

    @property
    def seq(self) -> int: ...
    @property
    def t0_ns(self) -> int: ...
    @property
    def period_ns(self) -> int: ...
    @property
    def n_samples(self) -> int: ...


class Link(Enum):
    """How a frame follows the last accepted frame of its stream."""

    FIRST = "first"
    """Nothing came before it (or the stream was restarted on purpose)."""
    NEXT = "next"
    """The very next frame: carry on."""
    GAP = "gap"
    """Frames were lost or rejected in between (`Continuity.missing_samples`)."""
    BACK = "back"
    """Its seq is at or below the last one: the publisher restarted, or a replay looped."""
    CLOCK = "clock"
    """Its seq is the next one, but its t0 is half a frame or more from where it should be."""


@dataclass(frozen=True)
class Continuity:
    """How a frame follows the last accepted one, and what is missing between them."""

    link: Link
    missing_frames: int = 0
    """Frames lost on the wire (seq jump) before this one."""
    missing_samples: int = 0
    """Samples between the last accepted frame's end and this one's start: lost ones plus
    those of rejected frames (0 unless `link` is GAP)."""
    t0_error_ns: int = 0
    """This frame's t0 minus where it was expected (clock jitter, when `link` is NEXT)."""

    @property
    def follows(self) -> bool:
        """Whether the state of a filter can be carried straight over to this frame."""
        return self.link is Link.NEXT


FIRST = Continuity(Link.FIRST)
NEXT = Continuity(Link.NEXT)
"""The very next frame, exactly where it was expected (most frames: one object for all)."""


@dataclass(frozen=True)
class Accepted:
    """A frame an `Intake` accepted, with how it follows the last one."""

    frame: Frame
    continuity: Continuity


class ContinuityTracker:
    """The continuity rule for one stream: `place` every accepted frame, `skip` every frame
    with a valid header that was rejected."""

    def __init__(self) -> None:
        self._last_seq: int | None = None  # of the last frame seen (accepted or skipped)
        self._end_ns = 0  # where the last accepted frame ended
        self._frame_samples = 0  # the last accepted frame's length
        self._longest = 0  # the longest accepted frame's length
        self._period_ns = 0
        self._skipped_samples = 0  # lost or rejected since the last accepted frame

    def reset(self) -> None:
        """Start afresh: the next frame is FIRST (a seek, a loop, a reset on request)."""
        self._last_seq = None
        self._skipped_samples = 0

    def skip(self, frame: Timed) -> None:
        """A rejected frame: its samples (and any lost before it) are missing."""
        last = self._last_seq
        if last is None or frame.seq <= last:
            self._last_seq = None  # nothing accepted to carry on from
            return
        self._skipped_samples += (frame.seq - last - 1) * self._frame_samples + frame.n_samples
        self._last_seq = frame.seq

    def place_next(self, seq: int, t0_ns: int) -> int | None:
        """`place` for a frame of the last accepted one's length and period, when it is the
        very next one (Link.NEXT: seq the next, nothing skipped, t0 within half a frame of
        where the last ended): it becomes the last one and its end (ns) is returned. For
        anything else nothing changes and None is returned: `place` judges it."""
        last = self._last_seq
        if last is None or seq != last + 1 or self._skipped_samples:
            return None
        length_ns = self._frame_samples * self._period_ns
        if abs(t0_ns - self._end_ns) >= max(1, length_ns // 2):
            return None
        self._last_seq = seq
        self._end_ns = end_ns = t0_ns + length_ns
        return end_ns

    def place_exact(self, seq: int, t0_ns: int) -> bool:
        """`place` for a frame of the last accepted one's length and period that is the very
        next one exactly where expected (seq the next, nothing skipped, t0 where the last
        ended: `NEXT`): it becomes the last one and True is returned. For anything else
        nothing changes and False is returned: `place` judges it."""
        last = self._last_seq
        if last is None or seq != last + 1 or self._skipped_samples or t0_ns != self._end_ns:
            return False
        self._last_seq = seq
        self._end_ns = t0_ns + self._frame_samples * self._period_ns
        return True

    def place(self, frame: Timed) -> Continuity:
        """How `frame` follows the last accepted one; it becomes the last one."""
        last = self._last_seq
        if last is None:
            result = FIRST
        elif frame.seq <= last:
            result = Continuity(Link.BACK)
        else:
            lost = frame.seq - last - 1
            missing = self._skipped_samples + lost * self._frame_samples
            error_ns = frame.t0_ns - (self._end_ns + missing * self._period_ns)
            half_frame_ns = max(1, self._frame_samples * self._period_ns // 2)
            if lost > 0 and abs(error_ns) >= half_frame_ns:
                # A real front end (acquire --source file|serial) ends the frame before a gap
                # short and stamps the next one exactly: then t0 counts what is missing, when
                # it fits the frames the seq says were lost (1 to the longest frame each).
                measured = round((frame.t0_ns - self._end_ns) / self._period_ns)
                low = self._skipped_samples + lost
                if low <= measured <= self._skipped_samples + lost * self._longest:
                    missing = measured
                    error_ns = frame.t0_ns - (self._end_ns + missing * self._period_ns)
            if abs(error_ns) >= half_frame_ns:
                result = Continuity(Link.CLOCK, lost, missing, error_ns)
            elif missing == 0:
                result = NEXT if error_ns == 0 else Continuity(Link.NEXT, 0, 0, error_ns)
            else:
                result = Continuity(Link.GAP, lost, missing, error_ns)
        self._last_seq = frame.seq
        self._end_ns = frame.t0_ns + frame.n_samples * frame.period_ns
        self._frame_samples = frame.n_samples
        self._longest = max(self._longest, frame.n_samples)
        self._period_ns = frame.period_ns
        self._skipped_samples = 0
        return result


@dataclass(frozen=True, eq=False)
class _Shape:
    """What `Intake.accept` knows of a stream's last accepted payload: the bytes of its
    header that every frame of the same shape repeats, and how to read and check the
    samples of such a frame."""

    size: int
    head: bytes  # bytes 0..6
    tail: bytes  # bytes 24..header_len
    header_len: int
    n_samples: int
    period_ns: int
    names: tuple[str, ...]
    latest_t0_ns: int  # the last t0 whose frame ends within int64 ns
    finite_rows: tuple[int, ...] | None  # the rows whose samples must be finite (None: none)

    @classmethod
    def of(
        cls, payload: bytes | bytearray | memoryview, header: FrameHeader, intake: Intake
    ) -> _Shape:
        names = header.channel_names
        rows = None
        if intake.require_finite:
            rows = tuple(names.index(name) for name in intake.require or names)
        return cls(
            size=len(payload),
            head=bytes(payload[:6]),
            tail=bytes(payload[24 : header.header_len]),
            header_len=header.header_len,
            n_samples=header.n_samples,
            period_ns=header.period_ns,
            names=names,
            latest_t0_ns=INT64_MAX - header.duration_ns,
            finite_rows=rows,
        )

    def samples(self, payload: bytes | bytearray | memoryview) -> npt.NDArray[np.float64] | None:
        """The payload's samples, one row per channel (read-only views of it); None if a
        row that must be finite is not (the whole way then says which)."""
        data = np.frombuffer(
            payload, dtype="<f8", count=len(self.names) * self.n_samples, offset=self.header_len
        ).reshape(len(self.names), self.n_samples)
        rows = self.finite_rows
        if rows is not None:
            checked = data if len(rows) == len(self.names) else data[list(rows)]
            # One isfinite and a count over every row at once (ndarray.all() is a Python
            # wrapper: it cost more than the check).
            if np.count_nonzero(np.isfinite(checked)) != checked.size:
                return None
        return data


class Intake:
    """One stream of one sensor as a consumer takes it in: decode, check, place, count.

    `require` names the channels this consumer needs; `period_ns` the sample period it
    expects (None: any); `reject_clipped` and `require_finite` turn on those checks. A frame
    failing any check is rejected: counted in `stats` under its reason, logged (one line),
    and its samples are counted as missing before the next accepted frame.
    """

    def __init__(
        self,
        stats: StreamStats,
        *,
        sensor: str,
        require: tuple[str, ...] = (),
        period_ns: float | None = None,
        period_tol_ns: float = 0.5,
        reject_clipped: bool = False,
        require_finite: bool = False,
    ) -> None:
        self.stats = stats
        self.sensor = sensor
        self.require = require
        self.period_ns = period_ns
        self.period_tol_ns = max(period_tol_ns, 1e-6 * (period_ns or 0.0))
        self.reject_clipped = reject_clipped
        self.require_finite = require_finite
        self.tracker = ContinuityTracker()
        self._headers = HeaderDecoder()
        # Whether `problem` has more to check of a header than its time range.
        self._checks_more = bool(require) or period_ns is not None or reject_clipped
        # The last accepted payload's length, bytes 0..6 and 24..header_len, header_len and
        # sample count (`accept_times`).
        self._shape: tuple[int, bytes, bytes, int, int] | None = None
        self._frame_shape: _Shape | None = None  # the last accepted payload's (`accept`)
        self.rejection: tuple[str, str] | None = None
        """(reason, detail) of the last frame rejected (for a caller that reports it)."""

    def _reject(self, reason: str, detail: str) -> None:
        """Count a rejected frame under `reason` (logged by the stats) and keep it as the
        last rejection."""
        self.stats.reject(reason, detail)
        self.rejection = (reason, detail)

    def _refuse(self, frame: Timed, problem: tuple[str, str]) -> None:
        """A frame that decoded but fails a check: its seq is no gap, its place in the
        stream is skipped, and it is counted under the problem's reason."""
        reason, detail = problem
        self.stats.skip(frame.seq)
        self.tracker.skip(frame)
        self._reject(reason, f"seq {frame.seq}: {detail}")

    def _place(self, frame: Timed) -> Continuity:
        """Count an accepted frame and place it in the stream (a clock step is counted)."""
        self.stats.observe(frame.seq, frame.n_samples)
        continuity = self.tracker.place(frame)
        if continuity.link is Link.CLOCK:
            self.stats.clock_step(frame.seq, continuity.t0_error_ns)
        return continuity

    def repeats_last(self, payload: bytes | bytearray | memoryview) -> bool:
        """Whether `payload` is shaped like the last payload `accept` took (its length, and
        its header but for flags, seq and t0): then `accept` judges it on what can differ."""
        return self._repeated_shape(payload) is not None

    def _repeated_shape(self, payload: bytes | bytearray | memoryview) -> _Shape | None:
        shape = self._frame_shape
        if shape is not None and repeats_header(
            payload, shape.size, shape.head, shape.tail, shape.header_len
        ):
            return shape
        return None

    def accept(self, payload: bytes | bytearray | memoryview) -> Accepted | None:
        """Decode and accept one payload; None if it was rejected (counted and logged).

        A payload shaped like the last accepted one (its length, and its header but for
        flags, seq and t0: the same sensor, names, period and length, which passed) is judged
        on what can differ: t0's range, the clipped flag, the samples' finiteness and its
        place in the stream, without a `FrameHeader` or a check of its names (a third of
        the live estimator's intake per frame); anything else, or a frame failing one of
        those, goes the whole way and is judged and counted there."""
        shape = self._repeated_shape(payload)
        if shape is not None:
            flags, seq, t0_ns = VARYING.unpack_from(payload, 6)
            if (
                0 <= t0_ns <= shape.latest_t0_ns
                and not (self.reject_clipped and flags & FLAG_CLIPPED)
                and (data := shape.samples(payload)) is not None
            ):
                frame = trusted_frame(
                    sensor=self.sensor,
                    seq=seq,
                    t0_ns=t0_ns,
                    period_ns=shape.period_ns,
                    channels=dict(zip(shape.names, data, strict=True)),
                    n_samples=shape.n_samples,
                    flags=flags,
                )
                stats = self.stats
                if stats.last_seq == seq - 1 and self.tracker.place_exact(seq, t0_ns):
                    stats.observe_next(seq, shape.n_samples)
                    return Accepted(frame, NEXT)
                return Accepted(frame, self._place(frame))
        try:
            # The stream's header decoder: a frame shaped like the last one has only its
            # seq, t0 and flags read (its names are not checked again, frame after frame).
            header = self._headers.decode(payload)
            frame = frame_of(payload, header)
        except FrameError as error:
            self._reject("malformed", str(error))
            return None
        accepted = self.accept_frame(frame)
        if accepted is not None:
            self._frame_shape = _Shape.of(payload, header, self)
        return accepted

    def accept_frame(self, frame: Frame) -> Accepted | None:
        """Accept an already decoded frame (offline readers); None if it was rejected."""
        if frame.sensor != self.sensor:
            detail = f"seq {frame.seq}: a frame of sensor {frame.sensor!r} on {self.sensor}'s key"
            self._reject("sensor", detail)
            return None
        problem = self.problem(frame)
        if problem is not None:
            self._refuse(frame, problem)
            return None
        continuity = self._place(frame)
        return Accepted(frame, continuity)

    def accept_header(self, payload: bytes) -> tuple[FrameHeader, Continuity] | None:
        """`accept` for a consumer that needs no samples (the recorder stores the payload
        unchanged): the header alone is decoded and checked, the same way, with the same
        counting. Not for an intake that must check the samples (`require_finite`)."""
        assert not self.require_finite, "the samples' check needs accept()"
        try:
            header = self._headers.decode(payload)
        except FrameError as error:
            self._reject("malformed", str(error))
            return None
        if header.sensor != self.sensor:
            detail = f"seq {header.seq}: a frame of sensor {header.sensor!r} on {self.sensor}'s key"
            self._reject("sensor", detail)
            return None
        t0_ns = header.t0_ns
        if (
            t0_ns < 0
            or t0_ns + header.n_samples * header.period_ns > INT64_MAX
            or self._checks_more
        ) and (problem := self.problem(header)) is not None:
            self._refuse(header, problem)
            return None
        continuity = self._place(header)
        return header, continuity

    def accept_times(self, payload: bytes) -> tuple[int, int, int] | None:
        """`accept_header` for a consumer that keeps only (seq, t0_ns, end_ns) of each
        accepted frame (the recorder: 40 k frames/s at 10 ms frames from 400 sensors): the
        same checks, counting and continuity, but the very next frame of a stream whose
        header keeps its shape is judged from its seq and t0 alone, without building a
        header or a `Continuity` (which cost more than the rest of the recorder's frame).
        None if rejected (counted and logged)."""
        shape = self._shape
        if shape is not None and repeats_header(payload, shape[0], shape[1], shape[2], shape[3]):
            _flags, seq, t0_ns = VARYING.unpack_from(payload, 6)
            stats = self.stats
            if (
                t0_ns >= 0
                and stats.last_seq == seq - 1
                and (end_ns := self.tracker.place_next(seq, t0_ns)) is not None
                and end_ns <= INT64_MAX
            ):
                stats.observe_next(seq, shape[4])
                return seq, t0_ns, end_ns
        accepted = self.accept_header(payload)
        if accepted is None:
            return None
        header = accepted[0]
        end_ns = header.t0_ns + header.duration_ns
        if not self._checks_more:  # else flags and period must be looked at every time
            tail = payload[24 : header.header_len]
            self._shape = (len(payload), payload[:6], tail, header.header_len, header.n_samples)
        return header.seq, header.t0_ns, end_ns

    def problem(self, frame: Frame | FrameHeader) -> tuple[str, str] | None:
        """(reason, detail) of the first check `frame` fails, or None if it passes them all
        (a header passes the samples' check: only a `Frame` has samples)."""
        if frame.t0_ns < 0 or frame.t0_ns + frame.duration_ns > INT64_MAX:
            return "time", f"t0_ns {frame.t0_ns} + {frame.duration_ns} ns is outside 0..2^63-1"
        channels: tuple[str, ...] | Mapping[str, npt.NDArray[np.float64]] = (
            frame.channel_names if isinstance(frame, FrameHeader) else frame.channels
        )
        missing = [name for name in self.require if name not in channels]
        if missing:
            return "channels", f"no {' or '.join(missing)} channel (has {', '.join(channels)})"
        if self.period_ns is not None and abs(frame.period_ns - self.period_ns) > (
            self.period_tol_ns
        ):
            return "period", (
                f"sample period {frame.period_ns} ns is not the expected {self.period_ns:g} ns"
            )
        if self.reject_clipped and frame.flags & FLAG_CLIPPED:
            return "clipped", "FLAG_CLIPPED: an ADC input sat on a rail"
        if self.require_finite and isinstance(frame, Frame):
            for name in self.require or tuple(frame.channels):
                finite = np.isfinite(frame.channels[name])
                # (ndarray.all() is a Python wrapper, and numpy's errstate around a sum cost
                # more: a count is one call.)
                good = np.count_nonzero(finite)
                if good != finite.size:
                    return "non_finite", f"{finite.size - good} NaN/inf sample(s) in {name}"
        return None

    def restart(self) -> None:
        """The next frame starts afresh on purpose (a replay's loop or seek, a reset)."""
        self.tracker.reset()
        self.stats.restart()
