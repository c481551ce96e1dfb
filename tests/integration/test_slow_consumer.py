"""A subscriber much slower than acquire at --pace max still receives every frame.

The backlog (~11 MB) sits in the queues between them when acquire finishes. This caught
acquire undeclaring its publishers before closing: the undeclaration overtook the queued
frames and the router dropped them (1475 of 3000 arrived).
"""

from __future__ import annotations

import time

import pytest
import zenoh

from microforce.bus import keys
from microforce.bus.frame import decode_frame
from microforce.bus.session import ZenohOptions, open_session
from tests.conftest import Launcher, Router

pytestmark = pytest.mark.integration


def test_a_slow_subscriber_backpressures_acquire_without_loss(
    launcher: Launcher, router: Router
) -> None:
    frames = 3000  # 30 s of samples at --pace max
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        sub = session.declare_subscriber(
            keys.stream_key("s1", "adc"), zenoh.handlers.FifoChannel(16)
        )
        proc = launcher.start(
            "acquire",
            "--pace",
            "max",
            "--duration",
            "30",
            "--seed",
            "1",
            "--connect",
            router.endpoint,
        )
        seqs: list[int] = []
        deadline = time.monotonic() + 90
        first_at = None
        while len(seqs) < frames and time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                if proc.popen.poll() is not None and first_at and time.monotonic() - first_at > 60:
                    break
                time.sleep(0.001)
                continue
            first_at = first_at or time.monotonic()
            seqs.append(decode_frame(sample.payload.to_bytes()).seq)
            time.sleep(0.0025)  # the consumer's work: 3000 frames take > 7 s
        assert proc.wait(60) == 0, proc.stderr()
    assert first_at is not None
    missing = sorted(set(range(frames)) - set(seqs))
    assert seqs == list(range(frames)), (len(seqs), missing[:5], len(missing))
