"""Regression tests for what the fuzzer found in damaged recordings: each reader answers with
one RecordingError, never a traceback (zstd's and lz4's own errors, undeclared channels)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType

from microforce import record
from microforce.bus.errors import RecordingError
from microforce.bus.frame import Frame, encode_frame
from microforce.record.export import ExportConfig
from microforce.record.export import run as export_run
from microforce.record.reader import read_messages
from microforce.record.recover import recover
from microforce.record.writer import SessionWriter

pytestmark = pytest.mark.unit


def recording(path: Path, compression: CompressionType) -> tuple[int, int]:
    """A small recording; (offset, length) of its last chunk (the first holds the channel
    records, without which recover could salvage no message)."""
    rng = np.random.default_rng(5)
    with SessionWriter(path, chunk_size=4096, compression=compression) as writer:
        for seq in range(20):
            frame = Frame(
                sensor="s1", seq=seq, t0_ns=10**18 + seq * 10**7, period_ns=40_000,
                channels={"v_in_v": rng.standard_normal(64), "v_out_v": rng.standard_normal(64)},
            )  # fmt: skip
            writer.write_frame("microforce/s1/adc", encode_frame(frame), log_time_ns=frame.t0_ns,
                               frame=frame)  # fmt: skip
    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None
    last = summary.chunk_indexes[-1]
    return last.chunk_start_offset, last.chunk_length


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
def test_a_damaged_compressed_chunk_is_one_recording_error(
    tmp_path: Path, compression: CompressionType
) -> None:
    """Bytes changed inside a chunk's compressed data: zstd raised ZstdError and lz4
    RuntimeError through export and replay; now RecordingError, and recover skips it."""
    path = tmp_path / "d.mcap"
    offset, length = recording(path, compression)
    data = bytearray(path.read_bytes())
    middle = offset + length // 2
    data[middle : middle + 16] = bytes(range(16))
    path.write_bytes(data)
    with pytest.raises(RecordingError, match="unreadable or truncated MCAP"):
        list(read_messages(path))
    with pytest.raises(RecordingError):
        export_run(ExportConfig(path, tmp_path / "out.npz"))
    with pytest.raises(RecordingError):
        list(record.iter_chunks(path))
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.damaged_chunks == 1
    assert 0 < sum(report.messages.values()) < 20  # the other chunks are salvaged


def test_a_message_on_an_undeclared_channel_is_one_recording_error(tmp_path: Path) -> None:
    """A channel id changed inside an uncompressed chunk: mcap's reader raised KeyError."""
    path = tmp_path / "d.mcap"
    offset, _length = recording(path, CompressionType.NONE)
    data = bytearray(path.read_bytes())
    message = data.index(b"\x05", offset + 40)  # the first Message record's opcode
    data[message + 9 : message + 11] = (0x7777).to_bytes(2, "little")  # its channel id
    path.write_bytes(data)
    with pytest.raises(RecordingError):
        list(read_messages(path))
