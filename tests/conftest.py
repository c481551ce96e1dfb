"""Shared test fixtures: a real Zenoh router on 127.0.0.1, real subprocesses, deadlines.

Every process a test starts is stopped by its PID; every wait has a deadline and watches
something observable (a TCP port, a seq, a file, an exit status).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from microforce.bus.localrouter import free_port, port_open
from microforce.bus.watch import StatusWatch

__all__ = ["free_port", "port_open"]  # re-exported: tests import them from here

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable


def pytest_configure(config: pytest.Config) -> None:
    """Ctrl-C reaches the tools the tests start, however the suite was started: a suite run
    as a shell's background job (`cmd &` in a script, no job control) inherits SIGINT
    ignored and hands that to every child, and a Python tool that starts with SIGINT ignored
    never raises KeyboardInterrupt (zenoh-cli then outlives the Ctrl-C the docs tests send)."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def wait_until(predicate: Callable[[], Any], timeout_secs: float, what: str) -> Any:
    """Poll `predicate` until it returns something truthy; fail the test at the deadline."""
    deadline = time.monotonic() + timeout_secs
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout_secs} s waiting for {what}")
        time.sleep(0.02)


@dataclass
class Proc:
    """A microforce command running as a subprocess, its output going to files."""

    popen: subprocess.Popen[bytes]
    stdout_path: Path
    stderr_path: Path
    args: list[str]

    @property
    def pid(self) -> int:
        return self.popen.pid

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout_secs: float = 10.0) -> int:
        """Send `sig` to the PID and wait; SIGKILL (and fail) if it does not exit in time."""
        if self.popen.poll() is None:
            os.kill(self.popen.pid, sig)
            try:
                self.popen.wait(timeout=timeout_secs)
            except subprocess.TimeoutExpired:
                os.kill(self.popen.pid, signal.SIGKILL)
                self.popen.wait(timeout=5)
                pytest.fail(f"{self.args[:2]} did not exit within {timeout_secs} s of {sig}")
        return int(self.popen.returncode)

    def wait(self, timeout_secs: float) -> int:
        try:
            return int(self.popen.wait(timeout=timeout_secs))
        except subprocess.TimeoutExpired:
            self.stop(signal.SIGKILL)
            pytest.fail(f"{self.args[:2]} still running after {timeout_secs} s:\n{self.stderr()}")


class Launcher:
    """Starts `microforce` subcommands; stops every one left running at teardown."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.procs: list[Proc] = []

    def start(self, *args: str, env: dict[str, str] | None = None) -> Proc:
        index = len(self.procs)
        name = f"{index}-{args[0] if args else 'cmd'}"
        out, err = self.tmp_path / f"{name}.out", self.tmp_path / f"{name}.err"
        argv = [PYTHON, "-m", "microforce", *args]
        with open(out, "wb") as out_f, open(err, "wb") as err_f:
            popen = subprocess.Popen(
                argv,
                stdout=out_f,
                stderr=err_f,
                stdin=subprocess.DEVNULL,
                cwd=ROOT,
                env={**os.environ, **(env or {})},
            )
        proc = Proc(popen, out, err, list(args))
        self.procs.append(proc)
        return proc

    def run(self, *args: str, timeout_secs: float = 60.0) -> subprocess.CompletedProcess[str]:
        """Run a command to completion (bounded) and return its output."""
        return subprocess.run(
            [PYTHON, "-m", "microforce", *args],
            capture_output=True,
            text=True,
            timeout=timeout_secs,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
        )

    def stop_all(self) -> None:
        stop_procs(self.procs)


@dataclass(frozen=True)
class CliResult:
    """What an in-process `microforce` command did: its exit status and its output."""

    returncode: int
    stdout: str
    stderr: str


Cli = Callable[..., CliResult]


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Cli:
    """Run `microforce ARGS...` in this process (the command's own `main`, as the console
    script does), for checks of what a command says and its exit status. Commands that run
    for a while, or hold sessions, are started as subprocesses with `launcher` instead."""
    import logging

    from microforce.bus.cli import main

    def run(*args: str) -> CliResult:
        # run_main gives the logger a handler on the stderr it finds: the captured one here.
        logging.getLogger("microforce").handlers.clear()
        capsys.readouterr()
        try:
            code = main(list(args))
        except SystemExit as exit_:  # argparse's usage errors
            code = exit_.code if isinstance(exit_.code, int) else 2
        captured = capsys.readouterr()
        logging.getLogger("microforce").handlers.clear()
        return CliResult(code, captured.out, captured.err)

    return run


def status_dicts(watch: StatusWatch, sensor: str = "s1") -> Callable[[str], dict[str, Any]]:
    """`process` -> its newest status for `sensor` from `watch`, as a dict ({} before the
    first)."""

    def latest(process: str) -> dict[str, Any]:
        found = watch.latest(process, sensor)
        return found.to_dict() if found is not None else {}

    return latest


def stop_procs(procs: list[Proc]) -> None:
    """SIGTERM every process still running, newest first; SIGKILL any that outlives 10 s."""
    for proc in reversed(procs):
        if proc.popen.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
    for proc in reversed(procs):
        try:
            proc.popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.popen.wait(timeout=5)


@pytest.fixture
def launcher(tmp_path: Path) -> Iterator[Launcher]:
    runner = Launcher(tmp_path)
    yield runner
    runner.stop_all()


@dataclass
class Router:
    endpoint: str
    port: int
    proc: Proc


@pytest.fixture
def router(launcher: Launcher) -> Router:
    """A `microforce router` listening on a free 127.0.0.1 port, ready to accept."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = launcher.start("router", "--listen", endpoint)
    wait_until(lambda: port_open(port) or proc.popen.poll() is not None, 15, "router port")
    assert proc.popen.poll() is None, proc.stderr()
    return Router(endpoint, port, proc)


@pytest.fixture
def client_args(router: Router) -> list[str]:
    """Network flags for a command that talks through the test router."""
    return ["--mode", "client", "--connect", router.endpoint]


def require_tool(path_or_name: str, why: str) -> str:
    """The tool's path; skip the test where it is missing, but fail in CI (CI=true), where
    .ci/run installs it: a CI run must not pass by skipping."""
    import shutil

    found = shutil.which(path_or_name)
    if found:
        return found
    if os.environ.get("CI") == "true":
        pytest.fail(f"{path_or_name} is missing in CI ({why}); .ci/run must install it")
    pytest.skip(f"{path_or_name} not installed ({why})")
