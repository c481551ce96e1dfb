"""Every process's last status ("stopped" or "finished") reaches a subscriber when it stops."""

from __future__ import annotations

from pathlib import Path

import pytest

from microforce.bus import keys
from microforce.bus.messages import Status
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from tests.conftest import Launcher, Router, wait_until
from tests.e2e.test_record_e2e import synthetic_recording

pytestmark = pytest.mark.e2e


def command_for(process: str, tmp_path: Path) -> list[str]:
    if process == "acquire":
        return ["acquire", "--sensor", "s1"]
    if process == "estimate":
        return ["estimate", "--sensor", "s1"]
    if process == "record":
        return ["record", "-o", str(tmp_path / "r.mcap"), "--sensor", "s1"]
    if process == "visualize":
        return ["visualize", "--sensor", "s1", "--save", str(tmp_path / "v.rrd")]
    recording = tmp_path / "in.mcap"
    synthetic_recording(recording, secs=1.0)
    return ["replay", str(recording), "--loop"]


@pytest.mark.parametrize("process", ["acquire", "estimate", "record", "visualize", "replay"])
def test_the_stopped_status_is_the_last_word_a_subscriber_hears(
    process: str, launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    argv = command_for(process, tmp_path)
    with (
        open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session,
        StatusWatch(session, keys.status_key("s1", process)) as watch,
    ):
        proc = launcher.start(*argv, "--connect", router.endpoint)

        def running() -> Status | None:
            status = watch.latest(process, "s1")
            return status if status is not None and status.state == "running" else None

        started = wait_until(running, 60, f"{process} running")
        assert started.pid == proc.pid
        assert proc.stop() == 0, proc.stderr()

        def final() -> Status | None:
            status = watch.latest(process, "s1")
            return status if status is not None and status.final else None

        last = wait_until(final, 10, f"{process}'s final status")
    assert last.state == "stopped"
    assert last.pid == proc.pid
