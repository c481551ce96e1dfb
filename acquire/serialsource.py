"""`acquire --source serial`: an ADC board on a (USB) serial port, as adc frames.

The port is read in blocks of about a frame's bytes (pyserial, with a 50 ms timeout so a stop
is seen at once); the bytes go through the protocol's decoder (acquire.serialproto) into
chunks indexed by the board's sample counter, and the `FrameAssembler` makes frames at the
model's period, stamped by a `DisciplinedClock` (docs/serial-protocol.md says how).

The port going away (a board unplugged: the read fails) is a runtime condition, not an
error: the frame in progress is published short, the status says ``port_state: lost`` with
the outage's length, and the port is reopened with a backoff of 0.1 s doubling to at most 1 s
between attempts until it returns or the process is stopped. On the binary protocol the
board's counter then says exactly how many samples the outage cost (a gap); the line protocol
has no counter, so the run restarts (seq skips by the frames the host clock says were lost).
A port that cannot be opened at start is a usage error (exit 2: a wrong path, no permission);
one held by another process (exclusively: a second reader would steal bytes) exits 1.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import time
from dataclasses import dataclass
from typing import Any

from microforce.acquire.assembler import Chunk, DisciplinedClock, FrameAssembler
from microforce.acquire.channels import Scaling
from microforce.acquire.serialproto import PROTOCOLS, decoder_for, packet_bytes
from microforce.bus.errors import ConfigError, RunError
from microforce.bus.frame import Frame

log = logging.getLogger("microforce")
READ_TIMEOUT_SECS = 0.05
REOPEN_FIRST_SECS = 0.1
REOPEN_MAX_SECS = 1.0
LINE_BYTES_GUESS = 20
"""Bytes of one line-protocol sample (``-0.123456,0.012345\\n``), to size a frame's read."""
PACKET_SAMPLES_GUESS = 25


@dataclass(frozen=True)
class SerialSpec:
    """The port and protocol flags (validated before anything is opened)."""

    port: str
    baud: int = 115_200
    protocol: str = "binary"
    clock_tolerance_ms: float = 5.0

    def __post_init__(self) -> None:
        if not self.port:
            raise ConfigError("--source serial needs --port DEVICE (e.g. /dev/ttyACM0)")
        if not 0 < self.baud <= 100_000_000:
            raise ConfigError(f"--baud must be a positive bit rate, got {self.baud}")
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"--protocol must be line or binary, got {self.protocol!r}")
        if not 0.1 <= self.clock_tolerance_ms <= 10_000:
            raise ConfigError(
                f"--clock-tolerance-ms must be in [0.1, 10000], got {self.clock_tolerance_ms}"
            )

    def bytes_per_second(self, rate_hz: float) -> float:
        if self.protocol == "line":
            return rate_hz * LINE_BYTES_GUESS
        return rate_hz * packet_bytes(PACKET_SAMPLES_GUESS) / PACKET_SAMPLES_GUESS


def _serial_errors() -> tuple[type[BaseException], ...]:
    import serial

    return (serial.SerialException, OSError)


