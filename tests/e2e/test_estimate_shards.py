"""Two `microforce estimate --sensor '*' --shard I/2` split a fleet with no per-sensor
configuration, each sensor estimated by exactly the shard rendezvous hashing names; killed,
a shard's sensors move to the other, which starts them afresh (no gap counted: new
streams there) and carries on."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from microforce.bus import keys
from microforce.bus.messages import Status
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.estimate.bench import trial_sensor
from microforce.estimate.shard import owner
from tests.conftest import Launcher, Router, wait_until

pytestmark = pytest.mark.e2e
SENSORS = [trial_sensor(i) for i in range(8)]  # the bench publisher's names


def test_two_shards_split_the_fleet_and_a_dead_shards_sensors_move(
    launcher: Launcher, router: Router
) -> None:
    connect = ("--connect", router.endpoint)
    shards = [
        launcher.start(
            "estimate",
            "--sensor",
            "*",
            "--shard",
            f"{i}/2",
            "--force-model",
            "random-walk",
            *connect,
        )
        for i in range(2)
    ]
    with (
        open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session,
        StatusWatch(session, keys.status_key("*", "estimate")) as watch,
    ):

        def info_of(pid: int, name: str) -> object:
            """`name` in the newest status of estimator `pid` (None before it is seen)."""
            found = [s for s in watch.all() if s.pid == pid]
            return max(found, key=lambda s: s.time_ns).info.get(name) if found else None

        def live_shards_of(pid: int) -> object:
            return info_of(pid, "live_shards")

        for shard in shards:  # both know of both before the first frame
            wait_until(lambda sh=shard: "live shards [0, 1]" in sh.stderr(), 60, "both shards")
        publisher = subprocess.Popen(
            [sys.executable, "-m", "microforce.estimate.bench", "publish", *connect,
             "--sensors", str(len(SENSORS)), "--seconds", "30"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:

            def handled_by() -> dict[str, set[int]] | None:
                """The pids estimating each sensor (a status with frames, of the last 3 s)."""
                by: dict[str, set[int]] = {s: set() for s in SENSORS}
                recent = time.time_ns() - 3_000_000_000
                for status in watch.all():
                    adc = status.stream("adc")
                    fresh = status.time_ns > recent and adc is not None and adc.frames > 0
                    if status.sensor in by and fresh:
                        by[status.sensor].add(status.pid)
                return by if all(by.values()) else None

            by = wait_until(handled_by, 60, "every sensor estimated")
            pid_of = {i: shards[i].pid for i in range(2)}
            for sensor in SENSORS:
                assert by[sensor] == {pid_of[owner(sensor, {0, 1})]}, (sensor, by[sensor])
            moved = [s for s in SENSORS if owner(s, {0, 1}) == 1]
            assert moved and len(moved) < len(SENSORS)  # both shards have a share
            # Each shard subscribes to the adc frames of its own sensors only.
            for i, count in ((0, len(SENSORS) - len(moved)), (1, len(moved))):
                wait_until(
                    lambda i=i, count=count: info_of(pid_of[i], "adc_subscriptions") == count,
                    30,
                    f"shard {i} subscribed to its {count} sensors",
                )

            shards[1].stop(signal.SIGKILL)

            def taken_over() -> list[Status] | None:
                found = []
                for sensor in moved:
                    mine = [s for s in watch.all() if s.sensor == sensor and s.pid == pid_of[0]]
                    adc = mine[0].stream("adc") if mine else None
                    if adc is None or adc.frames < 50:
                        return None
                    found.append(mine[0])
                return found

            statuses = wait_until(taken_over, 30, "shard 0 estimating shard 1's sensors")
            assert live_shards_of(pid_of[0]) == [0]
            wait_until(
                lambda: info_of(pid_of[0], "adc_subscriptions") == len(SENSORS),
                30,
                "shard 0 subscribed to every sensor",
            )
            for status in statuses:
                adc = status.stream("adc")
                assert adc is not None and adc.gaps == 0 and adc.lost_frames == 0, adc
                assert status.info.get("resets", 0) == 0  # started afresh, not reset
        finally:
            publisher.kill()
            publisher.wait(timeout=10)
    assert shards[0].stop() == 0, shards[0].stderr()
