"""`microforce estimate` as a command: offline re-estimation of a recording (copy everything,
replace the derived channels), one-line errors with exit 2, clean stop on signals, and the
estimator inside `microforce up`."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus import keys
from microforce.bus.frame import FLAG_FORCE_STEP, Frame, encode_frame
from microforce.bus.model import model_from_json, paper_model
from microforce.bus.process import one_blas_thread
from microforce.estimate.offline import estimate_arrays
from microforce.record.reader import read_messages, read_metadata
from microforce.record.writer import SessionWriter
from tests.conftest import Cli, Launcher, Router, wait_until

pytestmark = pytest.mark.e2e
N_FRAMES = 40


def write_recording(path: Path) -> list[Frame]:
    """adc + truth of s1, a stale deflection channel and a status message."""
    front = FrontEnd(
        FrontEndConfig(
            voltage=parse_profile("step:15@0.05"), force=parse_profile("step:1e-3@0.2"), seed=3
        )
    )
    adc_frames = []
    with SessionWriter(path) as writer:
        writer.write_model("s1", paper_model().to_json())
        writer.write_metadata("microforce.run", {"scenario": "test"})
        for index in range(N_FRAMES):
            adc, truth = front.next_frames()
            adc_frames.append(adc)
            log_ns = adc.t0_ns + 10_000_000 + index
            for key, frame in (
                (keys.stream_key("s1", "adc"), adc),
                (keys.stream_key("s1", "truth"), truth),
            ):
                writer.write_frame(key, encode_frame(frame), log_time_ns=log_ns, frame=frame)
            stale = Frame(
                sensor="s1",
                seq=adc.seq,
                t0_ns=adc.t0_ns,
                period_ns=adc.period_ns,
                channels={"deflection_m": np.zeros(250), "sigma_m": np.zeros(250)},
            )
            writer.write_frame(
                keys.stream_key("s1", "deflection"),
                encode_frame(stale),
                log_time_ns=log_ns + 1,
                frame=stale,
            )
        writer.write_json(
            keys.status_key("s1", "acquire"), b'{"schema": "x"}', log_time_ns=log_ns + 2
        )
    return adc_frames


@pytest.mark.parametrize("smoother", [False, True])
def test_offline_copies_everything_and_replaces_the_derived_channels(
    launcher: Launcher, tmp_path: Path, smoother: bool
) -> None:
    source, target = tmp_path / "in.mcap", tmp_path / "out.mcap"
    adc = write_recording(source)
    args = ["estimate", "--input", str(source), "--output", str(target)]
    result = launcher.run(*args, *(["--smoother"] if smoother else []), timeout_secs=120)
    assert result.returncode == 0, result.stderr
    before = list(read_messages(source))
    after = list(read_messages(target))
    kept = [m for m in before if not m.key.endswith("/deflection")]
    copied = [m for m in after if m.key in {k.key for k in kept}]
    assert [(m.key, m.payload, m.log_time_ns) for m in copied] == [
        (m.key, m.payload, m.log_time_ns) for m in kept
    ]
    u = np.concatenate([f.channels["v_in_v"] for f in adc])
    v = np.concatenate([f.channels["v_out_v"] for f in adc])
    # One BLAS thread, as the command runs (estimate/recording.py): with several, the
    # smoother's matrix products sum in another order (~1e-9 relative apart).
    with one_blas_thread():
        expected = estimate_arrays(paper_model(), u, v, smoother=smoother)
    for stream, channel in (("deflection", "deflection_m"), ("force", "force_n")):
        frames = [m.frame() for m in after if m.key == keys.stream_key("s1", stream)]
        assert [f.seq for f in frames] == [f.seq for f in adc]
        assert [f.t0_ns for f in frames] == [f.t0_ns for f in adc]
        values = np.concatenate([f.channels[channel] for f in frames])
        # The offline estimator streams: the causal filter runs frame by frame (as live),
        # summing in another order than one pass over the run: ~1e-17 apart (0.01 fm/fN).
        assert_allclose(values, expected[channel], rtol=1e-12, atol=1e-16)
    metadata = read_metadata(target)
    assert model_from_json(metadata["microforce.model.s1"]["json"]).name == "haddab2009"
    assert metadata["microforce.run"] == {"scenario": "test"}
    assert metadata["microforce.estimate"]["smoother"] == ("true" if smoother else "false")


@pytest.mark.parametrize("force_model", ["switch", "piecewise"])
def test_offline_json_reports_the_model_check_and_the_force_steps(
    launcher: Launcher, tmp_path: Path, force_model: str
) -> None:
    """--json prints one object with each sensor's model check and force steps; the frames
    are the live estimator's (the same core), lag included."""
    source, target = tmp_path / "in.mcap", tmp_path / "out.mcap"
    adc = write_recording(source)  # a 15 V step at 0.05 s, a 1 mN step at 0.2 s
    result = launcher.run(
        "estimate", "--input", str(source), "--output", str(target), "--json",
        "--force-model", force_model, "--lag-ms", "2", timeout_secs=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    s1 = report["sensors"]["s1"]
    check = s1["model_check"]
    assert set(check) >= {"nis_ratio", "white", "ok"}
    assert check["ok"] is True and abs(check["nis_ratio"] - 1) < 0.15
    assert s1["force_steps"] == 1  # the 1 mN step; the 15 V step is no force step
    forces = [m.frame() for m in read_messages(target) if m.key == keys.stream_key("s1", "force")]
    assert [f.seq for f in forces] == [f.seq for f in adc]
    flagged = [f.seq for f in forces if f.flags & FLAG_FORCE_STEP]
    assert flagged == [20]  # the frame holding the onset (sample 5000)
    metadata = read_metadata(target)["microforce.estimate"]
    assert metadata["force_model"] == force_model and metadata["lag_ms"] == "2.0"


def test_offline_deflection_mode_writes_no_force_channel(
    launcher: Launcher, tmp_path: Path
) -> None:
    source, target = tmp_path / "in.mcap", tmp_path / "out.mcap"
    write_recording(source)
    result = launcher.run(
        "estimate", "--input", str(source), "--output", str(target), "--mode", "deflection"
    )
    assert result.returncode == 0, result.stderr
    streams = {m.key for m in read_messages(target)}
    assert keys.stream_key("s1", "deflection") in streams
    assert keys.stream_key("s1", "force") not in streams


def test_a_truncated_recording_is_a_one_line_error(launcher: Launcher, tmp_path: Path) -> None:
    source = tmp_path / "in.mcap"
    write_recording(source)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    result = launcher.run("estimate", "--input", str(cut), "--output", str(tmp_path / "o.mcap"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "cut.mcap" in lines[0], result.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--mode", "bogus"], "invalid choice"),
        (["--estimator-mode", "kalman"], "invalid choice"),
        (["--smoother"], "offline only"),
        (["--input", "a.mcap"], "go together"),
        (["--model", "/nonexistent/model.toml"], "cannot read model file"),
        (["--random-walk-n2-per-sample", "-1"], "must be positive"),
        (["--sensor", "a/b"], "invalid sensor id"),
        (["--connect", "nowhere"], "invalid endpoint"),
        (["--lag-ms", "-1"], "--lag-ms must be 0..1000"),
        (["--lag-ms", "5000"], "--lag-ms must be 0..1000"),
        (["--lag-ms", "nan"], "--lag-ms must be 0..1000"),
        (["--force-model", "kalman"], "invalid choice"),
        (["--force-model", "piecewise", "--mode", "deflection"], "needs force mode"),
        (
            ["--input", "a.mcap", "--output", "b.mcap", "--smoother", "--lag-ms", "2"],
            "drop --lag-ms",
        ),
        (
            ["--input", "a.mcap", "--output", "b.mcap", "--smoother", "--force-model", "switch"],
            "random-walk",
        ),
        (["--input", "a.mcap", "--output", "b.mcap", "--smoother", "--adapt"], "do not go"),
        (["--json"], "offline only"),
        (["--adapt", "--adapt-window", "0.1"], "adaptation window"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(cli: Cli, args: list[str], message: str) -> None:
    result = cli("estimate", *args)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert message in lines[0]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_live_estimator_exits_zero_promptly_on_a_signal(
    launcher: Launcher, router: Router, sig: int
) -> None:
    """SIGINT or SIGTERM stops the live estimator with status 0 and nothing on stderr but its
    log (no abort at exit). A generous deadline: on a loaded 2-core machine a stop that
    takes ~0.3 s idle can take seconds, and this checks the behaviour, not the speed."""
    proc = launcher.start("estimate", "--connect", router.endpoint)
    wait_until(lambda: "estimating sensor s1" in proc.stderr(), 60, "estimate running")
    assert proc.stop(sig, timeout_secs=30.0) == 0, proc.stderr()
    assert "FATAL" not in proc.stderr() and "Traceback" not in proc.stderr(), proc.stderr()


def test_up_runs_the_estimator_and_records_every_derived_frame(
    launcher: Launcher, tmp_path: Path
) -> None:
    output = tmp_path / "up.mcap"
    proc = launcher.start(
        "up", "--duration", "1", "--no-viz", "--pace", "max", "--seed", "1", "-o", str(output)
    )
    assert proc.wait(90) == 0, proc.stderr()
    counts: dict[str, int] = {}
    for message in read_messages(output, frames_only=True):
        counts[message.key] = counts.get(message.key, 0) + 1
    # Every one of acquire's 100 frames was estimated and published before up stopped us.
    assert counts[keys.stream_key("s1", "force")] == 100
    assert counts[keys.stream_key("s1", "deflection")] == 100
