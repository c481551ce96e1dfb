"""microforce.bus: what every microforce process shares: the wire formats (frames, status
and control messages, the model file), the Zenoh key space with each key's QoS, and the
process kit (docs/developing.md).

Other tools use the frame codec through the top-level package::

    from microforce import decode_frame, encode_frame, Frame, FrameError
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
