"""State that would grow with time or with the sensors seen is bounded or forgotten."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from microforce.bus.frame import Frame, encode_frame
from microforce.bus.status import StatusBoard
from microforce.bus.window import Window, percentiles
from microforce.record.recorder import Recorder, SegmentedWriter

pytestmark = pytest.mark.unit


def adc(sensor: str, seq: int) -> bytes:
    rng = np.random.default_rng(seq)
    return encode_frame(
        Frame(
            sensor=sensor,
            seq=seq,
            t0_ns=1_700_000_000_000_000_000 + seq * 10_000_000,
            period_ns=40_000,
            channels={"v_in_v": rng.standard_normal(250), "v_out_v": rng.standard_normal(250)},
        )
    )


def test_a_sensor_idle_for_the_forget_time_is_reported_but_a_pinned_one_never_is() -> None:
    """idle_sensors names a sensor once its counters stood still for idle_secs, not before,
    not while frames arrive, and never one named on the command line."""
    board = StatusBoard("x")
    board.pinned.add("named")
    for sensor in ("named", "gone", "busy"):
        board.sensor(sensor).stream("adc", "in").observe(0, 250)
    assert board.idle_sensors(600, now=0.0) == []
    board.sensor("busy").stream("adc", "in").observe(1, 250)
    assert board.idle_sensors(600, now=599.0) == []
    board.sensor("busy").stream("adc", "in").observe(2, 250)
    assert board.idle_sensors(600, now=600.0) == ["gone"]
    board.forget("gone")
    assert sorted(board.sensors) == ["busy", "named"]


def test_the_recorder_forgets_a_sensor_and_starts_it_afresh_when_it_returns(
    tmp_path: Path,
) -> None:
    """After forget(), a sensor's routes and intakes are gone; its next frame is recorded as
    the first of a new stream (no gap counted against the old one)."""
    board = StatusBoard("record")
    writer = SegmentedWriter(tmp_path / "r.mcap", run_metadata={})
    recorder = Recorder(writer, board)
    for index in range(50):
        recorder.handle(f"microforce/t{index:02d}/adc", adc(f"t{index:02d}", 0), 1)
    assert len(recorder._routes) == 50
    for index in range(50):
        recorder.forget(f"t{index:02d}")
        board.forget(f"t{index:02d}")
    assert recorder._routes == {} and board.sensors == {}
    assert recorder.handle("microforce/t00/adc", adc("t00", 7), 2)
    stats = board.sensor("t00").streams["adc"]
    assert stats.frames == 1 and stats.gaps == 0
    # status keys are taken but not remembered: any number of them leaves no route behind
    assert not recorder.handle("microforce/t99/status/x", b"{}", 3)  # not a valid status
    assert list(recorder._routes) == ["microforce/t00/adc"]
    writer.finish()


def test_a_window_holds_its_size_however_many_values_it_sees() -> None:
    """Window keeps the last `size` values in a fixed array; the maximum covers them all."""
    window = Window(size=100)
    for value in range(100_000):
        window.add(float(value))
    assert window.values().shape == (100,)
    assert window.values()[0] == 99_900.0 and window.maximum == 99_999.0
    assert window._values.nbytes == 800


def test_a_window_s_percentiles_are_numpy_s_bit_for_bit() -> None:
    """The partial-sort percentiles equal `np.percentile` (linear) exactly, from one value to
    a wrapped window, whatever the values' scale and ties."""
    rng = np.random.default_rng(7)
    for n in [*range(1, 60), 99, 100, 101, 10_000]:
        values = rng.random(n) * 10.0 ** rng.uniform(-9, 3)
        if n % 3 == 0:
            values = np.round(values, 2)  # ties
        want = np.percentile(values, (0, 1, 50, 99, 99.9, 100))
        assert percentiles(values, (0, 1, 50, 99, 99.9, 100)) == [float(w) for w in want]
    window = Window(size=100)
    for value in rng.random(250):
        window.add(float(value))
    expected = np.percentile(window.values(), (50, 99))
    assert window.summary() == {
        "p50": round(float(expected[0]), 4),
        "p99": round(float(expected[1]), 4),
        "max": round(float(window.maximum or 0.0), 4),
    }
    assert window.percentile(99) == float(expected[1])
