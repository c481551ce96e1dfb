"""`microforce estimate`: the Kalman estimator, live from Zenoh or offline on a recording.

Live: subscribes to ``microforce/<s>/adc`` of one sensor (``--sensor s1``) or of every
sensor (``--sensor '*'``, each with its own filter state), publishes deflection (and in force
mode force) frames carrying the adc frame's seq and times, serves the model in use on
``microforce/<s>/model`` and takes commands on ``microforce/<s>/control/estimate``
(docs/estimator.md). Offline: ``--input A.mcap --output B.mcap`` re-estimates a recording.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.control import ControlCall
from microforce.bus.errors import ConfigError, MessageError
from microforce.bus.frame import encode_frame
from microforce.bus.intake import Intake
from microforce.bus.model import Model, load_model
from microforce.bus.node import Node
from microforce.bus.process import run_main
from microforce.bus.session import ZenohOptions, add_zenoh_arguments, zenoh_options_from_args
from microforce.bus.status import SensorStatus
from microforce.bus.window import Window
from microforce.estimate.adapt import AdaptSettings
from microforce.estimate.core import Accumulator, Estimates, SensorEstimator, new_estimator
from microforce.estimate.design import MODES
from microforce.estimate.pipeline import DEFAULT_FORCE_MODEL, FORCE_MODELS

log = logging.getLogger("microforce")
PROCESS = "estimate"
MAX_COMMAND_SAMPLES = 100_000_000
MAX_LAG_MS = 1000.0


@dataclass(frozen=True)
class EstimateConfig:
    """Everything `microforce estimate` needs; validated before any session or file opens."""

    sensor: str = "s1"
    mode: str = "force"
    model_path: Path | None = None
    random_walk_n2_per_sample: float | None = None
    smoother: bool = False
    input_path: Path | None = None
    output_path: Path | None = None
    block: int = 50
    lag_ms: float = 0.0
    force_model: str | None = None  # None: the default (DEFAULT_FORCE_MODEL) in force mode
    adapt: AdaptSettings | None = None
    as_json: bool = False
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    status_interval_secs: float = 1.0

    def __post_init__(self) -> None:
        if self.sensor != "*":
            keys.check_sensor(self.sensor)
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        q = self.random_walk_n2_per_sample
        if q is not None and not (math.isfinite(q) and q > 0):
            raise ConfigError(f"--random-walk-n2-per-sample must be positive, got {q!r}")
        if (self.input_path is None) != (self.output_path is None):
            raise ConfigError("--input and --output go together (offline re-estimation)")
        if self.smoother and self.input_path is None:
            raise ConfigError("--smoother is offline only: it needs --input and --output")
        if self.input_path is not None and self.input_path == self.output_path:
            raise ConfigError("--output must differ from --input")
        if not 1 <= self.block <= 4096:
            raise ConfigError("--block must be 1..4096 samples")
        if not (math.isfinite(self.lag_ms) and 0 <= self.lag_ms <= MAX_LAG_MS):
            raise ConfigError(f"--lag-ms must be 0..{MAX_LAG_MS:g} ms, got {self.lag_ms!r}")
        if self.force_model is not None:
            if self.force_model not in FORCE_MODELS:
                raise ConfigError(
                    f"--force-model must be one of {', '.join(FORCE_MODELS)}, "
                    f"got {self.force_model!r}"
                )
            if self.mode != "force":
                raise ConfigError("--force-model needs force mode (--estimator-mode force)")
        if self.smoother:
            if self.lag_ms:
                raise ConfigError("--smoother uses the whole recording: drop --lag-ms")
            if self.force_model not in (None, "random-walk"):
                raise ConfigError(
                    "--smoother smooths the random-walk (or deflection) filter: "
                    "drop --force-model or use --force-model random-walk"
                )
            if self.adapt is not None:
                raise ConfigError("--smoother and --adapt do not go together")
        if self.as_json and self.input_path is None:
            raise ConfigError("--json is offline only: it needs --input and --output")

    @property
    def offline(self) -> bool:
        return self.input_path is not None

    @property
    def effective_force_model(self) -> str:
        """The force model in use (force mode): the one asked for, else the default; with
        --smoother, the random-walk filter it smooths."""
        if self.smoother:
            return "random-walk"
        return self.force_model or DEFAULT_FORCE_MODEL

    def lag_samples(self, period_s: float) -> int:
        """--lag-ms in samples of the model's period (rounded)."""
        return round(self.lag_ms * 1e-3 / period_s)


