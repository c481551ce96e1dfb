"""acquire streams 25 kHz in real time through a router with nothing lost or mistimed."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh

from microforce.bus import keys
from microforce.bus.frame import decode_frame
from microforce.bus.messages import Status
from microforce.bus.session import ZenohOptions, open_session
from tests.conftest import Launcher, Router

pytestmark = pytest.mark.integration


def test_ten_seconds_real_time_arrive_complete_and_on_the_sensor_clock(
    launcher: Launcher, router: Router
) -> None:
    options = ZenohOptions(mode="client", connect=(router.endpoint,))
    with open_session(options) as session:
        subs = {
            name: session.declare_subscriber(
                keys.stream_key("s1", name), zenoh.handlers.FifoChannel(4096)
            )
            for name in ("adc", "truth")
        }
        status_sub = session.declare_subscriber(
            keys.status_key("s1", "acquire"), zenoh.handlers.FifoChannel(64)
        )
        started_ns = time.time_ns()
        proc = launcher.start(
            "acquire", "--duration", "10", "--seed", "1", "--connect", router.endpoint
        )
        frames: dict[str, list] = {"adc": [], "truth": []}
        first_received_ns: int | None = None
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and any(len(f) < 1000 for f in frames.values()):
            for name, sub in subs.items():
                sample = sub.try_recv()
                while sample is not None:
                    first_received_ns = first_received_ns or time.time_ns()
                    frames[name].append(decode_frame(sample.payload.to_bytes()))
                    sample = sub.try_recv()
            time.sleep(0.005)
        assert proc.wait(15) == 0, proc.stderr()
        statuses = []
        sample = status_sub.try_recv()
        while sample is not None:
            statuses.append(Status.from_json(sample.payload.to_bytes()))
            sample = status_sub.try_recv()

    for name, received in frames.items():
        assert sum(f.n_samples for f in received) == 250_000, name
        assert [f.seq for f in received] == list(range(1000)), name
        t0 = np.array([f.t0_ns for f in received])
        assert np.all(np.diff(t0) == 250 * 40_000), name
        assert all(f.period_ns == 40_000 for f in received)
        # The sensor clock starts at wall time: after the process started, before its first
        # frame arrived (however long a loaded machine takes to start it).
        assert first_received_ns is not None
        assert started_ns <= received[0].t0_ns < first_received_ns
    assert [f.t0_ns for f in frames["adc"]] == [f.t0_ns for f in frames["truth"]]
    assert statuses, "no status message seen"
    final = statuses[-1]
    assert final.state == "finished"
    assert final.streams["adc"].frames == 1000
    assert final.streams["adc"].gaps == 0