class SerialSource:
    """Frames from a board on a serial port (see the module docstring)."""

    publishes_truth = False
    paced = False
    failure: str | None = None

    def __init__(
        self,
        spec: SerialSpec,
        *,
        sensor: str,
        frame_samples: int,
        period_ns: int,
        scaling: Scaling,
        max_samples: int | None = None,
    ) -> None:
        self.spec = spec
        self.frame_samples = frame_samples
        self.max_samples = max_samples
        self.decoder = decoder_for(spec.protocol)
        self.clock = DisciplinedClock(period_ns, tolerance_ns=round(spec.clock_tolerance_ms * 1e6))
        self.assembler = FrameAssembler(
            sensor=sensor,
            frame_samples=frame_samples,
            period_ns=period_ns,
            scaling=scaling,
            clock=self.clock,
        )
        rate_hz = 1e9 / period_ns
        self._read_size = max(256, round(spec.bytes_per_second(rate_hz) * frame_samples / rate_hz))
        self._errors = _serial_errors()
        self.state = "closed"
        self.outages = 0
        self.outage_secs_total = 0.0
        self.reopen_attempts = 0
        self.backlogged_reads = 0
        self._lost_at: float | None = None
        self._next_attempt = 0.0
        self._backoff = REOPEN_FIRST_SECS
        self._last_data: float | None = None
        self._logged_rejects = 0
        self._last_reject_log = 0.0
        self._done = False
        try:
            self._port: Any = self._open()
        except self._errors as error:
            if getattr(error, "errno", None) in (errno.EAGAIN, errno.EBUSY):
                # The right port, held by another process: the command was right (exit 1).
                raise RunError(f"--port {spec.port}: busy: {_reason(error)}") from None
            raise ConfigError(f"--port {spec.port}: cannot open: {_reason(error)}") from None
        self.state = "open"
        line_bps = spec.baud / 10
        needed = spec.bytes_per_second(rate_hz)
        if line_bps < needed:
            log.warning(
                "--baud %d carries %.0f B/s on a real UART, the %s protocol at %g Hz needs "
                "about %.0f B/s (USB CDC boards ignore the baud rate)",
                spec.baud,
                line_bps,
                spec.protocol,
                rate_hz,
                needed,
            )

    def _open(self) -> Any:
        import serial

        # exclusive: a second reader of the same board would steal half its bytes.
        return serial.Serial(
            self.spec.port, baudrate=self.spec.baud, timeout=READ_TIMEOUT_SECS, exclusive=True
        )

    @property
    def finished(self) -> bool:
        return self._done

    def begin(self, start_ns: int) -> None:
        pass  # the board's counter and the host clock set the times (DisciplinedClock)

    # --- the link ---------------------------------------------------------------------------
    def _lose(self, error: BaseException) -> list[Frame]:
        self.state = "lost"
        self.outages += 1
        self._lost_at = time.monotonic()
        self._backoff = REOPEN_FIRST_SECS
        self._next_attempt = self._lost_at + self._backoff
        log.error(
            "serial port %s lost (%s); reopening it when it returns", self.spec.port, _reason(error)
        )
        with contextlib.suppress(*self._errors):  # already gone: nothing more to release
            self._port.close()
        return self.assembler.flush()

    def _try_reopen(self) -> bool:
        now = time.monotonic()
        if now < self._next_attempt:
            time.sleep(min(self._next_attempt - now, 0.1))
            return False
        self.reopen_attempts += 1
        try:
            self._port = self._open()
        except self._errors:
            self._backoff = min(self._backoff * 2, REOPEN_MAX_SECS)
            self._next_attempt = time.monotonic() + self._backoff
            return False
        assert self._lost_at is not None
        outage = time.monotonic() - self._lost_at
        self.outage_secs_total += outage
        self._lost_at = None
        self.state = "open"
        self.decoder.reset_stream()
        if self.spec.protocol == "line":
            self.assembler.break_run()  # no counter: the outage's length is unknown exactly
        log.info("serial port %s reopened after %.2f s", self.spec.port, outage)
        return True

    # --- frames -----------------------------------------------------------------------------
    def next_block(self, max_frames: int) -> list[tuple[Frame, Frame | None]]:
        if self._done:
            return []
        if self.state != "open" and not self._try_reopen():
            return []
        try:
            waiting = self._port.in_waiting
            data = self._port.read(max(self._read_size, waiting))
        except self._errors as error:
            return [(frame, None) for frame in self._lose(error)]
        if not data:
            return []
        arrival_ns: int | None = time.time_ns()
        self._last_data = time.monotonic()
        try:
            behind = self._port.in_waiting >= self._read_size
        except self._errors:
            behind = False  # the next read reports the port's loss
        if behind:
            # A read's worth still queued: this read returned old data, whose arrival time
            # says how late we are, not when the board sent it. Only reads within one read
            # of the port's end time the clock.
            arrival_ns = None
            self.backlogged_reads += 1
        chunks = self._cap(self.decoder.feed(data))
        frames = self.assembler.push(chunks, arrival_ns)
        if self._done:
            frames.extend(self.assembler.flush())
        self._log_rejects()
        return [(frame, None) for frame in frames]

    def _cap(self, chunks: list[Chunk]) -> list[Chunk]:
        """Stop at --duration: samples read plus samples lost reach `max_samples`."""
        if self.max_samples is None:
            return chunks
        room = self.max_samples - self.assembler.samples - self.assembler.lost_samples
        out = []
        for chunk in chunks:
            if chunk.n_samples >= room:
                if room > 0:
                    rail = None if chunk.rail is None else chunk.rail[:room]
                    out.append(Chunk(chunk.index, chunk.v_in[:room], chunk.v_out[:room], rail))
                self._done = True
                break
            out.append(chunk)
            room -= chunk.n_samples
        return out

    def _log_rejects(self) -> None:
        total = self.decoder.stats.rejects
        if total == self._logged_rejects:
            return
        now = time.monotonic()
        if self._logged_rejects == 0 or now - self._last_reject_log >= 10:
            log.error(
                "serial port %s: %d rejected %s so far (%s)",
                self.spec.port,
                total,
                "packets" if self.spec.protocol == "binary" else "lines",
                ", ".join(f"{k}: {v}" for k, v in sorted(self.decoder.stats.rejected.items())),
            )
            self._logged_rejects, self._last_reject_log = total, now

    def finish(self) -> list[tuple[Frame, Frame | None]]:
        return [(frame, None) for frame in self.assembler.flush()]

    def info(self) -> dict[str, Any]:
        stats = self.decoder.stats
        now = time.monotonic()
        current = now - self._lost_at if self._lost_at is not None else 0.0
        return {
            "source": "serial",
            "port": self.spec.port,
            "protocol": self.spec.protocol,
            "port_state": self.state,
            "outages": self.outages,
            "outage_s": round(self.outage_secs_total + current, 3),
            "current_outage_s": round(current, 3),
            "reopen_attempts": self.reopen_attempts,
            "backlogged_reads": self.backlogged_reads,
            "silent_s": round(now - self._last_data, 3) if self._last_data is not None else None,
            "packets" if self.spec.protocol == "binary" else "lines": stats.units,
            "rejected": stats.rejects,
            "rejected_reasons": dict(stats.rejected),
            "discarded_bytes": stats.discarded_bytes,
            **self.assembler.info(),
        }

    def close(self) -> None:
        if self.state == "open":
            with contextlib.suppress(*self._errors):  # gone as we stopped: nothing to release
                self._port.close()


def _reason(error: BaseException) -> str:
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0]
