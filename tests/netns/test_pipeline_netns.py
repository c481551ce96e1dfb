"""The pipeline across four hosts: acquire, router, estimate and record each in its own network
namespace, started by `microforce launch` from one deployment file.

- a complete recording with no gap;
- the router killed (SIGKILL) and restarted mid-run: the pipeline resumes by itself within
  5 s, and the loss is counted in status and visible in the recording as a seq gap.
"""

from __future__ import annotations

import itertools
import json
import signal
import time
from pathlib import Path
from typing import Any

import pytest

from microforce.record.reader import read_messages
from tests.conftest import ROOT, Proc, require_tool, wait_until
from tests.netns.conftest import PROBE, Lab
from tests.netns.test_status_netns import _has_estimate

pytestmark = pytest.mark.netns
FRAME_MS = 10
STREAMS = ("adc", "truth", "deflection", "force")


def write_deployment(lab: Lab, tmp: Path, *, router_command: str, acquire_args: list[str]) -> Path:
    """A deployment file like deploy/deployment.toml, for the lab's four hosts."""
    addresses = {name: host.address for name, host in lab.hosts.items()}
    recording = tmp / "run.mcap"
    text = f"""
[hosts.router]
address = "{addresses["router"]}"
[[hosts.router.processes]]
command = "{router_command}"
zenoh_config = "{ROOT / "deploy" / "router-lab.json5"}"
listen = ["tcp/{{router}}:7447"]

[hosts.daq]
address = "{addresses["daq"]}"
[[hosts.daq.processes]]
command = "acquire"
connect = ["tcp/{{router}}:7447"]
args = {json.dumps(["--frame-ms", str(FRAME_MS), "--seed", "7", *acquire_args])}

[hosts.compute]
address = "{addresses["compute"]}"
[[hosts.compute.processes]]
command = "estimate"
connect = ["tcp/{{router}}:7447"]
args = ["--sensor", "s1"]

[hosts.storage]
address = "{addresses["storage"]}"
[[hosts.storage.processes]]
command = "record"
connect = ["tcp/{{router}}:7447"]
args = ["-o", "{recording}"]
"""
    path = tmp / "deployment.toml"
    path.write_text(text)
    return path


def status(lab: Lab, host: str) -> dict[str, Any]:
    connect = f"tcp/{lab.hosts['router'].address}:7447"
    result = lab.microforce(host, "status", "--json", "--wait-secs", "1.2", "--connect", connect)
    assert result.returncode == 0, result.stderr
    data: dict[str, Any] = json.loads(result.stdout)
    return data


def streams_of(data: dict[str, Any], process: str) -> dict[str, Any]:
    for proc in data["processes"]:
        if proc["process"] == process and proc["alive"] and proc["status"]:
            streams: dict[str, Any] = proc["status"][0]["streams"]
            return streams
    return {}


def start_pipeline(
    lab: Lab,
    tmp: Path,
    router_command: str,
    acquire_args: list[str],
    *,
    router_in_launch: bool = True,
) -> dict[str, Proc]:
    if not _has_estimate():
        pytest.skip("microforce estimate is not in this tree yet (estimate/cli.py)")
    if router_command == "zenohd":
        require_tool("zenohd", "the official router, built by .ci/run")
    for name in ("router", "daq", "compute", "storage"):
        lab.add_host(name)
    deployment = write_deployment(
        lab, tmp, router_command=router_command, acquire_args=acquire_args
    )
    procs = {}
    if router_in_launch:
        procs["router"] = lab.start("router", "launch", str(deployment), "--host", "router")
    else:  # a bare router, to be killed outright (launch would restart it)
        procs["router"] = bare_router(lab, router_command)
    lab.wait_port("router", lab.hosts["router"].address, 7447, procs["router"])
    for host in ("storage", "compute"):
        procs[host] = lab.start(host, "launch", str(deployment), "--host", host)

    def consumers_ready() -> bool:
        data = status(lab, "daq")
        return "adc" in streams_of(data, "estimate") or bool(
            {p["process"] for p in data["processes"] if p["alive"]} >= {"estimate", "record"}
        )

    wait_until(consumers_ready, 40, "estimate and record alive in status")
    procs["daq"] = lab.start("daq", "launch", str(deployment), "--host", "daq")
    return procs


