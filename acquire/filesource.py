"""`acquire --source file`: a lab's recorded signals as adc frames, streamed in blocks.

The file's samples become frames on the sensor clock exactly as the simulator's do: sample k
of the timeline is at ``start_ns + k * period_ns`` (start_ns: the host's wall time when
publishing begins), so consecutive frames are contiguous and ``--pace realtime`` publishes
each when its last sample would have been acquired. With ``--loop`` the file starts again
at its end and the timeline goes on (seq keeps counting, t0 keeps advancing). Memory is one
block (``BLOCK_SAMPLES``) whatever the file's length.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from microforce.acquire.assembler import Chunk, FixedClock, FrameAssembler
from microforce.acquire.channels import Scaling
from microforce.acquire.readers import READ_ERRORS, FileSpec, Reader, open_reader, read_failure
from microforce.bus.errors import ConfigError
from microforce.bus.frame import Frame

log = logging.getLogger("microforce")
BLOCK_SAMPLES = 25_000
"""Samples read per block (1 s at 25 kHz: 400 kB of float64 per channel pair)."""


def check_rate(
    spec: FileSpec, file_rate_hz: float | None, period_ns: int, model_name: str
) -> float:
    """The rate to use (``--rate-hz`` over the file's own); refuse one that does not match the
    model's sample period."""
    rate = spec.rate_hz if spec.rate_hz is not None else file_rate_hz
    if rate is None:
        raise ConfigError(
            f"--input {spec.path}: the file states no sample rate; pass --rate-hz "
            f"(the model expects {1e9 / period_ns:g} Hz)"
        )
    file_period_ns = 1e9 / rate
    if abs(file_period_ns - period_ns) > max(0.5, 1e-6 * period_ns):
        raise ConfigError(
            f"--input {spec.path}: sample rate {rate:g} Hz does not match the model's "
            f"{1e9 / period_ns:g} Hz ({model_name}): resample the file, or pass --model with a "
            f"model identified at {rate:g} Hz"
        )
    if (
        spec.rate_hz is not None
        and file_rate_hz is not None
        and abs(rate - file_rate_hz) > 1e-9 * rate
    ):
        log.warning(
            "--rate-hz %g overrides the %g Hz that %s states", rate, file_rate_hz, spec.path.name
        )
    return rate


class FileSource:
    """Frames from one file (see the module docstring)."""

    publishes_truth = False
    paced = True

    def __init__(
        self,
        spec: FileSpec,
        *,
        sensor: str,
        frame_samples: int,
        period_ns: int,
        model_name: str,
        scaling: Scaling,
        loop: bool = False,
        max_samples: int | None = None,
    ) -> None:
        self.spec = spec
        self.reader: Reader = open_reader(spec)
        try:
            self.rate_hz = check_rate(spec, self.reader.rate_hz, period_ns, model_name)
        except BaseException:
            self.reader.close()
            raise
        self.loop = loop
        self.max_samples = max_samples
        self.frame_samples = frame_samples
        self.clock = FixedClock(period_ns)
        self.assembler = FrameAssembler(
            sensor=sensor,
            frame_samples=frame_samples,
            period_ns=period_ns,
            scaling=scaling,
            clock=self.clock,
        )
        self.passes = 0
        self._offset = 0  # index of the current pass's first sample on the timeline
        self._done = False
        self._failure: str | None = None
        self._covered = 0  # timeline samples handed to the assembler (incl. gaps)

    @property
    def finished(self) -> bool:
        return self._done

    @property
    def failure(self) -> str | None:
        return self._failure

    def begin(self, start_ns: int) -> None:
        self.clock.start_ns = start_ns

    def _read(self, n: int) -> list[Chunk]:
        try:
            return self.reader.read(n)
        except READ_ERRORS as error:
            self._failure = read_failure(self.spec.path, error)
            log.error("%s", self._failure)
            return []

    def next_block(self, max_frames: int) -> list[tuple[Frame, Frame | None]]:
        want = max(1, max_frames) * self.frame_samples
        frames: list[Frame] = []
        got = 0
        while got < want and not self._done:
            chunks = self._read(min(BLOCK_SAMPLES, want - got))
            if not chunks:
                if self._failure is None and self.loop and self.reader.end_index() > 0:
                    self._offset += self.reader.end_index()
                    self.passes += 1
                    self.reader.rewind()
                    continue
                self._done = True
                break
            if self._offset:
                chunks = [Chunk(c.index + self._offset, c.v_in, c.v_out, c.rail) for c in chunks]
            chunks = self._cap(chunks)
            frames.extend(self.assembler.push(chunks))
            got += sum(c.n_samples for c in chunks)
        if self._done:
            frames.extend(self.assembler.flush())
        return [(frame, None) for frame in frames]

    def _cap(self, chunks: list[Chunk]) -> list[Chunk]:
        """Stop at --duration: no sample beyond `max_samples` on the timeline."""
        if self.max_samples is None:
            return chunks
        out = []
        for chunk in chunks:
            room = self.max_samples - chunk.index
            if room <= 0:
                self._done = True
                break
            if chunk.n_samples >= room:
                rail = None if chunk.rail is None else chunk.rail[:room]
                out.append(Chunk(chunk.index, chunk.v_in[:room], chunk.v_out[:room], rail))
                self._done = True
                break
            out.append(chunk)
        return out

    def finish(self) -> list[tuple[Frame, Frame | None]]:
        return [(frame, None) for frame in self.assembler.flush()]

    def info(self) -> dict[str, Any]:
        position_s = self.assembler.next_index or 0
        return {
            "source": "file",
            "input": str(self.spec.path),
            **self.reader.describe(),
            "rate_hz": round(self.rate_hz, 6),
            "loop": self.loop,
            "passes": self.passes,
            "position_s": round(position_s / self.rate_hz, 3),
            "rejected_rows": dict(self.reader.rejected),
            **self.assembler.info(),
        }

    def close(self) -> None:
        self.reader.close()


def max_samples_for(duration_secs: float | None, frame_samples: int, period_s: float) -> int | None:
    """--duration as samples: whole frames covering it, as the simulator counts them."""
    if duration_secs is None:
        return None
    frame_secs = frame_samples * period_s
    return max(1, math.ceil(duration_secs / frame_secs - 1e-9)) * frame_samples
