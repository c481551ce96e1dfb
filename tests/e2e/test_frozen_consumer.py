"""A recorder frozen for 7 s while acquire runs flat out loses nothing: BLOCK blocks.

Two Zenoh defaults each lost frames here, and bus.session overrides both:
- a transport is closed once a BLOCK message has waited 5 s for queue room (its default
  wait_before_close): the frozen recorder's link was dropped and every frame after it lost.
  The limit is now 60 s; a frozen peer is still dropped by its lease (10 s), so a consumer
  that never comes back cannot stall the pipeline for ever;
- shared memory: payloads of 3 KB and more (adc frames are) travel in SHM buffers between
  processes of one host, and while the consumer was frozen 13-46 frames were lost and a few
  arrived thousands of frames early (with SHM on, this test fails). SHM is now off.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from tests.conftest import Launcher, Router, wait_until
from tests.e2e.test_record_e2e import Statuses, frames_of, session_for, start_recorder

pytestmark = pytest.mark.e2e
FREEZE_SECS = 7.0
FRAMES = 20_000  # 200 s of samples at --pace max: far more than the links can buffer


def test_a_recorder_frozen_for_seven_seconds_misses_no_frame(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    output = tmp_path / "frozen.mcap"
    with session_for(router) as session:
        statuses = Statuses(session)
        recorder = start_recorder(launcher, router, session, output, "--sensor", "s1")
        wait_until(lambda: statuses.get("record"), 10, "the recorder's status")
        acquire = launcher.start(
            "acquire",
            "--pace",
            "max",
            "--duration",
            str(FRAMES / 100),
            "--seed",
            "3",
            "--connect",
            router.endpoint,
        )
        wait_until(lambda: statuses.last_seq("record", "adc") >= 100, 30, "frames recorded")
        os.kill(recorder.pid, signal.SIGSTOP)
        try:
            # The stimulus, not a wait for something: the recorder stays frozen this long.
            time.sleep(FREEZE_SECS)
            # Still running: the freeze reached the publisher (BLOCK), it did not end first.
            assert acquire.popen.poll() is None, "acquire finished before the freeze ended"
        finally:
            os.kill(recorder.pid, signal.SIGCONT)
        assert acquire.wait(120) == 0, acquire.stderr()
        wait_until(
            lambda: statuses.last_seq("record", "adc") == FRAMES - 1,
            120,
            "the recorder to catch up",
        )
        status = statuses.get("record")
        assert recorder.stop() == 0, recorder.stderr()
    assert status is not None
    adc = status.streams["adc"]
    assert (adc.lost_frames, adc.out_of_order) == (0, 0), adc
    seqs = [m.sequence for m in frames_of(output, "microforce/s1/adc")]
    assert seqs == list(range(FRAMES))  # every frame, once, in order
