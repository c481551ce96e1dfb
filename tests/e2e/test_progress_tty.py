"""Progress on a real pseudo-terminal: a long command draws a bar there (and only lines in a
log), and `record` shows its live counts."""

from __future__ import annotations

import os
import pty
import re
import select
import subprocess
import time
from pathlib import Path

import pytest

from microforce.bus.frame import Frame, encode_frame
from microforce.record.writer import SessionWriter
from tests.conftest import PYTHON, ROOT, Launcher, Router, wait_until

pytestmark = pytest.mark.e2e


class Terminal:
    """A command whose stderr is a pseudo-terminal; its output read with a deadline."""

    def __init__(self, *args: str) -> None:
        master, slave = pty.openpty()
        self.master = master
        self.proc = subprocess.Popen(
            [PYTHON, "-m", "microforce", *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave, cwd=ROOT,
        )  # fmt: skip
        os.close(slave)
        self.text = ""

    def read(self, timeout_secs: float = 0.2) -> str:
        while select.select([self.master], [], [], timeout_secs)[0]:
            try:
                chunk = os.read(self.master, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            self.text += chunk.decode(errors="replace")
            timeout_secs = 0.05
        return self.text

    def close(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
        code = self.proc.wait(timeout=20)
        self.read()
        os.close(self.master)
        return code


def write(path: Path, frames: int) -> None:
    with SessionWriter(path) as writer:
        for seq in range(frames):
            frame = Frame("s1", seq, 10**18 + seq * 10**7, 40_000, {"force_n": [0.0] * 250})
            writer.write_frame(
                "microforce/s1/force", encode_frame(frame), log_time_ns=frame.t0_ns, frame=frame
            )


def test_a_long_command_draws_a_bar_on_a_terminal(tmp_path: Path) -> None:
    source = tmp_path / "a.mcap"
    write(source, 2000)
    term = Terminal("filter", str(source), "-o", str(tmp_path / "b.mcap"), "--start", "1")
    deadline = time.monotonic() + 60
    while term.proc.poll() is None and time.monotonic() < deadline:
        term.read()
    assert term.close() == 0, term.text
    assert re.search(r"filter: +100%\|[^\n]*\| 2000/2000", term.text), term.text


def test_record_shows_live_counts_on_a_terminal(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    term = Terminal("record", "-o", str(tmp_path / "r.mcap"), "--connect", router.endpoint)
    try:
        launcher.start("acquire", "--duration", "3", "--connect", router.endpoint)
        wait_until(
            lambda: re.search(r"record: [0-9.]+k? ?msg.*r\.mcap, [0-9.]+ MB, 0 gap", term.read()),
            60,
            "the recorder's live counts",
        )
    finally:
        assert term.close() == 0, term.text
