"""The live estimator under a measured clock (`acquire --clock-jitter-ns 20000` stamps each
t0 up to 20 µs off: every frame is taken as the next one, no restart, no clock step, no gap,
no bridge), and adapting its model live (`--adapt`)."""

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


def test_adapt_live_swaps_an_identified_model_in_and_stops_cleanly(
    launcher: Launcher, router: Router
) -> None:
    """`estimate --adapt` on a mismatched plant under a PRBS: a fit from its worker process
    is swapped in while frames flow (status says so), and SIGTERM stops it at once."""
    net = ["--connect", router.endpoint]
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        watch = StatusWatch(session, keys.status_key("s1", "estimate"))
        estimator = launcher.start(
            "estimate", "--sensor", "s1", "--mode", "deflection", "--adapt",
            "--adapt-window", "1", "--adapt-every", "1", *net,
        )  # fmt: skip
        acquire = launcher.start(
            "acquire", "--duration", "60", "--seed", "9", "--voltage", "prbs:5",
            "--mismatch-resonance", "1.02", "--mismatch-gain", "1.05", *net,
        )  # fmt: skip

        def adapted(w: StatusWatch) -> Status | None:
            found = w.latest("estimate", "s1")
            return found if found is not None and found.info.get("adaptations", 0) >= 1 else None

        final = watch.wait(adapted, timeout_secs=90, what="an adaptation in the status")
        assert final.info["resets"] == 0
        assert final.info["model"].endswith("+adapted")
        assert acquire.stop() == 0, acquire.stderr()
        assert estimator.stop(timeout_secs=10) == 0, estimator.stderr()
