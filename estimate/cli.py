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
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.frame import encode_frame
from microforce.bus.model import Model, load_model
from microforce.bus.process import Stopper, liveliness_token, run_main
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    flush,
    open_session,
    zenoh_options_from_args,
)
from microforce.bus.status import SensorStatus, StatusBoard, StatusPublisher
from microforce.estimate.adapt import AdaptSettings
from microforce.estimate.core import Estimates, SensorEstimator, new_estimator
from microforce.estimate.design import MODES
from microforce.estimate.pipeline import DEFAULT_FORCE_MODEL, FORCE_MODELS

log = logging.getLogger("microforce")
PROCESS = "estimate"
MAX_COMMAND_SAMPLES = 100_000_000
MAX_LAG_MS = 1000.0
LATENCY_WINDOW = 10_000
WAKE_INTERVAL_SECS = 0.2
WAKE_SENSOR = "estimate-wakeup"  # '*' mode: a sensor id for the local wake-up key
WAKE_MARK = b"microforce-estimate-wakeup"  # the attachment of a wake-up (empty payload)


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


class LatencyWindow:
    """The latest receipt-to-publication latencies, for percentiles in status."""

    def __init__(self, size: int = LATENCY_WINDOW) -> None:
        self._values = np.zeros(size)
        self._count = 0

    def add(self, seconds: float) -> None:
        self._values[self._count % self._values.size] = seconds
        self._count += 1

    def percentile_ms(self, q: float) -> float | None:
        n = min(self._count, self._values.size)
        return round(float(np.percentile(self._values[:n], q)) * 1e3, 4) if n else None


class _Waker:
    """Wakes the main loop out of its blocking adc ``recv()`` without touching its state.

    The main loop blocks on the adc FifoChannel (the fastest consumer, no thread hop on the
    data path). A wake-up is an empty sample marked by its attachment, put on the subscribed
    key with ``allowed_destination=SESSION_LOCAL``: it never leaves this session, and an empty
    payload is never a frame (an unmarked one is counted as malformed). It is sent by a timer
    every `interval_secs` (so the wait is bounded: the status info is refreshed and queries
    are answered while no adc arrives, without spinning) and right after each query arrives
    (threads that only queue the query).
    """

    def __init__(self, session: zenoh.Session, key: str, *, interval_secs: float) -> None:
        self._session, self._key, self._interval = session, key, interval_secs
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.queries: queue.SimpleQueue[tuple[str, zenoh.Query]] = queue.SimpleQueue()

    def wake(self) -> None:
        # A put fails only while the session closes: then there is nobody left to wake.
        with contextlib.suppress(zenoh.ZError):
            self._session.put(
                self._key,
                b"",
                attachment=WAKE_MARK,
                allowed_destination=zenoh.Locality.SESSION_LOCAL,
            )

    def start(self, handlers: dict[str, Any]) -> None:
        self._spawn("tick", self._tick)
        for kind, handler in handlers.items():
            self._spawn(kind, lambda k=kind, h=handler: self._forward(k, h))

    def _spawn(self, name: str, target: Any) -> None:
        thread = threading.Thread(target=target, name=f"estimate-{name}", daemon=True)
        thread.start()
        self._threads.append(thread)

    def _tick(self) -> None:
        while not self._stop.wait(self._interval):
            self.wake()

    def _forward(self, kind: str, handler: Any) -> None:
        try:
            while True:
                query = handler.recv()
                self.queries.put((kind, query))
                self.wake()
        except zenoh.ZError:
            return  # the session closed: nothing more will come

    def stop(self) -> None:
        self._stop.set()


