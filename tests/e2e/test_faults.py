"""Faults a long run meets: the system clock stepped by ±1 s mid-run, the output directory
turning read-only, and a recorder killed and restarted (what its status says it lost is the
gap in the recording). kill -9 of every process in turn, with figures: `bench faults`."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from microforce.bus.frame import decode_header
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.record.reader import read_messages
from tests.conftest import Launcher, Router, wait_until

pytestmark = pytest.mark.e2e
SHIM = Path(__file__).parent / "shims" / "clockshift.c"


def clock_shim(tmp_path: Path) -> Path:
    """Our LD_PRELOAD shim (shims/clockshift.c), built here: a process's own system clock,
    shifted by what a file says, the machine's clock untouched."""
    compiler = shutil.which("cc")
    if compiler is None:
        if os.environ.get("CI") == "true":
            pytest.fail("no C compiler in CI for the clock-step shim")
        pytest.skip("no C compiler (cc) for the clock-step shim")
    library = tmp_path / "libclockshift.so"
    subprocess.run(
        [compiler, "-shared", "-fPIC", "-O2", "-o", str(library), str(SHIM), "-ldl"], check=True
    )
    return library


def frames(path: Path, key: str) -> list[tuple[int, int, int]]:
    """(seq, t0_ns, log_time_ns) of every frame of `key`, as a reader returns them."""
    return [
        (decode_header(m.payload).seq, m.publish_time_ns, m.log_time_ns)
        for m in read_messages(path, keys=[key])
    ]


