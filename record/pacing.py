"""Keeping a timed replay on time: reading ahead on a helper thread, and collecting
Python's garbage only in the replay's idle time."""

from __future__ import annotations

import gc
import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

from microforce.bus.errors import RecordingError
from microforce.record.reader import RecordedMessage


class Prefetcher:
    """Reads messages ahead on a helper thread, so decompressing and parsing a chunk (several
    ms in Python) never delays a message that is due. Bounded: at most `depth` messages."""

    _END = object()

    def __init__(self, messages: Iterator[RecordedMessage], depth: int = 4096) -> None:
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._ready = threading.Event()  # the queue was full once, or the reading is done
        self._messages = messages
        self._thread = threading.Thread(target=self._run, name="replay-read", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for message in self._messages:
                while not self._stop.is_set():
                    try:
                        self._queue.put(message, timeout=0.1)
                        break
                    except queue.Full:
                        self._ready.set()
                        continue
                if self._stop.is_set():
                    return
            self._put_end(self._END)
        except RecordingError as error:  # handed to the main thread, raised there
            self._put_end(error)

    def _put_end(self, item: Any) -> None:
        self._ready.set()
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def wait_ready(self, timeout_secs: float) -> None:
        """Wait (bounded) until the read-ahead is full, so that the first seconds of a timed
        replay do not compete with a reader racing to fill it."""
        self._ready.wait(timeout_secs)

    def __iter__(self) -> Iterator[RecordedMessage]:
        while True:
            item = self._queue.get()
            if item is self._END:
                return
            if isinstance(item, RecordingError):
                raise item
            yield item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class IdleCollector:
    """Python's cycle collector, run by the replay loop in its idle time only.

    Left automatic, a collection runs whenever some thread's allocations trip it, mostly the
    read-ahead thread's, and holds the GIL (a millisecond or more) while a message falls due.
    Here the objects alive at
    the start are frozen (never scanned again), and a collection runs only where the next
    message is due in more than `MIN_SLACK_SECS` plus twice what that generation last cost:
    the young generation every `interval_secs`, the middle one every tenth time, all of them
    every `full_every_secs` (or at once, whatever the slack, after ten times that: a replay
    never waits for slack for ever). Refcounting frees what a replay makes; this is only for
    cycles.
    """

    MIN_SLACK_SECS = 0.003

    def __init__(self, interval_secs: float = 0.5, full_every_secs: float = 30.0) -> None:
        self.interval_secs = interval_secs
        self.full_every_secs = full_every_secs
        self.was_enabled = gc.isenabled()
        self.cost_secs = [0.0, 0.0, 0.0]
        self.runs = 0
        gc.disable()
        gc.freeze()
        now = time.monotonic()
        self.next_at = now + interval_secs
        self.last_full = now

    def idle(self, slack_secs: float) -> None:
        """There are `slack_secs` free before the next message: collect if it is time."""
        now = time.monotonic()
        if now < self.next_at:
            return
        since_full = now - self.last_full
        generation = 2 if since_full >= self.full_every_secs else (1 if self.runs % 10 == 9 else 0)
        overdue = since_full >= 10 * self.full_every_secs
        if not overdue and slack_secs < self.MIN_SLACK_SECS + 2 * self.cost_secs[generation]:
            return
        started = time.perf_counter()
        gc.collect(generation)
        self.cost_secs[generation] = time.perf_counter() - started
        self.runs += 1
        self.next_at = now + self.interval_secs
        if generation == 2:
            self.last_full = now

    def close(self) -> None:
        gc.unfreeze()
        if self.was_enabled:
            gc.enable()
