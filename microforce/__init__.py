"""microforce: an acquisition pipeline for strain-gauge micro-force sensors.

The one installed package. Its subpackages are the project's top-level folders:
`microforce.bus` (the shared wire formats, key space and process kit), `microforce.acquire`,
`microforce.estimate`, `microforce.record`, `microforce.visualize` and `microforce.deploy`.

The frame codec, for any tool that reads the force keys::

    from microforce import decode_frame
    frame = decode_frame(sample.payload.to_bytes())   # -> microforce.Frame
    frame.sensor, frame.seq, frame.t0_ns, frame.period_ns, frame.channels["force_n"]

A malformed payload raises `microforce.FrameError` (a ValueError) saying what is wrong.
Recordings: ``microforce.record.load("session.mcap")``.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from microforce.bus.errors import FrameError, MicroforceError
from microforce.bus.frame import ENCODING, Frame, decode_frame, encode_frame

SUBPACKAGES = ("bus", "acquire", "estimate", "record", "visualize", "deploy")

__all__ = [
    "ENCODING",
    "Frame",
    "FrameError",
    "MicroforceError",
    "decode_frame",
    "encode_frame",
]


def __getattr__(name: str) -> ModuleType:
    """``microforce.record`` and the other subpackages, imported on first use."""
    if name in SUBPACKAGES:
        return importlib.import_module(f"microforce.{name}")
    raise AttributeError(f"module 'microforce' has no attribute {name!r}")
