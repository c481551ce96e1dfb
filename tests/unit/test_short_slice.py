"""`bus.process.short_slice`: the live path's short scheduler slice, inherited by the threads
a process starts after asking (Zenoh's), where the kernel has custom slices (Linux >= 6.12)."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from microforce.bus.process import SHORT_SLICE_NS, short_slice

pytestmark = pytest.mark.unit


def _slice_ns(tid: int) -> int | None:
    for line in Path(f"/proc/self/task/{tid}/sched").read_text().splitlines():
        if line.startswith("se.slice"):
            return int(line.split(":")[1])
    return None


def test_a_thread_started_after_asking_has_the_short_slice() -> None:
    """A thread that asked, and the thread it starts next, both run with a 0.1 ms slice
    (a thread of its own asks, so the test process keeps its scheduling)."""
    found: dict[str, object] = {}

    def asker() -> None:
        found["taken"] = short_slice()
        found["own"] = _slice_ns(threading.get_native_id())
        child = threading.Thread(
            target=lambda: found.setdefault("child", _slice_ns(threading.get_native_id()))
        )
        child.start()
        child.join()

    thread = threading.Thread(target=asker)
    thread.start()
    thread.join()
    if not found["taken"] or found["own"] is None:
        pytest.skip("this kernel has no custom slices for normal scheduling")
    assert found["own"] == SHORT_SLICE_NS
    assert found["child"] == SHORT_SLICE_NS
