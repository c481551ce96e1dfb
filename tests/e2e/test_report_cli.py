"""`microforce report` on the paper's scenario: the table's numbers and every figure."""

from __future__ import annotations

import html
import json
from pathlib import Path

import pytest
from numpy.testing import assert_allclose

from microforce.acquire.profiles import parse_profile
from microforce.visualize.report_figures import CAPTIONS, FIGURES, PNG_DPI
from tests.conftest import Launcher
from tests.unit.test_identify import write_recording

pytestmark = pytest.mark.e2e
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def paper_session(path: Path, seed: int) -> Path:
    return write_recording(path, 1.0, voltage=parse_profile("step:15@0.05"), seed=seed)


def check_report(out: Path, numbers: dict) -> None:
    assert numbers["noise_reduction"] >= 40
    assert numbers["worst_case_force_error_n"]["kalman"] <= 50e-6
    series = numbers["series"]
    assert_allclose(series["kalman"]["first_peak_m"], series["truth"]["first_peak_m"], rtol=0.02)
    assert_allclose(series["kalman"]["ringing_hz"], series["truth"]["ringing_hz"], rtol=0.02)
    page = (out / "index.html").read_text(encoding="utf-8")
    for name in FIGURES:
        figure = out / name
        assert figure.stat().st_size > 1000, name
        head = figure.read_bytes()[:24]
        assert head[:8] == PNG_MAGIC, name
        width_px = int.from_bytes(head[16:20], "big")
        assert width_px >= 6 * PNG_DPI, (name, width_px)  # at least 6 inches wide
        vector = figure.with_suffix(".svg").read_text(encoding="utf-8")
        assert vector.lstrip().startswith("<?xml") and "<svg" in vector, name
        assert f'src="{name}"' in page and f'href="{figure.stem}.svg"' in page
        assert html.escape(CAPTIONS[name]) in page
    assert "time from the step" in (out / "step_static.svg").read_text(encoding="utf-8")
    assert json.loads((out / "report.json").read_text()) == numbers


def test_report_of_the_papers_scenario_has_the_papers_figures(
    launcher: Launcher, tmp_path: Path
) -> None:
    recording = paper_session(tmp_path / "paper.mcap", seed=61)
    out = tmp_path / "report"
    result = launcher.run("report", str(recording), "-o", str(out), "--json")
    assert result.returncode == 0, result.stderr
    numbers = json.loads(result.stdout)
    check_report(out, numbers)
    # The raw gauge reading is as bad as the paper's: ~1 mN worst case from 0.3 µm noise.
    assert 0.5e-3 < numbers["worst_case_force_error_n"]["measured"] < 2.5e-3
    assert_allclose(numbers["series"]["measured"]["static_noise_m"], 3.0e-7, rtol=0.05)
    assert numbers["figures"] == list(FIGURES)
    lowpass = [p for p in numbers["tradeoff"] if p["cutoff_hz"] is not None]
    kalman = next(p for p in numbers["tradeoff"] if p["filter"].startswith("Kalman (paper"))
    assert len(lowpass) >= 5
    # No low-pass filter beats the Kalman estimator on static noise and transient error both.
    assert all(
        p["static_noise_n"] > kalman["static_noise_n"]
        and p["transient_rms_error_n"] > kalman["transient_rms_error_n"]
        for p in lowpass
    )


def test_the_whole_workflow_identify_characterize_tare_report(
    launcher: Launcher, tmp_path: Path
) -> None:
    """Another user's route: identify the cantilever, characterise its noise, then report a
    session filtered with the model those two commands wrote."""
    step = paper_session(tmp_path / "step.mcap", seed=62)
    quiet = write_recording(tmp_path / "quiet.mcap", 1.0, seed=63)
    model_file = tmp_path / "mine.toml"
    for argv in (
        ["identify", str(step), "-o", str(model_file)],
        ["characterize", str(quiet), "--update", str(model_file)],
        ["tare", str(quiet), "--model", str(model_file), "--samples", "5000", "--start", "0.5"],
    ):
        result = launcher.run(*argv)
        assert result.returncode == 0, result.stderr
    out = tmp_path / "report"
    result = launcher.run("report", str(step), "-o", str(out), "--model", str(model_file), "--json")
    assert result.returncode == 0, result.stderr
    numbers = json.loads(result.stdout)
    assert numbers["model"] == "haddab2009+identified"
    check_report(out, numbers)


def test_report_covers_only_its_window_of_a_longer_session(
    launcher: Launcher, tmp_path: Path
) -> None:
    """`--start`/`--duration` pick the window reported on (times counted from its start,
    stated as `window_s`); a window longer than the bound is a usage error (exit 2)."""
    recording = write_recording(
        tmp_path / "long.mcap", 2.0, voltage=parse_profile("step:15@1.05"), seed=62
    )
    out = tmp_path / "report"
    result = launcher.run(
        "report", str(recording), "-o", str(out), "--start", "1", "--duration", "0.8", "--json"
    )
    assert result.returncode == 0, result.stderr
    numbers = json.loads(result.stdout)
    assert numbers["n_samples"] == 20_000
    assert_allclose(numbers["window_s"], [1.0, 1.8])
    assert_allclose(numbers["step_at_s"], 0.05, atol=1e-3)  # 1.05 s, from the window's start
    assert numbers["noise_reduction"] >= 40
    refused = launcher.run("report", str(recording), "-o", str(out), "--duration", "61")
    assert refused.returncode == 2
    assert "--duration" in refused.stderr.strip().splitlines()[-1]