def bare_router(lab: Lab, command: str) -> Proc:
    config = str(ROOT / "deploy" / "router-lab.json5")
    if command == "zenohd":
        zenohd = require_tool("zenohd", "the official router, built by .ci/run")
        return lab.start_argv("router", [zenohd, "-c", config], label="zenohd")
    return lab.start("router", "router", "--zenoh-config", config)


def recorded_seqs(path: Path) -> dict[str, list[int]]:
    seqs: dict[str, list[int]] = {}
    for message in read_messages(path, frames_only=True):
        seqs.setdefault(message.key.rsplit("/", 1)[1], []).append(message.frame().seq)
    return seqs


def stop(proc: Proc) -> None:
    assert proc.stop(signal.SIGTERM, timeout_secs=30) == 0, proc.stderr()


def test_four_hosts_record_a_complete_run_with_no_gap(lab: Lab, tmp_path: Path) -> None:
    n_frames = 300  # 3 s of 10 ms frames
    procs = start_pipeline(lab, tmp_path, "zenohd", ["--duration", "3"])
    assert procs["daq"].wait(40) == 0, procs["daq"].stderr()  # acquire ended by itself

    def drained() -> bool:
        rec = streams_of(status(lab, "router"), "record")
        return all(rec.get(s, {}).get("last_seq") == n_frames - 1 for s in ("adc", "force"))

    wait_until(drained, 30, "the recorder to receive the last frame")
    stop(procs["storage"])
    stop(procs["compute"])
    seqs = recorded_seqs(tmp_path / "run.mcap")
    for stream in ("adc", "truth", "force"):
        assert seqs.get(stream) == list(range(n_frames)), (stream, len(seqs.get(stream, [])))


@pytest.mark.parametrize("router_command", ["router", "zenohd"])
def test_router_restart_mid_run_resumes_within_5_s_and_the_loss_is_counted(
    lab: Lab, tmp_path: Path, router_command: str
) -> None:
    procs = start_pipeline(lab, tmp_path, router_command, [], router_in_launch=False)
    router = lab.hosts["router"]
    received = tmp_path / "force-times.txt"
    watcher = lab.start_argv(
        "storage",
        [*PROBE, "sub", "microforce/s1/force", "--out", str(received), "--connect",
         f"tcp/{router.address}:7447"],
        label="watch",
    )  # fmt: skip
    wait_until(lambda: "ready" in watcher.stdout(), 20, "the force watcher")

    def force_lines() -> list[tuple[int, int]]:
        rows = (line.split() for line in received.read_text().splitlines())
        return [(int(r[1]), int(r[3])) for r in rows]

    wait_until(lambda: len(force_lines()) > 50, 30, "force frames flowing")
    # Kill the router outright and bring a new one up on the same address.
    procs["router"].stop(signal.SIGKILL)
    wait_until(lambda: not lab.port_open("daq", router.address, 7447), 10, "router gone")
    seen_before = len(force_lines())
    restarted = bare_router(lab, router_command)
    lab.wait_port("router", router.address, 7447, restarted)
    up_ns = time.time_ns()
    wait_until(lambda: len(force_lines()) > seen_before + 20, 20, "force frames again")
    after = [t for _seq, t in force_lines()[seen_before:] if t >= up_ns]
    resumed_secs = (after[0] - up_ns) / 1e9 if after else 0.0
    assert resumed_secs <= 5.0, resumed_secs
    for name in ("daq", "compute", "storage"):
        assert procs[name].popen.poll() is None, procs[name].stderr()  # nobody crashed

    def gap_counted() -> dict[str, Any] | None:
        data = status(lab, "storage")
        rec, est = streams_of(data, "record"), streams_of(data, "estimate")
        lost = rec.get("force", {}).get("lost_frames", 0), est.get("adc", {}).get("lost_frames", 0)
        return data if all(n >= 1 for n in lost) else None

    data = wait_until(gap_counted, 15, "the loss counted in the status of record and estimate")
    assert data["totals"]["lost_frames"] >= 2
    stop(procs["daq"])
    stop(procs["storage"])
    stop(procs["compute"])
    seqs = recorded_seqs(tmp_path / "run.mcap")
    for stream in ("adc", "force"):
        got = seqs[stream]
        jumps = [b - a for a, b in itertools.pairwise(got) if b != a + 1]
        assert jumps and all(j > 1 for j in jumps), (stream, jumps)  # a gap, no reordering
    print(f"force frames again {resumed_secs:.3f} s after the new router listened")
