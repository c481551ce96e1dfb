"""`microforce acquire`: the ADC front end of one sensor: simulated, a file or a serial board.

The source (`acquire.source`: the simulator's `FrontEnd`, `FileSource`, `SerialSource`) yields
adc frames (and truth, simulated); this shell paces them on a monotonic clock (or as fast as
possible; a serial board paces itself), publishes them with BLOCK/reliable QoS and reports
status about once a second: a thin Zenoh shell around them. Each adc frame's put carries its
put time (`bus.stamps`), from which consumers split a frame's latency into hops.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from microforce.acquire.frontend import NOISE_SHAPES, Adc, FrontEndConfig
from microforce.acquire.options import (
    SourceSpec,
    add_source_arguments,
    open_source,
    source_from_args,
)
from microforce.acquire.profiles import parse_profile
from microforce.acquire.source import FrameSource
from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.model import load_model
from microforce.bus.node import Node
from microforce.bus.process import precise_timers, run_main
from microforce.bus.session import ZenohOptions, add_zenoh_arguments, zenoh_options_from_args
from microforce.bus.stamps import source_stamps
from microforce.bus.window import Window

log = logging.getLogger("microforce")
PACES = ("realtime", "max")
MAX_PACE_SAMPLES = 2500
REALTIME_AHEAD_SAMPLES = 1000
REALTIME_PASS_FRAMES = 50
"""In real time, a paced source produces up to `REALTIME_AHEAD_SAMPLES` samples (40 ms at
25 kHz) and up to `REALTIME_PASS_FRAMES` frames per pass (fifty 0.2 ms frames, forty 1 ms
frames, four 10 ms frames): the per-call cost of making them is shared (the simulator, warm:
12-13 µs a 1 ms frame ten to a pass, 6-7 µs forty to a pass; 7 µs a 0.2 ms frame fifty to
a pass), and each frame is still put at its own deadline; a pass's simulation (0.1-0.15 ms) is
made right after the previous frame's put, inside the frame before its first."""


@dataclass(frozen=True)
class AcquireConfig:
    front_end: FrontEndConfig = field(default_factory=FrontEndConfig)
    source: SourceSpec = field(default_factory=SourceSpec)
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    duration_secs: float | None = None
    pace: str = "realtime"
    status_interval_secs: float = 1.0

    def __post_init__(self) -> None:
        if self.pace not in PACES:
            raise ConfigError(f"--pace must be realtime or max, got {self.pace!r}")
        if self.duration_secs is not None and not (
            math.isfinite(self.duration_secs) and self.duration_secs > 0
        ):
            raise ConfigError("--duration must be a positive number of seconds")

    @property
    def frame_secs(self) -> float:
        return self.front_end.frame_samples * self.front_end.model.period_s

    @property
    def n_frames(self) -> int | None:
        """Frames to produce: enough to cover the duration (None = until stopped)."""
        if self.duration_secs is None:
            return None
        return max(1, math.ceil(self.duration_secs / self.frame_secs - 1e-9))


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """The scenario flags shared by `acquire` and `up`."""
    group = parser.add_argument_group("scenario")
    group.add_argument("--sensor", default="s1", help="sensor id (default s1)")
    group.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="SECS",
        help="stop after this many seconds of samples (default: until stopped)",
    )
    group.add_argument("--seed", type=int, default=None, help="noise seed (default: random)")
    group.add_argument(
        "--pace",
        choices=PACES,
        default="realtime",
        help="realtime (25 kHz on the wall clock) or max (as fast as possible)",
    )
    group.add_argument(
        "--voltage",
        default="zero",
        metavar="PROFILE",
        help="actuator voltage profile, e.g. step:15@0.05 (volts)",
    )
    group.add_argument(
        "--force",
        default="zero",
        metavar="PROFILE",
        help="tip force profile, e.g. step:1e-3@0.1 (newtons)",
    )
    group.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="the simulated sensor (default: the paper's)",
    )
    group.add_argument(
        "--frame-ms",
        type=float,
        default=10.0,
        help="frame length in ms (default 10; 1 for low latency)",
    )
    group.add_argument(
        "--noise-scale",
        type=float,
        default=1.0,
        help="factor on both noise standard deviations (0 = no noise)",
    )
    group.add_argument(
        "--noise-shape",
        choices=NOISE_SHAPES,
        default="gaussian",
        help="distribution of the measurement noise (default gaussian)",
    )
    group.add_argument(
        "--noise-corner-hz",
        type=float,
        default=0.0,
        help="colour the measurement noise with a first-order low-pass at this "
        "corner (default 0 = white)",
    )
    group.add_argument(
        "--mismatch-gain",
        type=float,
        default=1.0,
        help="simulated plant's static gain / the model's (default 1)",
    )
    group.add_argument(
        "--mismatch-resonance",
        type=float,
        default=1.0,
        help="simulated plant's resonance frequency / the model's (default 1)",
    )
    group.add_argument(
        "--mismatch-damping",
        type=float,
        default=1.0,
        help="simulated plant's damping ratio / the model's (default 1)",
    )
    group.add_argument(
        "--clock-jitter-ns",
        type=int,
        default=0,
        metavar="N",
        help="stamp each frame's t0 with a measured clock: its ideal value ± up to N ns "
        "(uniform; default 0 = the ideal clock)",
    )
    group.add_argument("--vout-adc-bits", type=int, default=16)
    group.add_argument("--vout-range-v", type=float, default=10.0, help="v_out ADC: ±range")
    group.add_argument("--vin-adc-bits", type=int, default=24)
    group.add_argument("--vin-range-v", type=float, default=20.0, help="v_in ADC: ±range")


