"""Input profiles for the actuator voltage V and the tip force F.

A profile maps sample indices to values, vectorised over a whole frame::

    zero                     0 everywhere
    step:AMPLITUDE@T0        AMPLITUDE from T0 seconds on        (step:15@0.05 volts)
    sine:AMPLITUDE:HZ        AMPLITUDE sin(2π HZ t)
    square:AMPLITUDE:HZ      +AMPLITUDE for the first half of each period, -AMPLITUDE after
    chirp:AMPLITUDE:F0:F1[:SECS]  linear sweep F0 → F1 Hz over SECS (default 1 s), repeated
    pulse:AMPLITUDE@T0:WIDTH AMPLITUDE between T0 and T0+WIDTH seconds
    prbs:AMPLITUDE[:BIT_HZ]  ±AMPLITUDE, maximum-length sequence (2^15-1 bits), default
                             2500 bits/s, for identification
    file:PATH.csv            two columns, time_s and value (a header line is allowed),
                             linearly interpolated, held at the last value after the end
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Profile:
    """A named function of time (seconds since the start of acquisition)."""

    spec: str
    function: Callable[[FloatArray], FloatArray]

    def __call__(self, t_s: FloatArray) -> FloatArray:
        return self.function(t_s)

    @property
    def is_zero(self) -> bool:
        return self.spec == "zero"


def _numbers(spec: str, text: str, count: tuple[int, ...]) -> list[float]:
    try:
        values = [float(part) for part in text.split(":")]
    except ValueError:
        raise ConfigError(f"profile {spec!r}: expected numbers separated by ':'") from None
    if len(values) not in count:
        raise ConfigError(f"profile {spec!r}: expected {' or '.join(map(str, count))} numbers")
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"profile {spec!r}: numbers must be finite")
    return values


def parse_profile(spec: str) -> Profile:
    """Parse a PROFILE string (see the module docstring); ConfigError if it is invalid."""
    kind, _, rest = spec.partition(":")
    if kind == "zero" and not rest:
        return Profile(spec, np.zeros_like)
    if kind == "step":
        amplitude_text, at, t0_text = rest.partition("@")
        (amplitude,) = _numbers(spec, amplitude_text, (1,))
        (t0,) = _numbers(spec, t0_text, (1,)) if at else (0.0,)
        return Profile(spec, lambda t: np.where(t >= t0, amplitude, 0.0))
    if kind == "pulse":
        amplitude_text, at, window = rest.partition("@")
        if not at:
            raise ConfigError(f"profile {spec!r}: expected pulse:AMPLITUDE@T0:WIDTH")
        (amplitude,) = _numbers(spec, amplitude_text, (1,))
        t0, width = _numbers(spec, window, (2,))
        return Profile(spec, lambda t: np.where((t >= t0) & (t < t0 + width), amplitude, 0.0))
    if kind == "sine":
        amplitude, hz = _numbers(spec, rest, (2,))
        return Profile(spec, lambda t: amplitude * np.sin(2 * np.pi * hz * t))
    if kind == "square":
        amplitude, hz = _numbers(spec, rest, (2,))
        _positive(spec, hz)
        return Profile(spec, lambda t: np.where((t * hz) % 1.0 < 0.5, amplitude, -amplitude))
    if kind == "chirp":
        values = _numbers(spec, rest, (3, 4))
        amplitude, f0, f1 = values[:3]
        sweep_s = values[3] if len(values) == 4 else 1.0
        _positive(spec, sweep_s)

        def chirp(t: FloatArray) -> FloatArray:
            tau = t % sweep_s
            phase = 2 * np.pi * (f0 * tau + (f1 - f0) * tau**2 / (2 * sweep_s))
            return amplitude * np.sin(phase)

        return Profile(spec, chirp)
    if kind == "prbs":
        values = _numbers(spec, rest, (1, 2))
        amplitude = values[0]
        bit_hz = values[1] if len(values) == 2 else 2500.0
        _positive(spec, bit_hz)
        from scipy.signal import max_len_seq

        bits = max_len_seq(15)[0].astype(np.float64) * 2 - 1

        def prbs(t: FloatArray) -> FloatArray:
            index = np.floor(t * bit_hz + 1e-9).astype(np.int64) % bits.size
            return np.asarray(amplitude * bits[index], dtype=np.float64)

        return Profile(spec, prbs)
    if kind == "file":
        return _file_profile(spec, Path(rest))
    raise ConfigError(
        f"unknown profile {spec!r}: use zero, step:A@T0, pulse:A@T0:W, sine:A:HZ, "
        "square:A:HZ, chirp:A:F0:F1[:SECS], prbs:A[:BIT_HZ] or file:PATH.csv"
    )


def _positive(spec: str, value: float) -> None:
    if value <= 0:
        raise ConfigError(f"profile {spec!r}: frequencies and durations must be positive")


def _file_profile(spec: str, path: Path) -> Profile:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as error:
        raise ConfigError(f"profile {spec!r}: cannot read {path}: {error.strerror}") from None
    rows: list[tuple[float, float]] = []
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        cells = [c.strip() for c in text.replace(";", ",").split(",")]
        try:
            t, value = float(cells[0]), float(cells[1])
        except (ValueError, IndexError):
            if not rows and number == 1:
                continue  # a header line
            raise ConfigError(f"profile {spec!r}: line {number} is not 'time_s,value'") from None
        rows.append((t, value))
    if not rows:
        raise ConfigError(f"profile {spec!r}: {path} has no rows")
    times = np.array([r[0] for r in rows])
    values = np.array([r[1] for r in rows])
    if np.any(np.diff(times) <= 0) or not np.all(np.isfinite(values)):
        raise ConfigError(f"profile {spec!r}: times must increase and values be finite")
    return Profile(spec, lambda t: np.interp(t, times, values))
