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


@pytest.mark.parametrize("finished", [True, False])
def test_recover_salvages_the_chunks_after_a_damaged_first_chunk(
    tmp_path: Path, finished: bool
) -> None:
    """A damaged first chunk (it holds every schema and channel record) is skipped and
    counted, and every message of the later chunks is salvaged on its own key: from the
    summary's channel records in a finished file, from what the payloads name in one whose
    writer died (no summary)."""
    path = tmp_path / "d.mcap"
    recording(path, CompressionType.ZSTD)
    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 3
    first = summary.chunk_indexes[0]
    in_first = sum(1 for m in read_messages(path) if m.log_time_ns <= first.message_end_time)
    data = bytearray(path.read_bytes())
    middle = first.chunk_start_offset + first.chunk_length // 2
    data[middle : middle + 16] = bytes(range(16))
    if not finished:  # cut where the writer would have died: no data end, summary, footer
        data = data[
            : summary.chunk_indexes[-1].chunk_start_offset + summary.chunk_indexes[-1].chunk_length
        ]
    path.write_bytes(data)
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.damaged_chunks == 1
    assert "1 damaged chunk(s)" in report.lost_text()
    assert report.messages_without_channel == 0
    assert report.restored_channels == {
        "microforce/s1/adc": "the summary" if finished else "its payload"
    }
    salvaged = list(read_messages(tmp_path / "fixed.mcap", frames_only=True))
    assert len(salvaged) == 20 - in_first > 0
    assert {m.key for m in salvaged} == {"microforce/s1/adc"}
    assert [m.frame().seq for m in salvaged] == list(range(in_first, 20))


def test_a_nul_in_a_summary_topic_is_one_recording_error_not_colliding_npz_members(
    tmp_path: Path,
) -> None:
    """A NUL byte in the summary's copy of a channel topic: zip ends a member name at a NUL,
    so the NPZ export wrote every array of that key under one duplicate name; now the
    readers refuse the topic with one RecordingError and nothing is written."""
    path = tmp_path / "d.mcap"
    recording(path, CompressionType.ZSTD)
    data = bytearray(path.read_bytes())
    # The summary's channel record comes last: its topic, then its {"key": topic} metadata.
    at = data.rindex(b"microforce/s1/adc", 0, data.rindex(b"microforce/s1/adc"))
    data[at + 14] = 0
    path.write_bytes(data)
    with pytest.raises(RecordingError, match="is not a key"):
        export_run(ExportConfig(path, tmp_path / "out.npz"))
    assert not (tmp_path / "out.npz").exists()


def test_npz_streams_refuse_a_name_zip_would_rewrite(tmp_path: Path) -> None:
    """The NPZ writer itself refuses a member name that zip would change (a NUL ends it),
    so two arrays can never share one name in the archive."""
    from microforce.record.export import NpzStreams

    sink = NpzStreams(tmp_path / "out.npz", compress=False)
    frame = Frame(sensor="s1", seq=0, t0_ns=0, period_ns=40_000, channels={"a": np.zeros(4)})
    try:
        with pytest.raises(RecordingError, match="cannot name an NPZ member"):
            sink.add("microforce/s1/a\x00dc", frame)
    finally:
        sink.close()


def test_summary_counts_for_an_undeclared_channel_are_one_recording_error(
    tmp_path: Path,
) -> None:
    """A damaged channel id in the summary's statistics: read_info raised KeyError (a
    traceback from info and export); now RecordingError."""
    path = tmp_path / "d.mcap"
    recording(path, CompressionType.ZSTD)
    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None and summary.statistics is not None
    data = bytearray(path.read_bytes())
    # Statistics: opcode 0x0B, length, message_count u64, schema u16, channel u32,
    # attachment u32, metadata u32, chunk u32, start u64, end u64, then the counts map
    # (u32 byte length, then channel id u16 + count u64 entries).
    start = data.rindex(b"\x0b", 0, len(data) - 8)
    count = summary.statistics.message_count
    while int.from_bytes(data[start + 9 : start + 17], "little") != count:
        start = data.rindex(b"\x0b", 0, start)
    counts_at = start + 9 + 8 + 2 + 4 * 4 + 8 + 8 + 4
    data[counts_at : counts_at + 2] = (0x7777).to_bytes(2, "little")
    path.write_bytes(data)
    with pytest.raises(RecordingError, match="undeclared channel"):
        export_run(ExportConfig(path, tmp_path / "out.npz"))
