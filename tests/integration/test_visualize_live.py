"""Live, the visualiser keeps up with a real-time 25 kHz stream with nothing dropped, and
under a flood it drops the oldest frames without slowing the publisher, and says so."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from microforce.bus import keys
from microforce.bus.frame import encode_frame
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.visualize.synthetic import StandInSession, read_rrd
from tests.conftest import Launcher, Router, wait_until

pytestmark = pytest.mark.integration


def visualiser(session: zenoh.Session) -> StatusWatch:
    return StatusWatch(session, keys.status_key("s1", "visualize"))


def state(watch: StatusWatch) -> str | None:
    status = watch.latest("visualize")
    return status.state if status is not None else None


def _publishers(session: zenoh.Session, sensor: str) -> dict[str, zenoh.Publisher]:
    return {
        name: keys.declare_stream_publisher(session, sensor, keys.STREAMS[name])
        for name in ("adc", "truth", "deflection", "force")
    }


def test_a_real_time_stream_is_shown_whole_with_no_drops(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    rrd = tmp_path / "live.rrd"
    options = ZenohOptions(mode="client", connect=(router.endpoint,))
    with open_session(options) as session:
        watch = visualiser(session)
        # A ring that holds the whole 2 s run: on a loaded machine the visualiser may fall
        # behind for a while (it then drops the oldest, by design); whether it keeps up at
        # 25 kHz is `microforce bench visualize`'s figure, this checks nothing is lost or
        # changed on the way when nothing has to be dropped.
        proc = launcher.start(
            "visualize", "--sensor", "s1", "--save", str(rrd), "--ring-frames", "2048",
            "--connect", router.endpoint,
        )  # fmt: skip
        wait_until(lambda: state(watch) == "running", 60, "visualize running")
        pubs = _publishers(session, "s1")
        source = StandInSession(seed=11)
        n_frames = 200  # 2 s of 25 kHz in 10 ms frames, paced like the sensor
        start = time.monotonic()
        for k in range(n_frames):
            for stream, frame in source.next().items():
                pubs[stream].put(encode_frame(frame))
            pause = start + (k + 1) * 0.01 - time.monotonic()
            if pause > 0:
                time.sleep(pause)  # pacing the source at 25 kHz, not waiting for a result
        wait_until(
            lambda: all(
                watch.last_seq("visualize", s) == n_frames - 1
                for s in ("adc", "truth", "deflection", "force")
            ),
            90,
            "visualize to have shown the last frame",
        )
        status = watch.latest("visualize")
        assert proc.stop() == 0, proc.stderr()
    assert status is not None
    for name in ("adc", "truth", "deflection", "force"):
        assert status.streams[name].frames == n_frames, name
        assert status.streams[name].lost_frames == 0, name
    assert status.info["dropped_frames"] == 0
    contents = read_rrd(rrd)
    # min/max per 25 samples: 20 points per 250-sample frame of noisy data.
    assert contents.scalars["s1/deflection/measured"][1].shape == (n_frames * 20,)
    assert contents.scalars["s1/noise/residual"][1].shape == (n_frames * 20,)
    assert "0 frame(s) dropped" in contents.texts["status"][-1]


def test_a_flood_is_dropped_oldest_first_counted_and_said_without_slowing_the_publisher(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    rrd = tmp_path / "flood.rrd"
    options = ZenohOptions(mode="client", connect=(router.endpoint,))
    with open_session(options) as session:
        watch = visualiser(session)
        proc = launcher.start(
            "visualize",
            "--sensor",
            "s1",
            "--save",
            str(rrd),
            "--ring-frames",
            "4",
            "--connect",
            router.endpoint,
        )
        wait_until(lambda: state(watch) == "running", 30, "visualize running")
        pub = keys.declare_stream_publisher(session, "s1", keys.ADC)
        source = StandInSession(seed=12, frame_samples=2500)
        frames = [source.next().adc for _ in range(300)]  # 30 s of samples, made beforehand
        payloads = [encode_frame(f) for f in frames]
        start = time.monotonic()
        for payload in payloads:
            pub.put(payload)  # BLOCK: a consumer that pushed back would slow this loop
        publish_secs = time.monotonic() - start
        wait_until(
            lambda: watch.last_seq("visualize", "adc") == len(frames) - 1, 20, "the newest frame"
        )
        status = watch.latest("visualize")
        assert proc.stop() == 0, proc.stderr()
    assert status is not None
    adc = status.streams["adc"]
    assert adc.lost_frames > 0  # a 4-frame ring cannot hold a burst of 300
    # Frames dropped before the first one it saw are not a gap it can see; the rest are.
    assert adc.frames + adc.lost_frames <= len(frames)
    assert adc.frames < len(frames)
    assert status.info["dropped_frames"] == adc.lost_frames
    assert publish_secs < 5.0  # 30 s of data went out at network speed
    final = read_rrd(rrd).texts["status"][-1]
    assert f"{adc.lost_frames} frame(s) dropped" in final
