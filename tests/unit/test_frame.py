"""The frame codec round-trips every field and rejects each kind of malformed payload."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from microforce import bus
from microforce.bus.frame import (
    FIXED_HEADER,
    FLAG_CLIPPED,
    MAX_SAMPLES,
    Frame,
    FrameError,
    decode_frame,
    encode_frame,
    trusted_frame,
)

pytestmark = pytest.mark.unit


def make_frame(n: int = 250, **overrides: object) -> Frame:
    rng = np.random.default_rng(7)
    fields: dict[str, object] = {
        "sensor": "s1",
        "seq": 42,
        "t0_ns": 1_765_000_000_123_456_789,
        "period_ns": 40_000,
        "channels": {"v_in_v": rng.normal(size=n), "v_out_v": rng.normal(size=n)},
        "flags": FLAG_CLIPPED,
    }
    fields.update(overrides)
    return Frame(**fields)  # type: ignore[arg-type]


def test_round_trip_keeps_every_field_and_bit() -> None:
    frame = make_frame()
    decoded = bus.decode_frame(bus.encode_frame(frame))
    assert (decoded.sensor, decoded.seq, decoded.t0_ns, decoded.period_ns, decoded.flags) == (
        "s1",
        42,
        frame.t0_ns,
        40_000,
        FLAG_CLIPPED,
    )
    assert list(decoded.channels) == ["v_in_v", "v_out_v"]
    for name in frame.channels:
        assert_array_equal(decoded.channels[name], frame.channels[name])
    assert decoded.n_samples == 250
    assert_array_equal(decoded.t_ns(), frame.t0_ns + 40_000 * np.arange(250))


def test_round_trip_of_nan_inf_and_extremes() -> None:
    values = np.array([np.nan, np.inf, -np.inf, 5e-324, -0.0, 1.7976931348623157e308])
    frame = make_frame(channels={"x": values}, seq=2**64 - 1, t0_ns=-(2**63))
    decoded = decode_frame(encode_frame(frame))
    assert decoded.seq == 2**64 - 1 and decoded.t0_ns == -(2**63)
    assert_array_equal(decoded.channels["x"].view(np.uint64), values.view(np.uint64))


def test_layout_matches_the_documented_table() -> None:
    frame = make_frame(n=3, channels={"ab": np.array([1.0, 2.0, 3.0])}, sensor="s1", flags=0)
    payload = encode_frame(frame)
    magic, version, n_ch, flags, seq, _t0, _period, n, header_len, sensor_len, reserved = (
        FIXED_HEADER.unpack_from(payload)
    )
    assert (magic, version, n_ch, flags, seq, n, sensor_len, reserved) == (
        b"MFRM",
        1,
        1,
        0,
        42,
        3,
        2,
        0,
    )
    assert payload[40:42] == b"s1" and payload[42] == 2 and payload[43:45] == b"ab"
    assert header_len == 48 and payload[45:48] == b"\0\0\0"
    assert struct.unpack_from("<3d", payload, 48) == (1.0, 2.0, 3.0)
    assert len(payload) == 48 + 24


def corrupt(payload: bytes, offset: int, fmt: str, value: int) -> bytes:
    data = bytearray(payload)
    struct.pack_into(fmt, data, offset, value)
    return bytes(data)


GOOD = encode_frame(make_frame(n=10))


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"", "truncated"),
        (GOOD[:39], "truncated"),
        (GOOD[:-1], "truncated"),
        (GOOD[:-8], "truncated"),
        (GOOD + b"\0" * 8, "oversized"),
        (b"XXXX" + GOOD[4:], "bad magic"),
        (corrupt(GOOD, 4, "<B", 2), "version 2"),
        (corrupt(GOOD, 5, "<B", 0), "channels"),
        (corrupt(GOOD, 5, "<B", 3), "truncated"),
        (corrupt(GOOD, 32, "<I", 0), "samples"),
        (corrupt(GOOD, 32, "<I", MAX_SAMPLES + 1), "samples"),
        (corrupt(GOOD, 32, "<I", 11), "truncated"),
        (corrupt(GOOD, 32, "<I", 9), "oversized"),
        (corrupt(GOOD, 36, "<H", 41), "header_len"),
        (corrupt(GOOD, 38, "<B", 0), "sensor id length"),
        (corrupt(GOOD, 38, "<B", 200), "sensor id length"),
        (corrupt(GOOD, 24, "<q", 0), "period_ns"),
        (corrupt(GOOD, 24, "<q", -5), "period_ns"),
        (corrupt(GOOD, 40, "<B", ord("/")), "sensor id"),
        (corrupt(GOOD, 42, "<B", 0), "channel name 0"),
        (corrupt(GOOD, 42, "<B", 250), "channel name 0"),
    ],
)
def test_malformed_payloads_raise_one_documented_error(payload: bytes, message: str) -> None:
    with pytest.raises(bus.FrameError, match=message) as info:
        decode_frame(payload)
    assert isinstance(info.value, ValueError)
    assert "\n" not in str(info.value)


def test_duplicate_channel_names_are_rejected() -> None:
    good = encode_frame(make_frame(n=2, channels={"aa": [1.0, 2.0], "bb": [3.0, 4.0]}))
    payload = good.replace(b"\x02bb", b"\x02aa", 1)
    assert payload != good
    with pytest.raises(bus.FrameError, match="duplicate"):
        decode_frame(payload)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"sensor": "a/b"}, "sensor id"),
        ({"sensor": "_proc"}, "sensor id"),
        ({"seq": -1}, "seq"),
        ({"period_ns": 0}, "period_ns"),
        ({"channels": {}}, "channels"),
        ({"channels": {"a": [1.0, 2.0], "b": [1.0]}}, "samples"),
        ({"channels": {"a": [[1.0]]}}, "1-D"),
        ({"channels": {"a": []}}, "samples"),
        ({"channels": {"bad name": [1.0]}}, "channel name"),
    ],
)
def test_invalid_frames_cannot_be_built(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(bus.FrameError, match=message):
        make_frame(**overrides)


def test_decoded_channels_are_read_only_views() -> None:
    decoded = decode_frame(GOOD)
    with pytest.raises(ValueError):
        decoded.channels["v_in_v"][0] = 1.0


def _fields(frame: Frame) -> tuple[object, ...]:
    return (frame.sensor, frame.seq, frame.t0_ns, frame.period_ns, frame.flags, frame.n_samples,
            type(frame.channels), list(frame.channels))  # fmt: skip


def test_a_decoded_frame_equals_a_checked_frame_of_the_same_fields() -> None:
    # decode_frame builds its Frame without Frame's checks (decode_header made them).
    frame = make_frame(n=5)
    decoded = decode_frame(encode_frame(frame))
    assert _fields(decoded) == _fields(frame)
    for name in frame.channels:
        assert decoded.channels[name].dtype == np.float64 and decoded.channels[name].ndim == 1
        assert_array_equal(decoded.channels[name], frame.channels[name])


def test_a_trusted_frame_equals_a_checked_one() -> None:
    checked = make_frame(n=7)
    trusted = trusted_frame(
        sensor=checked.sensor, seq=checked.seq, t0_ns=checked.t0_ns,
        period_ns=checked.period_ns, channels=dict(checked.channels), n_samples=7,
        flags=checked.flags,
    )  # fmt: skip
    assert _fields(trusted) == _fields(checked)
    assert encode_frame(trusted) == encode_frame(checked)


def test_the_codec_caches_never_mix_up_streams_and_still_reject_bad_names() -> None:
    # The names part of each stream's header is checked once and cached: frames of other
    # streams decode to their own names, and a bad name is rejected every time it comes.
    a = make_frame(n=3, sensor="a1", channels={"x": np.zeros(3)})
    b = make_frame(n=3, sensor="b2", channels={"y": np.ones(3), "z": np.ones(3)})
    for _ in range(3):
        assert list(decode_frame(encode_frame(a)).channels) == ["x"]
        decoded_b = decode_frame(encode_frame(b))
        assert decoded_b.sensor == "b2" and list(decoded_b.channels) == ["y", "z"]
    bad = bytearray(encode_frame(a))
    bad[FIXED_HEADER.size] = ord("!")  # the sensor id's first character
    for _ in range(2):
        with pytest.raises(FrameError, match="invalid sensor id"):
            decode_frame(bytes(bad))


def test_the_encoder_gives_the_documented_bytes_whatever_the_stream_shape_or_memory() -> None:
    # The header is cached per stream shape: frames that differ in period, length, flags,
    # seq or t0, and channels that are strided views, big-endian or decoded (read-only)
    # arrays, all encode to the layout of the table, field by field.
    def reference(frame: Frame) -> bytes:
        names = list(frame.channels)
        raw = frame.sensor.encode() + b"".join(bytes([len(n)]) + n.encode() for n in names)
        header_len = (FIXED_HEADER.size + len(raw) + 7) // 8 * 8
        head = FIXED_HEADER.pack(
            b"MFRM", 1, len(names), frame.flags, frame.seq, frame.t0_ns, frame.period_ns,
            frame.n_samples, header_len, len(frame.sensor), 0,
        )  # fmt: skip
        data = np.stack([np.asarray(frame.channels[n], dtype="<f8") for n in names])
        return head + raw + bytes(header_len - FIXED_HEADER.size - len(raw)) + data.tobytes()

    base = np.arange(20, dtype=np.float64)
    frames = [
        make_frame(n=10, channels={"a": base[::2], "b": base[10:]}),
        make_frame(n=10, channels={"a": base[::2], "b": base[10:]}, period_ns=7, seq=3),
        make_frame(n=5, channels={"a": base[:5], "b": base[5:10]}, flags=0, t0_ns=-1),
        make_frame(n=4, channels={"a": np.arange(4, dtype=">f8"), "b": np.ones(4)}),
    ]
    frames.append(decode_frame(encode_frame(frames[0])))
    for frame in frames * 2:
        assert encode_frame(frame) == reference(frame)
