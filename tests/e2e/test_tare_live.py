"""Live tare and characterize: `microforce tare` asks the running estimator over Zenoh, the
offset lands in the model file and in the estimator's status, which the recorder records."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from numpy.testing import assert_allclose

from microforce.bus import keys
from microforce.bus.model import load_model, paper_model
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.record.reader import read_messages
from tests.conftest import Launcher, Router, wait_until

pytestmark = pytest.mark.e2e
OFFSET_N = 1e-4


def test_tare_and_characterize_live_through_the_running_estimator(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    net = ["--connect", router.endpoint]
    status_key = keys.status_key("s1", "estimate")
    recording = tmp_path / "session.mcap"
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        watch = StatusWatch(session, status_key)

        def estimator_info() -> dict[str, Any]:
            status = watch.latest("estimate", "s1")
            return dict(status.info) if status is not None else {}

        recorder = launcher.start("record", "-o", str(recording), "--key", status_key, *net)
        launcher.start("estimate", "--sensor", "s1", *net)
        launcher.start(
            "acquire", "--duration", "60", "--seed", "51", "--force", f"step:{OFFSET_N}@0", *net
        )
        wait_until(lambda: estimator_info().get("converged"), 60, "estimator converged")
        model_file = tmp_path / "m.toml"
        paper_model().save(model_file)
        tare = launcher.run(
            "tare", "--samples", "12500", "--model", str(model_file), "--json", *net
        )
        assert tare.returncode == 0, tare.stderr
        reply = json.loads(tare.stdout)
        assert reply["samples"] == 12500
        assert_allclose(reply["offset_n"], OFFSET_N, atol=10e-6)
        assert load_model(model_file).offset_n == reply["offset_n"]
        wait_until(
            lambda: estimator_info().get("offset_n") == reply["offset_n"],
            10,
            "the offset in the estimator's status",
        )
        # Periodic re-characterisation: twice, 0.2 s apart, each reply on its own line.
        characterize = launcher.run(
            "characterize", "--live", "--samples", "25000", "--every", "0.2", "--count", "2",
            "--update", str(model_file), "--json", *net,
        )  # fmt: skip
        assert characterize.returncode == 0, characterize.stderr
        replies = [json.loads(line) for line in characterize.stdout.splitlines()]
        assert len(replies) == 2
        for found in replies:
            assert_allclose(found["measurement_noise_var_m2"], 9.02e-14, rtol=0.1)
        assert load_model(model_file).measurement_var_m2 == replies[-1]["measurement_noise_var_m2"]
        assert recorder.stop() == 0, recorder.stderr()
    recorded = [json.loads(m.payload) for m in read_messages(recording, keys=[status_key])]
    assert any(s.get("info", {}).get("offset_n") == reply["offset_n"] for s in recorded)


def test_tare_without_an_estimator_fails_in_one_line(launcher: Launcher, router: Router) -> None:
    result = launcher.run("tare", "--timeout", "1", "--connect", router.endpoint)
    assert result.returncode == 1  # a runtime failure: the command was right
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "no estimate answered" in lines[0], result.stderr
