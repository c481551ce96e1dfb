"""The live estimator under a measured clock: `acquire --clock-jitter-ns 20000` stamps each
t0 up to 20 µs off, and the estimator takes every frame as the next one (no restart, no
clock step, no gap, no bridge)."""

from __future__ import annotations

from typing import Any

import pytest
import zenoh

from microforce.bus import keys
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.status import decode_status
from tests.conftest import Launcher, Router, wait_until

pytestmark = pytest.mark.e2e


def test_a_jittered_clock_causes_no_restart(launcher: Launcher, router: Router) -> None:
    net = ["--connect", router.endpoint]
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        statuses = session.declare_subscriber(
            keys.status_key("s1", "estimate"), zenoh.handlers.FifoChannel(256)
        )
        latest: dict[str, dict[str, Any]] = {}

        def status() -> dict[str, Any]:
            sample = statuses.try_recv()
            while sample is not None:
                latest["s"] = decode_status(sample.payload.to_bytes())
                sample = statuses.try_recv()
            return latest.get("s", {})

        estimator = launcher.start("estimate", "--sensor", "s1", "--lag-ms", "2", *net)
        wait_until(lambda: status().get("state") == "running", 30, "estimator running")
        acquire = launcher.run(
            "acquire", "--duration", "2", "--pace", "max", "--seed", "8",
            "--clock-jitter-ns", "20000", *net, timeout_secs=60,
        )  # fmt: skip
        assert acquire.returncode == 0, acquire.stderr

        def done() -> dict[str, Any] | None:
            s = status()
            adc = s.get("streams", {}).get("adc", {})
            ready = adc.get("last_seq") == 199 and s.get("info", {}).get("converged")
            return s if ready else None

        final = wait_until(done, 30, "the last frame in the estimator's status")
        assert estimator.stop() == 0, estimator.stderr()
    adc = final["streams"]["adc"]
    assert (adc["gaps"], adc["clock_steps"], adc["rejected"]) == (0, 0, 0)
    info = final["info"]
    assert info["resets"] == 0 and info["bridged_gaps"] == 0
    assert set(info["model_check"]) >= {"nis_ratio", "white", "ok"}
