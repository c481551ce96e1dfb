"""`microforce.estimate.Estimator` in-process gives the live `microforce estimate`'s force
frames for the same adc frames, and docs/examples/inprocess_estimator.py, fed the live adc
stream, prints the same forces."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.bus import keys
from microforce.bus.messages import Status
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.estimate import Estimator
from microforce.record.reader import read_messages
from tests.conftest import PYTHON, ROOT, Launcher, Router, wait_until

pytestmark = pytest.mark.e2e
N_FRAMES = 300  # 3 s of 10 ms frames


def test_the_in_process_estimator_gives_the_live_processs_force_frames(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    recording = tmp_path / "live.mcap"
    connect = ("--connect", router.endpoint)
    example = subprocess.Popen(
        [PYTHON, str(ROOT / "docs" / "examples" / "inprocess_estimator.py"), *connect,
         "--count", str(N_FRAMES), "--timeout-secs", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        with (
            open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session,
            StatusWatch(session, keys.status_key("s1", "*")) as watch,
        ):
            estimate = launcher.start("estimate", "--sensor", "s1", *connect)
            record = launcher.start("record", "-o", str(recording), "--sensor", "s1", *connect)

            def running(process: str) -> Status | None:
                status = watch.latest(process, "s1")
                return status if status is not None and status.state == "running" else None

            for process in ("estimate", "record"):
                wait_until(lambda p=process: running(p), 60, f"{process} running")
            wait_until(lambda: running("inprocess"), 60, "the example running")
            scenario = ("--duration", "3", "--seed", "3", "--voltage", "step:5@0.5", "--force",
                        "step:1e-3@1.5")  # fmt: skip
            acquire = launcher.start("acquire", *scenario, *connect)
            assert acquire.wait(60) == 0, acquire.stderr()

            def recorded_force() -> bool:
                return watch.last_seq("record", "force") == N_FRAMES - 1

            wait_until(recorded_force, 60, "the live estimator's last force frame recorded")
            assert record.stop() == 0, record.stderr()
            assert estimate.stop() == 0, estimate.stderr()
        out, err = example.communicate(timeout=120)
    finally:
        if example.poll() is None:
            example.kill()
    assert example.returncode == 0, err
    adc, live = [], {}
    for message in read_messages(recording, frames_only=True):
        kind = message.key.rsplit("/", 1)[1]
        if kind == "adc":
            adc.append(message.frame())
        elif kind == "force":
            frame = message.frame()
            live[frame.seq] = frame
    assert [f.seq for f in adc] == list(range(N_FRAMES)) and sorted(live) == list(range(N_FRAMES))

    # The same adc frames through the API, fed in uneven groups: the live frames, exactly.
    estimator = Estimator()
    got = []
    for start in range(0, N_FRAMES, 7):
        got += estimator.feed_many(adc[start : start + 7])
    got += estimator.flush()
    assert [e.deflection.seq for e in got] == list(range(N_FRAMES))
    for estimates in got:
        force, want = estimates.force, live[estimates.deflection.seq]
        assert force is not None and (force.t0_ns, force.flags) == (want.t0_ns, want.flags)
        for name in ("force_n", "sigma_n"):
            assert_allclose(force.channels[name], want.channels[name], rtol=1e-9, atol=1e-15)

    # The example, fed the live adc stream, printed the same forces (mean of each frame).
    header, *rows = out.splitlines()
    assert header.split()[:2] == ["seq", "force_n"]
    printed = {int(r.split()[0]): float(r.split()[1]) for r in rows}
    assert sorted(printed) == list(range(N_FRAMES))
    assert_allclose([printed[s] for s in range(N_FRAMES)],
                    [float(np.mean(live[s].channels["force_n"])) for s in range(N_FRAMES)],
                    rtol=1e-9, atol=1e-15)  # fmt: skip
