"""While the main thread is busy with a due timer's work, the inbox's ticker waits a tick
before waking it again, instead of spinning (which held the GIL from the data path)."""

from __future__ import annotations

import threading
import time

import pytest

from microforce.bus import keys
from microforce.bus.node import TICK_SECS, Node
from microforce.bus.session import ZenohOptions
from tests.conftest import Router

pytestmark = pytest.mark.integration


def test_a_due_timer_the_main_thread_is_running_is_not_signalled_in_a_spin(
    router: Router,
) -> None:
    work_secs = 0.6
    wakes_during_work: list[float] = []
    state = {"working": False}
    with Node("ticker-test", ZenohOptions(connect=(router.endpoint,))) as node:
        inbox = node.inbox(keys.bench_key("ticker"))
        original = inbox.wake

        def counted_wake() -> None:
            if state["working"] and threading.current_thread() is not threading.main_thread():
                wakes_during_work.append(time.monotonic())
            original()

        inbox.wake = counted_wake  # type: ignore[method-assign]

        def slow_work() -> None:  # a timer's work that keeps the main thread busy
            state["working"] = True
            time.sleep(work_secs)
            state["working"] = False
            node.stopper.request("done")

        node.every(0.05, slow_work)
        deadline = time.monotonic() + 20
        for _ in inbox:  # ends at the stop slow_work asks for
            assert time.monotonic() < deadline
    # At most one wake-up a tick while the work ran (0.6 s / 0.2 s = 3), not thousands.
    assert len(wakes_during_work) <= work_secs / TICK_SECS + 1, len(wakes_during_work)
