"""The two board protocols of the serial source, as pure codecs (docs/serial-protocol.md).

**line**: one sample per line, ``V_IN,V_OUT\\n`` (optionally ``\\r\\n``), two decimal numbers in
volts (or ADC counts, turned into volts by ``--scale``/``--offset``). Blank lines are ignored.
The protocol carries no counter: every line, parsable or not, is one sample slot, so an
unparsable line is a counted reject *and* a one-sample gap.

**binary**: packets of 1..64 samples with a 32-bit sample counter and a CRC::

    offset  size  field
    0       2     sync: 0xA5 0x5A
    2       1     version: 1
    3       1     n: samples in this packet, 1..64
    4       4     counter (u32 LE): the board's number of the packet's first sample (wraps)
    8       1     status: bit 0 a v_in sample sat on a rail, bit 1 a v_out sample did
    9       3     reserved: 0
    12      8n    n samples, each v_in (i32 LE) then v_out (i32 LE), in ADC counts
    12+8n   2     CRC-16/CCITT-FALSE (u16 LE) of bytes 2 .. 11+8n (version to last sample)

A jump of the counter is a gap of exactly that many samples. A packet whose header or CRC is
wrong is a reject; the decoder then resynchronises on the next sync that starts a valid
packet. Rejects are counted once per lost stretch (bytes between two good packets), so one
corrupted packet is one reject whatever false syncs its bytes contain.

Both decoders are fed bytes as they arrive and return `Chunk`s (see acquire.assembler) whose
indices are the board's sample numbers (binary: the unwrapped counter; line: the line count).
Parsing is vectorised per read (numpy over whole blocks), never a Python step per sample.
"""

from __future__ import annotations

import binascii
import re
import struct
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from microforce.acquire.assembler import Chunk

PROTOCOLS = ("line", "binary")

SYNC = b"\xa5\x5a"
VERSION = 1
MAX_PACKET_SAMPLES = 64
HEADER = struct.Struct("<2sBBIB3s")
assert HEADER.size == 12
CRC = struct.Struct("<H")
STATUS_V_IN_RAIL = 0x01
STATUS_V_OUT_RAIL = 0x02
COUNTER_MODULUS = 1 << 32
MAX_LINE_BYTES = 128
"""A line longer than this without a newline is garbage (a wrong baud rate, a binary stream)."""


