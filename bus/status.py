"""Stream statistics, and the status every process publishes about once a second.

`StreamStats` counts one stream: frames, samples, rate, gaps (a jump in seq; `lost_frames`
counts the frames missing), frames out of order (a seq at or below the last one: a restarted
publisher or a replay loop), clock steps and rejected frames by reason. Each gap, seq going
back, clock step and rejection is logged as an error when it happens: lost data is never
silent. `StatusBoard` holds a process's streams per sensor and makes its `Status` messages
(`microforce.bus.messages`, ``microforce.status.v1``); `StatusPublisher` puts them.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import zenoh

from microforce.bus import keys
from microforce.bus.messages import Status, StreamStatus
from microforce.bus.process import host_name

log = logging.getLogger("microforce")


@dataclass
class StreamStats:
    """Counters for one stream of one sensor, updated by the process's main thread."""

    name: str
    direction: str  # "in" (received) or "out" (published)
    sensor: str = ""
    frames: int = 0
    samples: int = 0
    gaps: int = 0
    lost_frames: int = 0
    out_of_order: int = 0
    rejected: int = 0
    clock_steps: int = 0
    last_seq: int | None = None
    rejected_reasons: Counter[str] = field(default_factory=Counter)
    _window_samples: int = 0
    _window_start: float = field(default_factory=time.monotonic)
    rate_hz: float = 0.0

    def observe(self, seq: int, n_samples: int) -> int:
        """Count a frame; return how many frames were missing before it (0 if none)."""
        missing = self._sequence(seq)
        self.frames += 1
        self.samples += n_samples
        self._window_samples += n_samples
        return missing

    def observe_next(self, seq: int, n_samples: int) -> None:
        """`observe` for a frame known to be the next one (seq = last_seq + 1)."""
        self.last_seq = seq
        self.frames += 1
        self.samples += n_samples
        self._window_samples += n_samples

    def skip(self, seq: int) -> int:
        """A frame that arrived but was rejected: its seq is no gap, its samples not counted."""
        return self._sequence(seq)

    def clock_step(self, seq: int, error_ns: int) -> None:
        """The stream's clock stepped at `seq` (t0 off by half a frame or more)."""
        self.clock_steps += 1
        log.error(
            "%s/%s: seq %d: t0 is %+.3f ms from where the stream was (the clock stepped)",
            self.sensor,
            self.name,
            seq,
            error_ns * 1e-6,
        )

    def _sequence(self, seq: int) -> int:
        """Note `seq`; count and log a gap or a seq going back; return the frames missing."""
        missing = 0
        if self.last_seq is not None:
            expected = self.last_seq + 1
            if seq > expected:
                missing = seq - expected
                self.gaps += 1
                self.lost_frames += missing
                log.error(
                    "%s/%s: gap: %d frame(s) missing (seq %d..%d)",
                    self.sensor,
                    self.name,
                    missing,
                    expected,
                    seq - 1,
                )
            elif seq < expected:
                self.out_of_order += 1
                log.error(
                    "%s/%s: seq went back from %d to %d (publisher restarted or replay looped)",
                    self.sensor,
                    self.name,
                    self.last_seq,
                    seq,
                )
        self.last_seq = seq
        return missing

    def restart(self) -> None:
        """The next seq starts afresh on purpose (a replay's loop or seek): no gap to count."""
        self.last_seq = None

    def reject(self, reason: str, detail: str) -> None:
        """Count a rejected frame and log why (one line)."""
        self.rejected += 1
        self.rejected_reasons[reason] += 1
        log.error("%s/%s: rejected frame: %s", self.sensor or "?", self.name, detail)

    def snapshot(self) -> StreamStatus:
        """The counters now, as they go into a status message (the rate over ~0.5 s+)."""
        now = time.monotonic()
        elapsed = now - self._window_start
        if elapsed >= 0.5:
            self.rate_hz = self._window_samples / elapsed
            self._window_samples = 0
            self._window_start = now
        return StreamStatus(
            direction=self.direction,
            frames=self.frames,
            samples=self.samples,
            rate_hz=self.rate_hz,
            gaps=self.gaps,
            lost_frames=self.lost_frames,
            out_of_order=self.out_of_order,
            rejected=self.rejected,
            clock_steps=self.clock_steps,
            rejected_reasons=dict(self.rejected_reasons),
            last_seq=self.last_seq,
        )


