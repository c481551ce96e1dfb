"""A process runs on any host in client, peer or router mode with explicit endpoints."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import wait_until
from tests.netns.conftest import PROBE, Lab, endpoint
from tests.netns.test_status_netns import start_router

pytestmark = pytest.mark.netns


def test_a_peer_and_a_router_mode_acquire_reach_a_client_on_another_host(
    lab: Lab, tmp_path: Path
) -> None:
    for name in ("router", "daq", "bench", "storage"):
        lab.add_host(name)
    start_router(lab, "microforce")
    router = endpoint(lab.hosts["router"])
    # s1 from a peer, s2 from a process that is itself a router linked to the lab router.
    peer = lab.start("daq", "acquire", "--sensor", "s1", "--mode", "peer", "--connect", router,
                     "--listen", endpoint(lab.hosts["daq"], 7448))  # fmt: skip
    own_router = lab.start(
        "bench", "acquire", "--sensor", "s2", "--mode", "router", "--connect", router,
        "--listen", endpoint(lab.hosts["bench"], 7449),
    )  # fmt: skip
    files = {}
    for sensor in ("s1", "s2"):
        files[sensor] = tmp_path / f"{sensor}.txt"
        sub = lab.start_argv(
            "storage",
            [*PROBE, "sub", f"microforce/{sensor}/adc", "--out", str(files[sensor]),
             "--connect", router],
            label=f"sub-{sensor}",
        )  # fmt: skip
        wait_until(lambda s=sub: "ready" in s.stdout(), 20, f"subscriber {sensor}")

    def count(sensor: str) -> int:
        path = files[sensor]
        return len(path.read_text().splitlines()) if path.exists() else 0

    wait_until(lambda: count("s1") >= 20 and count("s2") >= 20, 30, "frames from both modes")
    # A client may also connect straight to the router-mode process.
    direct = tmp_path / "direct.txt"
    sub = lab.start_argv(
        "storage",
        [*PROBE, "sub", "microforce/s2/adc", "--out", str(direct), "--connect",
         endpoint(lab.hosts["bench"], 7449)],
        label="sub-direct",
    )  # fmt: skip
    wait_until(lambda: direct.exists() and len(direct.read_text().splitlines()) >= 20, 30,
               "frames straight from the router-mode acquire")  # fmt: skip
    for proc in (peer, own_router, sub):
        assert proc.popen.poll() is None, proc.stderr()
