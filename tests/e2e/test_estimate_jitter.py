"""The live estimator under a measured clock: `acquire --clock-jitter-ns 20000` stamps each
t0 up to 20 µs off, and the estimator takes every frame as the next one (no restart, no
clock step, no gap, no bridge)."""

from __future__ import annotations

import pytest

from microforce.bus import keys
from microforce.bus.messages import Status
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from tests.conftest import Launcher, Router

pytestmark = pytest.mark.e2e


def test_a_jittered_clock_causes_no_restart(launcher: Launcher, router: Router) -> None:
    net = ["--connect", router.endpoint]
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        watch = StatusWatch(session, keys.status_key("s1", "estimate"))

        def running(w: StatusWatch) -> Status | None:
            found = w.latest("estimate", "s1")
            return found if found is not None and found.state == "running" else None

        estimator = launcher.start("estimate", "--sensor", "s1", "--lag-ms", "2", *net)
        watch.wait(running, timeout_secs=30, what="the estimator running")
        acquire = launcher.run(
            "acquire", "--duration", "2", "--pace", "max", "--seed", "8",
            "--clock-jitter-ns", "20000", *net, timeout_secs=60,
        )  # fmt: skip
        assert acquire.returncode == 0, acquire.stderr

        def done(w: StatusWatch) -> Status | None:
            found = w.latest("estimate", "s1")
            if found is None or found.streams.get("adc") is None:
                return None
            last = found.streams["adc"].last_seq == 199
            return found if last and found.info.get("converged") else None

        final = watch.wait(done, timeout_secs=30, what="the last frame in the estimator's status")
        assert estimator.stop() == 0, estimator.stderr()
    adc = final.streams["adc"]
    assert (adc.gaps, adc.clock_steps, adc.rejected) == (0, 0, 0)
    assert final.info["resets"] == 0 and final.info["bridged_gaps"] == 0
    assert set(final.info["model_check"]) >= {"nis_ratio", "white", "ok"}