@dataclass
class SensorStatus:
    """What one process reports about one sensor."""

    sensor: str
    streams: dict[str, StreamStats] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def stream(self, name: str, direction: str) -> StreamStats:
        stats = self.streams.get(name)
        if stats is None:
            stats = self.streams[name] = StreamStats(name, direction, sensor=self.sensor)
        return stats


FORGET_SECS = 600.0
"""A sensor of a wildcard (``'*'``) process that sends nothing for this long is forgotten:
its status and per-sensor state are dropped (logged), so that a process that runs for days
while sensors come and go holds only the ones that are there. It starts afresh if it comes
back."""


class StatusBoard:
    """All the status a process keeps, one `SensorStatus` per sensor it handles."""

    def __init__(self, process: str) -> None:
        self.process = process
        self.started = time.monotonic()
        self.state = "starting"
        self.sensors: dict[str, SensorStatus] = {}
        self.info: dict[str, Any] = {}
        self.replayed = False  # a replay's board: its messages say so
        self.pinned: set[str] = set()  # named on the command line: never forgotten
        self._lock = threading.Lock()
        self._activity: dict[str, tuple[int, float]] = {}  # sensor -> (frames seen, since)

    def idle_sensors(self, idle_secs: float, now: float | None = None) -> list[str]:
        """The sensors (not pinned) whose streams took in nothing for `idle_secs`, judged by
        their counters between calls (no cost on the data path): call it periodically."""
        now = time.monotonic() if now is None else now
        idle: list[str] = []
        with self._lock:
            sensors = list(self.sensors.items())
        for name, status in sensors:
            if name in self.pinned:
                continue
            count = sum(s.frames + s.rejected for s in list(status.streams.values()))
            seen = self._activity.get(name)
            if seen is None or seen[0] != count:
                self._activity[name] = (count, now)
            elif now - seen[1] >= idle_secs:
                idle.append(name)
        return idle

    def forget(self, sensor: str) -> None:
        """Drop a sensor's status (its counters go with it; logged by the caller)."""
        with self._lock:
            self.sensors.pop(sensor, None)
        self._activity.pop(sensor, None)

    def sensor(self, sensor: str) -> SensorStatus:
        status = self.sensors.get(sensor)
        if status is None:
            with self._lock:
                status = self.sensors.setdefault(sensor, SensorStatus(sensor))
        return status

    def messages(self) -> list[tuple[str, Status]]:
        """(key, status) for every sensor seen so far (none before the first; liveliness
        shows the process meanwhile)."""
        with self._lock:
            sensors = list(self.sensors.values())
        now_ns = time.time_ns()
        uptime_s = time.monotonic() - self.started
        return [
            (
                keys.status_key(status.sensor, self.process),
                Status(
                    process=self.process,
                    sensor=status.sensor,
                    host=host_name(),
                    pid=os.getpid(),
                    time_ns=now_ns,
                    uptime_s=uptime_s,
                    state=self.state,
                    streams={n: s.snapshot() for n, s in list(status.streams.items())},
                    info={**self.info, **status.info},
                    replayed=self.replayed,
                ),
            )
            for status in sensors
        ]


class StatusPublisher:
    """Publishes a `StatusBoard` about once a second from a background thread.

    The thread only reads counters and puts JSON (it never touches a process's data path).
    `close()` joins it and puts a last message with the board's final state.
    """

    def __init__(
        self, session: zenoh.Session, board: StatusBoard, *, interval_secs: float = 1.0
    ) -> None:
        self._session = session
        self._board = board
        self._interval = interval_secs
        self._stop = threading.Event()
        self._soon = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def publish_soon(self) -> None:
        """Publish now from the status thread, not waiting for the next second."""
        self._soon.set()

    def publish_now(self) -> None:
        for key, message in self._board.messages():
            keys.put_status(self._session, key, message.to_json())

    def _run(self) -> None:
        while True:
            self._soon.wait(self._interval)
            self._soon.clear()
            if self._stop.is_set():
                return
            try:
                self.publish_now()
            except zenoh.ZError as error:  # a closing session: report and keep going
                log.warning("status publish failed: %s", error)

    def close(self) -> None:
        if self._thread.is_alive():
            self._stop.set()
            self._soon.set()
            self._thread.join(timeout=5)
        if self._board.state in ("starting", "running"):
            self._board.state = "stopped"
        try:
            self.publish_now()
        except zenoh.ZError as error:
            log.warning("final status publish failed: %s", error)
