"""`microforce identify` and `characterize` on recordings made by the real acquire and record."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.profiles import parse_profile
from microforce.bus import keys
from microforce.bus.model import load_model, paper_model
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.estimate.sysid import read_session
from microforce.record.reader import read_messages
from tests.conftest import Cli, Launcher, Router, wait_until
from tests.unit.test_identify import first_peak_and_frequency, write_recording

pytestmark = pytest.mark.e2e
FRAMES = 60  # 0.6 s of 250-sample frames


def record_acquisition(launcher: Launcher, router: Router, path: Path, *scenario: str) -> Path:
    """acquire --pace max through the router while `microforce record` records it."""
    options = ZenohOptions(mode="client", connect=(router.endpoint,))
    with open_session(options) as session:
        watch = StatusWatch(session, keys.status_key("*", "record"))

        recorder = launcher.start(
            "record",
            "-o",
            str(path),
            "--key",
            keys.stream_key("s1", keys.ADC),
            "--key",
            keys.stream_key("s1", keys.TRUTH),
            "--connect",
            router.endpoint,
        )
        # A publisher of ours matching means the recorder's subscription is at the router.
        probe = session.declare_publisher(keys.stream_key("s1", keys.ADC))
        wait_until(lambda: probe.matching_status.matching, 30, "recorder subscribed")
        probe.undeclare()
        acquire = launcher.start(
            "acquire", "--pace", "max", "--duration", "0.6", *scenario,
            "--connect", router.endpoint,
        )  # fmt: skip
        assert acquire.wait(60) == 0, acquire.stderr()
        wait_until(
            lambda: (
                (s := watch.latest("record")) is not None
                and s.info.get("messages", 0) >= 2 * FRAMES
            ),
            30,
            "every frame recorded",
        )
        assert recorder.stop() == 0, recorder.stderr()
    return path


def test_identify_a_recorded_15v_step_and_write_a_model(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    recording = record_acquisition(
        launcher, router, tmp_path / "step.mcap", "--voltage", "step:15@0.05", "--seed", "31"
    )
    model_file = tmp_path / "identified.toml"
    result = launcher.run("identify", str(recording), "-o", str(model_file), "--json")
    assert result.returncode == 0, result.stderr
    found = json.loads(result.stdout)
    truth = paper_model()
    assert_allclose(found["resonance_hz"], truth.resonance().frequency_hz, rtol=0.01)
    assert_allclose(found["static_gain_m_per_v"], truth.static_gain_m_per_v, rtol=0.02)
    assert 0 < found["damping_ratio"] < 0.05
    assert found["fit_percent"] > 85
    assert found["residual_whiteness"]["white"]
    assert found["n_samples"] == FRAMES * 250
    assert len(found["poles"]) == 4
    model = load_model(model_file)
    assert_allclose(model.resonance().frequency_hz, found["resonance_hz"], rtol=1e-9)
    # The default keeps the base model's gauge low-pass as known: G is the cantilever alone.
    assert found["gauge_lowpass"] == "known" and model.lowpass_hz == 3100.0

    # The estimator loads it (its own offline command) and meets the paper's figures.
    estimated = tmp_path / "estimated.mcap"
    result = launcher.run(
        "estimate", "--input", str(recording), "--output", str(estimated),
        "--model", str(model_file), "--estimator-mode", "deflection",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    frames = [m.frame() for m in read_messages(estimated, keys=["microforce/s1/deflection"])]
    estimate_m = np.concatenate([f.channels["deflection_m"] for f in frames])
    session = read_session(recording)
    truth_m = session.truth_deflection_m
    assert truth_m is not None and estimate_m.size == truth_m.size
    raw_m = session.v_out_v / model.volts_per_m
    static = slice(round(0.3 / session.period_s), None)
    assert (
        np.std(raw_m[static] - truth_m[static]) / np.std(estimate_m[static] - truth_m[static]) >= 40
    )
    assert np.max(np.abs(estimate_m[static] - truth_m[static])) / model.k1_m_per_n <= 50e-6
    step, rate = round(0.05 / session.period_s), 1 / session.period_s
    est_peak, est_hz = first_peak_and_frequency(estimate_m, step, rate)
    true_peak, true_hz = first_peak_and_frequency(truth_m, step, rate)
    assert_allclose(est_peak, true_peak, rtol=0.02)
    assert_allclose(est_hz, true_hz, rtol=0.02)


def test_characterize_cli_prints_json_and_updates_a_model(
    launcher: Launcher, tmp_path: Path
) -> None:
    recording = write_recording(tmp_path / "quiet.mcap", 1.0, seed=32)
    model_file = tmp_path / "m.toml"
    paper_model().save(model_file)
    result = launcher.run("characterize", str(recording), "--update", str(model_file), "--json")
    assert result.returncode == 0, result.stderr
    found = json.loads(result.stdout)
    assert_allclose(found["measurement_noise_var_m2"], 9.02e-14, rtol=0.05)
    assert_allclose(found["input_noise_var_v2"], 8.14e-9, rtol=0.05)
    model = load_model(model_file)
    assert model.measurement_var_m2 == found["measurement_noise_var_m2"]
    assert model.input_var_v2 == found["input_noise_var_v2"]
    text = launcher.run("characterize", str(recording))
    assert text.returncode == 0 and "gaussian" in text.stdout and "white" in text.stdout


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    where = tmp_path_factory.mktemp("bad")
    return {
        "quiet": write_recording(where / "q.mcap", 0.2, seed=33),
        "step": write_recording(
            where / "s.mcap", 0.2, seed=34, voltage=parse_profile("step:15@0.1")
        ),
        "clipped": write_recording(
            where / "c.mcap", 0.2, seed=35, voltage=parse_profile("step:25@0.1")
        ),
    }


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["identify", "/nonexistent.mcap"], "cannot read"),
        (["identify", "{quiet}"], "never moves"),
        (["identify", "{clipped}"], "clipped"),
        (["identify", "{quiet}", "--nk", "0"], "nk"),
        (["identify", "{quiet}", "--sensor", "s9"], "no adc stream"),
        (["characterize", "{step}"], "no input"),
        (["characterize"], "--live"),
        (["tare", "{quiet}"], "--model"),
        (["characterize", "{quiet}", "--every", "1"], "--live"),
        (["report", "{quiet}", "-o", "{quiet}.d", "--static", "1:2"], "static window"),
    ],
)
def test_bad_input_exits_2_with_one_line(
    cli: Cli, bad_inputs: dict[str, Path], args: list[str], message: str
) -> None:
    argv = [a.format(**{k: str(v) for k, v in bad_inputs.items()}) for a in args]
    result = cli(*argv)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert message in lines[0]