def parse_args(argv: list[str] | None) -> EstimateConfig:
    parser = parser_for(PROCESS, __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument(
        "--sensor", default="s1", help="sensor id, or '*' for every sensor (default s1)"
    )
    parser.add_argument(
        "--estimator-mode",
        choices=MODES,
        default="force",
        help="force (tip force as an estimated state; publishes deflection and force) or "
        "deflection (the paper's filter; publishes deflection only). Default force. "
        "`--mode force|deflection` is accepted as a synonym (--mode peer|client|router "
        "stays the Zenoh mode)",
    )
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="the sensor model (default: the paper's; offline: the recording's, else the paper's)",
    )
    parser.add_argument(
        "--random-walk-n2-per-sample",
        type=float,
        default=None,
        metavar="Q",
        help="force mode's tuning knob: the force random walk's variance increment per "
        "sample, N² (default: the model's [force] value, 1e-10 for the paper's)",
    )
    parser.add_argument(
        "--input", type=Path, default=None, metavar="A.mcap", help="re-estimate a recording"
    )
    parser.add_argument(
        "--output", type=Path, default=None, metavar="B.mcap", help="where to write it"
    )
    parser.add_argument(
        "--smoother",
        action="store_true",
        help="offline: fixed-interval (RTS) smoothing instead of the causal filter",
    )
    parser.add_argument(
        "--block", type=int, default=50, help="steady-state sub-block length, samples"
    )
    parser.add_argument(
        "--lag-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="fixed-lag smoothing: each sample's estimate uses the samples up to MS ms after "
        "it (its frame is published once they have arrived); 0 = causal (default)",
    )
    parser.add_argument(
        "--force-model",
        choices=FORCE_MODELS,
        default=None,
        help=f"force mode's model of the tip force (default {DEFAULT_FORCE_MODEL}: a mixture "
        "of a step detector and smooth models; piecewise: constant with detected steps; "
        "random-walk: the classic one, fastest; smooth: an integrated random walk)",
    )
    parser.add_argument(
        "--adapt",
        action="store_true",
        help="re-identify the plant (ARMAX) and the measurement noise from the data, when "
        "the input excites it, and swap the new model in without a reset",
    )
    parser.add_argument(
        "--adapt-window",
        type=float,
        default=AdaptSettings.window_s,
        metavar="SECS",
        help=f"--adapt: seconds of data per fit (default {AdaptSettings.window_s:g})",
    )
    parser.add_argument(
        "--adapt-every",
        type=float,
        default=AdaptSettings.period_s,
        metavar="SECS",
        help=f"--adapt: seconds between fits (default {AdaptSettings.period_s:g})",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="offline: print one JSON object (per sensor: model_check, force_steps, ...)",
    )
    add_zenoh_arguments(parser)
    args = parser.parse_args(_estimator_mode_synonym(argv))
    if args.model is not None:
        load_model(args.model)  # a bad model file is a one-line error before anything runs
    return EstimateConfig(
        sensor=args.sensor,
        mode=args.estimator_mode,
        model_path=args.model,
        random_walk_n2_per_sample=args.random_walk_n2_per_sample,
        smoother=args.smoother,
        input_path=args.input,
        output_path=args.output,
        block=args.block,
        lag_ms=args.lag_ms,
        force_model=args.force_model,
        adapt=AdaptSettings(args.adapt_window, args.adapt_every) if args.adapt else None,
        as_json=args.json,
        zenoh=zenoh_options_from_args(args),
    )


def _estimator_mode_synonym(argv: list[str] | None) -> list[str]:
    """``--mode force|deflection`` → ``--estimator-mode ...``: --mode is Zenoh's flag on
    every command (peer|client|router), and its values do not overlap the estimator's."""
    args = list(sys.argv[1:] if argv is None else argv)
    out: list[str] = []
    i = 0
    while i < len(args):
        token = args[i]
        if token == "--mode" and i + 1 < len(args) and args[i + 1] in MODES:
            out += ["--estimator-mode", args[i + 1]]
            i += 2
            continue
        if token.startswith("--mode=") and token.split("=", 1)[1] in MODES:
            out.append("--estimator-mode=" + token.split("=", 1)[1])
        else:
            out.append(token)
        i += 1
    return out


@dataclass
class _Sensor:
    """One sensor's share of the live estimator."""

    intake: Intake
    estimator: SensorEstimator
    deflection: zenoh.Publisher
    force: zenoh.Publisher | None
    status: SensorStatus


