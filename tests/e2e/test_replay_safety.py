"""replay beside live processes, and on files that are not microforce recordings: it refuses
to publish onto a live process's keys (or replays under a prefix), never shows the recorded
processes as live ghosts in `status`, and answers a foreign file with one line."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from mcap.writer import Writer

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.messages import Status
from microforce.record.writer import SessionWriter
from tests.conftest import Launcher, Router, wait_until

pytestmark = pytest.mark.e2e


T0_NS = 1_700_000_000_000_000_000


def write_session(path: Path, *, seconds: float = 2.0, pace: float = 1.0) -> None:
    """A recording as the recorder writes one: adc frames of the simulated front end, force
    frames, and the status of the recorded processes. `pace` > 1: acquired faster than real
    time (``--pace max``), so received in 1/pace of the acquisition time."""
    front = FrontEnd(FrontEndConfig(seed=4), start_ns=T0_NS)
    with SessionWriter(path) as writer:
        for index, (adc, _truth) in enumerate(front.next_block(int(seconds * 100))):
            log_ns = T0_NS + round((adc.t0_ns - T0_NS) / pace) + 2_000_000
            writer.write_frame(
                "microforce/s1/adc", encode_frame(adc), log_time_ns=log_ns, frame=adc
            )
            force = Frame("s1", adc.seq, adc.t0_ns, adc.period_ns, {
                "force_n": adc.channels["v_out_v"] * 1e-3, "sigma_n": adc.channels["v_in_v"],
            })  # fmt: skip
            writer.write_frame(
                "microforce/s1/force", encode_frame(force), log_time_ns=log_ns, frame=force
            )
            if index % 100 == 0:
                for process in ("acquire", "estimate"):
                    status = Status(
                        process=process, sensor="s1", host="lab", pid=4242, time_ns=log_ns,
                        uptime_s=1.0, state="running", streams={}, info={},
                    )  # fmt: skip
                    writer.write_json(
                        f"microforce/s1/status/{process}", status.to_json(), log_time_ns=log_ns
                    )


def status_report(launcher: Launcher, router: Router) -> dict[str, Any]:
    result = launcher.run("status", "--json", "--connect", router.endpoint)
    assert result.returncode == 0, result.stderr
    report: dict[str, Any] = json.loads(result.stdout)
    return report


def test_replay_beside_a_live_estimator_refuses_or_prefixes_and_leaves_no_ghost(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    source = tmp_path / "session.mcap"
    write_session(source)
    net = ("--connect", router.endpoint)
    estimate = launcher.start("estimate", "--sensor", "s1", *net)
    wait_until(
        lambda: any(p["process"] == "estimate" and p["status"] for p in
                    status_report(launcher, router)["processes"]),
        30,
        "the estimator's status",
    )  # fmt: skip
    refused = launcher.run("replay", str(source), "--speed", "0", *net)
    assert refused.returncode == 2, refused.stderr
    [line] = refused.stderr.strip().splitlines()
    assert "microforce/s1/force is published live by estimate" in line, line
    assert "--key-prefix" in line, line

    replay = launcher.start("replay", str(source), "--key-prefix", "rp", "--loop", *net)
    wait_until(
        lambda: any(p["process"] == "replay" and p["alive"] and p["status"]
                    for p in status_report(launcher, router)["processes"]),
        30,
        "the replay running",
    )  # fmt: skip
    report = status_report(launcher, router)
    processes = {(p["process"], p["pid"]): p for p in report["processes"]}
    assert {name for name, _pid in processes} == {"router", "estimate", "replay"}, processes
    assert all(p["alive"] for p in processes.values()), processes
    [replayed] = [p for (name, _), p in processes.items() if name == "replay"]
    assert all(s["replayed"] for s in replayed["status"])
    assert report["totals"]["alive"] == report["totals"]["processes"] == 3
    assert replay.stop() == 0, replay.stderr()
    assert estimate.popen.poll() is None


def test_a_foreign_mcap_is_one_line_for_every_command(launcher: Launcher, tmp_path: Path) -> None:
    foreign = tmp_path / "robot.mcap"
    with open(foreign, "wb") as handle:
        writer = Writer(handle)
        writer.start()
        schema = writer.register_schema("pose", "jsonschema", b'{"type": "object"}')
        channel = writer.register_channel("/robot/pose", "json", schema)
        for i in range(10):
            writer.add_message(channel, log_time=i, publish_time=i, data=b'{"x": 1}')
        writer.finish()
    out = tmp_path / "out"
    commands = [
        ("replay", str(foreign), "--connect", "tcp/127.0.0.1:1"),
        ("info", str(foreign)),
        ("export", str(foreign), "-o", str(tmp_path / "x.npz")),
        ("export", str(foreign), "-o", str(tmp_path / "x.mcap")),
        ("estimate", "--input", str(foreign), "--output", str(tmp_path / "e.mcap")),
        ("visualize", "--input", str(foreign), "--save", str(tmp_path / "v.rrd")),
        ("identify", str(foreign), "-o", str(tmp_path / "m.toml")),
        ("characterize", str(foreign)),
        ("report", str(foreign), "-o", str(out)),
    ]
    for args in commands:
        result = launcher.run(*args, timeout_secs=120)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2, (args, result.stderr)
        assert len(lines) == 1 and "error" in lines[0], (args, result.stderr)
        assert "Traceback" not in result.stderr


def test_a_fast_paced_recording_replays_on_its_acquisition_timeline(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    source = tmp_path / "max.mcap"
    write_session(source, seconds=4.0, pace=20.0)  # 4 s of data received in 0.2 s
    result = launcher.run(
        "replay", str(source), "--speed", "0", "--start", "1", "--end", "3",
        "--key-prefix", "fast", "--connect", router.endpoint,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "(4.00 s, 800 frames)" in result.stderr, result.stderr
    # Exactly the frames acquired in [1, 3) s: 200 of each stream.
    assert "published 400 messages" in result.stderr, result.stderr
    assert re.search(r"replay 100.0%: +3.00 s in 1.00..3.00 s", result.stderr), result.stderr
