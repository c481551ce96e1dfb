"""Other tools read a live run on another host: zenoh-cli with the microforce decoder prints
forces, a plain `zenoh get` reads the model, and the docs' stdlib-only consumer decodes force
frames from the documented layout."""

from __future__ import annotations

import json
import re
import signal
import sys
from pathlib import Path

import pytest

from tests.conftest import PYTHON, ROOT, wait_until
from tests.netns.conftest import Lab
from tests.netns.test_status_netns import _has_estimate, start_router

pytestmark = pytest.mark.netns
ZENOH_CLI = str(Path(sys.executable).parent / "zenoh")


def test_zenoh_cli_decoder_model_get_and_the_docs_consumer_on_a_live_run(lab: Lab) -> None:
    if not _has_estimate():
        pytest.skip("microforce estimate is not in this tree yet (estimate/cli.py)")
    assert Path(ZENOH_CLI).is_file(), "zenoh-cli is a dev dependency (pip install -e '.[dev]')"
    for name in ("router", "daq", "compute", "laptop"):
        lab.add_host(name)
    start_router(lab, "microforce")
    connect = f"tcp/{lab.hosts['router'].address}:7447"
    lab.start("compute", "estimate", "--sensor", "s1", "--connect", connect)
    lab.start("daq", "acquire", "--force", "step:1e-3@0.2", "--seed", "3", "--connect", connect)
    cli = ["--mode", "client", "--connect", connect, "--cfg", "scouting/multicast/enabled:false"]

    # zenoh subscribe ... --decoder microforce: one readable line per force frame.
    sub = lab.start_argv(
        "laptop",
        [ZENOH_CLI, *cli, "subscribe", "-k", "microforce/*/force", "--decoder", "microforce"],
        label="zenoh-subscribe",
    )

    def force_lines() -> list[str]:
        return [line for line in sub.stdout().splitlines() if "force_n: mean=" in line]

    # Generous deadlines: on a loaded machine five namespaced processes start slowly.
    wait_until(lambda: len(force_lines()) >= 5, 120, "zenoh-cli printing force frames")
    line = force_lines()[-1]
    assert line.startswith("microforce/s1/force seq=")
    assert re.search(r"force_n: mean=[+-][0-9.]+(e[+-]?[0-9]+)? [nµm]?N ", line), line
    sub.stop(signal.SIGINT)  # zenoh-cli ends on Ctrl-C

    # A plain `zenoh get` reads the model the estimator uses (JSON).
    get = lab.run(
        "laptop",
        [ZENOH_CLI, *cli, "get", "-s", "microforce/s1/model", "--decoder", "json"],
        timeout_secs=90,
    )
    assert get.returncode == 0, get.stderr
    model = json.loads(get.stdout.splitlines()[0])
    assert isinstance(model, dict) and model, get.stdout

    # The docs' example: only zenoh and the standard library.
    consumer = ROOT / "docs" / "examples" / "force_consumer.py"
    result = lab.run(
        "laptop",
        [PYTHON, "-I", str(consumer), "--connect", connect, "--count", "20"],
        timeout_secs=120,
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[-1] == "20 frames, 0 gaps", result.stdout
    assert all(" force " in x and x.endswith(" mN") for x in lines[:-1])
