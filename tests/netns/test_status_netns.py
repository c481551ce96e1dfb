"""microforce status, run on a fifth host, lists every process of a pipeline spread over four."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from tests.conftest import PYTHON, ROOT, require_tool, wait_until
from tests.netns.conftest import Lab, endpoint

pytestmark = pytest.mark.netns


def start_router(lab: Lab, kind: str, config: Path | None = None) -> None:
    """zenohd or microforce router on host 'router' with a deploy/ config, as shipped: it
    listens on port 7447 of every interface, which in a namespace is only the lab's."""
    host = lab.hosts["router"]
    path = str(config or ROOT / "deploy" / "router-lab.json5")
    if kind == "zenohd":
        zenohd = require_tool("zenohd", "the official router, built by .ci/run")
        proc = lab.start_argv("router", [zenohd, "-c", path], label="zenohd")
    else:
        proc = lab.start("router", "router", "--zenoh-config", path)
    lab.wait_port("router", host.address, 7447, proc)


@pytest.mark.parametrize("router_kind", ["microforce", "zenohd"])
def test_status_on_a_fifth_host_lists_every_process_of_every_host(
    lab: Lab, router_kind: str
) -> None:
    for name in ("router", "daq", "compute", "storage", "ops"):
        lab.add_host(name)
    start_router(lab, router_kind)
    connect = ["--connect", endpoint(lab.hosts["router"])]
    out = lab.tmp_path / "status.mcap"
    record = lab.start("storage", "record", "-o", str(out), *connect)
    acquire = lab.start("daq", "acquire", "--frame-ms", "10", *connect)
    # Until `microforce estimate` exists, a second sensor's acquire runs on the compute host.
    second = ["estimate", "--sensor", "s1"] if _has_estimate() else ["acquire", "--sensor", "s2"]
    compute = lab.start("compute", *second, *connect)

    def report() -> dict | None:
        result = lab.microforce("ops", "status", "--json", "--wait-secs", "2.5", *connect)
        assert result.returncode == 0, result.stderr
        data = json.loads(result.stdout)
        seen = {(p["host"], p["process"]) for p in data["processes"] if p["alive"]}
        want = {("daq", "acquire"), ("storage", "record"), ("compute", second[0])}
        if router_kind == "microforce":
            want.add(("router", "router"))
        return data if want <= seen and _streams_flowing(data) else None

    data = wait_until(report, 40, "every process in status")
    for proc in (acquire, compute, record):
        assert proc.popen.poll() is None, proc.stderr()
    by_process = {(p["host"], p["process"]): p for p in data["processes"]}
    acq = by_process[("daq", "acquire")]["status"][0]
    assert acq["schema"] == "microforce.status.v1"
    assert acq["streams"]["adc"]["rate_hz"] > 20_000
    assert data["routers"], "the router's admin space answered"
    table = lab.microforce("ops", "status", "--wait-secs", "1.5", *connect)
    assert table.returncode == 0, table.stderr
    for host in ("daq", "storage", "compute"):
        assert host in table.stdout


def _has_estimate() -> bool:
    """`microforce estimate` exists and parses its flags (it is being written alongside)."""
    if not (ROOT / "estimate" / "cli.py").is_file():
        return False
    result = subprocess.run(
        [PYTHON, "-m", "microforce", "estimate", "--help"],
        capture_output=True,
        timeout=30,
        cwd=ROOT,
    )
    return result.returncode == 0


def _streams_flowing(data: dict) -> bool:
    for proc in data["processes"]:
        for message in proc["status"]:
            if message["process"] == "acquire" and message["streams"]["adc"]["rate_hz"] > 0:
                return True
    return False
