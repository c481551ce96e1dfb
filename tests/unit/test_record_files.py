"""Recording files without Zenoh: the writer, the recorder core, rotation, recovery, export."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from microforce import record
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.messages import ControlRequest, Status
from microforce.bus.status import StatusBoard
from microforce.record.cli import parse_args as parse_record_args
from microforce.record.export import csv_path, write_csv, write_npz
from microforce.record.reader import _chunk_ordered, read_messages, read_metadata, read_summary
from microforce.record.recorder import Recorder, Rotation, SegmentedWriter, parse_size, segment_path
from microforce.record.recover import recover
from microforce.record.timeline import Timeline, apply_command, by_publish_time
from microforce.record.writer import SessionWriter

pytestmark = pytest.mark.unit
PERIOD_NS = 40_000
T0_NS = 1_700_000_000_000_000_000


def frame(seq: int, *, sensor: str = "s1", n: int = 250, seed: int = 0) -> Frame:
    rng = np.random.default_rng(seed * 100_003 + seq)
    return Frame(
        sensor=sensor,
        seq=seq,
        t0_ns=T0_NS + seq * n * PERIOD_NS,
        period_ns=PERIOD_NS,
        channels={"v_in_v": rng.standard_normal(n), "v_out_v": rng.standard_normal(n)},
    )


def write_frames(writer: SessionWriter, seqs: range, key: str = "microforce/s1/adc") -> None:
    for seq in seqs:
        f = frame(seq)
        writer.write_frame(key, encode_frame(f), log_time_ns=f.t0_ns + 10_000_000, frame=f)


def test_frames_round_trip_unchanged_with_their_times(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with SessionWriter(path) as writer:
        write_frames(writer, range(20))
        writer.write_json("microforce/s1/status/acquire", b'{"x": 1}', log_time_ns=T0_NS + 5)
        writer.write_model("s1", '{"schema": "m"}')
    messages = list(read_messages(path, frames_only=True))
    assert [m.payload for m in messages] == [encode_frame(frame(s)) for s in range(20)]
    assert [m.sequence for m in messages] == list(range(20))
    assert [m.publish_time_ns for m in messages] == [frame(s).t0_ns for s in range(20)]
    assert all(m.log_time_ns == m.publish_time_ns + 10_000_000 for m in messages)
    assert read_summary(path) == {"microforce/s1/adc": 20, "microforce/s1/status/acquire": 1}
    assert read_metadata(path)["microforce.model.s1"] == {"json": '{"schema": "m"}'}


def test_a_dead_writer_loses_only_what_it_had_not_flushed(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    writer = SessionWriter(path, chunk_size=1 << 30)
    write_frames(writer, range(50))
    writer.flush()
    write_frames(writer, range(50, 80))  # still in the open chunk when the writer "dies"
    shutil.copy(path, tmp_path / "dead.mcap")  # the file as SIGKILL would leave it
    writer.finish()
    with pytest.raises(RecordingError, match="truncated"):
        list(read_messages(tmp_path / "dead.mcap"))
    report = recover(tmp_path / "dead.mcap", tmp_path / "fixed.mcap")
    assert not report.complete
    assert report.last_seq == {"microforce/s1/adc": 49}
    assert report.frame_gaps == {}
    assert [m.sequence for m in read_messages(tmp_path / "fixed.mcap")] == list(range(50))


def test_recover_keeps_the_complete_messages_of_a_cut_last_chunk(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with SessionWriter(path, chunk_size=1 << 30) as writer:
        write_frames(writer, range(200))  # one chunk of several 128 KiB zstd blocks
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    report = recover(cut, tmp_path / "fixed.mcap")
    salvaged = [m.sequence for m in read_messages(tmp_path / "fixed.mcap")]
    assert report.messages_from_cut_chunk == len(salvaged) > 0
    assert salvaged == list(range(len(salvaged)))
    assert report.cut_record == "chunk"
    assert "lost:" in report.lost_text()


def test_recover_of_a_finished_file_loses_nothing(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with SessionWriter(path) as writer:
        write_frames(writer, range(10))
        writer.write_metadata("microforce.run", {"host": "h"})
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.complete and report.bytes_lost == 0
    assert read_metadata(tmp_path / "fixed.mcap")["microforce.run"] == {"host": "h"}
    assert "recovered" in " ".join(read_metadata(tmp_path / "fixed.mcap"))


def test_bad_files_raise_one_recording_error(tmp_path: Path) -> None:
    text = tmp_path / "text.mcap"
    text.write_text("hello\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        list(read_messages(text))
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recover(text, tmp_path / "out.mcap")
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as handle:
        writer = Writer(handle)
        writer.start()
        schema = writer.register_schema("x", "protobuf", b"")
        channel = writer.register_channel("/camera", "protobuf", schema)
        writer.add_message(channel, log_time=1, data=b"\x00", publish_time=1)
        writer.finish()
    with pytest.raises(RecordingError, match="unknown encoding 'protobuf'"):
        list(read_messages(foreign))


def test_the_recorder_stores_frames_and_status_and_rejects_the_rest(tmp_path: Path) -> None:
    board = StatusBoard("record")
    writer = SegmentedWriter(tmp_path / "r.mcap", run_metadata={"host": "h"})
    recorder = Recorder(writer, board)
    good = encode_frame(frame(0))
    assert recorder.handle("microforce/s1/adc", good, T0_NS)
    status = Status("acquire", "s1", "h", 1, T0_NS, 1.0, "running").to_json()
    assert recorder.handle("microforce/s1/status/acquire", status, T0_NS)
    assert not recorder.handle("microforce/s1/status/acquire", b'{"a": 1}', T0_NS)  # no schema
    assert not recorder.handle("microforce/s1/adc", good[:-8], T0_NS)  # truncated frame
    assert not recorder.handle("microforce/s2/adc", encode_frame(frame(1)), T0_NS)  # says s1
    assert not recorder.handle("elsewhere/key", b"x", T0_NS)
    assert not recorder.handle("microforce/s1/status/acquire", b"{not json", T0_NS)
    assert recorder.handle("microforce/s1/adc", encode_frame(frame(3)), T0_NS)  # a gap of 2
    writer.finish()
    stats = board.sensor("s1").streams["adc"]
    assert (stats.frames, stats.rejected, stats.lost_frames, stats.last_seq) == (2, 1, 2, 3)
    assert board.sensor("s2").streams["adc"].rejected == 1
    assert recorder.rejected_keys == 3
    assert recorder.new_sensors == ["s1", "s2"]
    assert read_summary(tmp_path / "r.mcap") == {
        "microforce/s1/adc": 2,
        "microforce/s1/status/acquire": 1,
    }
    meta = read_metadata(tmp_path / "r.mcap")
    assert json.loads(meta["microforce.stats"]["streams"])["s1/adc"]["lost_frames"] == 2


def test_rotation_starts_a_new_complete_file_without_losing_a_frame(tmp_path: Path) -> None:
    base = tmp_path / "r.mcap"
    writer = SegmentedWriter(base, run_metadata={"host": "h"}, rotation=Rotation())
    recorder = Recorder(writer, StatusBoard("record"))
    writer.write_model("s1", '{"m": 1}')
    for seq in range(30):
        recorder.handle("microforce/s1/adc", encode_frame(frame(seq)), T0_NS + seq)
        if seq in (9, 19):
            writer.rotate()
    writer.finish()
    assert writer.paths == [base, segment_path(base, 1), segment_path(base, 2)]
    assert segment_path(base, 2).name == "r-002.mcap"
    seqs = [m.sequence for p in writer.paths for m in read_messages(p)]
    assert seqs == list(range(30))
    for index, path in enumerate(writer.paths):
        meta = read_metadata(path)
        assert meta["microforce.model.s1"] == {"json": '{"m": 1}'}
        assert json.loads(meta["microforce.run"]["segment"]) == index


def test_rotation_by_size_is_due_once_the_file_is_that_big(tmp_path: Path) -> None:
    writer = SegmentedWriter(
        tmp_path / "r.mcap",
        run_metadata={},
        rotation=Rotation(max_bytes=parse_size("64K")),
        chunk_size=16 << 10,
    )
    assert not writer.due()
    write_frames(writer.current, range(40))
    assert writer.due()
    writer.finish()
    assert parse_size("2G") == 2 << 30


def test_load_and_export_follow_the_interface_layout(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with SessionWriter(path) as writer:
        write_frames(writer, range(8))
        writer.write_json("microforce/s1/status/acquire", b'{"a": 1}', log_time_ns=T0_NS)
    rec = record.load(path)
    adc = rec.stream("s1", "adc")
    assert adc.t_ns.dtype == np.int64 and adc.t_ns.shape == (2000,)
    np.testing.assert_array_equal(np.diff(adc.t_ns), PERIOD_NS)
    assert adc.frame_seq.dtype == np.uint64 and list(adc.frame_seq) == list(range(8))
    expected = np.concatenate([frame(s).channels["v_out_v"] for s in range(8)])
    np.testing.assert_array_equal(adc.channels["v_out_v"], expected)
    assert rec.status["microforce/s1/status/acquire"] == [{"a": 1}]
    assert rec.model("s1") is None

    write_npz(rec, tmp_path / "out.npz")
    with np.load(tmp_path / "out.npz") as npz:
        assert sorted(npz.files) == sorted(
            f"microforce/s1/adc/{name}" for name in ("t_ns", "v_in_v", "v_out_v", "frame_seq")
        )
        np.testing.assert_array_equal(npz["microforce/s1/adc/t_ns"], adc.t_ns)
        assert npz["microforce/s1/adc/frame_seq"].dtype == np.uint64

    csv = csv_path(tmp_path / "out.csv", "microforce/s1/adc")
    write_csv(adc, csv)
    assert csv.name == "out.microforce.s1.adc.csv"
    table = np.genfromtxt(csv, delimiter=",", names=True, dtype=None)
    assert table.dtype.names == ("t_ns", "t_s", "v_in_v", "v_out_v", "frame_seq")
    np.testing.assert_allclose(table["t_s"], (adc.t_ns - adc.t_ns[0]) / 1e9, atol=1e-9)
    np.testing.assert_array_equal(table["t_ns"], adc.t_ns)
    np.testing.assert_array_equal(table["v_out_v"], adc.channels["v_out_v"])  # bit for bit
    np.testing.assert_array_equal(table["frame_seq"], np.repeat(np.arange(8), 250))


def test_replay_order_is_by_acquisition_time_and_keeps_each_stream_in_order() -> None:
    from microforce.record.reader import RecordedMessage

    def message(key: str, publish_ms: int, index: int) -> RecordedMessage:
        return RecordedMessage(key, "x", bytes([index]), 0, publish_ms * 1_000_000, index)

    # File order is receive order: the status (stamped on receipt) stands before frames
    # acquired before it.
    file_order = [
        message("a", 0, 0),
        message("status", 25, 1),
        message("a", 10, 2),
        message("b", 10, 3),
        message("a", 20, 4),
        message("a", 30, 5),
    ]
    ordered = list(by_publish_time(iter(file_order), horizon_ns=1_000_000_000))
    assert [m.sequence for m in ordered] == [0, 2, 3, 4, 1, 5]


def test_control_commands_change_the_timeline() -> None:
    timeline = Timeline(origin_ns=0, origin_log_ns=0, duration_ns=10**10, speed=1.0)

    def apply(name: str, **args: object) -> str | None:
        return apply_command(timeline, ControlRequest(name, args))

    assert apply("pause") is None and timeline.paused
    assert apply("speed", speed=4) is None and timeline.speed == 4.0
    assert apply("seek", position_s=2.5) is None and timeline.seek_to_ns == 2_500_000_000
    assert apply("resume") is None and not timeline.paused
    assert "not a float" in (apply("speed", speed="fast") or "")
    assert "missing" in (apply("seek") or "")
    assert "unknown command" in (apply("rewind") or "")


def test_the_readme_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = readme[readme.index("## Recordings") :]
    code = section[section.index("```python") + len("```python") : section.index("```\n", 10)]
    with SessionWriter(tmp_path / "session.mcap") as writer:
        for seq in range(3):
            f = Frame("s1", seq, T0_NS + seq * 10_000_000, PERIOD_NS,
                      {"force_n": np.zeros(250), "sigma_n": np.ones(250)})  # fmt: skip
            writer.write_frame("microforce/s1/force", encode_frame(f), log_time_ns=T0_NS, frame=f)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})  # the README example, as written


def test_an_unfinished_recording_is_kept_not_overwritten(tmp_path: Path) -> None:
    base = tmp_path / "r.mcap"
    writer = SessionWriter(base, chunk_size=1 << 30)
    write_frames(writer, range(5))
    writer.flush()
    shutil.copy(base, tmp_path / "dead")  # what a killed recorder leaves behind
    writer.finish()
    shutil.move(tmp_path / "dead", base)
    SegmentedWriter(base, run_metadata={}).finish()  # a restarted recorder
    kept = list(tmp_path.glob("r.unfinished-*.mcap"))
    assert len(kept) == 1
    assert recover(kept[0], tmp_path / "fixed.mcap").last_seq == {"microforce/s1/adc": 4}
    SegmentedWriter(base, run_metadata={}).finish()  # a finished one is simply overwritten
    assert len(list(tmp_path.glob("r.unfinished-*.mcap"))) == 1


def test_overlapping_key_expressions_record_each_key_once_or_are_refused(tmp_path: Path) -> None:
    out = ["-o", str(tmp_path / "x.mcap")]
    narrower = parse_record_args([*out, "--sensor", "s1", "--key", "microforce/s1/adc"])
    assert narrower.key_exprs == ("microforce/s1/**",)
    twice = parse_record_args([*out, "--key", "microforce/s1/adc", "--key", "microforce/s1/adc"])
    assert twice.key_exprs == ("microforce/s1/adc",)
    apart = parse_record_args([*out, "--key", "microforce/s1/adc", "--key", "microforce/s2/adc"])
    assert apart.key_exprs == ("microforce/s1/adc", "microforce/s2/adc")
    with pytest.raises(ConfigError, match="overlaps"):
        parse_record_args([*out, "--key", "microforce/*/adc", "--sensor", "s1"])


@pytest.mark.parametrize("n_channels", [3, 300])
def test_the_chunk_writer_lays_files_out_byte_for_byte_as_mcaps_writer(n_channels: int) -> None:
    """Same records through our ChunkWriter and mcap's Writer give the same bytes, but for
    the data section CRC that ours fills in (mcap's Python writer leaves it 0), with few
    channels (many messages per message index) and many (mostly one)."""
    import io
    import random

    from mcap.reader import make_reader
    from mcap.writer import CompressionType

    from microforce.record.chunks import ChunkWriter

    rng = random.Random(13)
    messages = [
        (
            rng.randrange(n_channels),
            1000 + 7 * i - rng.randrange(5),
            rng.randbytes(rng.randrange(1, 300)),
        )
        for i in range(2000)
    ]

    def write(ours: bool) -> bytes:
        out = io.BytesIO()
        writer: Any = (
            ChunkWriter(out, chunk_size=4096, compression=CompressionType.NONE)
            if ours
            else Writer(out, chunk_size=4096, compression=CompressionType.NONE)
        )
        writer.start(profile="", library="microforce")
        schema = writer.register_schema("x", "raw", b"abc")
        channels = [
            writer.register_channel(f"t{i}", "raw", schema, {"key": f"t{i}"})
            for i in range(n_channels)
        ]
        for seq, (channel, log_time, data) in enumerate(messages):
            if ours:
                writer.add_message(channels[channel], log_time, data, log_time + 1, seq)
            else:
                writer.add_message(
                    channels[channel], log_time=log_time, data=data,
                    publish_time=log_time + 1, sequence=seq,
                )  # fmt: skip
        writer.add_metadata("m", {"a": "b"})
        writer.finish()
        return out.getvalue()

    ours, theirs = write(True), write(False)
    summary = make_reader(io.BytesIO(ours)).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(messages)
    data_end = ours.rindex(b"\x0f\x04\x00\x00\x00\x00\x00\x00\x00", 0, len(ours) - 100)
    crc = slice(data_end + 9, data_end + 13)
    assert theirs[crc] == bytes(4) and ours[crc] != bytes(4)
    assert ours[: crc.start] + bytes(4) + ours[crc.stop :] == theirs


def test_iter_chunks_streams_whole_frames_that_add_up_to_load(tmp_path: Path) -> None:
    """iter_chunks yields runs of whole frames of about chunk_samples each, per stream, whose
    concatenation is exactly what load() gives; keys and a time range read only a part."""
    path = tmp_path / "a.mcap"
    with SessionWriter(path) as writer:
        write_frames(writer, range(40))
        write_frames(writer, range(40), key="microforce/s1/truth")
    whole = record.load(path)["microforce/s1/adc"]
    chunks = list(record.iter_chunks(path, keys=["microforce/s1/adc"], chunk_samples=1000))
    assert {c.key for c in chunks} == {"microforce/s1/adc"}
    assert [c.n_samples for c in chunks] == [1000] * 10  # 4 frames of 250 each
    np.testing.assert_array_equal(np.concatenate([c.t_ns for c in chunks]), whole.t_ns)
    for name in ("v_in_v", "v_out_v"):
        np.testing.assert_array_equal(
            np.concatenate([c.channels[name] for c in chunks]), whole.channels[name]
        )
    np.testing.assert_array_equal(np.concatenate([c.frame_seq for c in chunks]), whole.frame_seq)
    assert whole.breaks().size == 0 and whole.clipped_frames == 0
    # Log times are t0 + 10 ms, one frame every 10 ms: [0.1 s, 0.2 s) holds frames 10..19.
    part = record.load(path, keys=["microforce/s1/adc"], start_s=0.1, end_s=0.2)
    assert list(part.streams) == ["microforce/s1/adc"]
    assert list(part["microforce/s1/adc"].frame_seq) == list(range(10, 20))


def test_breaks_follow_the_intakes_continuity_rule(tmp_path: Path) -> None:
    """A seq jump, a seq going back and a t0 half a frame off are breaks; jitter below half
    a frame is not."""
    path = tmp_path / "a.mcap"
    key = "microforce/s1/adc"
    with SessionWriter(path) as writer:
        for index, (seq, shift_ns) in enumerate(
            [(0, 0), (1, 3_000), (2, 0), (4, 0), (5, 0), (6, 5_000_000), (7, 5_000_000), (1, 0)]
        ):
            f = frame(seq)
            f = Frame(f.sensor, f.seq, f.t0_ns + shift_ns, f.period_ns, f.channels)
            writer.write_frame(key, encode_frame(f), log_time_ns=T0_NS + index, frame=f)
    stream = record.load(path)[key]
    assert list(stream.frame_seq) == [0, 1, 2, 4, 5, 6, 7, 1]  # recorded order, not sorted
    assert list(stream.breaks()) == [3, 5, 7]  # gap 2->4, clock step at 6, back to 1


def test_read_session_reads_only_its_window_and_refuses_a_gap_inside_it(tmp_path: Path) -> None:
    """read_session cuts [start, start + duration) by acquisition time from the chunks and
    needs the window, not the whole recording, to be contiguous."""
    from microforce.estimate.sysid import read_session

    path = tmp_path / "a.mcap"
    with SessionWriter(path) as writer:
        write_frames(writer, range(20))
        write_frames(writer, range(30, 40))  # a gap after frame 19
        write_frames(writer, range(20), key="microforce/s1/truth")
    period_s = PERIOD_NS * 1e-9
    window = read_session(path, start_s=100 * period_s, duration_s=1000 * period_s)
    expected = np.concatenate([frame(s).channels["v_out_v"] for s in range(20)])[100:1100]
    np.testing.assert_array_equal(window.v_out_v, expected)
    assert window.t0_ns == T0_NS + 100 * PERIOD_NS
    assert window.truth_deflection_m is None  # no truth channels of that name here
    with pytest.raises(RecordingError, match="gap"):
        read_session(path, start_s=0.0, duration_s=6000 * period_s)


def _library_order(path: Path, **kwargs: Any) -> list[tuple[str, int, bytes]]:
    """What the mcap library's own reader yields, in its log-time order."""
    with path.open("rb") as handle:
        reader = make_reader(handle)
        return [
            (channel.topic, message.log_time, bytes(message.data))
            for _schema, channel, message in reader.iter_messages(**kwargs)
        ]


def _ours(path: Path, **kwargs: Any) -> list[tuple[str, int, bytes]]:
    return [(m.key, m.log_time_ns, m.payload) for m in read_messages(path, **kwargs)]


def test_messages_come_in_the_libraries_log_time_order_chunk_after_chunk(
    tmp_path: Path,
) -> None:
    """A file whose chunks follow each other in time is read a chunk at a time, sorted by
    log time (ties in file order): the library's order exactly, with keys and a time range;
    a file whose chunks overlap in time goes through the library's ordering."""
    path = tmp_path / "s.mcap"
    with SessionWriter(path, chunk_size=200_000) as writer:  # several chunks
        for seq in range(120):
            for sensor in ("s1", "s2"):
                f = frame(seq, sensor=sensor)
                # Equal log times across streams, and two frames logged before the ones
                # written just ahead of them, inside the first chunk: there, log-time order
                # is not file order.
                log_ns = f.t0_ns - (sensor == "s2" and seq in (5, 6)) * 5_000_000
                writer.write_frame(f"microforce/{sensor}/adc", encode_frame(f), log_time_ns=log_ns,
                                   frame=f)  # fmt: skip
    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
        assert summary is not None and len(summary.chunk_indexes) >= 4
        assert _chunk_ordered(handle, summary, None, None, None) is not None  # the short way
    assert _ours(path) == _library_order(path)
    times = [t for _k, t, _p in _ours(path)]
    assert times == sorted(times)
    middle = T0_NS + 40 * 250 * PERIOD_NS
    assert _ours(path, keys=["microforce/s2/adc"], start_time_ns=middle) == _library_order(
        path, topics=["microforce/s2/adc"], starting_at=middle
    )
    assert _ours(path, end_time_ns=middle) == _library_order(path, ending_before=middle)

    overlapping = tmp_path / "o.mcap"
    with overlapping.open("wb") as out:
        raw = Writer(out, chunk_size=5_000)
        raw.start()
        schema = raw.register_schema("", "", b"")  # 0: none
        channel = raw.register_channel("microforce/s1/status", "json", schema)
        for i in range(300):  # log times jump back and forth across chunks
            log_ns = T0_NS + ((i * 7919) % 300) * 1_000_000
            raw.add_message(channel, log_ns, json.dumps({"i": i, "pad": "x" * 40}).encode(),
                            log_ns)  # fmt: skip
        raw.finish()
    with overlapping.open("rb") as handle:
        summary = make_reader(handle).get_summary()
        assert _chunk_ordered(handle, summary, None, None, None) is None  # the library's way
    assert _ours(overlapping) == _library_order(overlapping)
    assert [json.loads(p)["i"] for _k, _t, p in _ours(overlapping)] != list(range(300))