def crc16_ccitt(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor
    (check value: ``crc16_ccitt(b"123456789") == 0x29B1``)."""
    return binascii.crc_hqx(data, 0xFFFF)


def packet_bytes(n_samples: int) -> int:
    return HEADER.size + 8 * n_samples + CRC.size


def encode_packet(
    counter: int,
    v_in_counts: npt.ArrayLike,
    v_out_counts: npt.ArrayLike,
    *,
    status: int = 0,
) -> bytes:
    """One binary packet (what a board's firmware sends)."""
    raw_in, raw_out = np.asarray(v_in_counts), np.asarray(v_out_counts)
    for raw in (raw_in, raw_out):
        if raw.size and (raw.min() < -(2**31) or raw.max() >= 2**31):
            raise ValueError("ADC counts must fit in a signed 32-bit integer")
    v_in, v_out = raw_in.astype("<i4"), raw_out.astype("<i4")
    n = int(v_in.shape[0])
    if not 1 <= n <= MAX_PACKET_SAMPLES or v_out.shape != v_in.shape:
        raise ValueError(f"a packet holds 1..{MAX_PACKET_SAMPLES} samples of both channels")
    samples = np.empty((n, 2), dtype="<i4")
    samples[:, 0], samples[:, 1] = v_in, v_out
    body = (
        HEADER.pack(SYNC, VERSION, n, counter % COUNTER_MODULUS, status, bytes(3))
        + samples.tobytes()
    )
    return body + CRC.pack(crc16_ccitt(body[2:]))


def encode_lines(v_in: npt.ArrayLike, v_out: npt.ArrayLike, *, decimals: int = 6) -> bytes:
    """Samples as line-protocol text (what a simple board prints)."""
    a = np.asarray(v_in, dtype=np.float64).tolist()
    b = np.asarray(v_out, dtype=np.float64).tolist()
    # A test and simulator helper, not a hot path of the pipeline: formatting is per sample.
    text = "".join(f"{x:.{decimals}f},{y:.{decimals}f}\n" for x, y in zip(a, b, strict=True))
    return text.encode("ascii")


@dataclass
class DecoderStats:
    """What a decoder threw away, by reason."""

    rejected: Counter[str] = field(default_factory=Counter)
    discarded_bytes: int = 0
    units: int = 0  # packets (binary) or lines (line) accepted

    @property
    def rejects(self) -> int:
        return sum(self.rejected.values())


class BinaryDecoder:
    """Bytes of the binary protocol in, chunks out (one per run of consecutive counters)."""

    def __init__(self) -> None:
        self.stats = DecoderStats()
        self._buffer = bytearray()
        self._lost_sync = True  # at a (re)open the first bytes may be mid-packet: not a reject
        self._counting = False  # whether the current stretch of bad bytes was counted
        self._last_raw: int | None = None
        self._last_index = 0

    def reset_stream(self) -> None:
        """The port was reopened: drop partial bytes, keep the counter's unwrapping."""
        self._buffer.clear()
        self._lost_sync = True
        self._counting = False

    def _unwrap(self, raw: int) -> int:
        if self._last_raw is None:
            index = raw
        else:
            delta = (raw - self._last_raw) % COUNTER_MODULUS
            if delta >= COUNTER_MODULUS // 2:
                delta -= COUNTER_MODULUS  # the counter went back (a board reset)
            index = self._last_index + delta
        self._last_raw, self._last_index = raw, index
        return index

    def _bad(self, reason: str, skipped: int) -> None:
        self.stats.discarded_bytes += skipped
        if not self._lost_sync:
            self._lost_sync = True
            self._counting = True
        if self._counting:
            self.stats.rejected[reason] += 1
            self._counting = False

    def feed(self, data: bytes) -> list[Chunk]:
        buffer = self._buffer
        buffer += data
        view = memoryview(buffer)
        packets: list[tuple[int, int, int, int]] = []  # (index, n, status, data offset)
        position = 0
        size = len(buffer)
        try:
            while True:
                start = buffer.find(SYNC, position)
                if start < 0:
                    # Keep a last byte that may be half a sync.
                    half = size - 1 >= position and buffer[-1] == SYNC[0]
                    keep = size - 1 if half else size
                    if keep > position:
                        self._bad("sync", keep - position)
                    position = keep
                    break
                if start > position:
                    self._bad("sync", start - position)
                if size - start < HEADER.size:
                    position = start
                    break
                _sync, version, n, counter, status, reserved = HEADER.unpack_from(view, start)
                if version != VERSION or not 1 <= n <= MAX_PACKET_SAMPLES or any(reserved):
                    self._bad("header", 1)
                    position = start + 1
                    continue
                end = start + packet_bytes(n)
                if end > size:
                    position = start
                    break
                (crc,) = CRC.unpack_from(view, end - CRC.size)
                if crc != crc16_ccitt(view[start + 2 : end - CRC.size]):
                    self._bad("crc", 1)
                    position = start + 1
                    continue
                packets.append((self._unwrap(counter), n, status, start + HEADER.size))
                self._lost_sync = False
                self._counting = False
                self.stats.units += 1
                position = end
            chunks = self._chunks(view, packets)
        finally:
            view.release()
        del buffer[:position]
        return chunks

    def _chunks(self, view: memoryview, packets: list[tuple[int, int, int, int]]) -> list[Chunk]:
        """Gather the packets' samples in one array, cut where the counter is not consecutive."""
        if not packets:
            return []
        raw = b"".join(view[offset : offset + 8 * n] for _i, n, _s, offset in packets)
        samples = np.frombuffer(raw, dtype="<i4").reshape(-1, 2).astype(np.float64)
        rail_bits = STATUS_V_IN_RAIL | STATUS_V_OUT_RAIL
        rails = np.repeat(
            np.array([status & rail_bits for _i, _n, status, _o in packets]) != 0,
            [n for _i, n, _s, _o in packets],
        )
        chunks: list[Chunk] = []
        first, row, run_start, expected = packets[0][0], 0, 0, packets[0][0]
        for index, n, _status, _offset in packets:
            if index != expected:
                chunks.append(_chunk(first, samples, rails, run_start, row))
                first, run_start = index, row
            row += n
            expected = index + n
        chunks.append(_chunk(first, samples, rails, run_start, row))
        return chunks


def _chunk(
    index: int, samples: npt.NDArray[np.float64], rails: npt.NDArray[np.bool_], a: int, b: int
) -> Chunk:
    rail = rails[a:b]
    return Chunk(
        index=index,
        v_in=samples[a:b, 0].copy(),
        v_out=samples[a:b, 1].copy(),
        rail=rail if rail.any() else None,
    )


# The shape of a block of good lines: checked in one C call before numpy parses the numbers.
_LINES = re.compile(rb"(?:[-+0-9.eE]+,[-+0-9.eE]+\n)*")
_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


class LineDecoder:
    """Bytes of the line protocol in, chunks out; every line is one sample slot."""

    def __init__(self) -> None:
        self.stats = DecoderStats()
        self._partial = b""
        self._index = 0
        self._skip_first = True  # at a (re)open the first line may be cut: not a reject

    def reset_stream(self) -> None:
        self._partial = b""
        self._skip_first = True

    def feed(self, data: bytes) -> list[Chunk]:
        text = self._partial + data
        end = text.rfind(b"\n")
        if end < 0:
            if len(text) > MAX_LINE_BYTES:
                self._reject("too_long", len(text))
                text = b""
            self._partial = text
            return []
        block, self._partial = text[: end + 1], text[end + 1 :]
        if len(self._partial) > MAX_LINE_BYTES:
            self._reject("too_long", len(self._partial))
            self._partial = b""
        if self._skip_first:
            self._skip_first = False
            cut = block.find(b"\n")
            self.stats.discarded_bytes += cut + 1
            block = block[cut + 1 :]
        if b"\r" in block:
            block = block.replace(b"\r", b"")
        if not block:
            return []
        fast = self._parse_block(block)
        if fast is not None:
            return [fast]
        return self._parse_lines(block)

    def _parse_block(self, block: bytes) -> Chunk | None:
        lines = block.count(b"\n")
        if _LINES.fullmatch(block) is None:
            return None
        try:
            values = np.fromstring(block.replace(b"\n", b","), dtype=np.float64, sep=",")
        except ValueError:
            return None
        if values.shape[0] != 2 * lines:
            return None
        values = values.reshape(lines, 2)
        chunk = Chunk(self._index, values[:, 0].copy(), values[:, 1].copy())
        self._index += lines
        self.stats.units += lines
        return chunk

    def _parse_lines(self, block: bytes) -> list[Chunk]:
        """The slow path, for a block with a bad line in it: one line at a time."""
        chunks: list[Chunk] = []
        good: list[tuple[float, float]] = []
        first = self._index
        for raw_line in block.split(b"\n")[:-1]:
            line = raw_line.strip()
            if not line:
                continue
            parts = line.split(b",")
            if len(parts) == 2 and all(_NUMBER.fullmatch(p.strip()) for p in parts):
                good.append((float(parts[0]), float(parts[1])))
                self.stats.units += 1
            else:
                self._reject("parse", len(line) + 1)
                if good:
                    chunks.append(_line_chunk(first, good))
                    good = []
                first = self._index + 1
            self._index += 1
        if good:
            chunks.append(_line_chunk(first, good))
        return chunks

    def _reject(self, reason: str, n_bytes: int) -> None:
        self.stats.rejected[reason] += 1
        self.stats.discarded_bytes += n_bytes


def _line_chunk(first: int, good: list[tuple[float, float]]) -> Chunk:
    values = np.asarray(good, dtype=np.float64)
    return Chunk(first, values[:, 0].copy(), values[:, 1].copy())


def decoder_for(protocol: str) -> BinaryDecoder | LineDecoder:
    if protocol == "binary":
        return BinaryDecoder()
    if protocol == "line":
        return LineDecoder()
    raise ValueError(f"unknown protocol {protocol!r}")
