"""`microforce visualize --input` saves a verified .rrd holding every sample it should, the
headless screenshot works where Mesa's Vulkan driver is, `up` saves one without a display,
and bad arguments exit 2 with one line."""

from __future__ import annotations

import os
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from microforce.bus.model import paper_model
from microforce.visualize.synthetic import FrameSet, read_rrd, write_session
from microforce.visualize.viewer import rerun_executable
from tests.conftest import Cli, Launcher, Router

pytestmark = pytest.mark.e2e
MESA_ICDS = (
    Path("/usr/share/vulkan/icd.d/lvp_icd.x86_64.json"),
    Path("/usr/share/vulkan/icd.d/lvp_icd.aarch64.json"),
)


def _verify(rrd: Path) -> None:
    result = subprocess.run(
        [rerun_executable(), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr


def _expected_minmax(t_ns: np.ndarray, values: np.ndarray, bucket: int) -> tuple:
    """Independent reference: per bucket, the argmin and argmax samples, earlier first."""
    picks = []
    for start in range(0, values.shape[0], bucket):
        part = values[start : start + bucket]
        pair = sorted({start + int(np.argmin(part)), start + int(np.argmax(part))})
        picks.extend(pair)
    return t_ns[picks], values[picks]


def _expected(frames: list[FrameSet], bucket: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    model = paper_model()
    series: dict[str, tuple[list, list]] = {}

    def add(entity: str, t_ns: np.ndarray, values: np.ndarray) -> None:
        t_d, v_d = _expected_minmax(t_ns, values, bucket)
        series.setdefault(entity, ([], []))[0].append(t_d)
        series[entity][1].append(v_d)

    for fs in frames:
        s, t = fs.adc.sensor, fs.adc.t_ns()
        measured = (fs.adc.channels["v_out_v"] - model.offset_v) / model.volts_per_m * 1e6
        estimated = fs.deflection.channels["deflection_m"] * 1e6
        force = fs.force.channels["force_n"] * 1e3
        sigma = fs.force.channels["sigma_n"] * 1e3
        add(f"{s}/deflection/measured", t, measured)
        add(f"{s}/voltage/actuator", t, np.asarray(fs.adc.channels["v_in_v"]))
        add(f"{s}/deflection/truth", t, fs.truth.channels["deflection_m"] * 1e6)
        add(f"{s}/force/truth", t, fs.truth.channels["force_n"] * 1e3)
        add(f"{s}/deflection/estimated", t, estimated)
        add(f"{s}/force/estimated", t, force)
        add(f"{s}/force/upper", t, force + sigma)
        add(f"{s}/force/lower", t, force - sigma)
        add(f"{s}/noise/residual", t, measured - estimated)
    return {entity: (np.concatenate(ts), np.concatenate(vs)) for entity, (ts, vs) in series.items()}


def _compare(rrd: Path, frames: list[FrameSet], bucket: int) -> None:
    contents = read_rrd(rrd)
    expected = _expected(frames, bucket)
    assert set(contents.scalars) == set(expected)
    for entity, (t_ns, values) in expected.items():
        got_t, got_v = contents.scalars[entity]
        order = np.argsort(t_ns, kind="stable")
        assert got_v.shape == values.shape, entity
        assert_array_equal(got_t, t_ns[order], err_msg=entity)
        np.testing.assert_allclose(got_v, values[order], rtol=1e-12, atol=1e-12, err_msg=entity)


def test_a_recorded_ten_second_session_saves_a_verified_rrd_with_every_expected_sample(
    launcher: Launcher, tmp_path: Path
) -> None:
    mcap, rrd = tmp_path / "s.mcap", tmp_path / "s.rrd"
    frames = write_session(mcap, duration_secs=10, force="step:1e-3@2", seed=7)
    result = launcher.run("visualize", "--input", str(mcap), "--save", str(rrd), timeout_secs=90)
    assert result.returncode == 0, result.stderr
    _verify(rrd)
    _compare(rrd, frames, bucket=25)  # the default: min/max per 25 samples
    contents = read_rrd(rrd)
    # Noise updated every 0.5 s of acquisition time once 1024 samples are in: 20 in 10 s.
    assert contents.bars == {"s1/noise/histogram": 20, "s1/noise/spectrum": 20}
    status = contents.texts["status"][-1]
    assert "0 frame(s) missing" in status
    assert "| s1 | acquire |" in status  # the recorded status of the other processes
    about = contents.texts["s1/about"][0]
    assert "min/max per 25 samples (1 ms)" in about


def test_every_sample_of_two_sensors_with_decimation_off(
    launcher: Launcher, tmp_path: Path
) -> None:
    mcap, rrd = tmp_path / "two.mcap", tmp_path / "two.rrd"
    # 30 V from 0.5 s on: beyond the V channel's ±20 V, so those adc frames are clipped.
    frames = write_session(
        mcap, duration_secs=1, sensors=("s1", "s2"), seed=8, voltage="step:30@0.5"
    )
    result = launcher.run("visualize", "--input", str(mcap), "--save", str(rrd), "--decimate", "1")
    assert result.returncode == 0, result.stderr
    _verify(rrd)
    _compare(rrd, frames, bucket=1)
    contents = read_rrd(rrd)
    assert contents.scalars["s2/deflection/measured"][1].shape == (25_000,)
    clipped = sum(1 for fs in frames if fs.adc.sensor == "s1" and fs.adc.flags)
    assert clipped == 50
    assert f"s1: {clipped} adc frame(s) clipped" in contents.texts["status"][-1]
    only = tmp_path / "s2.rrd"
    result = launcher.run("visualize", "--input", str(mcap), "--save", str(only), "--sensor", "s2")
    assert result.returncode == 0, result.stderr
    assert {e.split("/")[0] for e in read_rrd(only).scalars} == {"s2"}


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    return int(width), int(height)


def test_the_headless_screenshot_path_works_where_mesas_vulkan_driver_is_installed(
    launcher: Launcher, tmp_path: Path
) -> None:
    if not any(icd.is_file() for icd in MESA_ICDS):
        if os.environ.get("CI") == "true":
            pytest.fail("Mesa's Vulkan driver is missing in CI; .ci/run must install it")
        pytest.skip("mesa-vulkan-drivers not installed (headless Rerun rendering)")
    mcap, png = tmp_path / "p.mcap", tmp_path / "p.png"
    write_session(mcap, duration_secs=0.3, seed=9)
    result = launcher.run(
        "visualize",
        "--input",
        str(mcap),
        "--screenshot",
        str(png),
        "--screenshot-size",
        "800x600",
        "--screenshot-settle-secs",
        "1",
        timeout_secs=120,
    )
    assert result.returncode == 0, result.stderr
    data = png.read_bytes()
    width, height = _png_size(data)
    assert width >= 800 and height >= 600  # logical points; HiDPI scales up
    assert len(data) > 20_000  # plots, not a blank frame


def test_up_without_a_display_saves_the_viewers_rrd(launcher: Launcher, tmp_path: Path) -> None:
    out = tmp_path / "up.mcap"
    proc = launcher.start(
        "up", "--duration", "2", "--seed", "1", "-o", str(out), env={"DISPLAY": ""}
    )
    assert proc.wait(120) == 0, proc.stderr()
    rrd = out.with_suffix(".rrd")
    _verify(rrd)
    contents = read_rrd(rrd)
    measured = contents.scalars["s1/deflection/measured"][1]
    assert measured.shape[0] > 0
    assert "s1/voltage/actuator" in contents.scalars


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--input", "/nonexistent.mcap", "--save", "x.rrd"], "no such file"),
        (["--save", "x.txt"], "must end in .rrd"),
        (["--connect-viewer", "http://h:9876"], "rerun+http://"),
        (["--sensor", "a/b", "--save", "x.rrd"], "invalid sensor id"),
        (["--decimate", "0", "--save", "x.rrd"], "--decimate"),
        (["--window-secs", "-1", "--save", "x.rrd"], "--window-secs"),
        (["--screenshot", "x.jpg"], "must end in .png"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(cli: Cli, args: list[str], message: str) -> None:
    result = cli("visualize", *args)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert message in lines[0]


def test_a_viewer_that_does_not_answer_is_a_one_line_error(launcher: Launcher) -> None:
    result = launcher.run(
        "visualize", "--connect-viewer", "rerun+http://127.0.0.1:1/proxy", timeout_secs=30
    )
    assert result.returncode == 2, result.stderr
    [line] = result.stderr.strip().splitlines()
    assert "no viewer answers" in line


def test_no_display_and_nowhere_to_show_is_a_one_line_error(tmp_path: Path) -> None:
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run(
        [sys.executable, "-m", "microforce", "visualize"],
        capture_output=True,
        text=True,
        timeout=30,
        env=env,
        stdin=subprocess.DEVNULL,
    )
    assert result.returncode == 2
    assert "no display" in result.stderr


def _listening_addresses(port: int) -> set[str]:
    """Local IPv4 addresses with a TCP socket listening on `port` (from /proc/net/tcp)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, port_hex = local.split(":")
        if int(port_hex, 16) == port and state == "0A":  # 0A = LISTEN
            octets = [str(int(address[i : i + 2], 16)) for i in (6, 4, 2, 0)]
            found.add(".".join(octets))
    return found


def test_serve_binds_loopback_by_default_and_stops_on_sigterm(
    launcher: Launcher, tmp_path: Path
) -> None:
    from tests.conftest import free_port, port_open, wait_until

    mcap = tmp_path / "serve.mcap"
    write_session(mcap, duration_secs=0.2, seed=10)
    port = free_port()
    proc = launcher.start("visualize", "--input", str(mcap), "--serve", "--serve-port", str(port))
    wait_until(lambda: "until stopped" in proc.stderr(), 60, "the recording served")
    assert port_open(port)
    assert _listening_addresses(port) == {"127.0.0.1"}
    assert proc.stop() == 0, proc.stderr()


def test_connect_viewer_streams_a_recording_into_a_viewer_on_another_port(
    launcher: Launcher, tmp_path: Path
) -> None:
    from rerun.experimental import ViewerClient

    from tests.conftest import free_port, port_open, wait_until

    if not any(icd.is_file() for icd in MESA_ICDS):
        if os.environ.get("CI") == "true":
            pytest.fail("Mesa's Vulkan driver is missing in CI; .ci/run must install it")
        pytest.skip("mesa-vulkan-drivers not installed (headless Rerun viewer)")
    mcap = tmp_path / "c.mcap"
    write_session(mcap, duration_secs=0.3, seed=13)
    port = free_port()
    viewer = subprocess.Popen(
        [rerun_executable(), "--headless", "--bind", "127.0.0.1", "--port", str(port)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_until(lambda: port_open(port), 30, "the headless viewer's port")
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        result = launcher.run("visualize", "--input", str(mcap), "--connect-viewer", url)
        assert result.returncode == 0, result.stderr
        client = ViewerClient.connect(url)

        def entities() -> str:
            return repr(client.get_recording_schema(paths_only=True))

        wait_until(lambda: "s1/noise/residual" in entities(), 30, "the entities in the viewer")
        assert "s1/deflection/measured" in entities()
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)


def test_a_remote_viewer_that_dies_is_cut_off_counted_and_taken_back(
    launcher: Launcher, router: Router
) -> None:
    """Live, a --connect-viewer viewer killed mid-run is no longer sent to (Rerun would
    buffer for it without bound): the visualiser says so, counts what it drops, and sends
    to the viewer again once one answers on that port."""
    from tests.conftest import free_port, port_open, wait_until

    if not any(icd.is_file() for icd in MESA_ICDS):
        if os.environ.get("CI") == "true":
            pytest.fail("Mesa's Vulkan driver is missing in CI; .ci/run must install it")
        pytest.skip("mesa-vulkan-drivers not installed (headless Rerun viewer)")
    port = free_port()

    def start_viewer() -> subprocess.Popen[bytes]:
        viewer = subprocess.Popen(
            [rerun_executable(), "--headless", "--bind", "127.0.0.1", "--port", str(port)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wait_until(lambda: port_open(port), 30, "the headless viewer's port")
        return viewer

    viewer = start_viewer()
    try:
        vis = launcher.start(
            "visualize", "--connect-viewer", f"rerun+http://127.0.0.1:{port}/proxy",
            "--connect", router.endpoint,
        )  # fmt: skip
        launcher.start("acquire", "--connect", router.endpoint, "--seed", "3")
        wait_until(lambda: "showing" in vis.stderr(), 60, "the visualiser running")
        viewer.kill()
        viewer.wait(timeout=10)
        wait_until(lambda: "no longer sent to" in vis.stderr(), 60, "the viewer cut off")
        viewer = start_viewer()
        wait_until(lambda: "is back" in vis.stderr(), 60, "the viewer taken back")
        assert vis.popen.poll() is None, vis.stderr()
        assert vis.stop(timeout_secs=60) == 0, vis.stderr()
        assert "points were not sent to it" in vis.stderr()
    finally:
        viewer.kill()
        viewer.wait(timeout=10)
