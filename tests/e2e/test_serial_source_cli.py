"""`microforce acquire --source serial` as a real command, reading the board simulator through
a real pseudo-terminal: every sample arrives exactly, on the board's clock; faults on the
wire are counted exactly; an unplugged port comes back by itself with the outage in status."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from numpy.testing import assert_allclose, assert_array_equal

from microforce.acquire.board_sim import V_IN_ADC, V_OUT_ADC
from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.bus import keys
from microforce.bus.frame import Frame, decode_frame
from microforce.bus.messages import Status
from microforce.bus.session import ZenohOptions, open_session
from tests.conftest import ROOT, Launcher, Router, wait_until

pytestmark = pytest.mark.e2e
P = 40_000
SCALE = [
    "--scale", f"v_in={V_IN_ADC.step_v!r}", "--scale", f"v_out={V_OUT_ADC.step_v!r}",
]  # fmt: skip


@dataclass
class Board:
    """The board simulator as a subprocess, its JSON events read back from its stdout."""

    popen: subprocess.Popen[bytes]
    stdout: Path
    stderr: Path
    link: Path

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        lines = self.stdout.read_text().splitlines()
        events = [json.loads(line) for line in lines if line.startswith("{")]
        return [e for e in events if kind is None or e["event"] == kind]

    def overran(self) -> int:
        """Stop the board; the samples it dropped because the host did not read in time."""
        assert self.stop() == 0, self.stderr.read_text()
        (stop,) = self.events("stop")
        return int(stop["overrun"])

    def stop(self) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=5)
                pytest.fail("board_sim did not stop within 15 s of SIGTERM")
        return int(self.popen.returncode)


@pytest.fixture
def board_sim(tmp_path: Path) -> Iterator[Any]:
    started: list[Board] = []

    def start(*args: str) -> Board:
        link = tmp_path / f"board{len(started)}"
        out, err = tmp_path / f"board{len(started)}.out", tmp_path / f"board{len(started)}.err"
        with open(out, "wb") as out_f, open(err, "wb") as err_f:
            popen = subprocess.Popen(
                [
                    *(sys.executable, "-m", "microforce.acquire.board_sim", "--link", str(link)),
                    # A board that buffers 20 s: a starved host on a loaded machine catches
                    # up instead of losing samples to an overrun (checked: overran()).
                    *("--buffer-ms", "20000", *args),
                ],
                stdout=out_f,
                stderr=err_f,
                stdin=subprocess.DEVNULL,
                cwd=ROOT,
            )
        board = Board(popen, out, err, link)
        started.append(board)
        wait_until(lambda: board.events("open") or popen.poll() is not None, 90, "the board's pty")
        assert popen.poll() is None, err.read_text()
        return board

    yield start
    for board in started:
        board.stop()


class Listener:
    """adc frames and acquire's status, from a real subscription through the router."""

    def __init__(self, session: zenoh.Session) -> None:
        self._adc = session.declare_subscriber(
            keys.stream_key("s1", keys.ADC), zenoh.handlers.FifoChannel(1 << 15)
        )
        self._status = session.declare_subscriber(
            keys.status_key("s1", "acquire"), zenoh.handlers.FifoChannel(1024)
        )
        self.frames: list[Frame] = []
        self.statuses: list[dict[str, Any]] = []

    def poll(self) -> None:
        sample = self._adc.try_recv()
        while sample is not None:
            self.frames.append(decode_frame(sample.payload.to_bytes()))
            sample = self._adc.try_recv()
        sample = self._status.try_recv()
        while sample is not None:
            self.statuses.append(Status.from_json(sample.payload.to_bytes()).to_dict())
            sample = self._status.try_recv()

    def final(self) -> dict[str, Any]:
        return self.statuses[-1] if self.statuses else {}


def acquire_serial(
    launcher: Launcher,
    router: Router,
    board: Board,
    *args: str,
    secs: float,
    during: Any = None,
) -> Listener:
    """Run `acquire --source serial` on the board for `secs` of samples; collect everything."""
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        listener = Listener(session)
        acquire = launcher.start(
            "acquire", "--source", "serial", "--port", str(board.link), "--duration", str(secs),
            *args, "--connect", router.endpoint,
        )  # fmt: skip

        def done() -> bool:
            listener.poll()
            if during is not None:
                during(listener)
            return acquire.popen.poll() is not None and listener.final().get("state") in (
                "finished",
                "stopped",
            )

        wait_until(done, secs + 90, "acquire to finish and report")
        assert acquire.wait(10) == 0, acquire.stderr()
        listener.poll()
    return listener


