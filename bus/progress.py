"""Progress of a long command: a bar on a terminal, a log line every few seconds otherwise.

Every command that can take more than about two seconds (identify, characterize, report,
offline estimate, export, recover, merge, filter) shows its progress through this one
helper, on stderr, so stdout stays the command's output (JSON, a table)::

    with Progress("export", total=n_messages, unit="msg") as progress:
        for message in messages:
            ...
            progress.update()

On a terminal the bar is tqdm's (redrawn at most 5 times a second); elsewhere (a log file,
CI, a pipe) a line ``microforce export: INFO: export: 41% (12000/29000 msg, 3.1 s)`` is
logged every `LINE_SECS`, and a last one at the end, so a long run in a log is never silent.
`total=None` counts without a percentage (the recorder's live counts).
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from types import TracebackType
from typing import Any, TextIO, TypeVar

log = logging.getLogger("microforce")

LINE_SECS = 5.0
"""How often a progress line is logged when stderr is not a terminal."""
_T = TypeVar("_T")


class Progress:
    """Progress towards `total` (None: a count without an end) in units of `unit`."""

    def __init__(
        self,
        what: str,
        *,
        total: float | None = None,
        unit: str = "",
        enabled: bool = True,
        stream: TextIO | None = None,
        line_secs: float = LINE_SECS,
    ) -> None:
        self.what = what
        self.total = total
        self.unit = unit
        self.done: float = 0.0
        self.enabled = enabled
        self.line_secs = line_secs
        self.started = time.monotonic()
        self._next_line = self.started + line_secs
        self._postfix = ""
        self._closed = False
        out = sys.stderr if stream is None else stream
        self._bar: Any = None
        if enabled and out.isatty():
            from tqdm import tqdm

            self._bar = tqdm(
                total=total,
                unit=unit or "it",
                desc=what,
                file=out,
                mininterval=0.2,
                ncols=_size(out)[0],
                nrows=_size(out)[1],
                leave=True,
                unit_scale=unit in ("B", "samples"),
            )

    @property
    def is_bar(self) -> bool:
        return self._bar is not None

    def update(self, n: float = 1.0) -> None:
        """`n` more units done."""
        self.done += n
        if self._bar is not None:
            self._bar.update(int(n) if float(n).is_integer() else n)  # "2000/2000", not 2000.0
        elif self.enabled:
            self._maybe_line()

    def set(self, done: float) -> None:
        """`done` units done so far (for work measured by position, e.g. a time)."""
        self.update(done - self.done)

    def note(self, text: str) -> None:
        """Extra text shown after the counts (e.g. ``2 gaps``)."""
        self._postfix = text
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)

    def _maybe_line(self, *, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now < self._next_line:
            return
        self._next_line = now + self.line_secs
        log.info("%s", self.line(now))

    def line(self, now: float | None = None) -> str:
        """The progress as one line of text."""
        elapsed = (time.monotonic() if now is None else now) - self.started
        unit = f" {self.unit}" if self.unit else ""
        if self.total is None and self.unit == "s":  # `busy`: only the time is known
            counts = f"working, {elapsed:.0f} s"
        elif self.total:
            share = min(100.0, 100.0 * self.done / self.total)
            counts = f"{share:.0f}% ({self.done:.0f}/{self.total:.0f}{unit}, {elapsed:.1f} s)"
        else:
            counts = f"{self.done:.0f}{unit} in {elapsed:.1f} s"
        extra = f", {self._postfix}" if self._postfix else ""
        return f"{self.what}: {counts}{extra}"

    def track(self, items: Iterable[_T], *, weight: float = 1.0) -> Iterator[_T]:
        """Yield `items`, counting `weight` units for each."""
        for item in items:
            yield item
            self.update(weight)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        elif self.enabled and time.monotonic() - self.started >= self.line_secs:
            self._maybe_line(final=True)  # a run long enough to have lines ends with one

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _size(out: TextIO) -> tuple[int, int]:
    """The terminal's columns and rows (80 x 24 where it says 0, as a fresh pseudo-terminal
    does: tqdm would then draw nothing)."""
    try:
        size = os.get_terminal_size(out.fileno())
    except (OSError, ValueError):
        return 80, 24
    return size.columns or 80, size.lines or 24


@contextmanager
def busy(what: str, *, enabled: bool = True) -> Iterator[Progress]:
    """Progress of a step whose share done nobody can tell (reading then fitting, inside a
    library): the elapsed time, redrawn on a terminal, a line every `LINE_SECS` otherwise,
    from a helper thread that only reads the clock."""
    progress = Progress(what, unit="s", enabled=enabled)
    done = threading.Event()

    def tick() -> None:
        while not done.wait(0.5 if progress.is_bar else LINE_SECS):
            progress.set(time.monotonic() - progress.started)

    thread = threading.Thread(target=tick, name="progress", daemon=True)
    if enabled:
        thread.start()
    try:
        yield progress
    finally:
        done.set()
        if enabled:
            thread.join(timeout=2)
        progress.close()