class LiveEstimator:
    """The live shell's state: one `SensorEstimator` and two publishers per sensor."""

    def __init__(self, config: EstimateConfig, session: zenoh.Session, board: StatusBoard):
        self.config = config
        self.session = session
        self.board = board
        self.model = load_model(config.model_path)
        self.estimators: dict[str, SensorEstimator] = {}
        self.publishers: dict[str, tuple[zenoh.Publisher, zenoh.Publisher | None]] = {}
        self.latency = LatencyWindow()
        self.lag = LatencyWindow()
        self.rejected_unknown = 0
        self._sensor_by_key: dict[str, str] = {}
        self.busy_secs = 0.0  # main-thread time spent on adc frames
        self.published_frames = 0
        self._busy_mark = (time.monotonic(), 0.0)

    # --- sensors ---------------------------------------------------------------------------
    def estimator(self, sensor: str) -> SensorEstimator:
        found = self.estimators.get(sensor)
        if found is None:
            config = self.config
            found = new_estimator(
                sensor,
                self.model,
                config.mode,
                random_walk_n2_per_sample=config.random_walk_n2_per_sample,
                block=config.block,
                lag_samples=config.lag_samples(self.model.period_s),
                force_model=config.effective_force_model,
                stats=self.status(sensor).streams["adc"],
                adapt=config.adapt,
            )
            self.estimators[sensor] = found
            defl = keys.declare_stream_publisher(self.session, sensor, keys.DEFLECTION)
            force = (
                keys.declare_stream_publisher(self.session, sensor, keys.FORCE)
                if found.design.C_force is not None
                else None
            )
            self.publishers[sensor] = (defl, force)
            log.info(
                "sensor %s: %s mode, model %s, start-up %d samples time-varying",
                sensor,
                found.mode,
                found.design.model.name,
                len(found.design.schedule.K),
            )
        return found

    def status(self, sensor: str) -> SensorStatus:
        status = self.board.sensor(sensor)
        status.stream("adc", "in")
        status.stream("deflection", "out")
        if self.config.mode == "force":
            status.stream("force", "out")
        return status

    def refresh_info(self) -> None:
        now = time.monotonic()
        since, busy_then = self._busy_mark
        if now - since >= 0.5:
            self.board.info["main_thread_busy"] = round(
                (self.busy_secs - busy_then) / (now - since), 3
            )
            self._busy_mark = (now, self.busy_secs)
        self.board.info.update(
            mode=self.config.mode,
            sensors=len(self.estimators),
            latency_p50_ms=self.latency.percentile_ms(50),
            latency_p99_ms=self.latency.percentile_ms(99),
            lag_p50_ms=self.lag.percentile_ms(50),
            lag_p99_ms=self.lag.percentile_ms(99),
        )
        for sensor, est in list(self.estimators.items()):
            self.board.sensor(sensor).info.update(est.info())

    # --- adc -------------------------------------------------------------------------------
    def _sensor_of(self, key: str) -> str:
        sensor = self._sensor_by_key.get(key)
        if sensor is None:
            sensor = keys.check_sensor(keys.parse_key(key).sensor)
            if len(self._sensor_by_key) < 100_000:
                self._sensor_by_key[key] = sensor
        return sensor

    def on_adc(self, sample: zenoh.Sample, payload: bytes, received_ns: int) -> None:
        key = str(sample.key_expr)
        try:
            sensor = self._sensor_of(key)
        except ConfigError as error:
            self.rejected_unknown += 1
            log.error("rejected a sample on %s: %s", key, error)
            return
        est = self.estimator(sensor)
        steady = est.converged  # latency figures leave out the start-up phase
        result = est.accept(payload)  # decoded, checked, placed and counted by its intake
        if result is None:
            return
        if result.reset and est.frames > 1:
            log.warning(
                "%s: filter restarted (a long gap, a restarted stream or a clock step)", sensor
            )
        for estimates in result.estimates:
            self.publish(sensor, estimates)
        if steady and result.estimates:
            last = result.estimates[-1].deflection
            self.latency.add((time.perf_counter_ns() - received_ns) * 1e-9)
            self.lag.add((time.time_ns() - last.t0_ns - last.duration_ns) * 1e-9)
        if est.has_pending:
            self.finish_commands(est)

    def flush_estimators(self) -> None:
        """Publish what every estimator still holds (a lag's last frames) and stop them."""
        for sensor, est in self.estimators.items():
            for estimates in est.flush().estimates:
                self.publish(sensor, estimates)
            est.close()

    def publish(self, sensor: str, result: Estimates) -> None:
        defl_pub, force_pub = self.publishers[sensor]
        streams = self.board.sensor(sensor).streams
        # Force first: it is what the instrument is for (lowest latency).
        if force_pub is not None and result.force is not None:
            force_pub.put(encode_frame(result.force))
            streams["force"].observe(result.force.seq, result.force.n_samples)
        defl_pub.put(encode_frame(result.deflection))
        self.published_frames += 1
        streams["deflection"].observe(result.deflection.seq, result.deflection.n_samples)

    # --- queries ---------------------------------------------------------------------------
    def _query_sensor(self, query: zenoh.Query) -> str | None:
        try:
            sensor = keys.parse_key(str(query.key_expr)).sensor
            return keys.check_sensor(sensor)
        except ConfigError:
            return None

    def on_model_query(self, query: zenoh.Query) -> None:
        sensor = self._query_sensor(query)
        try:
            if sensor is None:  # a wildcard: answer for every sensor handled
                for name, est in self.estimators.items():
                    query.reply(keys.model_key(name), est.model().to_json(), encoding=_JSON)
                if self.config.sensor != "*" and self.config.sensor not in self.estimators:
                    query.reply(
                        keys.model_key(self.config.sensor), self.model.to_json(), encoding=_JSON
                    )
            else:
                known = self.estimators.get(sensor)
                model = known.model() if known is not None else self.model
                query.reply(keys.model_key(sensor), model.to_json(), encoding=_JSON)
        finally:
            query.drop()

    def on_control_query(self, query: zenoh.Query) -> None:
        sensor = self._query_sensor(query)
        try:
            if sensor is None:
                raise _CommandError("name one sensor in the key (no wildcard)")
            command = _parse_command(query)
            est = self.estimator(sensor)
            name = command["command"]
            if name == "reset":
                for acc in est.cancel_pending():
                    _reply_error(acc.token, "cancelled by a reset")
                est.reset()
                log.info("%s: reset on request", sensor)
                _reply(query, sensor, {"ok": True, "command": "reset"})
                return
            if name == "tare" and est.design.C_force is None:
                raise _CommandError("tare needs force mode (this estimator runs deflection)")
            samples = command.get("samples", round(1.0 / est.design.model.period_s))
            if isinstance(samples, bool) or not isinstance(samples, int):
                raise _CommandError(f"samples must be an integer, got {samples!r}")
            if not 1 <= samples <= MAX_COMMAND_SAMPLES:
                raise _CommandError(f"samples must be 1..{MAX_COMMAND_SAMPLES}, got {samples}")
            est.start(name, samples, token=Pending(query, sensor))
            log.info("%s: %s over the next %d samples", sensor, name, samples)
            return  # replied when the samples have been seen; the query is kept until then
        except _CommandError as error:
            _reply_error(Pending(query, sensor), str(error))

    def finish_commands(self, est: SensorEstimator) -> None:
        for acc, reply in est.finished():
            token = acc.token
            assert isinstance(token, Pending)
            if reply.get("ok"):
                log.info("%s: %s done: %s", token.sensor, acc.command, json.dumps(reply))
                _reply(token.query, token.sensor or est.sensor, {"command": acc.command, **reply})
            else:
                _reply_error(acc.token, str(reply.get("error")))

    def cancel_all(self) -> None:
        for est in self.estimators.values():
            for acc in est.cancel_pending():
                _reply_error(acc.token, "the estimator is stopping")


