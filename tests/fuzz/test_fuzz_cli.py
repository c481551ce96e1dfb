"""Every command's argument parser under fuzzing: random flags and values give a config, a
UsageError (exit 2, one line) or argparse's own exit (2, or 0 for --help), nothing else,
and no session or file is opened on the way (the parsers only validate)."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from microforce.bus.cli import COMMANDS
from microforce.bus.errors import UsageError

pytestmark = pytest.mark.fuzz

PARSED = [name for name in COMMANDS if name != "bench"]

FLAGS = [
    "--sensor", "--duration", "--seed", "--pace", "--voltage", "--force", "--connect",
    "--listen", "--mode", "--zenoh-config", "-o", "--output", "--input", "--key", "--speed",
    "--start", "--end", "--json", "--rotate-size", "--rotate-secs", "--frame-ms", "--model",
    "--estimator-mode", "--window-secs", "--decimate", "--ring-frames", "--serve-port",
    "--serve-bind", "--save", "--connect-viewer", "--loop", "--key-prefix", "--control",
    "--smoother", "--host", "--method", "--na", "--nb", "--nk", "--nc", "--alpha", "--lags",
    "--update", "--every", "--count", "--watch", "--timeout", "--flush-secs", "--queue-depth",
    "--compression", "--memory-limit", "--noise-scale", "--noise-shape", "--vout-adc-bits",
    "--mismatch-gain", "--gauge-lowpass", "--max-iterations", "--block", "--no-viz",
]  # fmt: skip
VALUES = [
    "0", "1", "-1", "1e308", "-1e308", "nan", "inf", "-inf", "0.0", "3", "25000", "*", "s1",
    "", " ", "-", "--", "a b", "é", "step:15@0.05", "step:x@y", "sine:1:50", "square:1:0",
    "chirp:1:1:1e9", "prbs:-1", "file:/nonexistent.csv", "zero", "tcp/127.0.0.1:0",
    "tcp/127.0.0.1:99999", "udp/[::1]:7447", "peer", "client", "router", "max", "realtime",
    "/nonexistent/x.mcap", "x.mcap", "x.npz", "x.toml", "../x", "100M", "64", "1K", "zstd",
    "microforce/**", "microforce/s1/adc", "pause", "seek=-1", "speed=nan", "force", "arx",
    "rerun+http://127.0.0.1:1/proxy", "http://h", "0.0.0.0", "9876", "4G", "1/2", "2/1",
]  # fmt: skip

tokens = st.one_of(st.sampled_from(FLAGS), st.sampled_from(VALUES), st.text(max_size=12))
argvs = st.lists(tokens, max_size=8)


@given(st.sampled_from(PARSED), argvs)
@example("visualize", ["--decimate", "nan"])
@example("record", ["-o", "", "--rotate-size", "1e308"])
@example("replay", ["--control", "seek=-1"])
def test_a_command_line_parses_or_exits_2_with_one_line(
    tmp_path_factory: pytest.TempPathFactory,
    monkeypatch: pytest.MonkeyPatch,
    command: str,
    argv: list[str],
) -> None:
    """parse_args(argv) returns a config or raises UsageError / SystemExit(0 or 2)."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))
    module = importlib.import_module(COMMANDS[command][0])
    try:
        module.parse_args(argv)
    except UsageError as error:
        assert "\n" not in str(error).strip(), str(error)
    except SystemExit as done:
        assert done.code in (0, 2), done.code
    assert not any(Path().iterdir()), "a parser created a file"
