"""What `microforce acquire` publishes from: the simulator, a file or a serial board.

The shell drives every source the same way: `begin` once (the sensor clock's origin, the
host's wall time when publishing starts), then `next_block` until `finished` or a stop. A
*paced* source (sim, file) hands frames over at once and the shell publishes each when its
last sample would have been acquired (``--pace realtime``) or at once (``--pace max``); an
unpaced one (serial) blocks in `next_block` for at most about a frame while the board's
bytes arrive. Only the simulator publishes truth frames.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Protocol

from microforce.acquire.frontend import FrontEnd
from microforce.bus.frame import Frame

SOURCES = ("sim", "file", "serial")


class FrameSource(Protocol):
    publishes_truth: bool
    paced: bool

    @property
    def finished(self) -> bool:
        """No frame will come any more (the end of the file, the duration reached)."""

    @property
    def failure(self) -> str | None:
        """Why the source ended early (a file that failed mid-read), else None."""

    def begin(self, start_ns: int) -> None:
        """Publishing starts now: `start_ns` is the host's wall time."""

    def next_block(self, max_frames: int) -> Iterable[tuple[Frame, Frame | None]]:
        """The next frames (adc, truth or None), at most `max_frames`; may be empty. The
        caller iterates them once, each as it comes (a source may make them as it goes)."""

    def finish(self) -> list[tuple[Frame, Frame | None]]:
        """At a stop: whatever is still buffered, as (short) frames."""

    def info(self) -> dict[str, Any]:
        """The source's figures for the status message."""

    def close(self) -> None: ...


class SimSource:
    """The simulated front end (`acquire.frontend.FrontEnd`) as a source."""

    publishes_truth = True
    paced = True
    failure: str | None = None

    def __init__(self, front: FrontEnd, *, n_frames: int | None) -> None:
        self.front = front
        self.n_frames = n_frames

    @property
    def finished(self) -> bool:
        return self.n_frames is not None and self.front.seq >= self.n_frames

    def begin(self, start_ns: int) -> None:
        self.front.start_ns = start_ns

    def next_block(self, max_frames: int) -> Iterable[tuple[Frame, Frame | None]]:
        count = (
            max_frames if self.n_frames is None else min(max_frames, self.n_frames - self.front.seq)
        )
        # Each pair made as it is asked for (in real time, just before its deadline's wait).
        return self.front.iter_block(count) if count > 0 else []

    def finish(self) -> list[tuple[Frame, Frame | None]]:
        return []

    def info(self) -> dict[str, Any]:
        config = self.front.config
        return {
            "source": "sim",
            "clipped_frames": self.front.clipped_frames,
            "voltage": config.voltage.spec,
            "force": config.force.spec,
        }

    def close(self) -> None:
        pass