def front_end_from_args(args: argparse.Namespace) -> FrontEndConfig:
    model = load_model(args.model)
    samples = args.frame_ms * 1e-3 / model.period_s
    if not math.isfinite(samples) or samples < 1 or abs(samples - round(samples)) > 1e-6:
        raise ConfigError(
            f"--frame-ms {args.frame_ms} is not a whole number of {model.period_s * 1e6:g} µs "
            "sample periods"
        )
    return FrontEndConfig(
        sensor=keys.check_sensor(args.sensor),
        model=model,
        voltage=parse_profile(args.voltage),
        force=parse_profile(args.force),
        frame_samples=round(samples),
        seed=args.seed,
        noise_scale=args.noise_scale,
        measurement_noise_shape=args.noise_shape,
        measurement_noise_corner_hz=args.noise_corner_hz,
        gain_factor=args.mismatch_gain,
        resonance_factor=args.mismatch_resonance,
        damping_factor=args.mismatch_damping,
        vout_adc=Adc(args.vout_adc_bits, args.vout_range_v),
        vin_adc=Adc(args.vin_adc_bits, args.vin_range_v),
        clock_jitter_ns=args.clock_jitter_ns,
    )


def parse_args(argv: list[str] | None) -> AcquireConfig:
    parser = parser_for("acquire", __doc__.splitlines()[0] if __doc__ else "")
    add_scenario_arguments(parser)
    add_source_arguments(parser)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    return AcquireConfig(
        front_end=front_end_from_args(args),
        source=source_from_args(parser, args),
        zenoh=zenoh_options_from_args(args),
        duration_secs=args.duration,
        pace=args.pace,
    )


def run(config: AcquireConfig) -> int:
    fe_config = config.front_end
    # The file or port opens before the session: a bad one is a one-line usage error.
    source = open_source(
        config.source,
        fe_config,
        n_frames=config.n_frames,
        duration_secs=config.duration_secs,
        start_ns=time.time_ns(),
    )
    try:
        return _publish(config, source)
    finally:
        source.close()


