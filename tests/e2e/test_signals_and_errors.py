"""Every command stops cleanly on SIGINT/SIGTERM and refuses bad input with one line."""

from __future__ import annotations

import signal
import time

import pytest

from tests.conftest import Cli, Launcher, Router, free_port, port_open, wait_until

pytestmark = pytest.mark.e2e


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_acquire_exits_zero_within_two_seconds_of_a_signal(
    launcher: Launcher, router: Router, sig: int
) -> None:
    proc = launcher.start("acquire", "--connect", router.endpoint)
    wait_until(lambda: "frames at" in proc.stderr(), 20, "acquire running")
    start = time.monotonic()
    assert proc.stop(sig, timeout_secs=2.0) == 0, proc.stderr()
    assert time.monotonic() - start < 2.0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_router_exits_zero_within_two_seconds_of_a_signal(launcher: Launcher, sig: int) -> None:
    port = free_port()
    proc = launcher.start("router", "--listen", f"tcp/127.0.0.1:{port}")
    wait_until(lambda: port_open(port), 15, "router port")
    start = time.monotonic()
    assert proc.stop(sig, timeout_secs=2.0) == 0, proc.stderr()
    assert time.monotonic() - start < 2.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["acquire", "--voltage", "ramp:3"], "unknown profile"),
        (["acquire", "--sensor", "a/b"], "invalid sensor id"),
        (["acquire", "--frame-ms", "0.01"], "--frame-ms"),
        (["acquire", "--pace", "fast"], "invalid choice"),
        (["acquire", "--duration", "-1"], "--duration"),
        (["acquire", "--clock-jitter-ns", "-5"], "clock jitter must be"),
        (["acquire", "--model", "/nonexistent/model.toml"], "cannot read model file"),
        (["acquire", "--connect", "nowhere"], "invalid endpoint"),
        (["acquire", "--zenoh-config", "/nonexistent.json5"], "no such file"),
        (["acquire", "--bogus"], "unrecognized arguments"),
        (["nosuchcommand"], "unknown command"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(cli: Cli, args: list[str], message: str) -> None:
    result = cli(*args)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert message in lines[0]


def test_the_installed_command_says_a_bad_flag_in_one_line(launcher: Launcher) -> None:
    """The same check once through the real command, as a user runs it."""
    result = launcher.run("acquire", "--pace", "fast", timeout_secs=30)
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert "invalid choice" in line


def test_acquire_without_a_router_fails_clearly(launcher: Launcher) -> None:
    port = free_port()
    result = launcher.run("acquire", "--connect", f"tcp/127.0.0.1:{port}", timeout_secs=40)
    assert result.returncode == 1  # a runtime failure: the command itself was right
    [line] = result.stderr.strip().splitlines()
    assert f"no router at tcp/127.0.0.1:{port}: start `microforce router`" in line
