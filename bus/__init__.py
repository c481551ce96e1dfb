"""bus: what every microforce process shares — the Zenoh key space, the frame codec, the
sensor model, session and status helpers.

The public Python API for other tools::

    from microforce import bus
    frame = bus.decode_frame(sample.payload.to_bytes())   # -> bus.Frame
    frame.sensor, frame.seq, frame.t0_ns, frame.period_ns, frame.channels["force_n"]
    payload = bus.encode_frame(frame)

A malformed payload raises `bus.FrameError` (a ValueError) with a message saying what is wrong.
"""

from microforce.bus.errors import (
    ConfigError,
    FrameError,
    MicroforceError,
    ModelError,
    RecordingError,
)
from microforce.bus.frame import (
    ENCODING,
    FLAG_CLIPPED,
    FLAG_FORCE_STEP,
    FLAG_REPLAYED,
    Frame,
    decode_frame,
    encode_frame,
)

__all__ = [
    "ENCODING",
    "FLAG_CLIPPED",
    "FLAG_FORCE_STEP",
    "FLAG_REPLAYED",
    "ConfigError",
    "Frame",
    "FrameError",
    "MicroforceError",
    "ModelError",
    "RecordingError",
    "decode_frame",
    "encode_frame",
]