def _publish(config: AcquireConfig, source: FrameSource) -> int:
    fe_config = config.front_end
    with Node("acquire", config.zenoh, sensors=[fe_config.sensor], live_path=True) as node:
        adc_pub = node.publisher(fe_config.sensor, keys.ADC, express=True)  # the live path
        truth_pub = node.publisher(fe_config.sensor, keys.TRUTH) if source.publishes_truth else None
        sensor = node.board.sensor(fe_config.sensor)
        adc_stats = sensor.stream("adc", "out")
        truth_stats = sensor.stream("truth", "out") if source.publishes_truth else None
        lateness_s = Window()  # publication lateness against each frame's deadline
        late_frames = 0
        realtime = source.paced and config.pace == "realtime"

        def refresh_info() -> None:
            late = lateness_s.summary(scale=1e3, digits=3)
            sensor.info.update(
                pace=config.pace if source.paced else "board",
                frame_samples=fe_config.frame_samples,
                late_frames=late_frames,
                lateness_p50_ms=late["p50"],
                lateness_p99_ms=late["p99"],
                **source.info(),
            )

        def encoded(adc: Frame, truth: Frame | None) -> tuple[bytes, bytes | None]:
            if truth is None or truth_pub is None:
                return encode_frame(adc), None
            return encode_frame(adc), encode_frame(truth)

        def publish(adc: Frame, payloads: tuple[bytes, bytes | None], truth: Frame | None) -> None:
            adc_payload, truth_payload = payloads
            adc_pub.put(adc_payload, attachment=source_stamps(time.time_ns()))
            if truth_payload is not None and truth_pub is not None and truth_stats is not None:
                truth_pub.put(truth_payload)
            adc_stats.observe(adc.seq, adc.n_samples)
            if truth is not None and truth_stats is not None:
                truth_stats.observe(truth.seq, truth.n_samples)

        refresh_info()
        node.every(config.status_interval_secs / 2, refresh_info)
        node.running()
        log.info(
            "sensor %s: %s source, %d-sample frames at %.0f Hz, pace %s, %s",
            fe_config.sensor,
            config.source.kind,
            fe_config.frame_samples,
            1 / fe_config.model.period_s,
            config.pace if source.paced else "set by the board",
            f"{config.duration_secs} s"
            if config.duration_secs
            else "to the file's end"
            if config.source.kind == "file" and not config.source.loop
            else "until stopped",
        )
        start = time.monotonic()
        # One origin for the sensor clock and the pacing: frame k's last sample is then due
        # exactly when it is published (else t0 ran ms ahead of it).
        start_ns = time.time_ns()
        source.begin(start_ns)
        # Produce ~0.1 s of samples per pass at --pace max, up to 40 ms in real time (the
        # same samples, less per-call overhead); in real time each frame still waits for its
        # own deadline (the simulator makes each just before that wait: `FrontEnd.iter_block`).
        ahead = REALTIME_AHEAD_SAMPLES if realtime else MAX_PACE_SAMPLES
        per_pass = max(1, ahead // fe_config.frame_samples)
        if realtime:
            per_pass = min(per_pass, REALTIME_PASS_FRAMES)
        if realtime:
            precise_timers()  # a deadline's wait ends within ~1 µs of it, not 50 µs
        stopper = node.stopper
        while not source.finished and not stopper.requested:
            for adc, truth in source.next_block(per_pass):
                # Encoded before the wait: after it, only the puts stand between the frame's
                # deadline and its publication.
                payloads = encoded(adc, truth)
                late = 0.0
                if realtime:
                    deadline = start + (adc.t0_ns + adc.duration_ns - start_ns) * 1e-9
                    if not node.sleep(deadline - time.monotonic()):
                        break
                    late = time.monotonic() - deadline
                elif stopper.requested and source.paced:
                    break
                publish(adc, payloads, truth)
                if realtime:
                    lateness_s.add(late)
                    if late > config.frame_secs:
                        late_frames += 1
                        if late_frames == 1 or late_frames % 100 == 0:
                            log.error(
                                "frame published %.1f ms late (%d late so far)",
                                late * 1e3,
                                late_frames,
                            )
            if not realtime:
                node.service()  # the status timer, between blocks (a board paces this loop)
        for adc, truth in source.finish():
            publish(adc, encoded(adc, truth), truth)
        refresh_info()
        if source.failure is not None:
            raise ConfigError(source.failure)  # after the tail: the node flushes it, "failed"
        if not stopper.requested:
            node.finish()
    log.info(
        "published %d frames (%d samples per stream), %d late",
        adc_stats.frames,
        adc_stats.samples,
        late_frames,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("acquire", lambda: run(parse_args(argv)))