def test_a_system_clock_stepped_by_a_second_each_way_is_reported_and_changes_no_stamp(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    """acquire and record run with their system clock stepped +1 s, then back: acquisition
    times stay continuous (the sensor clock counts samples), log times stay monotonic (the
    recorder's steady clock), frames read back in order, and both steps are reported."""
    shim = clock_shim(tmp_path)
    shift = tmp_path / "shift"
    shift.write_text("0\n")
    env = {"LD_PRELOAD": str(shim), "CLOCKSHIFT_FILE": str(shift)}
    output = tmp_path / "c.mcap"
    net = ["--connect", router.endpoint]
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        watch = StatusWatch(session)
        recorder = launcher.start("record", "-o", str(output), "--sensor", "s1", *net, env=env)
        wait_until(lambda: "recording" in recorder.stderr(), 30, "the recorder running")
        acquire = launcher.start("acquire", "--seed", "5", "--duration", "6", *net, env=env)

        def recorded() -> int:
            return watch.last_seq("record", "adc", "s1") or -1

        wait_until(lambda: recorded() >= 150, 60, "1.5 s recorded")
        shift.write_text("1000000000\n")  # +1 s
        wait_until(lambda: recorded() >= 300, 60, "1.5 s more")
        shift.write_text("0\n")  # and back: -1 s
        assert acquire.wait(60) == 0, acquire.stderr()
        wait_until(lambda: recorded() >= 599, 60, "every frame recorded")
        status = watch.latest("record", "s1")
        watch.close()
    assert status is not None
    assert recorder.stop() == 0, recorder.stderr()
    assert status.info["wall_clock_steps"] == 2, status.info
    assert recorder.stderr().count("the system clock stepped by") == 2
    adc = frames(output, "microforce/s1/adc")
    assert [seq for seq, _t0, _log in adc] == list(range(600))  # in order, none missing
    t0 = np.array([t for _seq, t, _log in adc])
    np.testing.assert_array_equal(np.diff(t0), 10_000_000)  # the sensor clock: no step
    log_times = np.array([log for _seq, _t0, log in adc])
    assert np.all(np.diff(log_times) >= 0)  # receive times monotonic through both steps
    assert status.stream("adc").clock_steps == 0


def test_an_output_directory_turned_read_only_mid_run_exits_1_leaving_readable_files(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    """The recorder rotating into its output directory after that turned read-only (a
    read-only bind mount stacked over it mid-run: what the recorder opens from then on is
    refused, what it has open goes on): exit 1 with one line, every file readable in order."""
    if os.geteuid() != 0:
        pytest.skip("bind mounts need root")
    real, folder = tmp_path / "real", tmp_path / "out"
    real.mkdir()
    folder.mkdir()
    mounts = 0
    try:
        subprocess.run(["mount", "--bind", str(real), str(folder)], check=True)
        mounts += 1
        recorder = launcher.start(
            "record", "-o", str(folder / "ro.mcap"), "--rotate-secs", "1", "--sensor", "s1",
            "--connect", router.endpoint,
        )  # fmt: skip
        wait_until(lambda: "recording" in recorder.stderr(), 30, "the recorder running")
        acquire = launcher.start("acquire", "--seed", "6", "--connect", router.endpoint)
        with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
            watch = StatusWatch(session)
            wait_until(
                lambda: (watch.last_seq("record", "adc", "s1") or -1) >= 150, 60, "1.5 s recorded"
            )
            watch.close()
        files = len(list(real.glob("ro*.mcap")))
        wait_until(lambda: len(list(real.glob("ro*.mcap"))) > files, 60, "one more rotation")
        subprocess.run(["mount", "--bind", str(real), str(folder)], check=True)
        mounts += 1
        subprocess.run(["mount", "-o", "remount,bind,ro", str(folder)], check=True)
        code = recorder.wait(60)
        acquire.stop()
    finally:
        for _ in range(mounts):
            subprocess.run(["umount", "-l", str(folder)], check=False)
    errors = [line for line in recorder.stderr().splitlines() if "error:" in line]
    assert code == 1, recorder.stderr()
    assert len(errors) == 1 and "Read-only file system" in errors[0], recorder.stderr()
    seqs = []
    for path in sorted(real.glob("ro*.mcap"), key=lambda p: (len(p.name), p.name)):
        seqs += [seq for seq, _t0, _log in frames(path, "microforce/s1/adc")]
    assert seqs and seqs == list(range(len(seqs)))  # every file readable, in order


def test_a_restarted_recorder_reports_the_gap_its_outage_left_in_the_recording(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    """kill -9 of the recorder, restarted on the same file: the dead run's file is kept and
    salvaged, and the new recorder's status gives, per stream, the frames and seconds lost
    between them: exactly the gap between the two files."""
    output = tmp_path / "k.mcap"
    net = ["--connect", router.endpoint]
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        watch = StatusWatch(session)
        first = launcher.start("record", "-o", str(output), "--sensor", "s1", *net)
        wait_until(lambda: "recording" in first.stderr(), 30, "the recorder running")
        acquire = launcher.start("acquire", "--seed", "7", "--duration", "8", *net)
        wait_until(lambda: (watch.last_seq("record", "adc", "s1") or -1) >= 200, 60, "2 s")
        os.kill(first.pid, signal.SIGKILL)
        first.popen.wait(timeout=10)
        second = launcher.start("record", "-o", str(output), "--sensor", "s1", *net)

        def previous_run() -> dict[str, object] | None:
            status = watch.latest("record", "s1")
            if status is None or status.pid != second.pid:
                return None
            found = status.info.get("previous_run")
            streams = found.get("streams", {}) if isinstance(found, dict) else {}
            return found if "microforce/s1/adc" in streams else None

        reported = wait_until(previous_run, 60, "the new recorder's previous_run")
        assert acquire.wait(60) == 0, acquire.stderr()
        watch.close()
    assert second.stop() == 0, second.stderr()
    salvaged = Path(str(reported["file"]))  # type: ignore[index]
    assert salvaged.exists() and list(tmp_path.glob("k.unfinished-*.mcap"))
    before = frames(salvaged, "microforce/s1/adc")
    after = frames(output, "microforce/s1/adc")
    loss = reported["streams"]["microforce/s1/adc"]  # type: ignore[index]
    assert loss["lost_frames"] == after[0][0] - before[-1][0] - 1, json.dumps(reported)
    gap_s = (after[0][1] - (before[-1][1] + 10_000_000)) / 1e9
    assert abs(loss["lost_secs"] - gap_s) < 1e-6, (loss, gap_s)
    assert [seq for seq, *_ in before] == list(range(len(before)))
