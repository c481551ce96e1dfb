"""`microforce up` runs the pipeline as separate processes and stops every one of them."""

from __future__ import annotations

import os
import re
import signal
import subprocess
from pathlib import Path

import pytest

from microforce.record.reader import read_messages
from tests.conftest import PYTHON, ROOT, Launcher, wait_until

pytestmark = pytest.mark.e2e


def child_pids(stderr: str) -> dict[str, int]:
    return {m[1]: int(m[2]) for m in re.finditer(r"started (\w+) \(pid (\d+)\)", stderr)}


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead for our purpose: only `up` could reap it, and `up` has exited.
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_up_ends_by_itself_after_duration_with_every_child_stopped(launcher: Launcher) -> None:
    proc = launcher.start("up", "--duration", "2", "--no-viz", "--seed", "1")
    assert proc.wait(90) == 0, proc.stderr()
    pids = child_pids(proc.stderr())
    assert {"router", "acquire"} <= set(pids), proc.stderr()
    assert not [name for name, pid in pids.items() if alive(pid)]
    assert "published 200 frames" in proc.stderr()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_up_stops_cleanly_on_a_signal(launcher: Launcher, sig: int) -> None:
    proc = launcher.start("up", "--no-viz")
    wait_until(lambda: "frames at" in proc.stderr(), 60, "acquire running under up")
    assert proc.stop(sig, timeout_secs=30) == 0, proc.stderr()
    pids = child_pids(proc.stderr())
    assert pids and not [name for name, pid in pids.items() if alive(pid)]


def test_up_direct_topology_links_acquire_and_estimate_and_records_every_frame(
    launcher: Launcher, tmp_path: Path
) -> None:
    out = tmp_path / "direct.mcap"
    proc = launcher.start("up", "--topology", "direct", "--duration", "2", "--frame-ms", "1",
                          "--no-viz", "--seed", "1", "-o", str(out))  # fmt: skip
    assert proc.wait(120) == 0, proc.stderr()
    assert "direct topology: acquire and estimate are linked on tcp/127.0.0.1:" in proc.stderr()
    seqs: dict[str, list[int]] = {}
    for message in read_messages(out, frames_only=True):
        seqs.setdefault(message.key.rsplit("/", 1)[1], []).append(message.frame().seq)
    for stream in ("adc", "truth", "deflection", "force"):
        assert seqs.get(stream) == list(range(2000)), (stream, len(seqs.get(stream, [])))


def test_the_docs_controller_gets_force_frames_straight_from_the_estimator_with_their_hops(
    launcher: Launcher,
) -> None:
    # docs/examples/force_controller.py, linked to the estimator `up --topology direct`
    # names, handles 200 frames on its main thread and splits each one's latency.
    up = launcher.start("up", "--topology", "direct", "--no-viz", "--seed", "1")
    found = wait_until(
        lambda: re.search(r"linked on (tcp/127\.0\.0\.1:\d+)", up.stderr()), 60, "up's endpoint"
    )
    example = ROOT / "docs" / "examples" / "force_controller.py"
    result = subprocess.run(
        [PYTHON, str(example), "--connect", found[1], "--count", "200", "--timeout-secs", "60"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    header, *rows = result.stdout.splitlines()
    assert header.split()[:4] == ["seq", "force_mN", "command_V", "beyond_frame_ms"]
    assert len(rows) == 200
    seqs = [int(row.split()[0]) for row in rows]
    assert seqs == list(range(seqs[0], seqs[0] + 200))  # consecutive: nothing lost
    for row in rows:
        cells = row.split()
        assert all(cell != "-" for cell in cells[3:]), row  # every hop split by the stamps
        assert float(cells[3]) > 0
    assert up.stop(signal.SIGTERM, timeout_secs=30) == 0, up.stderr()
