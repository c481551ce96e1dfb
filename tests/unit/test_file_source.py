"""The file source: TDMS, WAV, CSV and NPZ files written by their own libraries come back as
frames of exactly their samples, in bounded blocks, with every problem a one-line error."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import soundfile
from nptdms import ChannelObject, TdmsWriter
from numpy.testing import assert_array_equal

from microforce.acquire.channels import Scaling
from microforce.acquire.filesource import BLOCK_SAMPLES, FileSource
from microforce.acquire.readers import FileSpec
from microforce.bus.errors import ConfigError
from microforce.bus.frame import FLAG_CLIPPED, Frame

pytestmark = pytest.mark.unit
P = 40_000


def source(
    path: Path, *, v_in: str | None = None, v_out: str | None = None, **options: object
) -> FileSource:
    rate = options.pop("rate_hz", None)
    scaling = options.pop("scaling", Scaling())
    src = FileSource(
        FileSpec(path, v_in, v_out, rate),  # type: ignore[arg-type]
        sensor="s1",
        frame_samples=250,
        period_ns=P,
        model_name="paper",
        scaling=scaling,  # type: ignore[arg-type]
        **options,  # type: ignore[arg-type]
    )
    src.begin(1_000_000_000)
    return src


def drain(src: FileSource, per_call: int = 7) -> list[Frame]:
    frames: list[Frame] = []
    for _ in range(100_000):
        if src.finished:
            break
        frames += [adc for adc, _truth in src.next_block(per_call)]
    return frames + [adc for adc, _ in src.finish()]


def channel(frames: list[Frame], name: str) -> np.ndarray:
    return np.concatenate([f.channels[name] for f in frames])


def write_tdms(path: Path, v_in: np.ndarray, v_out: np.ndarray, *, increment: float = 4e-5) -> Path:
    """A DAQ-style TDMS file: one segment per 0.1 s block."""
    with TdmsWriter(path) as writer:
        for a in range(0, v_in.shape[0], 2500):
            props = {"wf_increment": increment, "unit_string": "V"}
            writer.write_segment(
                [
                    ChannelObject("Analog", "Piezo", v_in[a : a + 2500], properties=props),
                    ChannelObject("Analog", "Bridge", v_out[a : a + 2500], properties=props),
                ]
            )
    return path


def test_tdms_frames_hold_the_files_samples_scaled_and_on_its_rate(tmp_path: Path) -> None:
    """GROUP/CHANNEL specs, per-channel scale and offset, t0 advancing by wf_increment."""
    rng = np.random.default_rng(10)
    v_in, v_out = rng.normal(0, 1, 30_000), rng.normal(0, 0.01, 30_000)
    path = write_tdms(tmp_path / "daq.tdms", v_in, v_out)
    scaling = Scaling(v_in_scale=20.0, v_out_offset_v=0.25)
    frames = drain(source(path, v_in="Analog/Piezo", v_out="Bridge", scaling=scaling))
    assert [f.seq for f in frames] == list(range(120))
    assert_array_equal(np.diff([f.t0_ns for f in frames]), 250 * P)
    assert_array_equal(channel(frames, "v_in_v"), v_in * 20.0)
    assert_array_equal(channel(frames, "v_out_v"), v_out + 0.25)


def test_wav_int16_reads_as_code_over_32768_and_marks_the_rails(tmp_path: Path) -> None:
    """soundfile's normalisation, bit for bit; a sample on a rail flags its frame."""
    rng = np.random.default_rng(11)
    codes = rng.integers(-30000, 30000, (10_000, 2)).astype(np.int16)
    codes[2600, 1] = 32767  # frame 10 clips
    path = tmp_path / "audio.wav"
    soundfile.write(path, codes, 25_000, subtype="PCM_16")
    frames = drain(source(path, scaling=Scaling(v_in_scale=10.0, v_out_scale=2.0)))
    assert_array_equal(channel(frames, "v_in_v"), codes[:, 0] / 32768.0 * 10.0)
    assert_array_equal(channel(frames, "v_out_v"), codes[:, 1] / 32768.0 * 2.0)
    assert [f.seq for f in frames if f.flags & FLAG_CLIPPED] == [10]