class LiveEstimator:
    """The live shell's state: per sensor, its intake, its estimator and its publishers."""

    def __init__(self, config: EstimateConfig, node: Node) -> None:
        self.config = config
        self.node = node
        self.model = load_model(config.model_path)
        self.sensors: dict[str, _Sensor] = {}
        self.latency_s = Window()  # adc receipt -> force publication, steady state
        self.lag_s = Window()  # end of the adc frame's samples -> force publication
        self.rejected_keys = 0
        self._sensor_by_key: dict[str, str | None] = {}
        self.busy_secs = 0.0  # main-thread time spent on adc frames
        self.published_frames = 0
        self._busy_mark = (time.monotonic(), 0.0)

    # --- sensors ---------------------------------------------------------------------------
    def sensor(self, sensor: str) -> _Sensor:
        found = self.sensors.get(sensor)
        if found is None:
            config = self.config
            est = new_estimator(
                sensor,
                self.model,
                config.mode,
                random_walk_n2_per_sample=config.random_walk_n2_per_sample,
                block=config.block,
                lag_samples=config.lag_samples(self.model.period_s),
                force_model=config.effective_force_model,
                adapt=config.adapt,
            )
            status = self.node.board.sensor(sensor)
            force = est.design.C_force is not None
            found = _Sensor(
                intake=est.intake(status.stream("adc", "in")),
                estimator=est,
                deflection=self.node.publisher(sensor, keys.DEFLECTION),
                force=self.node.publisher(sensor, keys.FORCE) if force else None,
                status=status,
            )
            status.stream("deflection", "out")
            if force:
                status.stream("force", "out")
            self.sensors[sensor] = found
            log.info(
                "sensor %s: %s mode, model %s, start-up %d samples time-varying",
                sensor,
                est.mode,
                est.design.model.name,
                len(est.design.schedule.K),
            )
        return found

    def forget(self, sensor: str) -> None:
        """Drop a sensor that went away (`Node.forget_idle_sensors`): its filter and its
        publishers (idle for minutes, so nothing is queued behind them)."""
        found = self.sensors.pop(sensor, None)
        if found is None:
            return
        found.estimator.close()  # its adaptation worker, if any
        for publisher in (found.deflection, found.force):
            if publisher is not None:
                try:
                    publisher.undeclare()
                except zenoh.ZError as error:
                    log.warning("sensor %s: undeclaring a publisher: %s", sensor, error)

    def _sensor_of(self, key: str) -> str | None:
        if key in self._sensor_by_key:
            return self._sensor_by_key[key]
        try:
            sensor: str | None = keys.check_sensor(keys.parse_key(key).sensor)
        except ConfigError as error:
            sensor = None
            log.error("ignored samples on %s: %s", key, error)
        if len(self._sensor_by_key) < 100_000:
            self._sensor_by_key[key] = sensor
        return sensor

    def refresh_info(self) -> None:
        now = time.monotonic()
        since, busy_then = self._busy_mark
        board = self.node.board
        if now - since >= 0.5:
            board.info["main_thread_busy"] = round((self.busy_secs - busy_then) / (now - since), 3)
            self._busy_mark = (now, self.busy_secs)
        latency = self.latency_s.summary(scale=1e3)
        lag = self.lag_s.summary(scale=1e3)
        board.info.update(
            mode=self.config.mode,
            sensors=len(self.sensors),
            rejected_keys=self.rejected_keys,
            latency_p50_ms=latency["p50"],
            latency_p99_ms=latency["p99"],
            lag_p50_ms=lag["p50"],
            lag_p99_ms=lag["p99"],
        )
        for one in list(self.sensors.values()):
            one.status.info.update(one.estimator.info())

    # --- adc -------------------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        """One adc sample: accepted, filtered, and its derived frames published at once."""
        received_ns = time.perf_counter_ns()
        sensor = self._sensor_of(str(sample.key_expr))
        if sensor is None:
            self.rejected_keys += 1
            return
        one = self.sensor(sensor)
        accepted = one.intake.accept(sample.payload.to_bytes())
        if accepted is not None:
            est = one.estimator
            steady = est.converged  # latency figures leave out the start-up phase
            result = est.process(accepted)  # the frames now complete: none or more, with a lag
            if result.reset and est.frames > 1:
                log.warning(
                    "%s: filter restarted at seq %d (%s before)",
                    sensor,
                    accepted.frame.seq,
                    accepted.continuity.link.value,
                )
            for estimates in result.estimates:
                self.publish(one, estimates)
            if steady and result.estimates:
                last = result.estimates[-1].deflection
                self.latency_s.add((time.perf_counter_ns() - received_ns) * 1e-9)
                self.lag_s.add((time.time_ns() - last.t0_ns - last.duration_ns) * 1e-9)
            if est.has_pending:
                self.finish_commands(est)
        self.busy_secs += (time.perf_counter_ns() - received_ns) * 1e-9

    def flush(self) -> None:
        """Publish what every estimator still holds (a lag's last frames) and stop their
        adaptation workers: the stream ended here."""
        for one in self.sensors.values():
            for estimates in one.estimator.flush().estimates:
                self.publish(one, estimates)
            one.estimator.close()

    def publish(self, one: _Sensor, result: Estimates) -> None:
        streams = one.status.streams
        # Force first: it is what the instrument is for (lowest latency).
        if one.force is not None and result.force is not None:
            one.force.put(encode_frame(result.force))
            streams["force"].observe(result.force.seq, result.force.n_samples)
        one.deflection.put(encode_frame(result.deflection))
        self.published_frames += 1
        streams["deflection"].observe(result.deflection.seq, result.deflection.n_samples)

    # --- queries ---------------------------------------------------------------------------
    def on_model_query(self, query: zenoh.Query) -> None:
        """The model in use, for every sensor the query's key matches."""
        try:
            wanted = zenoh.KeyExpr(str(query.key_expr))
            names = set(self.sensors)
            if self.config.sensor != "*":
                names.add(self.config.sensor)
            with contextlib.suppress(ConfigError):  # one sensor named: even before its data
                names.add(keys.check_sensor(keys.parse_key(str(query.key_expr)).sensor))
            for name in sorted(names):
                key = keys.model_key(name)
                if wanted.intersects(zenoh.KeyExpr(key)):
                    one = self.sensors.get(name)
                    model = one.estimator.model() if one is not None else self.model
                    query.reply(key, model.to_json(), encoding=_JSON)
        finally:
            query.drop()

    def on_control(self, call: ControlCall) -> None:
        """tare, characterize (over the next ``samples`` samples) and reset."""
        one = self.sensor(call.sensor)
        est = one.estimator
        name = call.command
        if name == "reset":
            for acc in est.cancel_pending():
                _pending(acc).refuse("cancelled by a reset")
            est.reset()
            log.info("%s: reset on request", call.sensor)
            call.reply()
            return
        if name not in ("tare", "characterize"):
            call.refuse(f"unknown command {name!r}: tare, characterize or reset")
            return
        if name == "tare" and est.design.C_force is None:
            call.refuse("tare needs force mode (this estimator runs deflection)")
            return
        try:
            samples = call.request.arg("samples", int, round(1.0 / est.design.model.period_s))
        except MessageError as error:
            call.refuse(str(error))
            return
        if not 1 <= samples <= MAX_COMMAND_SAMPLES:
            call.refuse(f"samples must be 1..{MAX_COMMAND_SAMPLES}, got {samples}")
            return
        est.start(name, samples, token=call)
        log.info("%s: %s over the next %d samples", call.sensor, name, samples)
        # answered when the samples have been seen (finish_commands)

    def finish_commands(self, est: SensorEstimator) -> None:
        for acc, reply in est.finished():
            call = _pending(acc)
            if reply.get("ok"):
                result = {k: v for k, v in reply.items() if k != "ok"}
                log.info("%s: %s done: %s", call.sensor, acc.command, json.dumps(result))
                call.reply(result)
            else:
                call.refuse(str(reply.get("error")))


