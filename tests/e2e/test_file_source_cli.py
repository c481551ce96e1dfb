"""`microforce acquire --source file` as a real command: a TDMS file written with npTDMS and a
WAV written with soundfile, acquired, recorded by `microforce record` and exported, give back
exactly the files' samples after scaling, on the files' own rate."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import soundfile
from nptdms import ChannelObject, TdmsWriter
from numpy.testing import assert_array_equal

from microforce.bus import keys
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.record.reader import read_messages
from tests.conftest import Launcher, Router, status_dicts, wait_until

pytestmark = pytest.mark.e2e
RATE_HZ = 25_000
SECONDS = 10
N = RATE_HZ * SECONDS
ADC_KEY = keys.stream_key("s1", keys.ADC)


def record_source(
    launcher: Launcher, router: Router, output: Path, frames: int, *acquire_args: str
) -> tuple[Path, dict, float]:
    """Record the adc key while `acquire` runs with `acquire_args`; return the recording, the
    acquire's final status and the acquire's wall time from start to exit."""
    with (
        open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session,
        StatusWatch(session, keys.status_key("s1", "*")) as statuses,
    ):
        watch = status_dicts(statuses)
        recorder = launcher.start(
            "record", "-o", str(output), "--key", ADC_KEY, "--connect", router.endpoint
        )
        probe = session.declare_publisher(ADC_KEY)
        wait_until(lambda: probe.matching_status.matching, 90, "the recorder's subscription")
        probe.undeclare()
        started = time.monotonic()
        acquire = launcher.start("acquire", *acquire_args, "--connect", router.endpoint)
        assert acquire.wait(120) == 0, acquire.stderr()
        wall_secs = time.monotonic() - started
        wait_until(
            lambda: watch("record").get("info", {}).get("messages", 0) >= frames,
            60,
            "every frame recorded",
        )
        final = wait_until(
            lambda: watch("acquire") if watch("acquire").get("state") == "finished" else None,
            30,
            "acquire's final status",
        )
        assert recorder.stop() == 0, recorder.stderr()
    return output, final, wall_secs


def exported(launcher: Launcher, recording: Path, tmp_path: Path) -> dict[str, np.ndarray]:
    out = tmp_path / "export.npz"
    result = launcher.run("export", str(recording), "-o", str(out))
    assert result.returncode == 0, result.stderr
    with np.load(out) as data:
        return {name: data[name] for name in data.files}


def check_timeline(arrays: dict[str, np.ndarray]) -> None:
    """1000 frames with consecutive seq, every sample one 40 µs period after the last."""
    assert_array_equal(arrays[f"{ADC_KEY}/frame_seq"], np.arange(N // 250))
    assert_array_equal(np.diff(arrays[f"{ADC_KEY}/t_ns"]), 1_000_000_000 // RATE_HZ)
    assert not any(name.startswith("microforce/s1/truth") for name in arrays)


def test_a_tdms_file_is_recorded_and_exported_sample_for_sample(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    """10 s at 25 kHz in 0.1 s segments, wf_increment 40 µs; v_in scaled ×20 (a 1:20 probe),
    v_out offset by -0.1 V: the export holds exactly those float64 values."""
    rng = np.random.default_rng(20)
    piezo = np.round(rng.normal(0, 0.4, N), 6)
    bridge = rng.normal(0.1, 0.0157, N)
    path = tmp_path / "lab.tdms"
    with TdmsWriter(path) as writer:
        for a in range(0, N, 2500):
            props = {"wf_increment": 1 / RATE_HZ, "wf_start_offset": 0.0, "unit_string": "V"}
            writer.write_segment(
                [
                    ChannelObject("PXI1Slot2", "ai0", piezo[a : a + 2500], properties=props),
                    ChannelObject("PXI1Slot2", "ai1", bridge[a : a + 2500], properties=props),
                ]
            )
    recording, final, _wall = record_source(
        launcher, router, tmp_path / "tdms.mcap", N // 250,
        "--source", "file", "--input", str(path), "--pace", "max",
        "--channel", "v_in=PXI1Slot2/ai0", "--channel", "v_out=ai1",
        "--scale", "v_in=20", "--offset", "v_out=-0.1",
    )  # fmt: skip
    arrays = exported(launcher, recording, tmp_path)
    check_timeline(arrays)
    assert_array_equal(arrays[f"{ADC_KEY}/v_in_v"], piezo * 20.0)
    assert_array_equal(arrays[f"{ADC_KEY}/v_out_v"], bridge + -0.1)
    assert final["info"]["rate_hz"] == RATE_HZ and final["info"]["source"] == "file"
    assert final["streams"]["adc"]["frames"] == 1000 and final["streams"]["adc"]["gaps"] == 0


def test_a_wav_file_at_pace_realtime_holds_real_time_with_no_gap(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    """A 16-bit stereo WAV: sample c reads as c/32768 (soundfile's normalisation), then
    ×10 V full scale. Published in real time: the run lasts its 10 s, every frame leaves no
    earlier than its last sample's time, and the recording has no gap."""
    rng = np.random.default_rng(21)
    codes = rng.integers(-20_000, 20_000, (N, 2)).astype(np.int16)
    path = tmp_path / "interface.wav"
    soundfile.write(path, codes, RATE_HZ, subtype="PCM_16")
    recording, final, wall = record_source(
        launcher, router, tmp_path / "wav.mcap", N // 250,
        "--source", "file", "--input", str(path), "--pace", "realtime",
        "--scale", "v_in=10", "--scale", "v_out=10",
    )  # fmt: skip
    arrays = exported(launcher, recording, tmp_path)
    check_timeline(arrays)
    assert_array_equal(arrays[f"{ADC_KEY}/v_in_v"], codes[:, 0] / 32768.0 * 10.0)
    assert_array_equal(arrays[f"{ADC_KEY}/v_out_v"], codes[:, 1] / 32768.0 * 10.0)
    assert SECONDS <= wall < SECONDS + 60  # real time, not --pace max (a loaded host lags)
    messages = list(read_messages(recording, keys=[ADC_KEY]))
    lead_ns = np.array([m.log_time_ns - m.publish_time_ns for m in messages])
    # Received only after the frame's last sample was due (1 ms for wall/monotonic rounding).
    assert np.all(lead_ns >= 250 * 40_000 - 1_000_000)
    assert np.median(lead_ns) < 250 * 40_000 + 200_000_000  # and not held back for long
    assert final["info"]["pace"] == "realtime"
    assert final["streams"]["adc"]["gaps"] == 0
