"""Stream statistics and the ~1 Hz status message every process publishes.

Message ``microforce.status.v1`` (JSON) on ``microforce/<s>/status/<process>``::

    {"schema": "microforce.status.v1", "process": "estimate", "sensor": "s1",
     "host": "lab-pc", "pid": 1234, "time_ns": ..., "uptime_s": 12.0, "state": "running",
     "streams": {"adc": {"direction": "in", "frames": 1200, "samples": 300000,
                         "rate_hz": 25000.0, "gaps": 0, "lost_frames": 0,
                         "out_of_order": 0, "rejected": 0, "last_seq": 1199}, ...},
     "rejected": {"nan": 0, ...}, "info": {...}}

A *gap* is a jump in a stream's seq (``lost_frames`` counts the frames missing); a frame with
a seq at or below the last one is *out of order* (a restarted publisher or a replay loop).
Each is logged as an error when it happens: lost data is never silent.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from microforce.bus import keys
from microforce.bus.process import host_name

SCHEMA = "microforce.status.v1"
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

    def snapshot(self) -> dict[str, Any]:
        now = time.monotonic()
        elapsed = now - self._window_start
        if elapsed >= 0.5:
            self.rate_hz = self._window_samples / elapsed
            self._window_samples = 0
            self._window_start = now
        return {
            "direction": self.direction,
            "frames": self.frames,
            "samples": self.samples,
            "rate_hz": round(self.rate_hz, 3),
            "gaps": self.gaps,
            "lost_frames": self.lost_frames,
            "out_of_order": self.out_of_order,
            "rejected": self.rejected,
            "clock_steps": self.clock_steps,
            "rejected_reasons": dict(self.rejected_reasons),
            "last_seq": self.last_seq,
        }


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


class StatusBoard:
    """All the status a process keeps, one `SensorStatus` per sensor it handles."""

    def __init__(self, process: str) -> None:
        self.process = process
        self.started = time.monotonic()
        self.state = "starting"
        self.sensors: dict[str, SensorStatus] = {}
        self.info: dict[str, Any] = {}
        self._lock = threading.Lock()

    def sensor(self, sensor: str) -> SensorStatus:
        status = self.sensors.get(sensor)
        if status is None:
            with self._lock:
                status = self.sensors.setdefault(sensor, SensorStatus(sensor))
        return status

    def messages(self) -> list[tuple[str, dict[str, Any]]]:
        """(key, message) for every sensor seen so far (none before the first; liveliness shows
        the process meanwhile)."""
        with self._lock:
            sensors = list(self.sensors.values())
        now_ns = time.time_ns()
        out = []
        for status in sensors:
            message = {
                "schema": SCHEMA,
                "process": self.process,
                "sensor": status.sensor,
                "host": host_name(),
                "pid": os.getpid(),
                "time_ns": now_ns,
                "uptime_s": round(time.monotonic() - self.started, 3),
                "state": self.state,
                "streams": {n: s.snapshot() for n, s in list(status.streams.items())},
                "info": {**self.info, **status.info},
            }
            out.append((keys.status_key(status.sensor, self.process), message))
        return out


def encode_status(message: dict[str, Any]) -> bytes:
    return json.dumps(message, allow_nan=False, default=str).encode("utf-8")


def decode_status(payload: bytes) -> dict[str, Any]:
    """Parse a status payload; raises ValueError for anything that is not one."""
    data = json.loads(payload)
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise ValueError("not a microforce.status.v1 message")
    return data


class StatusPublisher:
    """Publishes a `StatusBoard` about once a second from a background thread.

    The thread only reads counters and puts JSON (it never touches a process's data path).
    `close()` publishes a last message with state ``stopped`` and joins the thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        board: StatusBoard,
        *,
        interval_secs: float = 1.0,
        on_tick: Callable[[], None] | None = None,
    ) -> None:
        self._session = session
        self._board = board
        self._interval = interval_secs
        self._on_tick = on_tick
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status", daemon=True)

    def __enter__(self) -> StatusPublisher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publish_now(self) -> None:
        for key, message in self._board.messages():
            # Status is a snapshot: if the network is congested the next one replaces it.
            self._session.put(
                key,
                encode_status(message),
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(SCHEMA),
                congestion_control=zenoh.CongestionControl.DROP,
            )

    def _run(self) -> None:
        while not self._stop.wait(self._interval):
            if self._on_tick is not None:
                self._on_tick()
            try:
                self.publish_now()
            except zenoh.ZError as error:  # a closing session: report and keep going
                log.warning("status publish failed: %s", error)

    def close(self) -> None:
        if self._thread.is_alive():
            self._stop.set()
            self._thread.join(timeout=5)
        if self._board.state in ("starting", "running"):
            self._board.state = "stopped"
        try:
            self.publish_now()
        except zenoh.ZError as error:
            log.warning("final status publish failed: %s", error)
