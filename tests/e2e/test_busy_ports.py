"""A server command given a busy port says so in one line, naming the flag that changes it,
and exits 1 before it claims to serve anything."""

from __future__ import annotations

import socket

import pytest

from tests.conftest import Launcher, free_port

pytestmark = pytest.mark.e2e


def test_every_server_names_its_busy_port_and_the_flag(launcher: Launcher) -> None:
    port = free_port()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", port))
        taken.listen()
        cases = [
            (("visualize", "--serve", "--serve-port", str(port), "--connect", "tcp/127.0.0.1:1"),
             "--serve-port"),
            (("foxglove", "--port", str(port), "--connect", "tcp/127.0.0.1:1"), "--port"),
            (("router", "--listen", f"tcp/127.0.0.1:{port}"), "--listen"),
        ]  # fmt: skip
        for args, flag in cases:
            result = launcher.run(*args)
            [line] = result.stderr.strip().splitlines()
            assert result.returncode == 1, (args, result.stderr)
            assert "in use" in line and flag in line and str(port) in line, line
            assert "serving" not in result.stderr


def test_an_address_not_on_this_host_is_one_line_naming_the_flag(launcher: Launcher) -> None:
    absent = "192.0.2.1"  # TEST-NET-1: on no host; binding it fails at once, nothing is sent
    cases = [
        (("visualize", "--serve", "--serve-bind", absent, "--connect", "tcp/127.0.0.1:1"),
         "--serve-bind"),
        (("foxglove", "--host", absent, "--port", "0", "--connect", "tcp/127.0.0.1:1"),
         "--host"),
        (("router", "--listen", f"tcp/{absent}:{free_port()}"), "--listen"),
    ]  # fmt: skip
    for args, flag in cases:
        result = launcher.run(*args)
        [line] = result.stderr.strip().splitlines()
        assert result.returncode == 1, (args, result.stderr)
        assert "no such address" in line and flag in line, line
