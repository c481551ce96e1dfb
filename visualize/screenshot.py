"""A screenshot of a saved recording's default layout, rendered by a headless Rerun viewer.

Needs a Vulkan adapter; on a machine without a GPU, Mesa's software one (apt packages
``mesa-vulkan-drivers libvulkan1``). The viewer is our own child process, bound to 127.0.0.1
on a free port, driven through ``rerun.experimental.ViewerClient`` and stopped by its PID.
"""

from __future__ import annotations

import logging
import subprocess
import time
from pathlib import Path

from microforce.bus.errors import ConfigError
from microforce.bus.localrouter import free_port, port_open
from microforce.bus.process import stop_child
from microforce.visualize.viewer import rerun_executable

log = logging.getLogger("microforce")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def screenshot(
    rrd: Path,
    png: Path,
    *,
    size: tuple[int, int] = (1600, 1000),
    timeout_secs: float = 60.0,
    settle_secs: float = 12.0,
) -> None:
    """Open `rrd` in a headless viewer with its saved layout and write a PNG of it.

    Raises ConfigError (naming the cause) if the viewer cannot start or render here.
    """
    from rerun.experimental import ViewerClient

    port = free_port()
    argv = [
        rerun_executable(),
        "--headless",
        "--bind",
        "127.0.0.1",
        "--port",
        str(port),
        "--window-size",
        f"{size[0]}x{size[1]}",
        "--hide-welcome-screen",
        "--memory-limit",
        "2GiB",
    ]
    proc = subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group: stopping it stops all of it
    )
    try:
        deadline = time.monotonic() + timeout_secs
        while not port_open(port):
            if proc.poll() is not None or time.monotonic() > deadline:
                err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                last = err.strip().splitlines()[-1:] or ["no output"]
                raise ConfigError(
                    f"the headless Rerun viewer did not start ({last[0]}); is a Vulkan "
                    "driver installed (apt install mesa-vulkan-drivers libvulkan1)?"
                )
            time.sleep(0.05)
        client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
        client.open(str(rrd.resolve()))
        # The viewer's start-up notices (gRPC address, software rasteriser) cover the top
        # right corner for several seconds; a screenshot taken after they fade shows the views.
        time.sleep(settle_secs)
        data = client.take_screenshot()
        if not data.startswith(PNG_MAGIC):
            raise ConfigError("the headless viewer returned something that is not a PNG")
        png.write_bytes(data)
    finally:
        stop_child(proc)
        if proc.stderr is not None:
            proc.stderr.close()
