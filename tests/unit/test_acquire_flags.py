"""Every source flag is checked before anything opens: a bad one exits 2 with one line that
names it, even with no router to connect to."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import soundfile

from microforce.acquire.cli import main, parse_args

pytestmark = pytest.mark.unit
NO_ROUTER = ["--mode", "client", "--connect", "tcp/127.0.0.1:9"]
FILE = ["--source", "file", "--input", "{wav}"]
SERIAL = ["--source", "serial", "--port", "/dev/null"]


@pytest.fixture(autouse=True)
def fresh_log_handler(monkeypatch: pytest.MonkeyPatch) -> None:
    """run_main binds its log handler to the stderr of its first call: give each test its own
    (pytest swaps stderr per test)."""
    monkeypatch.setattr(logging.getLogger("microforce"), "handlers", [])


def exit_status(argv: list[str]) -> int:
    """`microforce acquire ARGV` in-process: its return value, or argparse's exit status."""
    try:
        return main(argv)
    except SystemExit as stop:
        return int(stop.code or 0)


@pytest.fixture
def wav(tmp_path: Path) -> str:
    path = tmp_path / "in.wav"
    soundfile.write(path, np.zeros((1000, 2)), 25_000)
    return str(path)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--source", "file"], "--source file needs --input PATH"),
        (["--source", "file", "--input", "x.mat"], "unknown format '.mat'"),
        (["--source", "file", "--input", "missing.wav"], "missing.wav: no such file"),
        ([*FILE, "--voltage", "step:1@0"], "--voltage: only for --source sim"),
        ([*FILE, "--port", "/dev/ttyS0"], "--port: only for --source serial"),
        (["--port", "/dev/ttyS0"], "--port: only for --source serial, not sim"),
        (["--input", "{wav}"], "--input: only for --source file, not sim"),
        (["--scale", "v_in=2"], "--scale: only for --source file"),
        (["--source", "serial"], "--source serial needs --port DEVICE"),
        (["--source", "serial", "--port", "/no/tty"], "--port /no/tty: cannot open"),
        ([*SERIAL, "--pace", "max"], "--pace: not for --source serial"),
        ([*SERIAL, "--loop"], "--loop: only for --source file"),
        ([*SERIAL, "--channel", "v_in=1"], "--channel does not apply"),
        ([*SERIAL, "--baud", "0"], "--baud must be a positive"),
        ([*SERIAL, "--protocol", "morse"], "invalid choice: 'morse'"),
        ([*FILE, "--channel", "vin=0"], "channel must be v_in or v_out"),
        ([*FILE, "--channel", "v_in=0", "--channel", "v_in=1"], "--channel v_in given twice"),
        ([*FILE, "--scale", "v_in=0"], "--scale v_in: must be a finite non-zero"),
        ([*FILE, "--scale", "v_out=abc"], "'abc' is not a number"),
        ([*FILE, "--offset", "v_out"], "expected NAME=VALUE"),
        ([*FILE, "--rate-hz", "-5"], "--rate-hz must be a positive number"),
        ([*FILE, "--rate-hz", "48000"], "48000 Hz does not match the model's 25000 Hz"),
        ([*FILE, "--channel", "v_out=7"], "a WAV channel is an index 0..1"),
    ],
)  # fmt: skip
def test_a_bad_flag_is_one_line_and_exit_2_before_any_session(
    args: list[str], message: str, wav: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.replace("{wav}", wav) for a in args]
    assert exit_status([*argv, *NO_ROUTER]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err
    assert len(err.splitlines()) == 1, err
    assert "Zenoh" not in err  # the flag was refused before a session was tried


def test_the_simulator_stays_the_default_with_its_own_flags() -> None:
    config = parse_args(["--voltage", "step:15@0.05", "--seed", "3"])
    assert config.source.kind == "sim" and config.source.file is None


def test_file_flags_parse_into_one_frozen_spec(wav: str) -> None:
    config = parse_args(
        ["--source", "file", "--input", wav, "--channel", "v_out=0", "--scale", "v_in=10",
         "--offset", "v_out=-0.5", "--loop", "--rate-hz", "25000"]
    )  # fmt: skip
    spec = config.source
    assert spec.kind == "file" and spec.loop
    assert spec.file is not None and spec.file.channels == ("0", "0")
    assert spec.scaling.v_in_scale == 10 and spec.scaling.v_out_offset_v == -0.5
