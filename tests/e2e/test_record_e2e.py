"""record, replay, recover and export as real commands, through a real router."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.stream_reader import StreamReader

from microforce.bus import keys
from microforce.bus.control import ask
from microforce.bus.errors import CommandRefusedError, NoAnswerError
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.messages import ControlRequest, Status
from microforce.bus.process import host_name
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.record.reader import read_messages, read_summary
from microforce.record.writer import SessionWriter
from tests.conftest import ROOT, Cli, Launcher, Proc, Router, require_tool, wait_until

pytestmark = pytest.mark.e2e
FRAME_KEYS = ("microforce/s1/adc", "microforce/s1/truth")


class Statuses:
    """The latest status of every (process, sensor), from a real subscription."""

    def __init__(self, session: zenoh.Session) -> None:
        self.watch = StatusWatch(session)

    def get(self, process: str, sensor: str = "s1") -> Status | None:
        return self.watch.latest(process, sensor)

    def last_seq(self, process: str, stream: str, sensor: str = "s1") -> int:
        value = self.watch.last_seq(process, stream, sensor)
        return -1 if value is None else value


def session_for(router: Router) -> Any:
    return open_session(ZenohOptions(mode="client", connect=(router.endpoint,)))


def alive(session: zenoh.Session, process: str, pid: int) -> bool:
    key = keys.liveliness_key(process, host_name(), pid)
    return any(reply.ok is not None for reply in session.liveliness().get(key, timeout=1.0))


def start_recorder(
    launcher: Launcher, router: Router, session: zenoh.Session, output: Path, *args: str
) -> Proc:
    proc = launcher.start("record", "-o", str(output), *args, "--connect", router.endpoint)
    wait_until(
        lambda: proc.popen.poll() is not None or alive(session, "record", proc.pid),
        20,
        "the recorder's liveliness token",
    )
    assert proc.popen.poll() is None, proc.stderr()
    return proc


def frames_of(path: Path, key: str) -> list[Any]:
    return [m for m in read_messages(path, keys=[key])]


def check_crcs(path: Path) -> int:
    """Read every record with CRC checks on (chunks and data section); return the count."""
    with open(path, "rb") as handle:
        return sum(1 for _ in StreamReader(handle, validate_crcs=True).records)


def read_with_mcap_core(path: Path) -> dict[str, Any]:
    node = require_tool("node", "the @mcap/core check of recordings")
    script = ROOT / "tests" / "js" / "count.mjs"
    if not (ROOT / "tests" / "js" / "node_modules" / "@mcap" / "core").is_dir():
        if os.environ.get("CI") == "true":
            pytest.fail("tests/js/node_modules missing in CI; .ci/run runs npm ci")
        pytest.skip("run `npm ci --prefix tests/js` for the @mcap/core check")
    result = subprocess.run(
        [node, str(script), str(path)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    out: dict[str, Any] = json.loads(result.stdout)
    return out


def test_a_real_time_run_is_recorded_whole_and_replays_byte_identical(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    original, replayed, fast = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    with session_for(router) as session:
        statuses = Statuses(session)
        recorder = start_recorder(launcher, router, session, original, "--sensor", "s1")
        wait_until(lambda: statuses.get("record"), 10, "the recorder's status")
        acquire = launcher.start(
            "acquire", "--duration", "10", "--seed", "1", "--connect", router.endpoint
        )
        assert acquire.wait(40) == 0, acquire.stderr()
        wait_until(
            lambda: min(statuses.last_seq("record", s) for s in ("adc", "truth")) == 999,
            15,
            "the recorder to have stored frame 999",
        )
        assert recorder.stop() == 0, recorder.stderr()

        # Every frame present, seq consecutive, CRCs valid, same counts in @mcap/core.
        for key in FRAME_KEYS:
            assert [m.sequence for m in frames_of(original, key)] == list(range(1000)), key
        assert check_crcs(original) > 2000
        counts = read_summary(original)
        js = read_with_mcap_core(original)
        assert js["indexed"] == js["streamed"] == js["statistics"] == counts
        for key in FRAME_KEYS:
            assert js["frames"][key] == {"first_seq": 0, "last_seq": 999, "gaps": 0}

        # Replay at speed 1 under a prefix, recorded by a second recorder.
        second = start_recorder(launcher, router, session, replayed, "--key", "rp/microforce/**")
        replay = launcher.start(
            "replay", str(original), "--key-prefix", "rp", "--connect", router.endpoint
        )
        assert replay.wait(60) == 0, replay.stderr()
        wait_until(
            lambda: (
                statuses.last_seq("record", "rp/adc") == 999
                and statuses.last_seq("record", "rp/truth") == 999
            ),
            15,
            "the second recorder to have the whole replay",
        )
        assert second.stop() == 0, second.stderr()

        # Speed 0: as fast as possible.
        third = start_recorder(launcher, router, session, fast, "--key", "fast/microforce/**")
        replay = launcher.start(
            "replay", str(original), "--key-prefix", "fast", "--speed", "0",
            "--connect", router.endpoint,
        )  # fmt: skip
        assert replay.wait(60) == 0, replay.stderr()
        wait_until(
            lambda: (
                statuses.last_seq("record", "fast/adc") == 999
                and statuses.last_seq("record", "fast/truth") == 999
            ),
            15,
            "the third recorder to have the whole fast replay",
        )
        assert third.stop() == 0, third.stderr()

    for key in FRAME_KEYS:
        live = frames_of(original, key)
        again = frames_of(replayed, "rp/" + key)
        assert [m.payload for m in again] == [m.payload for m in live], key  # same bytes, order
        assert [m.payload for m in frames_of(fast, "fast/" + key)] == [m.payload for m in live]
        # At speed 1 the replay is paced by the acquisition times. Its accuracy (2 ms p99)
        # is `microforce bench replay`'s; on a shared 2-core machine a busy neighbour can
        # stall any process for tens of ms, so this checks that it is paced at all: the
        # replay spans the recording's time, and the typical frame is on time to half a
        # frame (10 ms frames).
        wanted = np.diff([m.publish_time_ns for m in live])
        got = np.diff([m.log_time_ns for m in again])
        error_ns = np.abs(got - wanted)
        assert np.percentile(error_ns, 50) < 5e6, key
        span_ns = live[-1].publish_time_ns - live[0].publish_time_ns
        replayed_ns = again[-1].log_time_ns - again[0].log_time_ns
        assert 0.9 * span_ns < replayed_ns < 1.5 * span_ns, (replayed_ns, span_ns)
        quick = frames_of(fast, "fast/" + key)
        assert quick[-1].log_time_ns - quick[0].log_time_ns < span_ns / 10  # bench: >= 50x


def test_a_recorder_killed_mid_run_loses_at_most_about_a_second(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    broken, fixed = tmp_path / "broken.mcap", tmp_path / "fixed.mcap"
    with session_for(router) as session:
        statuses = Statuses(session)
        recorder = start_recorder(launcher, router, session, broken, "--sensor", "s1")
        wait_until(lambda: statuses.get("record"), 10, "the recorder's status")
        adc = session.declare_subscriber(
            keys.stream_key("s1", "adc"), zenoh.handlers.FifoChannel(4096)
        )
        acquire = launcher.start(
            "acquire", "--duration", "8", "--seed", "2", "--connect", router.endpoint
        )
        wait_until(lambda: statuses.last_seq("record", "adc") >= 350, 20, "3.5 s recorded")
        received = -1
        sample = adc.try_recv()
        while sample is not None:
            received += 1
            sample = adc.try_recv()
        os.kill(recorder.pid, signal.SIGKILL)  # no handler can run: the file has no footer
        recorder.popen.wait(timeout=10)
        acquire.stop()

    result = launcher.run("recover", str(broken), "-o", str(fixed), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert not report["complete"] and report["bytes_lost"] >= 0
    seqs = [m.sequence for m in frames_of(fixed, "microforce/s1/adc")]
    assert seqs == list(range(len(seqs)))  # nothing salvaged out of order or twice
    # The kill came after frame `received` had arrived here: at most ~1 s (100 frames)
    # plus the 0.1 s the recorder may lag behind this subscriber is lost.
    assert seqs[-1] >= received - 110, (seqs[-1], received, report)
    assert report["last_seq_per_key"]["microforce/s1/adc"] == seqs[-1]
    assert read_with_mcap_core(fixed)["indexed"] == read_summary(fixed)  # a sound file
    human = launcher.run("recover", str(broken), "-o", str(tmp_path / "again.mcap"))
    assert "lost:" in human.stderr and "salvaged" in human.stderr


def test_sighup_and_rotate_secs_start_new_files_without_losing_a_frame(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    base = tmp_path / "rot.mcap"
    with session_for(router) as session:
        statuses = Statuses(session)
        recorder = start_recorder(
            launcher, router, session, base, "--sensor", "s1", "--rotate-secs", "1.5"
        )
        wait_until(lambda: statuses.get("record"), 10, "the recorder's status")
        acquire = launcher.start(
            "acquire", "--duration", "4", "--seed", "3", "--connect", router.endpoint
        )
        wait_until(lambda: statuses.last_seq("record", "adc") >= 100, 20, "1 s recorded")
        os.kill(recorder.pid, signal.SIGHUP)
        assert acquire.wait(30) == 0, acquire.stderr()
        wait_until(lambda: statuses.last_seq("record", "adc") == 399, 15, "all 400 frames")
        assert recorder.stop() == 0, recorder.stderr()
    files = sorted(tmp_path.glob("rot*.mcap"), key=lambda p: (len(p.name), p.name))
    assert files[0] == base and len(files) >= 3, files
    for key in FRAME_KEYS:
        seqs = [m.sequence for path in files for m in frames_of(path, key)]
        assert seqs == list(range(400)), key


def test_a_full_disk_fails_clearly_and_leaves_a_readable_file(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting a tiny tmpfs needs root")
    mount = tmp_path / "tiny"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=640k", "tmpfs", str(mount)], check=True)
    try:
        output = mount / "full.mcap"
        with session_for(router) as session:
            recorder = start_recorder(
                launcher, router, session, output, "--sensor", "s1", "--flush-secs", "0.2"
            )
            acquire = launcher.start(
                "acquire", "--duration", "6", "--seed", "4", "--connect", router.endpoint
            )
            code = recorder.wait(30)
            acquire.stop()
        assert code == 1, recorder.stderr()  # a runtime failure
        errors = [line for line in recorder.stderr().splitlines() if "error:" in line]
        assert len(errors) == 1 and "No space left on device" in errors[0], recorder.stderr()
        assert "stays readable" in errors[0]
        seqs = [m.sequence for m in frames_of(output, "microforce/s1/adc")]
        assert seqs and seqs == list(range(len(seqs)))
    finally:
        subprocess.run(["umount", str(mount)], check=False)


def write_foreign(path: Path, *, schema: str = "pose", encoding: str = "cdr") -> None:
    from mcap.writer import Writer

    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start()
        schema_id = writer.register_schema(schema, "x", b"")
        channel = writer.register_channel("/pose", encoding, schema_id)
        writer.add_message(channel, log_time=1, data=b"\x00", publish_time=1)
        writer.finish()


def synthetic_recording(path: Path, *, secs: float = 3.0) -> int:
    """A recording of `secs` seconds of 10 ms adc frames of sensor s1; returns the count."""
    count = round(secs * 100)
    rng = np.random.default_rng(7)
    start = time.time_ns()
    with SessionWriter(path) as writer:
        for seq in range(count):
            frame = Frame(
                "s1",
                seq,
                start + seq * 10_000_000,
                40_000,
                {"v_in_v": rng.standard_normal(250), "v_out_v": rng.standard_normal(250)},
            )
            writer.write_frame(
                "microforce/s1/adc",
                encode_frame(frame),
                log_time_ns=frame.t0_ns + 10_500_000,
                frame=frame,
            )
    return count


def test_bad_recordings_get_a_one_line_error_and_exit_2(cli: Cli, tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    good = tmp_path / "good.mcap"
    synthetic_recording(good, secs=0.5)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(good.read_bytes()[:-200])
    foreign = tmp_path / "foreign.mcap"
    write_foreign(foreign)
    future = tmp_path / "future.mcap"
    write_foreign(future, schema="microforce.frame.v9", encoding="microforce.frame.v1")
    cases = [
        (text, "not an MCAP file"),
        (truncated, "truncated"),
        (foreign, "unknown encoding 'cdr'"),
        (future, "unknown schema 'microforce.frame.v9'"),
    ]
    for path, message in cases:
        for command in (
            ["replay", str(path), "--connect", "tcp/127.0.0.1:9"],
            ["export", str(path), "-o", str(tmp_path / "out.npz")],
        ):
            result = cli(*command)
            lines = result.stderr.strip().splitlines()
            assert result.returncode == 2 and len(lines) == 1, (command, result.stderr)
            assert message in lines[0], (command, lines)
    result = cli("recover", str(text), "-o", str(tmp_path / "fixed.mcap"))
    assert result.returncode == 2 and "not an MCAP file" in result.stderr
    for command, message in (
        (["record", "-o", "/nonexistent/dir/x.mcap"], "does not exist"),
        (["record", "-o", str(tmp_path / "x.txt")], "must end in .mcap"),
        (["replay", str(good), "--speed", "-1"], "--speed"),
        (["export", str(good), "-o", str(tmp_path / "x.json")], ".npz, .csv or .mcap"),
    ):
        result = cli(*command)
        assert result.returncode == 2, (command, result.stderr)
        assert message in result.stderr.strip().splitlines()[-1], (command, result.stderr)


def test_replay_obeys_pause_seek_speed_and_stop_while_running(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    path = tmp_path / "synthetic.mcap"
    synthetic_recording(path, secs=3.0)
    control = keys.control_key("s1", "replay")

    def command(session: zenoh.Session, name: str = "status", **args: Any) -> dict[str, Any]:
        [reply] = ask(
            session,
            sensor="s1",
            process="replay",
            request=ControlRequest(name, args),
            timeout_secs=3.0,
        )
        return dict(reply.result)

    with session_for(router) as session:
        statuses = Statuses(session)
        replay = launcher.start("replay", str(path), "--loop", "--connect", router.endpoint)
        wait_until(lambda: alive(session, "replay", replay.pid), 20, "the replay")

        def published() -> int:
            try:
                return int(command(session)["published"])
            except NoAnswerError:  # its token is up before its control key (a loaded machine)
                return 0

        wait_until(lambda: published() > 20, 20, "the replay under way")
        # From a shell: one JSON line per replay that answered.
        cli = launcher.run("replay", "--control", "pause", "--connect", router.endpoint)
        assert cli.returncode == 0, cli.stderr
        paused = json.loads(cli.stdout.splitlines()[0])
        assert paused["paused"] is True
        assert paused["key"] == control
        held = command(session)["published"]
        paused_ns = time.time_ns()

        def status_since_pause() -> bool:
            status = statuses.get("replay")
            return status is not None and bool(status.info["paused"]) and status.time_ns > paused_ns

        wait_until(status_since_pause, 5, "a status published while paused")
        assert command(session)["published"] == held
        command(session, "seek", position_s=2.5)
        command(session, "speed", speed=4)
        moved = command(session, "resume")
        assert moved["speed"] == 4.0 and moved["paused"] is False
        wait_until(lambda: command(session)["loops"] >= 1, 10, "the loop back to the start")
        looped_ns = time.time_ns()

        def status_since_loop() -> Status | None:
            status = statuses.get("replay")
            return status if status is not None and status.time_ns > looped_ns else None

        adc = wait_until(status_since_loop, 5, "a status after the loop").streams["adc"]
        # The seek forward and the loop back jump in seq on purpose: neither is a loss.
        assert (adc.gaps, adc.out_of_order) == (0, 0), adc
        with pytest.raises(CommandRefusedError, match="not a float"):
            command(session, "speed", speed="fast")
        refused = launcher.run("replay", "--control", "speed=fast", "--connect", router.endpoint)
        assert refused.returncode == 2 and "not a number" in refused.stderr
        command(session, "stop")
        assert replay.wait(10) == 0, replay.stderr()

        def last_status() -> Status | None:
            status = statuses.get("replay")
            return status if status is not None and status.state == "stopped" else None

        # Put before the replay's final flush, so it arrives before the session closes.
        last = wait_until(last_status, 5, "the replay's last status")
        assert last.info["published"] > 0
        nobody = launcher.run("replay", "--control", "status", "--connect", router.endpoint)
        assert nobody.returncode == 1 and "no replay answered" in nobody.stderr


def test_up_records_the_demo(launcher: Launcher, tmp_path: Path) -> None:
    output = tmp_path / "demo.mcap"
    result = launcher.run(
        "up", "--duration", "3", "--no-viz", "--seed", "5", "-o", str(output), timeout_secs=120
    )
    assert result.returncode == 0, result.stderr
    counts = read_summary(output)
    for key in FRAME_KEYS:
        assert [m.sequence for m in frames_of(output, key)] == list(range(300)), key
    for key in ("microforce/s1/deflection", "microforce/s1/force"):
        if key in counts:  # recorded when the estimator is part of the demo
            assert counts[key] == 300, key
