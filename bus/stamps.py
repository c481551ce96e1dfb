"""Timing stamps: when a frame was put and taken along the live path, beside the frame.

Wire format ``microforce.stamps.v1``, a Zenoh attachment of a frame's put (the frame itself is
unchanged; recordings keep the frame only)::

    offset size  field
    0      4     magic  b"MFST"
    4      8     source_put_ns (i64): the front end put the adc frame
    12     8     estimator_received_ns (i64): the estimator took the adc frame from Zenoh
    20     8     estimator_put_ns (i64): the estimator put this derived frame

Each time is the wall clock (ns since the Unix epoch) of the host that stamped it, 0 where
not known: an adc frame carries only ``source_put_ns``; a derived frame carries all three
(``source_put_ns`` is 0 when the adc frame had no stamps, e.g. a replay). Against the frame's
own times (the end of its samples, ``t0_ns + duration_ns``) and a consumer's receipt, they
split the latency of a force frame into its hops (`Hops`); across hosts, only as well as
their clocks agree (PTP, or one kernel: network namespaces).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

STAMPS = struct.Struct("<4sqqq")
MAGIC = b"MFST"


@dataclass(frozen=True)
class Stamps:
    """The stamps of one frame (ns since the Unix epoch; 0 = not known)."""

    source_put_ns: int = 0
    estimator_received_ns: int = 0
    estimator_put_ns: int = 0

    def encode(self) -> bytes:
        return STAMPS.pack(
            MAGIC, self.source_put_ns, self.estimator_received_ns, self.estimator_put_ns
        )


def source_stamps(put_ns: int) -> bytes:
    """The attachment of an adc frame put at `put_ns`."""
    return STAMPS.pack(MAGIC, put_ns, 0, 0)


def derived_stamps(source_put_ns: int, received_ns: int, put_ns: int) -> bytes:
    """The attachment of a derived frame."""
    return STAMPS.pack(MAGIC, source_put_ns, received_ns, put_ns)


def read_stamps(attachment: bytes | None) -> Stamps | None:
    """The stamps in an attachment, or None if it holds none (absent, or something else)."""
    if attachment is None or len(attachment) != STAMPS.size or attachment[:4] != MAGIC:
        return None
    _, source, received, put = STAMPS.unpack(attachment)
    return Stamps(source, received, put)


_SOURCE = struct.Struct("<4sq")  # the magic and source_put_ns


def source_put_ns(attachment: bytes | None) -> int:
    """An adc frame's ``source_put_ns`` (0 when it carries no stamps)."""
    if attachment is None or len(attachment) != STAMPS.size:
        return 0
    magic, put_ns = _SOURCE.unpack_from(attachment)
    return int(put_ns) if magic == MAGIC else 0


@dataclass(frozen=True)
class Hops:
    """One derived frame's latency, hop by hop (ns; None where a stamp is missing).

    ``pacing``: frame end → the front end's put (its wait for the last sample's deadline,
    and its wake-up); ``to_estimator``: that put → the estimator's receipt (the network: one
    link, or two and a router); ``estimator``: receipt → put of the derived frame (decode,
    filter, encode); ``to_consumer``: that put → the consumer's receipt; ``total``: frame end
    → the consumer's receipt, the sum of the four.
    """

    pacing: int | None
    to_estimator: int | None
    estimator: int | None
    to_consumer: int | None
    total: int

    @classmethod
    def of(cls, stamps: Stamps | None, *, frame_end_ns: int, received_ns: int) -> Hops:
        total = received_ns - frame_end_ns
        if stamps is None or not stamps.estimator_put_ns:
            return cls(None, None, None, None, total)
        source = stamps.source_put_ns or None
        return cls(
            pacing=None if source is None else source - frame_end_ns,
            to_estimator=None if source is None else stamps.estimator_received_ns - source,
            estimator=stamps.estimator_put_ns - stamps.estimator_received_ns,
            to_consumer=received_ns - stamps.estimator_put_ns,
            total=total,
        )