_JSON = zenoh.Encoding.APPLICATION_JSON


def _pending(acc: Accumulator) -> ControlCall:
    assert isinstance(acc.token, ControlCall)
    return acc.token


def run_live(config: EstimateConfig) -> int:
    sensors = [] if config.sensor == "*" else [config.sensor]
    with Node(PROCESS, config.zenoh, sensors=sensors) as node:
        live = LiveEstimator(config, node)
        for sensor in sensors:
            live.sensor(sensor)  # publishers and status from the start (up waits for it)
        inbox = node.inbox(keys.stream_key(config.sensor, keys.ADC), depth=256)
        node.serve(keys.model_key(config.sensor), live.on_model_query)
        node.serve_control(config.sensor, live.on_control)
        node.every(0.5, live.refresh_info)
        node.forget_idle_sensors(live.forget)
        live.refresh_info()
        node.running()
        log.info(
            "estimating %s in %s mode (model %s)",
            "every sensor" if config.sensor == "*" else f"sensor {config.sensor}",
            config.mode,
            live.model.name,
        )
        for sample in inbox:
            live.on_sample(sample)
        live.flush()
        live.refresh_info()
    return 0


def run(config: EstimateConfig) -> int:
    if config.offline:
        from microforce.bus.progress import busy
        from microforce.estimate.recording import reestimate
        from microforce.record.summary import require_frames

        assert config.input_path is not None and config.output_path is not None
        model: Model | None = load_model(config.model_path) if config.model_path else None
        require_frames(config.input_path, streams=("adc",))
        with busy("estimate"):
            summary = reestimate(
                config.input_path,
                config.output_path,
                model=model,
                mode=config.mode,
                smoother=config.smoother,
                random_walk_n2_per_sample=config.random_walk_n2_per_sample,
                force_model=config.effective_force_model,
                lag_ms=config.lag_ms,
                adapt=config.adapt,
            )
        if config.as_json:
            print(json.dumps({"sensors": summary.sensors}, allow_nan=False))
        return 0
    return run_live(config)


def main(argv: list[str] | None = None) -> int:
    return run_main(PROCESS, lambda: run(parse_args(argv)))
