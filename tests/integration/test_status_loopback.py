"""microforce status on one host: lists a live acquire with its rates; --watch refreshes until
stopped and exits 0; a bad flag exits 2 before any session opens."""

from __future__ import annotations

import json
import signal

import pytest

from tests.conftest import Launcher, Router, wait_until

pytestmark = pytest.mark.integration


def test_status_lists_processes_and_watch_refreshes_until_stopped(
    launcher: Launcher, router: Router
) -> None:
    acquire = launcher.start("acquire", "--connect", router.endpoint)

    def acquire_running() -> dict | None:
        result = launcher.run("status", "--json", "--wait-secs", "1.2", "--connect",
                              router.endpoint)  # fmt: skip
        assert result.returncode == 0, result.stderr
        report = json.loads(result.stdout)
        # The routers are asked first, the rest is gathered after: a process that connected
        # meanwhile shows in the next report's session count.
        sessions = report["routers"][0]["sessions"] if report["routers"] else 0
        for proc in report["processes"]:
            if proc["process"] == "acquire" and proc["status"] and proc["alive"] and sessions >= 2:
                return report
        return None

    report = wait_until(acquire_running, 30, "acquire in status, its session at the router")
    assert report["schema"] == "microforce.status-report.v1"
    assert {p["process"] for p in report["processes"]} >= {"acquire", "router"}

    watch = launcher.start("status", "--watch", "--wait-secs", "0.5", "--connect",
                           router.endpoint)  # fmt: skip
    wait_until(lambda: watch.stdout().count(" alive of ") >= 2, 20, "two refreshes")
    assert watch.stop(signal.SIGTERM) == 0, watch.stderr()
    assert "acquire" in watch.stdout()
    assert acquire.stop() == 0


def test_status_rejects_a_bad_wait(launcher: Launcher) -> None:
    result = launcher.run("status", "--wait-secs", "0")
    assert result.returncode == 2
    assert "--wait-secs" in result.stderr
