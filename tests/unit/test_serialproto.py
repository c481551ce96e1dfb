"""The board protocols: packets and lines decode back to the samples, faults are counted."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from microforce.acquire.assembler import Chunk
from microforce.acquire.serialproto import (
    COUNTER_MODULUS,
    STATUS_V_OUT_RAIL,
    BinaryDecoder,
    LineDecoder,
    crc16_ccitt,
    encode_lines,
    encode_packet,
    packet_bytes,
)

pytestmark = pytest.mark.unit


def pieces(data: bytes, rng: np.random.Generator, largest: int = 700) -> list[bytes]:
    """`data` cut at random places, as reads from a port return it."""
    cuts = np.sort(rng.integers(0, len(data), size=len(data) // max(1, largest // 2)))
    return [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]


def feed_all(decoder: BinaryDecoder | LineDecoder, parts: list[bytes]) -> list[Chunk]:
    chunks: list[Chunk] = []
    for part in parts:
        chunks.extend(decoder.feed(part))
    return chunks


def joined(chunks: list[Chunk]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    index = np.concatenate([c.index + np.arange(c.n_samples) for c in chunks])
    return (
        index,
        np.concatenate([c.v_in for c in chunks]),
        np.concatenate([c.v_out for c in chunks]),
    )


def packets(counter: int, v_in: np.ndarray, v_out: np.ndarray, n: int) -> list[bytes]:
    return [
        encode_packet(counter + a, v_in[a : a + n], v_out[a : a + n])
        for a in range(0, v_in.shape[0], n)
    ]


def test_the_crc_is_crc16_ccitt_false() -> None:
    """The documented check value of CRC-16/CCITT-FALSE, which the C reference reproduces."""
    assert crc16_ccitt(b"123456789") == 0x29B1


def test_a_packet_has_the_documented_layout() -> None:
    """Byte by byte as docs/serial-protocol.md gives it."""
    packet = encode_packet(0x01020304, [1, -1], [256, -2], status=STATUS_V_OUT_RAIL)
    assert len(packet) == packet_bytes(2) == 12 + 16 + 2
    assert packet[:12] == bytes([0xA5, 0x5A, 1, 2, 4, 3, 2, 1, 0x02, 0, 0, 0])
    assert packet[12:16] == (1).to_bytes(4, "little", signed=True)
    assert packet[16:20] == (256).to_bytes(4, "little", signed=True)
    assert packet[20:24] == (-1).to_bytes(4, "little", signed=True)
    assert packet[-2:] == crc16_ccitt(packet[2:-2]).to_bytes(2, "little")


def test_binary_stream_cut_anywhere_decodes_to_every_sample_with_its_counter() -> None:
    """Packets split across reads at random places give back every count, in order."""
    rng = np.random.default_rng(1)
    v_in = rng.integers(-(2**23), 2**23, 10_000)
    v_out = rng.integers(-(2**15), 2**15, 10_000)
    data = b"".join(packets(1000, v_in, v_out, 25))
    decoder = BinaryDecoder()
    index, got_in, got_out = joined(feed_all(decoder, pieces(data, rng)))
    assert_array_equal(index, 1000 + np.arange(10_000))
    assert_array_equal(got_in, v_in)
    assert_array_equal(got_out, v_out)
    assert decoder.stats.rejects == 0 and decoder.stats.discarded_bytes == 0
    assert decoder.stats.units == 400


def test_the_counter_unwraps_past_two_to_the_32() -> None:
    """A counter that wraps keeps counting up: no gap, no restart."""
    v = np.zeros(100, dtype=np.int64)
    data = b"".join(packets(COUNTER_MODULUS - 50, v, v, 10))
    chunks = BinaryDecoder().feed(data)
    assert len(chunks) == 1
    assert chunks[0].index == COUNTER_MODULUS - 50 and chunks[0].n_samples == 100


def test_a_counter_jump_splits_the_chunks_at_exactly_the_missing_samples() -> None:
    """Samples 500..536 never sent: the next chunk starts at 537."""
    v = np.arange(1000, dtype=np.int64)
    all_packets = packets(0, v, v, 1)
    data = b"".join(all_packets[:500] + all_packets[537:])
    chunks = BinaryDecoder().feed(data)
    assert [(c.index, c.n_samples) for c in chunks] == [(0, 500), (537, 463)]


def test_each_corrupted_packet_is_one_reject_and_its_samples_are_missing() -> None:
    """A flipped byte fails the CRC: one reject per damaged packet, whatever false syncs its
    bytes hold; the good packets around it all arrive."""
    rng = np.random.default_rng(2)
    v_in = np.full(5000, 0x5AA55AA5, dtype=np.int64)  # sync-like bytes in the data
    v_out = rng.integers(-1000, 1000, 5000)
    all_packets = [bytearray(p) for p in packets(0, v_in, v_out, 25)]
    damaged = [3, 50, 51, 120]
    for k in damaged:
        all_packets[k][12 + 8 * 5] ^= 0x10
    decoder = BinaryDecoder()
    chunks = feed_all(decoder, pieces(b"".join(bytes(p) for p in all_packets), rng))
    index, got_in, _ = joined(chunks)
    expected = np.array([i for i in range(5000) if i // 25 not in damaged])
    assert_array_equal(index, expected)
    assert_array_equal(got_in, v_in[expected])
    assert decoder.stats.rejected == {"crc": 3}  # packets 50 and 51 are one lost stretch


def test_garbage_between_packets_is_one_reject_and_costs_no_sample() -> None:
    """Noise on the line between two packets: discarded, counted once."""
    v = np.arange(50, dtype=np.int64)
    first, second = packets(0, v, v, 25)
    decoder = BinaryDecoder()
    chunks = decoder.feed(first + b"\x00\x13\xa5\x99garbage" + second)
    assert [(c.index, c.n_samples) for c in chunks] == [(0, 50)]
    assert decoder.stats.rejects == 1
    assert decoder.stats.discarded_bytes == 11


def test_bytes_before_the_first_packet_after_an_open_are_not_a_reject() -> None:
    """A port opened mid-packet: the partial packet is skipped silently (but counted as
    discarded bytes)."""
    v = np.arange(50, dtype=np.int64)
    first, second = packets(0, v, v, 25)
    decoder = BinaryDecoder()
    chunks = decoder.feed(first[7:] + second)
    assert [(c.index, c.n_samples) for c in chunks] == [(25, 25)]
    assert decoder.stats.rejects == 0 and decoder.stats.discarded_bytes == len(first) - 7


def test_rail_bits_mark_the_packets_samples() -> None:
    v = np.zeros(50, dtype=np.int64)
    data = encode_packet(0, v[:25], v[:25]) + encode_packet(25, v[:25], v[:25], status=2)
    (chunk,) = BinaryDecoder().feed(data)
    assert chunk.rail is not None
    assert_array_equal(chunk.rail, np.arange(50) >= 25)


def test_lines_cut_anywhere_decode_to_every_sample() -> None:
    """The vectorised path reads back what the board printed, to its decimals."""
    rng = np.random.default_rng(3)
    v_in, v_out = rng.normal(0, 5, 20_000), rng.normal(0, 0.02, 20_000)
    decoder = LineDecoder()
    decoder.reset_stream()
    decoder._skip_first = False  # the stream starts on a line boundary here
    index, got_in, got_out = joined(feed_all(decoder, pieces(encode_lines(v_in, v_out), rng)))
    assert_array_equal(index, np.arange(20_000))
    np.testing.assert_allclose(got_in, v_in, atol=5.1e-7, rtol=0)
    np.testing.assert_allclose(got_out, v_out, atol=5.1e-7, rtol=0)
    assert decoder.stats.rejects == 0


def test_a_bad_line_is_one_reject_and_a_one_sample_gap() -> None:
    """Without a counter each line holds one sample's place: the samples after a bad line
    keep their index."""
    text = b"1.0,2.0\r\n3.0,4.0\n\n3.x,4.0\n5.0,6.0\n-7e-3,+8\n"
    decoder = LineDecoder()
    decoder._skip_first = False
    chunks = decoder.feed(text)
    assert [(c.index, c.v_in.tolist(), c.v_out.tolist()) for c in chunks] == [
        (0, [1.0, 3.0], [2.0, 4.0]),
        (3, [5.0, -7e-3], [6.0, 8.0]),
    ]
    assert decoder.stats.rejected == {"parse": 1}


def test_the_first_line_after_an_open_is_skipped_and_a_runaway_line_rejected() -> None:
    """A port opened mid-line: the cut first line is dropped silently; 300 bytes without a
    newline (a wrong baud rate) are one reject."""
    decoder = LineDecoder()
    (chunk,) = decoder.feed(b"34,0.5\n1,2\n")
    assert (chunk.index, chunk.v_in.tolist(), chunk.v_out.tolist()) == (0, [1.0], [2.0])
    assert decoder.stats.discarded_bytes == 7 and decoder.stats.rejects == 0
    assert decoder.feed(b"x" * 300) == []
    assert decoder.stats.rejected == {"too_long": 1}
