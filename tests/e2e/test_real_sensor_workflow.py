"""A real sensor's route through microforce, with no truth stream anywhere: samples from a lab's
files (written with npTDMS and numpy) go through the file source into every consumer, and
identify and characterize find in them exactly what they find in the simulator's recording of
the same samples."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from nptdms import ChannelObject, TdmsWriter
from numpy.testing import assert_allclose

from microforce.acquire.profiles import parse_profile
from microforce.bus import keys
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.record import load
from microforce.visualize.synthetic import read_rrd
from tests.conftest import Launcher, Router, status_dicts, wait_until
from tests.e2e.test_file_source_cli import record_source
from tests.unit.test_identify import write_recording

pytestmark = pytest.mark.e2e
ADC = keys.stream_key("s1", keys.ADC)
IDENTIFY_KEYS = ("resonance_hz", "damping_ratio", "static_gain_m_per_v", "fit_percent")
NOISE_KEYS = ("measurement_noise_var_m2", "input_noise_var_v2")


def adc_samples(recording: Path) -> tuple[np.ndarray, np.ndarray]:
    stream = load(recording)[ADC]
    return stream.channels["v_in_v"], stream.channels["v_out_v"]


def write_tdms(path: Path, v_in: np.ndarray, v_out: np.ndarray) -> Path:
    with TdmsWriter(path) as writer:
        props = {"wf_increment": 4e-5}
        writer.write_segment(
            [
                ChannelObject("DAQ", "v_in_v", v_in, properties=props),
                ChannelObject("DAQ", "v_out_v", v_out, properties=props),
            ]
        )
    return path


def findings(launcher: Launcher, *argv: str) -> dict[str, Any]:
    result = launcher.run(*argv, "--json")
    assert result.returncode == 0, result.stderr
    found: dict[str, Any] = json.loads(result.stdout)
    return found


def test_identify_and_characterize_find_the_same_in_the_file_sources_recording(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    """The simulator's samples of a 15 V step (to TDMS) and of a quiet sensor (to NPZ), played
    back by `acquire --source file` and recorded again without truth: the same model and the
    same noise, to the last bit of float64."""
    step_sim = write_recording(
        tmp_path / "step-sim.mcap", 0.6, voltage=parse_profile("step:15@0.05"), seed=11
    )
    quiet_sim = write_recording(tmp_path / "quiet-sim.mcap", 1.0, seed=63)
    step_file = write_tdms(tmp_path / "step.tdms", *adc_samples(step_sim))
    v_in, v_out = adc_samples(quiet_sim)
    quiet_file = tmp_path / "quiet.npz"
    np.savez(quiet_file, v_in_v=v_in, v_out_v=v_out)

    step_rec, _, _ = record_source(
        launcher, router, tmp_path / "step-file.mcap", 60,
        "--source", "file", "--input", str(step_file), "--pace", "max",
    )  # fmt: skip
    quiet_rec, _, _ = record_source(
        launcher, router, tmp_path / "quiet-file.mcap", 100,
        "--source", "file", "--input", str(quiet_file), "--rate-hz", "25000", "--pace", "max",
    )  # fmt: skip
    assert not any("truth" in key for key in load(step_rec).streams)

    sim_model = findings(launcher, "identify", str(step_sim))
    file_model = findings(launcher, "identify", str(step_rec))
    for name in IDENTIFY_KEYS:
        assert_allclose(file_model[name], sim_model[name], rtol=1e-12, err_msg=name)
    sim_noise = findings(launcher, "characterize", str(quiet_sim))
    file_noise = findings(launcher, "characterize", str(quiet_rec))
    for name in NOISE_KEYS:
        assert_allclose(file_noise[name], sim_noise[name], rtol=1e-12, err_msg=name)


def test_every_consumer_works_on_a_file_source_without_truth(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    """Live: estimate, record, visualize and status alongside `acquire --source file`;
    offline on that recording: estimate, visualize, report, identify and characterize."""
    sim = write_recording(tmp_path / "sim.mcap", 2.0, voltage=parse_profile("step:15@1.0"), seed=70)
    source = write_tdms(tmp_path / "lab.tdms", *adc_samples(sim))
    live_mcap, live_rrd = tmp_path / "live.mcap", tmp_path / "live.rrd"
    net = ["--connect", router.endpoint]
    with (
        open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session,
        StatusWatch(session, keys.status_key("s1", "*")) as statuses,
    ):
        status = status_dicts(statuses)
        estimate = launcher.start("estimate", "--sensor", "s1", *net)
        recorder = launcher.start("record", "-o", str(live_mcap), "--sensor", "s1", *net)
        viewer = launcher.start("visualize", "--sensor", "s1", "--save", str(live_rrd), *net)
        for process in ("estimate", "record", "visualize"):
            wait_until(lambda p=process: status(p).get("state") == "running", 60, process)
        probe = session.declare_publisher(ADC)
        wait_until(lambda: probe.matching_status.matching, 90, "subscribers of adc")
        probe.undeclare()
        # Looped to 8 s: long enough for `status` to start and see it on a loaded machine.
        acquire = launcher.start(
            "acquire", "--source", "file", "--input", str(source), "--pace", "realtime",
            "--loop", "--duration", "8", *net,
        )  # fmt: skip
        wait_until(lambda: status("acquire").get("state") == "running", 60, "acquire running")
        table = launcher.run("status", "--json", *net, timeout_secs=60)
        assert acquire.wait(60) == 0, acquire.stderr()
        for process, stream in (("estimate", "adc"), ("record", "force"), ("visualize", "force")):
            wait_until(
                lambda p=process, s=stream: (
                    status(p).get("streams", {}).get(s, {}).get("last_seq") == 799
                ),
                60,
                f"{process} to reach the last {stream} frame",
            )
        final = {p: status(p) for p in ("estimate", "record", "visualize")}
        for proc in (viewer, recorder, estimate):
            assert proc.stop() == 0, proc.stderr()
    assert table.returncode == 0, table.stderr
    seen = {p["process"] for p in json.loads(table.stdout)["processes"] if p["alive"]}
    assert {"acquire", "estimate", "record", "visualize"} <= seen
    assert final["estimate"]["streams"]["adc"]["gaps"] == 0
    assert final["estimate"]["streams"]["adc"]["rejected"] == 0
    recorded = load(live_mcap)
    assert {"microforce/s1/adc", "microforce/s1/deflection", "microforce/s1/force"} <= set(
        recorded.streams
    )
    assert "microforce/s1/truth" not in recorded.streams
    assert recorded["microforce/s1/force"].n_samples == 200_000
    assert read_rrd(live_rrd).scalars["s1/force/estimated"][1].size > 0

    offline = tmp_path / "offline.mcap"
    result = launcher.run("estimate", "--input", str(live_mcap), "--output", str(offline))
    assert result.returncode == 0, result.stderr
    assert load(offline)["microforce/s1/force"].n_samples == 200_000
    result = launcher.run("visualize", "--input", str(live_mcap), "--save", str(tmp_path / "o.rrd"))
    assert result.returncode == 0, result.stderr
    report = findings(launcher, "report", str(live_mcap), "-o", str(tmp_path / "report"))
    assert report["has_truth"] is False
    model = findings(launcher, "identify", str(live_mcap), "--start", "0.9")
    assert 650 < model["resonance_hz"] < 780
    noise = findings(launcher, "characterize", str(live_mcap), "--duration", "0.9")
    assert 0.5 < noise["measurement_noise_var_m2"] / 9.02e-14 < 2
