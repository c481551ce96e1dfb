"""The two adc channels of a real front end: where each comes from, and how it becomes volts.

Every source (file or serial) reads two raw series, ``v_in`` (the actuator voltage) and
``v_out`` (the gauge chain's output), in its own units (a TDMS channel's engineering units, a
WAV file's full-scale fraction, ADC counts), and turns them into volts with one affine map per
channel: ``volts = raw * scale + offset`` (``--scale v_in=X``, ``--offset v_in=X``). The map is
applied to whole blocks (vectorised), never per sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError

FloatArray = npt.NDArray[np.float64]
CHANNELS = ("v_in", "v_out")
"""The channel names the flags use; the frames carry them as ``v_in_v`` and ``v_out_v``."""


def parse_assignments(flag: str, values: Sequence[str], *, numeric: bool) -> dict[str, str | float]:
    """``["v_in=X", "v_out=Y"]`` from a repeatable ``--flag NAME=VALUE`` into a dict.

    Each name must be one of CHANNELS and given at most once; with `numeric` the value must
    be a finite number.
    """
    out: dict[str, str | float] = {}
    for item in values:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not value:
            raise ConfigError(f"{flag} {item!r}: expected NAME=VALUE with NAME v_in or v_out")
        if name not in CHANNELS:
            raise ConfigError(f"{flag} {item!r}: channel must be v_in or v_out, not {name!r}")
        if name in out:
            raise ConfigError(f"{flag} {name} given twice")
        if numeric:
            try:
                number = float(value)
            except ValueError:
                raise ConfigError(f"{flag} {item!r}: {value!r} is not a number") from None
            if not math.isfinite(number):
                raise ConfigError(f"{flag} {item!r}: must be finite")
            out[name] = number
        else:
            out[name] = value
    return out


@dataclass(frozen=True)
class Scaling:
    """``volts = raw * scale + offset``, per channel."""

    v_in_scale: float = 1.0
    v_in_offset_v: float = 0.0
    v_out_scale: float = 1.0
    v_out_offset_v: float = 0.0

    def __post_init__(self) -> None:
        for name in ("v_in_scale", "v_out_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value != 0):
                raise ConfigError(f"--scale {name[:-6]}: must be a finite non-zero number")

    @classmethod
    def from_flags(cls, scales: Sequence[str], offsets: Sequence[str]) -> Scaling:
        scale = parse_assignments("--scale", scales, numeric=True)
        offset = parse_assignments("--offset", offsets, numeric=True)
        return cls(
            v_in_scale=float(scale.get("v_in", 1.0)),
            v_in_offset_v=float(offset.get("v_in", 0.0)),
            v_out_scale=float(scale.get("v_out", 1.0)),
            v_out_offset_v=float(offset.get("v_out", 0.0)),
        )

    def v_in(self, raw: npt.ArrayLike) -> FloatArray:
        return _affine(raw, self.v_in_scale, self.v_in_offset_v)

    def v_out(self, raw: npt.ArrayLike) -> FloatArray:
        return _affine(raw, self.v_out_scale, self.v_out_offset_v)

    def describe(self) -> dict[str, float]:
        return {
            "v_in_scale": self.v_in_scale,
            "v_in_offset_v": self.v_in_offset_v,
            "v_out_scale": self.v_out_scale,
            "v_out_offset_v": self.v_out_offset_v,
        }


def _affine(raw: npt.ArrayLike, scale: float, offset: float) -> FloatArray:
    volts = np.asarray(raw, dtype=np.float64)
    # Skip the identity's multiply and add: a file already in volts passes bit for bit.
    if scale != 1.0:
        volts = volts * scale
    if offset != 0.0:
        volts = volts + offset
    return np.ascontiguousarray(volts)
