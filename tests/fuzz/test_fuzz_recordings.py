"""Recordings with bytes changed, cut or appended: every reader (info, load, chunks,
metadata, export, recover, replay's span) answers with one RecordingError (or, for
what it writes, OutputError), never another exception (a traceback to the user)."""

from __future__ import annotations

import contextlib
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from microforce import record
from microforce.bus.errors import OutputError, RecordingError, UsageError
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.messages import Status
from microforce.record.export import ExportConfig
from microforce.record.export import run as export_run
from microforce.record.reader import read_info, read_messages, read_metadata
from microforce.record.recover import recover
from microforce.record.timeline import publish_span
from microforce.record.writer import SessionWriter

pytestmark = pytest.mark.fuzz


def _recording(compression: str) -> bytes:
    from mcap.writer import CompressionType

    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    path = Path(f"/tmp/microforce-fuzz-base-{compression}.mcap")
    rng = np.random.default_rng(3)
    with SessionWriter(path, chunk_size=2048, compression=kinds[compression]) as writer:
        writer.write_metadata("microforce.run", {"command": ["x"]})
        for seq in range(12):
            t0 = 1_700_000_000_000_000_000 + seq * 320_000
            for key in ("microforce/s1/adc", "microforce/s1/truth"):
                frame = Frame(
                    sensor="s1", seq=seq, t0_ns=t0, period_ns=40_000,
                    channels={"a": rng.integers(-99, 99, 8) / 7, "b": rng.standard_normal(8)},
                )  # fmt: skip
                writer.write_frame(key, encode_frame(frame), log_time_ns=t0 + 9, frame=frame)
            status = Status(process="acquire", sensor="s1", host="h", pid=1, time_ns=t0,
                            uptime_s=0.0, state="running", streams={}, info={})  # fmt: skip
            writer.write_json("microforce/s1/status/acquire", status.to_json(), log_time_ns=t0)
    data = path.read_bytes()
    path.unlink()
    return data


BASES = {name: _recording(name) for name in ("zstd", "lz4", "none")}


@st.composite
def damaged(draw: st.DrawFn) -> bytes:
    data = bytearray(BASES[draw(st.sampled_from(sorted(BASES)))])
    for _ in range(draw(st.integers(1, 8))):
        kind = draw(st.sampled_from(("byte", "byte", "flip", "cut", "extend", "zero")))
        at = draw(st.integers(0, len(data) - 1))
        if kind == "byte":
            data[at] = draw(st.integers(0, 255))
        elif kind == "flip":
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif kind == "cut":
            del data[at:]
            if not data:
                break
        elif kind == "extend":
            data[at:at] = draw(st.binary(min_size=1, max_size=32))
        else:
            data[at : at + draw(st.integers(1, 64))] = bytes(64)[: len(data[at : at + 64])]
    return bytes(data)


def _random_bytes_changed(seed: int) -> bytes:
    """The issue's own case: a few random bytes of a zstd recording changed."""
    r = random.Random(seed)
    data = bytearray(BASES["zstd"])
    for _ in range(4):
        data[r.randrange(len(data))] = r.randrange(256)
    return bytes(data)


@given(damaged())
@example(_random_bytes_changed(1))
@example(_random_bytes_changed(2))
@example(BASES["zstd"][:-1])
def test_a_damaged_recording_gives_one_recording_error_everywhere(
    tmp_path_factory: pytest.TempPathFactory, data: bytes
) -> None:
    """Each reader returns or raises RecordingError / OutputError / a usage error only."""
    folder = tmp_path_factory.mktemp("fuzz")
    path = folder / "d.mcap"
    path.write_bytes(data)
    readers = [
        lambda: read_info(path),
        lambda: list(read_messages(path)),
        lambda: read_metadata(path),
        lambda: record.load(path),
        lambda: list(record.iter_chunks(path, chunk_samples=16)),
        lambda: record.load(path, start_s=0.0, end_s=0.002),
        lambda: publish_span(path, read_info(path)),
        lambda: export_run(ExportConfig(path, folder / "out.npz")),
        lambda: export_run(ExportConfig(path, folder / "out.csv")),
        lambda: recover(path, folder / "fixed.mcap"),
    ]
    for reader in readers:
        with contextlib.suppress(RecordingError, OutputError, UsageError):
            reader()
