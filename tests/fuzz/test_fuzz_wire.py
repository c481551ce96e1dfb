"""Wire formats under fuzzing: the frame decoder, the status and control JSON, the model file.
Each may only raise its documented error for whatever bytes it is given."""

from __future__ import annotations

import contextlib
import json
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from microforce.bus.errors import FrameError, MessageError, ModelError, UsageError
from microforce.bus.frame import (
    FIXED_HEADER,
    Frame,
    HeaderDecoder,
    decode_frame,
    decode_header,
    encode_frame,
)
from microforce.bus.intake import Intake
from microforce.bus.messages import ControlReply, ControlRequest, Status
from microforce.bus.status import StatusBoard

pytestmark = pytest.mark.fuzz

PAPER_TOML = (Path(__file__).parents[2] / "bus" / "models" / "paper.toml").read_text("utf-8")


def valid_frame(n: int = 8, seq: int = 5) -> bytes:
    rng = np.random.default_rng(n)
    return encode_frame(
        Frame(
            sensor="s1",
            seq=seq,
            t0_ns=1_700_000_000_000_000_000,
            period_ns=40_000,
            channels={"v_in_v": rng.standard_normal(n), "v_out_v": rng.standard_normal(n)},
        )
    )


@st.composite
def mutated(draw: st.DrawFn, base: bytes) -> bytes:
    """`base` with bit flips, byte overwrites (header fields most often), a cut or a tail."""
    data = bytearray(base)
    for _ in range(draw(st.integers(0, 6))):
        kind = draw(st.sampled_from(("flip", "byte", "field", "cut", "extend", "nan")))
        if not data:
            break
        if kind == "flip":
            at = draw(st.integers(0, len(data) - 1))
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif kind == "byte":
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        elif kind == "field" and len(data) >= FIXED_HEADER.size:
            offset, fmt = draw(
                st.sampled_from([(4, "<B"), (5, "<B"), (6, "<H"), (8, "<Q"), (16, "<q"),
                                 (24, "<q"), (32, "<I"), (36, "<H"), (38, "<B")])
            )  # fmt: skip
            size = struct.calcsize(fmt)
            bits = 8 * size
            signed = fmt[-1].islower() and fmt[-1] != "b"
            low, high = (
                (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
            )
            value = draw(st.one_of(st.sampled_from([low, high, 0, 1, -1 if signed else 2]),
                                   st.integers(low, high)))  # fmt: skip
            struct.pack_into(fmt, data, offset, value)
        elif kind == "cut":
            del data[draw(st.integers(0, len(data) - 1)) :]
        elif kind == "extend":
            data += draw(st.binary(max_size=64))
        elif kind == "nan" and len(data) >= 64 + 8:
            at = draw(st.integers(64, len(data) - 8)) // 8 * 8
            data[at : at + 8] = struct.pack("<d", draw(st.sampled_from([np.nan, np.inf, -np.inf])))
    return bytes(data)


payloads = st.one_of(mutated(valid_frame()), mutated(valid_frame(250)), st.binary(max_size=200))


@given(payloads)
@example(b"")
@example(valid_frame()[:39])
def test_decoding_a_payload_gives_a_frame_or_one_frame_error(payload: bytes) -> None:
    """decode_frame, decode_header and the fast HeaderDecoder agree, and raise only
    FrameError."""
    try:
        header = decode_header(payload)
    except FrameError:
        with pytest.raises(FrameError):
            decode_frame(payload)
        with pytest.raises(FrameError):
            HeaderDecoder().decode(payload)
        return
    frame = decode_frame(payload)
    assert (frame.sensor, frame.seq, frame.t0_ns, frame.n_samples) == (
        header.sensor, header.seq, header.t0_ns, header.n_samples,
    )  # fmt: skip
    primed = HeaderDecoder()
    primed.decode(valid_frame())
    assert primed.decode(payload) == header


@given(st.lists(payloads, min_size=1, max_size=8))
def test_an_intake_counts_every_payload_as_accepted_or_rejected(batch: list[bytes]) -> None:
    """Every payload is accepted or rejected under one of REASONS; nothing raises; a frame
    whose times do not fit MCAP's u64 fields is never accepted (the recorder's old crash)."""
    stats = StatusBoard("x").sensor("s1").stream("adc", "in")
    full = Intake(stats, sensor="s1", require=("v_in_v", "v_out_v"), require_finite=True)
    header_only = Intake(StatusBoard("y").sensor("s1").stream("adc", "in"), sensor="s1")
    accepted = 0
    for payload in batch:
        one = full.accept(payload)
        two = header_only.accept_header(payload)
        if one is not None:
            accepted += 1
            assert one.frame.t0_ns >= 0 and one.frame.t0_ns + one.frame.duration_ns < 1 << 63
        if two is not None:
            assert 0 <= two[0].t0_ns < 1 << 63
    assert stats.frames == accepted
    assert stats.frames + stats.rejected == len(batch)


def status_json() -> st.SearchStrategy[bytes]:
    good = Status(process="record", sensor="s1", host="h", pid=1, time_ns=1, uptime_s=0.0,
                  state="running", streams={}, info={}).to_json()  # fmt: skip
    control = json.dumps({"command": "pause", "args": {}}).encode()
    json_values = st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                    max_size=4),
        max_leaves=12,
    )  # fmt: skip
    return st.one_of(
        mutated(good),
        mutated(control),
        json_values.map(lambda v: json.dumps(v).encode()),
        st.binary(max_size=100),
        st.dictionaries(
            st.sampled_from(["process", "sensor", "host", "pid", "time_ns", "uptime_s", "state",
                             "streams", "info", "command", "args", "ok", "error", "schema"]),
            json_values, max_size=10,
        ).map(lambda d: json.dumps(d).encode()),
    )  # fmt: skip


@given(status_json())
def test_status_and_control_json_parse_or_raise_one_message_error(payload: bytes) -> None:
    """Status, ControlRequest and ControlReply.from_json raise only MessageError."""
    for parse in (Status.from_json, ControlRequest.from_json, ControlReply.from_json):
        with contextlib.suppress(MessageError):
            parse(payload)


@given(
    st.one_of(
        mutated(PAPER_TOML.encode()),
        st.text(max_size=300).map(str.encode),
        st.binary(max_size=200),
    )
)
@example(b"\xff\xfe")  # not UTF-8: once escaped read_text() as UnicodeDecodeError
def test_a_model_file_loads_or_raises_one_usage_error(tmp_path_factory: pytest.TempPathFactory,
                                                      text: bytes) -> None:  # fmt: skip
    """load_model on mutated TOML raises only ModelError (a UsageError: exit 2)."""
    from microforce.bus.model import load_model

    path = tmp_path_factory.mktemp("model") / "m.toml"
    path.write_bytes(text)
    with contextlib.suppress(ModelError, UsageError):
        load_model(path)
