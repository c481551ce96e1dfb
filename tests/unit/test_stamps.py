"""Timing stamps round-trip, are told apart from other attachments, and split a frame's
latency into hops that add up to the whole."""

from __future__ import annotations

import pytest

from microforce.bus.stamps import (
    STAMPS,
    Hops,
    Stamps,
    derived_stamps,
    read_stamps,
    source_put_ns,
    source_stamps,
)

pytestmark = pytest.mark.unit


def test_stamps_round_trip_and_an_adc_frame_carries_only_its_put() -> None:
    assert read_stamps(derived_stamps(1, 2, 3)) == Stamps(1, 2, 3)
    assert read_stamps(source_stamps(10)) == Stamps(10, 0, 0)
    assert Stamps(4, 5, 6).encode() == derived_stamps(4, 5, 6)
    assert len(source_stamps(1)) == STAMPS.size == 28


@pytest.mark.parametrize("attachment", [None, b"", b"microforce-wake", b"MFST" + bytes(20),
                                        b"XXXX" + bytes(24)])  # fmt: skip
def test_anything_else_is_no_stamps(attachment: bytes | None) -> None:
    assert read_stamps(attachment) is None
    assert source_put_ns(attachment) == 0


def test_hops_add_up_to_the_latency_beyond_the_frame() -> None:
    stamps = Stamps(source_put_ns=1_100, estimator_received_ns=1_400, estimator_put_ns=1_600)
    hops = Hops.of(stamps, frame_end_ns=1_000, received_ns=1_900)
    assert (hops.pacing, hops.to_estimator, hops.estimator, hops.to_consumer) == (100, 300, 200,
                                                                                  300)  # fmt: skip
    assert hops.total == 900 == sum((hops.pacing, hops.to_estimator, hops.estimator,
                                     hops.to_consumer))  # fmt: skip


def test_a_frame_without_stamps_has_only_its_total() -> None:
    assert Hops.of(None, frame_end_ns=10, received_ns=25) == Hops(None, None, None, None, 15)
    replayed = Hops.of(Stamps(0, 40, 50), frame_end_ns=10, received_ns=60)
    assert (replayed.pacing, replayed.to_estimator, replayed.estimator) == (None, None, 10)
    assert replayed.to_consumer == 10 and replayed.total == 50