def board_samples(seed: int, first: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The simulated board's volts for samples first..first+n-1 (the same seeded sensor)."""
    front = FrontEnd(FrontEndConfig(seed=seed, vin_adc=V_IN_ADC, vout_adc=V_OUT_ADC))
    frames = front.next_block((first + n) // 250 + 1)
    v_in = np.concatenate([a.channels["v_in_v"] for a, _ in frames])[first : first + n]
    v_out = np.concatenate([a.channels["v_out_v"] for a, _ in frames])[first : first + n]
    return v_in, v_out


def frame_starts(frames: list[Frame], seed: int, board: Board) -> np.ndarray:
    """Each frame's first sample number on the board, found by its exact values (binary
    protocol; the board stopped), so gaps are measured without trusting any clock."""
    total = board.events("stop")[0]["samples"]
    v_in, v_out = board_samples(seed, 0, total)
    key = 8

    def head(a: np.ndarray, b: np.ndarray) -> bytes:
        # + 0.0: the simulator's -0.0 arrives as a count of 0, i.e. +0.0 (equal, other bytes).
        return (a[:key] + 0.0).tobytes() + (b[:key] + 0.0).tobytes()

    where = {head(v_in[k:], v_out[k:]): k for k in range(total - key)}
    starts: list[int] = []
    for frame in frames:
        if frame.n_samples >= key:
            found = where.get(head(frame.channels["v_in_v"], frame.channels["v_out_v"]))
            assert found is not None, f"frame {frame.seq} holds samples the board never took"
            starts.append(found)
        else:  # a short frame before a gap follows its predecessor
            starts.append(starts[-1] + frames[len(starts) - 1].n_samples)
    for frame, start in zip(frames, starts, strict=True):
        assert_array_equal(frame.channels["v_in_v"], v_in[start : start + frame.n_samples])
        assert_array_equal(frame.channels["v_out_v"], v_out[start : start + frame.n_samples])
    return np.array(starts)


def holes_of(frames: list[Frame], starts: np.ndarray) -> list[int]:
    """The board's samples missing between consecutive frames."""
    n = np.array([f.n_samples for f in frames])
    holes = starts[1:] - (starts[:-1] + n[:-1])
    assert np.all(holes >= 0)
    return sorted(holes[holes > 0].tolist())


def check_clock(frames: list[Frame], starts: np.ndarray, board: Board, info: dict) -> None:
    """No drift: the offset of each frame's t0 from the instant the board took its first
    sample changes only by counted clock steps (none unless a starved host anchored the clock
    late and a later read proved it), and t0 is never early."""
    taken = board.events("start")[0]["t0_ns"] + starts * P
    offset = np.array([f.t0_ns for f in frames]) - taken
    changes = np.diff(offset)[np.diff(offset) != 0]
    assert len(changes) <= info["clock_steps"]
    assert offset[-1] - offset[0] == round(info["clock_stepped_us"] * 1000)
    assert np.all(offset >= 0) and offset[-1] < 50_000_000  # late by the link's latency


def test_binary_protocol_every_sample_exactly_on_the_boards_clock(
    launcher: Launcher, router: Router, board_sim: Any
) -> None:
    """6 s at 25 kHz: 0 lost, the volts are the simulator's bit for bit (counts × the ADC
    step), seq consecutive, t0 exactly one period per sample with no drift (only counted
    steps), stamped no earlier than the board took the sample."""
    board = board_sim("--protocol", "binary", "--seed", "40")
    listener = acquire_serial(launcher, router, board, *SCALE, secs=6.0)
    frames, final = listener.frames, listener.final()
    info = final["info"]
    assert board.overran() == 0, "the host was starved for 20 s"
    assert [f.seq for f in frames] == list(range(600))
    assert sum(f.n_samples for f in frames) == 150_000
    starts = frame_starts(frames, 40, board)  # every value the board's, bit for bit
    assert_array_equal(np.diff(starts), 250)  # consecutive: nothing lost
    check_clock(frames, starts, board, info)
    assert info["lost_samples"] == 0 and info["rejected"] == 0
    assert final["streams"]["adc"]["gaps"] == 0


def test_line_protocol_in_volts_at_the_full_25_khz_loses_nothing(
    launcher: Launcher, router: Router, board_sim: Any
) -> None:
    """About 500 kB/s of text for 5 s: 0 lost, 0 rejected, the volts to the printed decimals."""
    board = board_sim("--protocol", "line", "--seed", "41")
    listener = acquire_serial(launcher, router, board, "--protocol", "line", secs=5.0)
    frames, info = listener.frames, listener.final()["info"]
    assert board.overran() == 0, "the host was starved for 20 s"
    assert [f.seq for f in frames] == list(range(500))
    steps = np.diff([f.t0_ns for f in frames]) != 250 * P
    assert np.count_nonzero(steps) <= info["clock_steps"]  # contiguous but for counted steps
    connected = board.events("connected")[0]["sample"]
    v_in, v_out = board_samples(41, connected, 200_000)
    got = np.concatenate([f.channels["v_out_v"] for f in frames])
    shift = int(np.argmin([np.abs(v_out[s : s + 200] - got[:200]).max() for s in range(5000)]))
    assert_allclose(got, v_out[shift : shift + 125_000], atol=5.1e-7, rtol=0)
    got_in = np.concatenate([f.channels["v_in_v"] for f in frames])
    assert_allclose(got_in, v_in[shift : shift + 125_000], atol=5.1e-7, rtol=0)
    assert info["lost_samples"] == 0 and info["rejected"] == 0 and info["lines"] >= 125_000


def test_a_counter_jump_is_an_exact_gap_and_corrupt_packets_exact_rejects(
    launcher: Launcher, router: Router, board_sim: Any
) -> None:
    """The board drops 37 samples at 2 s and spoils three packets later: acquire counts a
    37-sample gap, 3 rejects and their 75 samples lost, and frames keep flowing after."""
    board = board_sim(
        "--protocol", "binary", "--seed", "42", "--jump", "2:37",
        "--corrupt", "3", "--corrupt", "3.5", "--corrupt", "4",
    )  # fmt: skip
    listener = acquire_serial(launcher, router, board, *SCALE, secs=7.0)
    frames, final = listener.frames, listener.final()
    info = final["info"]
    assert board.overran() == 0, "the host was starved for 20 s"
    spoiled = board.events("corrupt")
    assert len(spoiled) == 3
    assert info["rejected"] == 3 and info["rejected_reasons"] == {"crc": 3}
    assert info["lost_samples"] == 37 + 3 * 25
    assert info["sample_gaps"] == 4
    assert final["streams"]["adc"]["gaps"] == 4
    starts = frame_starts(frames, 42, board)
    assert holes_of(frames, starts) == [25, 25, 25, 37]
    check_clock(frames, starts, board, info)
    last_fault = spoiled[-1]["sample"]
    assert starts[-1] > last_fault + 25_000  # good frames flowed on after the last fault


def test_an_unplugged_port_is_reopened_by_itself_with_the_outage_in_status(
    launcher: Launcher, router: Router, board_sim: Any
) -> None:
    """The pty vanishes for 1.5 s: status says `lost` meanwhile, acquisition resumes on its
    own, and the board's counter makes the outage an exact gap."""
    board = board_sim("--protocol", "binary", "--seed", "43", "--unplug", "4:1.5")
    seen_lost: list[dict[str, Any]] = []

    def watch(listener: Listener) -> None:
        if listener.statuses and listener.statuses[-1]["info"].get("port_state") == "lost":
            seen_lost.append(listener.statuses[-1])

    listener = acquire_serial(launcher, router, board, *SCALE, secs=8.0, during=watch)
    assert seen_lost, "no status said the port was lost"
    assert board.overran() == 0, "the host was starved for 20 s"
    assert len(board.events("open")) == 2  # the pty re-created behind the same link
    info = listener.final()["info"]
    assert info["port_state"] == "open" and info["outages"] == 1
    assert 1.4 <= info["outage_s"] < 10
    frames = listener.frames
    starts = frame_starts(frames, 43, board)
    (hole,) = holes_of(frames, starts)
    assert hole == info["lost_samples"]  # exactly the counter's jump
    assert 1.5 * 25_000 <= hole < 10 * 25_000
    assert info["restarts"] == 0
    check_clock(frames, starts, board, info)
    assert sum(f.n_samples for f in frames) + hole == 200_000  # 8 s of samples: read or lost


def test_bench_serial_prints_one_json_object_with_nothing_lost(launcher: Launcher) -> None:
    """A short `microforce bench serial`: the figures of the 60 s run, on 3 s."""
    result = launcher.run(
        "bench", "serial", "--secs", "3", "--baseline-secs", "1", timeout_secs=240
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert figures["name"] == "serial" and figures["samples"] == 75_000
    assert figures["lost_samples"] == 0 and figures["reported_lost_samples"] == 0
    assert figures["values_exact"] is True
    # t0 moves only by counted clock steps (a host starved while the clock settled anchors
    # it late; a later read proves it and the step corrects it).
    if figures["clock_steps"] == 0:
        assert figures["t0_drift_periods"] < 1
    else:
        assert figures["t0_drift_ns"] == abs(round(figures["clock_stepped_us"] * 1000))
    assert figures["baseline_cpu_fraction"] > 0 and figures["acquire_cpu_fraction"] > 0


def test_a_board_held_by_another_acquire_is_a_runtime_failure(
    launcher: Launcher, router: Router, board_sim: Any
) -> None:
    """The second reader of a port is refused in one line with exit 1 (the first keeps it);
    a port that does not exist is a usage error, exit 2."""
    board = board_sim("--protocol", "binary", "--seed", "44")
    first = launcher.start(
        "acquire", "--source", "serial", "--port", str(board.link), "--connect", router.endpoint
    )
    wait_until(lambda: board.events("connected") or first.popen.poll() is not None, 90, "open")
    assert first.popen.poll() is None, first.stderr()
    second = launcher.run("acquire", "--source", "serial", "--port", str(board.link))
    assert second.returncode == 1
    [line] = second.stderr.strip().splitlines()
    assert f"--port {board.link}: busy" in line
    missing = launcher.run("acquire", "--source", "serial", "--port", str(board.link) + "-none")
    assert missing.returncode == 2 and "cannot open" in missing.stderr
    assert first.stop() == 0, first.stderr()
