"""microforce launch starts one host's processes from a deployment file and stops them all by
SIGTERM when it is stopped; a child with a configuration error is not restarted."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from tests.conftest import Launcher, free_port, port_open, wait_until

pytestmark = pytest.mark.e2e


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_launch_starts_its_host_share_and_stops_every_child_on_sigterm(
    launcher: Launcher, tmp_path: Path
) -> None:
    port = free_port()
    deployment = tmp_path / "deployment.toml"
    deployment.write_text(
        f"""
[hosts.bench]
address = "127.0.0.1"
[[hosts.bench.processes]]
command = "router"
listen = ["tcp/{{bench}}:{port}"]
[[hosts.bench.processes]]
command = "acquire"
connect = ["tcp/{{bench}}:{port}"]
args = ["--frame-ms", "10"]

[hosts.elsewhere]
[[hosts.elsewhere.processes]]
command = "record"
args = ["-o", "{tmp_path / "never.mcap"}"]
"""
    )
    proc = launcher.start("launch", str(deployment), "--host", "bench")
    connect = f"tcp/127.0.0.1:{port}"

    def pids() -> dict[str, int] | None:
        result = launcher.run("status", "--json", "--wait-secs", "1.2", "--connect", connect)
        if result.returncode != 0:
            return None
        alive = {p["process"]: p["pid"] for p in json.loads(result.stdout)["processes"]}
        return alive if {"router", "acquire"} <= set(alive) else None

    children = wait_until(pids, 40, "router and acquire in status")
    assert "record" not in children  # the other host's share stays there
    assert proc.stop(signal.SIGTERM, timeout_secs=30) == 0, proc.stderr()
    assert not port_open(port)
    for name, pid in children.items():
        assert not _alive(pid), f"{name} (pid {pid}) outlived launch"
    assert "stopped (status 0)" in proc.stderr()


def test_a_child_with_a_configuration_error_is_not_restarted(
    launcher: Launcher, tmp_path: Path
) -> None:
    deployment = tmp_path / "deployment.toml"
    deployment.write_text(
        '[hosts.a]\n[[hosts.a.processes]]\ncommand = "acquire"\nargs = ["--voltage", "nope"]\n'
    )
    proc = launcher.start("launch", str(deployment), "--host", "a")
    assert proc.wait(30) == 1
    err = proc.stderr()
    assert err.count("started acquire") == 1
    assert "exited with status 2 (a configuration error); not restarting it" in err


def test_launch_dry_run_and_bad_host(launcher: Launcher) -> None:
    root = Path(__file__).resolve().parents[2]
    result = launcher.run("launch", str(root / "deploy" / "deployment.toml"), "--host", "daq",
                          "--dry-run")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "acquire:" in result.stdout and "--connect tcp/192.0.2.10:7447" in result.stdout
    bad = launcher.run("launch", str(root / "deploy" / "deployment.toml"), "--host", "nope")
    assert bad.returncode == 2
    assert "no host 'nope'" in bad.stderr
