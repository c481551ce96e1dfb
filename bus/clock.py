"""A wall clock that never steps: receive times that stay monotonic when the system clock is
stepped (NTP, an operator, a VM resumed), with the step reported.

The recorder stamps every message with its receive time (MCAP's log_time, which readers sort
by). Taken from the system clock, a step back of 1 s would put the next second of messages
before the last one and interleave them on read-back. `SteadyWallClock` is the wall time at
its creation advanced by the monotonic clock: it moves exactly as real time does. `check()`
compares it with the system clock; a difference of `STEP_NS` or more is a step: logged once
per step and counted (``wall_clock_steps``, ``wall_clock_offset_ms`` in status), and the
stamps go on unmoved (monotonic per stream; the offset says how far from the system clock).
Acquisition times need none of this: the sensor clock is the start time plus one period per
sample (acquire/frontend.py).
"""

from __future__ import annotations

import logging
import time

log = logging.getLogger("microforce")

STEP_NS = 500_000_000
"""A difference from the system clock this large is a step, not drift (NTP slews at most
0.5 ms per second)."""


class SteadyWallClock:
    """Wall-clock nanoseconds that advance with the monotonic clock."""

    def __init__(self) -> None:
        self._anchor_wall_ns = time.time_ns()
        self._anchor_mono_ns = time.monotonic_ns()
        self.steps = 0
        self.offset_ns = 0  # system clock minus this clock, at the last check

    def now_ns(self) -> int:
        return self._anchor_wall_ns + (time.monotonic_ns() - self._anchor_mono_ns)

    def check(self) -> int:
        """Compare with the system clock (call it about every second); the offset in ns."""
        offset = time.time_ns() - self.now_ns()
        stepped = abs(offset - self.offset_ns) >= STEP_NS
        if stepped:
            self.steps += 1
            log.error(
                "the system clock stepped by %+.3f s (now %+.3f s from the receive-time "
                "clock, which goes on unmoved: log times stay monotonic)",
                (offset - self.offset_ns) / 1e9,
                offset / 1e9,
            )
        self.offset_ns = offset
        return offset

    def info(self) -> dict[str, float | int]:
        return {
            "wall_clock_steps": self.steps,
            "wall_clock_offset_ms": round(self.offset_ns / 1e6, 3),
        }
