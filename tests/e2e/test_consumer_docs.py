"""docs/consumer-example.md's commands, run as written against `microforce up`: zenoh-cli's
subscribe with the microforce decoder prints force frames, its get reads the model, and the
stdlib-only consumer decodes frames; only the endpoint is the one `up` printed."""

from __future__ import annotations

import json
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import PYTHON, ROOT, Launcher, wait_until

pytestmark = pytest.mark.e2e
DOC = ROOT / "docs" / "consumer-example.md"
ZENOH_CLI = str(Path(sys.executable).parent / "zenoh")
DOC_ENDPOINT = "tcp/127.0.0.1:7447"


def doc_commands() -> list[list[str]]:
    """The `zenoh ...` commands of the doc's list, and the consumer's command line."""
    text = DOC.read_text(encoding="utf-8")
    commands = [shlex.split(c) for c in re.findall(r"^- `(zenoh [^`]+)`", text, flags=re.M)]
    commands += [shlex.split(c) for c in re.findall(r"^(python docs/\S+ .+)$", text, flags=re.M)]
    return commands


def test_the_docs_commands_work_against_up(launcher: Launcher, tmp_path: Path) -> None:
    up = launcher.start("up", "--duration", "120", "--no-viz", "--force", "step:1e-3@0.2")

    def endpoint() -> str | None:
        found = re.findall(r"the router is at (tcp/127\.0\.0\.1:\d+)", up.stderr())
        return found[0] if found else None

    where = wait_until(lambda: endpoint() or up.popen.poll() is not None, 60, "up's endpoint")
    assert isinstance(where, str), up.stderr()
    commands = doc_commands()
    assert [c[:4] for c in commands[:2]] == [["zenoh", "--mode", "client", "--connect"]] * 2

    def local(argv: list[str]) -> list[str]:
        argv = [a.replace(DOC_ENDPOINT, where).replace("tcp/ROUTER:7447", where) for a in argv]
        if argv[0] == "zenoh":
            return [ZENOH_CLI, *argv[1:]]
        return [PYTHON, "-I", *argv[1:]]  # `python docs/examples/...`: no microforce needed

    subscribe, get, consumer = (local(c) for c in commands)
    assert "subscribe" in subscribe and "get" in get
    out = tmp_path / "subscribe.out"
    with open(out, "wb") as handle:
        sub = subprocess.Popen(subscribe, stdout=handle, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        wait_until(
            lambda: len(re.findall(r"force_n: mean=", out.read_text(errors="replace"))) >= 5,
            90,
            "zenoh-cli printing force frames",
        )
    finally:
        sub.send_signal(signal.SIGINT)  # zenoh-cli ends on Ctrl-C
        sub.wait(timeout=15)
    assert re.search(r"^microforce/s1/force seq=", out.read_text(), flags=re.M)
    result = subprocess.run(get, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert isinstance(json.loads(result.stdout.splitlines()[0]), dict)
    result = subprocess.run(consumer, capture_output=True, text=True, timeout=90, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[-1] == "100 frames, 0 gaps", result.stdout
    assert up.stop() == 0, up.stderr()