def test_wav_float32_passes_its_values_and_knows_no_rails(tmp_path: Path) -> None:
    rng = np.random.default_rng(12)
    data = rng.normal(0, 0.5, (5000, 3)).astype(np.float32)
    data[100, 2] = 1.0
    path = tmp_path / "float.wav"
    soundfile.write(path, data, 25_000, subtype="FLOAT")
    frames = drain(source(path, v_in="2", v_out="0"))
    assert_array_equal(channel(frames, "v_in_v"), data[:, 2].astype(np.float64))
    assert_array_equal(channel(frames, "v_out_v"), data[:, 0].astype(np.float64))
    assert not any(f.flags for f in frames)


def test_csv_from_an_export_gets_its_rate_and_its_holes_from_t_ns(tmp_path: Path) -> None:
    """A CSV shaped like `microforce export`'s: rate from t_ns, a hole in t_ns is a gap."""
    t_ns = 1_700_000_000_000_000_000 + np.arange(3000, dtype=np.int64) * P
    keep = np.ones(3000, dtype=bool)
    keep[1000:1037] = False
    v_in, v_out = np.arange(3000) * 0.5, np.arange(3000) * -0.25
    rows = [
        f"{t},{a!r},{b!r},0"
        for t, a, b in zip(
            t_ns[keep].tolist(), v_in[keep].tolist(), v_out[keep].tolist(), strict=True
        )
    ]
    path = tmp_path / "export.microforce.s1.adc.csv"
    path.write_text("t_ns,v_in_v,v_out_v,frame_seq\n" + "\n".join(rows) + "\n")
    src = source(path)
    assert src.rate_hz == pytest.approx(25_000)
    frames = drain(src)
    assert src.assembler.lost_samples == 37 and src.assembler.gaps == 1
    assert_array_equal(channel(frames, "v_in_v"), v_in[keep])
    jump = next(f for f in frames if f.seq > 0 and f.t0_ns - frames[0].t0_ns > 1000 * P)
    assert jump.t0_ns - frames[0].t0_ns == 1037 * P


def test_a_malformed_csv_row_is_a_reject_and_a_one_sample_gap(tmp_path: Path) -> None:
    lines = ["a;b"] + [f"{i};{-i}" for i in range(600)]
    lines[301] = "3oo;-300"
    path = tmp_path / "semicolon.csv"
    path.write_text("\n".join(lines) + "\n")
    src = source(path, v_in="a", v_out="b", rate_hz=25_000.0)
    frames = drain(src)
    assert src.reader.rejected == {"parse": 1}
    assert src.assembler.lost_samples == 1
    got = channel(frames, "v_in_v")
    assert got.shape[0] == 599 and 300.0 not in got.tolist()


@pytest.mark.parametrize("compress", [False, True])
def test_npz_arrays_stream_from_the_zip_and_an_export_is_found_alone(
    tmp_path: Path, compress: bool
) -> None:
    """The `K/v_in_v` and `K/t_ns` of an export are found without --channel."""
    key = "microforce/s1/adc"
    v_in, v_out = np.linspace(-1, 1, 7000), np.linspace(1, -1, 7000)
    arrays = {f"{key}/v_in_v": v_in, f"{key}/v_out_v": v_out, f"{key}/t_ns": np.arange(7000) * P}
    path = tmp_path / "rec.npz"
    (np.savez_compressed if compress else np.savez)(path, **arrays)
    frames = drain(source(path))
    assert_array_equal(channel(frames, "v_in_v"), v_in)
    assert_array_equal(channel(frames, "v_out_v"), v_out)


def test_loop_keeps_counting_seq_and_advancing_t0(tmp_path: Path) -> None:
    """Three passes of a 1100-sample file: one unbroken timeline of 3300 samples."""
    v = np.arange(1100, dtype=np.float64)
    path = write_tdms(tmp_path / "short.tdms", v, -v)
    src = source(path, v_in="Piezo", v_out="Bridge", loop=True, max_samples=3300)
    frames = drain(src)
    assert src.passes == 2  # rewound twice
    assert [f.seq for f in frames] == list(range(14))
    assert_array_equal(np.diff([f.t0_ns for f in frames]), 250 * P)
    assert_array_equal(channel(frames, "v_in_v"), np.tile(v, 3))


