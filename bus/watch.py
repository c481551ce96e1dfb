"""Watching the status of other processes: the newest `Status` of each, as it arrives.

`up` waits on it for its children, `status` and the benchmarks read it, tests assert on it::

    with StatusWatch(session) as watch:
        status = watch.wait(lambda w: w.latest("record", "s1"), timeout_secs=10, what="record")
        status.streams["adc"].last_seq
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import TypeVar

import zenoh

from microforce.bus import keys
from microforce.bus.errors import MessageError, NoAnswerError
from microforce.bus.messages import Status
from microforce.bus.status import FORGET_SECS

log = logging.getLogger("microforce")
WAKE_MARK = b"microforce-status-watch-close"
_T = TypeVar("_T")
MAX_WATCHED = 10_000
"""At most this many (process, sensor, host, pid) are kept; the least recently heard go."""


class StatusWatch:
    """The newest status message of every (process, sensor, host, pid) seen on `key_expr`."""

    def __init__(self, session: zenoh.Session, key_expr: str | None = None) -> None:
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._latest: dict[tuple[str, str, str, int], Status] = {}
        self._heard: dict[tuple[str, str, str, int], float] = {}  # when, monotonic
        self._swept = time.monotonic()
        self.malformed = 0
        self._session = session
        self._key_expr = key_expr or keys.status_key("*", "*")
        self._closed = threading.Event()
        self._sub = session.declare_subscriber(self._key_expr, zenoh.handlers.FifoChannel(4096))
        self._thread = threading.Thread(target=self._receive, name="status watch", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while True:
            try:
                sample = self._sub.recv()
            except zenoh.ZError:  # the session closed
                return
            if self._closed.is_set():
                return
            self._on_sample(sample)

    def __enter__(self) -> StatusWatch:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            status = Status.from_json(sample.payload.to_bytes())
        except MessageError as error:
            with self._lock:
                self.malformed += 1
            log.error("ignored a malformed status message on %s: %s", sample.key_expr, error)
            return
        ident = (status.process, status.sensor, status.host, status.pid)
        now = time.monotonic()
        with self._changed:
            previous = self._latest.get(ident)
            # Newest by the process's own uptime (monotonic), not its wall clock: a step of
            # the sender's system clock must not make its next statuses look old.
            if previous is None or previous.uptime_s <= status.uptime_s:
                self._latest.pop(ident, None)  # re-inserted: the dict's order is by arrival
                self._latest[ident] = status
                self._heard[ident] = now
            if now - self._swept >= 10.0 or len(self._latest) > MAX_WATCHED:
                self._sweep(now)
            self._changed.notify_all()

    def _sweep(self, now: float) -> None:
        """Forget the processes not heard of for FORGET_SECS (a PID that died, a sensor that
        went away), and the oldest beyond MAX_WATCHED: a watch that runs for days (`status
        --watch`, a bench) holds what is there, whatever arrived. Lock held."""
        self._swept = now
        for ident in [i for i, t in self._heard.items() if now - t >= FORGET_SECS]:
            del self._heard[ident]
            self._latest.pop(ident, None)
        while len(self._latest) > MAX_WATCHED:
            oldest = next(iter(self._latest))
            del self._latest[oldest]
            self._heard.pop(oldest, None)

    def all(self) -> list[Status]:
        with self._lock:
            return list(self._latest.values())

    def latest(self, process: str, sensor: str | None = None) -> Status | None:
        """The newest status of `process` (about `sensor`, if given), or None."""
        with self._lock:
            found = [
                s
                for s in self._latest.values()
                if s.process == process and (sensor is None or s.sensor == sensor)
            ]
        return max(found, key=lambda s: s.time_ns) if found else None

    def last_seq(self, process: str, stream: str, sensor: str | None = None) -> int | None:
        """The last seq `process` reported on `stream`, or None."""
        status = self.latest(process, sensor)
        found = status.stream(stream) if status is not None else None
        return found.last_seq if found is not None else None

    def wait(
        self,
        predicate: Callable[[StatusWatch], _T | None],
        *,
        timeout_secs: float,
        what: str,
        alive: Callable[[], bool] | None = None,
    ) -> _T:
        """Wait until `predicate(self)` is not None (re-tested at each status message, at
        least every 0.1 s) and return it; `NoAnswerError` after `timeout_secs` or as soon as
        `alive()` says the awaited process is gone."""
        end = time.monotonic() + timeout_secs
        while True:
            found = predicate(self)
            if found is not None:
                return found
            remaining = end - time.monotonic()
            if remaining <= 0 or (alive is not None and not alive()):
                raise NoAnswerError(f"no status showed {what} within {timeout_secs:g} s")
            with self._changed:
                self._changed.wait(min(remaining, 0.1))

    def close(self) -> None:
        """Stop watching: end the receiving thread (a local put wakes it), then undeclare
        (undeclaring a subscription a thread waits on fails)."""
        self._closed.set()
        with contextlib.suppress(zenoh.ZError):  # a closed session has ended the thread
            keys.put_wake(self._session, keys.wake_key(self._key_expr), WAKE_MARK)
        self._thread.join(timeout=5)
        if not self._thread.is_alive():
            try:
                self._sub.undeclare()
            except zenoh.ZError as error:
                log.warning("undeclaring the status watch: %s", error)
