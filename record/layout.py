"""The layout of a microforce recording: its encodings, schemas and metadata names.

See docs/recording.md:
- one channel per Zenoh key (topic = the key, e.g. ``microforce/s1/adc``), message encoding
  ``microforce.frame.v1`` for frames (payload = the frame bytes, unchanged) or ``json`` for
  status messages;
- one schema record per encoding: ``microforce.frame.v1`` carries the byte layout table;
- publish_time = acquisition time of the frame's first sample, log_time = receive time,
  sequence = frame seq (low 32 bits);
- zstd chunks; metadata records ``microforce.run`` (configuration, host, versions),
  ``microforce.model.<sensor>`` (the model in use, as JSON under the key ``json``) and, written
  when the file is finished, ``microforce.stats`` (frames, gaps and rejections per stream).
"""

from __future__ import annotations

from microforce.bus import frame as wire

FRAME_ENCODING = wire.ENCODING
STATUS_ENCODING = "json"
FRAME_SCHEMA_NAME = "microforce.frame.v1"
FRAME_SCHEMA_ENCODING = "x-microforce-layout"  # text: the byte layout (bus/frame.py docstring)
STATUS_SCHEMA_NAME = "microforce.status.v1"
RUN_METADATA = "microforce.run"
MODEL_METADATA_PREFIX = "microforce.model."
KNOWN_ENCODINGS = (FRAME_ENCODING, STATUS_ENCODING)
MCAP_MAGIC = b"\x89MCAP0\r\n"
STATS_METADATA = "microforce.stats"


ZSTD_LEVEL = 1
"""The recorder's chunks: level 1 compresses sensor frames about twice as fast as mcap's
default (3) at a slightly better ratio (`microforce bench recorder` measures the writer)."""