@pytest.mark.parametrize("kind", ["tdms", "wav"])
def test_memory_stays_bounded_whatever_the_files_length(tmp_path: Path, kind: str) -> None:
    """Streaming 4 M samples (a 64 MB TDMS, a 16 MB WAV) never holds more than a few blocks:
    the peak of traced allocations stays far below the file's data."""
    n = 4_000_000
    if kind == "tdms":
        v = np.arange(n, dtype=np.float64)
        path = write_tdms(tmp_path / "long.tdms", v, v)
        spec = {"v_in": "Piezo", "v_out": "Bridge"}
    else:
        path = tmp_path / "long.wav"
        with soundfile.SoundFile(path, "w", 25_000, 2, "PCM_16") as f:
            block = np.zeros((100_000, 2), dtype=np.int16)
            for _ in range(n // 100_000):
                f.write(block)
        spec = {}
    src = source(path, **spec)
    tracemalloc.start()
    try:
        samples = 0
        while not src.finished:
            samples += sum(adc.n_samples for adc, _ in src.next_block(100))
        _current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert samples == n
    assert peak < 12 * BLOCK_SAMPLES * 8 * 2  # a dozen blocks of float64 pairs, ~5 MB


@pytest.mark.parametrize(
    ("name", "make", "spec", "message"),
    [
        (
            "x.tdms",
            "tdms",
            ("Nope", None),
            "no channel 'Nope' for v_in (has: Analog/Piezo, Analog/Bridge)",
        ),
        ("x.wav", "wav", ("5", None), "a WAV channel is an index 0..1"),
        ("x.csv", "csv", ("v_in_v", "zzz"), "no column 'zzz' for v_out (columns: v_in_v, v_out_v)"),
        ("x.npz", "npz", (None, None), "no array 'v_in_v' for v_in"),
        ("x.wav", "junk", (None, None), "not a readable .wav file"),
        ("x.npz", "junk", (None, None), "not a readable .npz file"),
        ("x.tdms", "junk", (None, None), "not a readable .tdms file"),
    ],
)
def test_bad_files_and_channels_are_one_line_errors(
    tmp_path: Path, name: str, make: str, spec: tuple[str | None, str | None], message: str
) -> None:
    path = tmp_path / name
    v = np.zeros(100)
    if make == "tdms":
        write_tdms(path, v, v)
    elif make == "wav":
        soundfile.write(path, np.zeros((100, 2)), 25_000)
    elif make == "csv":
        path.write_text("v_in_v,v_out_v\n1,2\n")
    elif make == "npz":
        np.savez(path, other=v)
    else:
        path.write_bytes(b"\x00garbage" * 50)
    with pytest.raises(ConfigError) as error:
        source(path, v_in=spec[0], v_out=spec[1], rate_hz=25_000.0)
    assert message in str(error.value)
    assert "\n" not in str(error.value)


def test_a_rate_that_is_not_the_models_is_refused_naming_both(tmp_path: Path) -> None:
    path = tmp_path / "audio.wav"
    soundfile.write(path, np.zeros((100, 2)), 48_000)
    with pytest.raises(
        ConfigError, match=r"sample rate 48000 Hz does not match the model's 25000 Hz"
    ):
        source(path)
    with pytest.raises(ConfigError, match="states no sample rate; pass --rate-hz"):
        np.savez(tmp_path / "bare.npz", v_in_v=np.zeros(10), v_out_v=np.zeros(10))
        source(tmp_path / "bare.npz")
    assert source(path, rate_hz=25_000.0).rate_hz == 25_000.0  # --rate-hz overrides the file


def test_a_file_damaged_mid_way_publishes_what_precedes_and_says_why(tmp_path: Path) -> None:
    """A compressed NPZ with a byte flipped in the middle of its deflate stream opens fine
    and fails mid-read: the frames before the damage come out, then the source ends with a
    one-line reason (the shell exits 2 with it after flushing)."""
    rng = np.random.default_rng(13)
    path = tmp_path / "damaged.npz"
    np.savez_compressed(path, v_in_v=rng.normal(size=400_000), v_out_v=rng.normal(size=400_000))
    data = bytearray(path.read_bytes())
    data[len(data) // 4] ^= 0xFF  # inside the first member's compressed data
    path.write_bytes(bytes(data))
    src = source(path, rate_hz=25_000.0)
    frames = drain(src, per_call=40)
    assert src.finished and src.failure is not None
    assert src.failure.startswith(f"--input {path}: read failed: ")
    assert "\n" not in src.failure
    assert 0 < sum(f.n_samples for f in frames) < 400_000
