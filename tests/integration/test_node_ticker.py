"""While the main thread is busy with a due timer's work, the inbox's ticker waits a tick
before waking it again, instead of spinning (which held the GIL from the data path)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from microforce.bus import keys
from microforce.bus.node import DATA_GRACE_SECS, TICK_SECS, Node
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


def test_a_timer_due_while_data_flows_runs_after_a_sample_not_on_a_wake_up(
    router: Router,
) -> None:
    """While samples keep coming, a due timer is run by the receive loop when it comes round
    after handling one (the gap before the next sample), not by waking the main thread at
    whatever point of that gap it falls due: the ticker's wake-ups stay at one a tick."""
    run_secs = 3.0
    period_secs = 0.05
    ticker_wakes: list[float] = []
    runs: list[float] = []
    stop = threading.Event()
    key = keys.bench_key("ticker-data")
    with (
        Node("ticker-test", ZenohOptions(connect=(router.endpoint,))) as node,
        Node("ticker-pub", ZenohOptions(connect=(router.endpoint,))) as pub_node,
    ):
        inbox = node.inbox(key)
        original = inbox.wake

        def counted_wake() -> None:
            if threading.current_thread() is not threading.main_thread():
                ticker_wakes.append(time.monotonic())
            original()

        inbox.wake = counted_wake  # type: ignore[method-assign]
        publisher = pub_node.session.declare_publisher(key)

        def publish() -> None:  # a sample every 2 ms, well within DATA_GRACE_SECS
            end = time.monotonic() + run_secs + 5
            while not stop.is_set() and time.monotonic() < end:
                publisher.put(b"x")
                time.sleep(0.002)

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        node.every(period_secs, lambda: runs.append(time.monotonic()))
        deadline = time.monotonic() + 20
        started = None
        handed: list[float] = []
        for _ in inbox:
            now = time.monotonic()
            assert now < deadline
            if started is None:
                started = now
                ticker_wakes.clear()
                runs.clear()
            elif now - started > run_secs:
                break
            handed.append(now)
        stop.set()
        thread.join(timeout=5)
    # The timer kept its period (about 60 runs) ...
    assert len(runs) >= run_secs / period_secs / 3, len(runs)
    # ... but the ticker woke the main thread only in the gaps where no sample came for about
    # DATA_GRACE_SECS (a loaded machine makes a few): at most one wake-up per timer period of
    # such a gap, and one more for its start. Woken for every due time, an idle machine's
    # 2 ms samples saw 17-22 wake-ups in these 3 s, none of them in a gap.
    gaps = np.diff(np.asarray(handed))
    late = gaps[gaps > DATA_GRACE_SECS / 2]
    allowed = int(np.sum(np.ceil(late / period_secs) + 1)) + 2
    assert len(ticker_wakes) <= allowed, (len(ticker_wakes), np.round(late, 3).tolist())