_JSON = zenoh.Encoding.APPLICATION_JSON


class _CommandError(Exception):
    """A control query that cannot be honoured (answered with reply_err, not raised)."""


def _parse_command(query: zenoh.Query) -> dict[str, Any]:
    payload = query.payload
    if payload is None:
        raise _CommandError('send a JSON payload, e.g. {"command": "tare", "samples": 25000}')
    try:
        command = json.loads(payload.to_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise _CommandError(f"payload is not JSON: {error}") from error
    if not isinstance(command, dict) or command.get("command") not in (
        "tare",
        "characterize",
        "reset",
    ):
        raise _CommandError("command must be one of tare, characterize, reset")
    return command


def _reply(query: zenoh.Query, sensor: str, body: dict[str, Any]) -> None:
    try:
        query.reply(
            keys.control_key(sensor, PROCESS), json.dumps(body, allow_nan=False), encoding=_JSON
        )
    finally:
        query.drop()


@dataclass(frozen=True)
class Pending:
    """A control query waiting for its reply, and the sensor it is about."""

    query: zenoh.Query
    sensor: str | None


def _reply_error(token: object, message: str) -> None:
    assert isinstance(token, Pending)
    log.error("control %s: %s", token.sensor or "?", message)
    try:
        token.query.reply_err(json.dumps({"ok": False, "error": message}), encoding=_JSON)
    finally:
        token.query.drop()


def _is_wakeup(sample: zenoh.Sample) -> bool:
    """An empty sample with our mark: one of `_Waker`'s (anything else empty is malformed)."""
    attachment = sample.attachment
    return attachment is not None and attachment.to_bytes() == WAKE_MARK


def run_live(config: EstimateConfig) -> int:
    stopper = Stopper().install()
    board = StatusBoard(PROCESS)
    try:
        with open_session(config.zenoh) as session, liveliness_token(session, PROCESS):
            live = LiveEstimator(config, session, board)
            if config.sensor != "*":
                live.estimator(config.sensor)  # status from the start (up waits for it)
            adc = session.declare_subscriber(
                keys.stream_key(config.sensor, keys.ADC), zenoh.handlers.FifoChannel(256)
            )
            models = session.declare_queryable(
                keys.model_key(config.sensor), zenoh.handlers.FifoChannel(64)
            )
            controls = session.declare_queryable(
                keys.control_key(config.sensor, PROCESS), zenoh.handlers.FifoChannel(64)
            )
            # Any key the adc subscription matches will do for the (local, empty) wake-ups.
            wake_key = keys.stream_key(
                config.sensor if config.sensor != "*" else WAKE_SENSOR, keys.ADC
            )
            waker = _Waker(session, wake_key, interval_secs=WAKE_INTERVAL_SECS)
            waker.start({"model": models, "control": controls})
            board.state = "running"
            log.info(
                "estimating %s in %s mode (model %s)",
                "every sensor" if config.sensor == "*" else f"sensor {config.sensor}",
                config.mode,
                live.model.name,
            )
            with StatusPublisher(
                session, board, interval_secs=config.status_interval_secs, on_tick=None
            ) as status:
                live.refresh_info()
                next_info = time.monotonic()
                while not stopper.requested:
                    # Not inside stopper.waiting(): a stop raised just as recv() returns
                    # would drop that frame. The waker's tick bounds the wait instead.
                    sample = adc.recv()
                    received_ns = time.perf_counter_ns()
                    payload = sample.payload.to_bytes()
                    if payload or not _is_wakeup(sample):
                        live.on_adc(sample, payload, received_ns)
                        live.busy_secs += (time.perf_counter_ns() - received_ns) * 1e-9
                    while not waker.queries.empty():
                        kind, query = waker.queries.get_nowait()
                        if kind == "model":
                            live.on_model_query(query)
                        else:
                            live.on_control_query(query)
                    if time.monotonic() >= next_info:  # status info, on the main thread
                        live.refresh_info()
                        next_info = time.monotonic() + 0.5
                waker.stop()
                # Stop taking adc first: with a backlog, a full FifoChannel would hold
                # session.close() back (the receiving task blocks on it).
                adc.undeclare()
                board.state = "stopped"
                live.flush_estimators()
                live.cancel_all()
                live.refresh_info()
                if live.published_frames:
                    flush(session)
                status.close()
    finally:
        stopper.restore()
    return 0


def run(config: EstimateConfig) -> int:
    if config.offline:
        from microforce.estimate.recording import reestimate

        assert config.input_path is not None and config.output_path is not None
        model: Model | None = load_model(config.model_path) if config.model_path else None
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
