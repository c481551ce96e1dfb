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
import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.control import ControlCall
from microforce.bus.errors import ConfigError, MessageError
from microforce.bus.frame import encode_frame
from microforce.bus.intake import Accepted
from microforce.bus.model import Model, load_model
from microforce.bus.node import Inbox, Node
from microforce.bus.process import host_name, one_blas_thread, run_main
from microforce.bus.session import ZenohOptions, add_zenoh_arguments, zenoh_options_from_args
from microforce.bus.stamps import derived_stamps, source_put_ns
from microforce.bus.status import FORGET_SECS, SensorStatus
from microforce.bus.window import Window
from microforce.estimate.adapt import AdaptSettings
from microforce.estimate.core import Accumulator, Estimates, SensorEstimator
from microforce.estimate.design import MODES
from microforce.estimate.estimator import Estimator
from microforce.estimate.pipeline import DEFAULT_FORCE_MODEL, FORCE_MODELS
from microforce.estimate.shard import Shard, ShardInbox, parse_shard

log = logging.getLogger("microforce")
PROCESS = "estimate"
MAX_COMMAND_SAMPLES = 100_000_000
MAX_BATCH = 64
"""The most adc samples taken from the inbox at once (only those already there)."""
MAX_HELD = 10_000
"""The most adc frames whose times are kept for their derived frames' stamps (more than a
lag of up to 1 s holds at 0.2 ms frames)."""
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
    shard: tuple[int, int] | None = None  # (I, N): --shard I/N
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
        if self.shard is not None and (self.sensor != "*" or self.input_path is not None):
            raise ConfigError("--shard splits a fleet live: it needs --sensor '*' (and no --input)")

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
    parser.add_argument(
        "--shard",
        default=None,
        metavar="I/N",
        help="with --sensor '*': take only this shard's share of the sensors seen (of N "
        "estimators, each started with its own I): no per-sensor configuration; the share of "
        "a shard that goes away moves to the others (docs/estimator.md)",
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
        shard=parse_shard(args.shard) if args.shard is not None else None,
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
    """One sensor's share of the live estimator: its estimator (in `LiveEstimator.estimator`),
    its publishers and its status."""

    estimator: SensorEstimator
    deflection: zenoh.Publisher
    force: zenoh.Publisher | None
    status: SensorStatus
    # (seq, acquire's put, our receipt) of the adc frames whose estimates are not out yet
    # (one with no lag; a lag's worth otherwise): what their derived frames' stamps carry.
    times: deque[tuple[int, int, int]] = field(default_factory=lambda: deque(maxlen=MAX_HELD))


class LiveEstimator:
    """The live shell: the in-process `Estimator` fed from Zenoh, its derived frames published,
    per sensor its publishers and status."""

    def __init__(self, config: EstimateConfig, node: Node) -> None:
        self.config = config
        self.node = node
        self.model = load_model(config.model_path)
        self.estimator = Estimator(
            model=self.model,
            mode=config.mode,
            force_model=config.effective_force_model,
            lag_ms=config.lag_ms,
            random_walk_n2_per_sample=config.random_walk_n2_per_sample,
            block=config.block,
            adapt=config.adapt,
            stats=lambda sensor: node.board.sensor(sensor).stream("adc", "in"),
        )
        self.sensors: dict[str, _Sensor] = {}
        self._publishers: dict[str, tuple[zenoh.Publisher, zenoh.Publisher | None]] = {}
        self.shard = Shard(*config.shard) if config.shard is not None else None
        self.inbox: ShardInbox | None = None  # a shard's subscriptions (run_live makes it)
        self._glanced: dict[str, float] = {}  # subscribed sensor -> when a glance last saw it
        self._shard_tokens: dict[str, int] = {}  # live shard tokens: key -> index
        self.own_token = ""  # this shard's token key (run_live declares it)
        self.held: list[object] = []  # its token and the subscriber to the others'
        self.latency_s = Window()  # adc receipt -> force publication, steady state
        self.lag_s = Window()  # end of the adc frame's samples -> force publication
        self.rejected_keys = 0
        self._sensor_by_key: dict[str, str | None] = {}
        self._one_sensor = config.sensor if config.sensor != "*" else None
        self.busy_secs = 0.0  # main-thread time spent on adc frames
        self.published_frames = 0
        self._busy_mark = (time.monotonic(), 0.0)

    # --- sensors ---------------------------------------------------------------------------
    def sensor(self, sensor: str) -> _Sensor:
        found = self.sensors.get(sensor)
        if found is None:
            est = self.estimator.sensor(sensor)
            status = self.node.board.sensor(sensor)
            force = est.design.C_force is not None
            publishers = self._publishers.get(sensor)
            if publishers is None:  # declared once, kept if the sensor moves to another shard
                publishers = self._publishers[sensor] = (
                    self.node.publisher(sensor, keys.DEFLECTION),
                    # One sensor: a control loop's, express; '*' (a fleet): throughput first.
                    self.node.publisher(sensor, keys.FORCE, express=self.config.sensor != "*")
                    if force
                    else None,
                )
            found = _Sensor(
                estimator=est,
                deflection=publishers[0],
                force=publishers[1],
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
        if self.shard is not None:
            board.info.update(
                shard=self.shard.label,
                live_shards=sorted(self.shard.live),
                adc_subscriptions=len(self.inbox.sensors) if self.inbox is not None else 0,
            )
        for one in list(self.sensors.values()):
            one.status.info.update(one.estimator.info())

    # --- adc -------------------------------------------------------------------------------
    def on_batch(self, samples: list[zenoh.Sample]) -> None:
        """The adc samples that had arrived together (usually one): each taken in by its
        sensor's intake, each sensor's consecutive frames filtered in one pass (`Estimator`),
        and every derived frame published at once, its put stamped with its adc frame's put,
        that frame's receipt here and its own put (`bus.stamps`)."""
        received_ns = time.perf_counter_ns()
        received_wall_ns = time.time_ns()
        taken: dict[str, list[Accepted]] = {}
        for sample in samples:
            # One sensor: its key is the subscription's own (no key to read and parse).
            sensor = self._one_sensor or self._sensor_of(str(sample.key_expr))
            if sensor is None:
                self.rejected_keys += 1
                continue
            one = self.sensor(sensor)
            accepted = self.estimator.accept(sample.payload.to_bytes(), sensor=sensor)
            if accepted is not None:
                attachment = sample.attachment
                source_ns = source_put_ns(None if attachment is None else attachment.to_bytes())
                one.times.append((accepted.frame.seq, source_ns, received_wall_ns))
                taken.setdefault(sensor, []).append(accepted)
        # Latency figures leave out the start-up phase.
        steady_before = {sensor: self.sensors[sensor].estimator.converged for sensor in taken}
        for sensor, released in self.estimator.filter_many(taken).items():
            one = self.sensors[sensor]
            est = one.estimator
            steady = steady_before[sensor]
            for estimates in released:  # none or more, with a lag
                self.publish(one, estimates)
                if steady:
                    last = estimates.deflection
                    self.latency_s.add((time.perf_counter_ns() - received_ns) * 1e-9)
                    self.lag_s.add((time.time_ns() - last.t0_ns - last.duration_ns) * 1e-9)
            if est.has_pending:
                self.finish_commands(est)
        self.busy_secs += (time.perf_counter_ns() - received_ns) * 1e-9

    # --- shards ----------------------------------------------------------------------------
    def take(self, sensor: str) -> None:
        """Subscribe to `sensor`'s adc frames if this shard owns it (main thread)."""
        if self.inbox is not None and self.shard is not None and self.shard.owns(sensor):
            self.inbox.take(sensor)
            self._glanced[sensor] = time.monotonic()

    def on_seen(self, seen: set[str]) -> None:
        """The adc keys a glance saw (main thread): the sensors this shard owns are taken;
        one taken that has sent nothing here and was not seen for `FORGET_SECS` is given up
        (one that sent frames is forgotten by `Node.forget_idle_sensors`)."""
        assert self.inbox is not None
        now = time.monotonic()
        for key in seen:
            sensor = self._sensor_of(key)
            if sensor is None:
                self.rejected_keys += 1
            elif sensor in self._glanced:
                self._glanced[sensor] = now
            else:
                self.take(sensor)
        for sensor in self.inbox.sensors - set(self.sensors):
            if now - self._glanced.get(sensor, now) > FORGET_SECS:
                self.forget(sensor)

    def on_shard_token(self, key: str, alive: bool) -> None:
        """A shard's liveliness token appeared or went (main thread): the live shards change,
        and with them the sensors this one owns."""
        assert self.shard is not None
        index = keys.shard_of_token(key)
        if index is None:
            return
        if alive:
            if (
                index == self.shard.index
                and key != self.own_token
                and key not in (self._shard_tokens)
            ):
                log.error("another estimator claims shard %s too (%s)", self.shard.label, key)
            self._shard_tokens[key] = index
        else:
            self._shard_tokens.pop(key, None)
        before = set(self.shard.live)
        gained, lost = self.shard.set_live(self._shard_tokens.values())
        for sensor in lost:
            self.forget(sensor)
        if self.inbox is not None:  # the subscriptions follow the shares
            for sensor in self.inbox.sensors:
                if not self.shard.owns(sensor):
                    self.forget(sensor)
            for sensor in gained:
                self.take(sensor)
        if self.shard.live != before:
            log.info(
                "shard %s: live shards %s; took %d sensor(s), gave up %d",
                self.shard.label,
                sorted(self.shard.live),
                len(gained),
                len(lost),
            )

    def forget(self, sensor: str) -> None:
        """Drop `sensor`: another shard owns it now, or it went away (idle for minutes,
        `Node.forget_idle_sensors`). Publish what its lag holds, refuse its open calls, then
        drop its state, its publishers and its status (it starts afresh if it comes back);
        a shard also drops its subscription to the sensor's adc frames."""
        if self.inbox is not None:
            self.inbox.give_up(sensor)
            self._glanced.pop(sensor, None)
        one = self.sensors.pop(sensor, None)
        if one is None:
            return
        for estimates in one.estimator.flush().estimates:
            self.publish(one, estimates)
        for acc in one.estimator.cancel_pending():
            _pending(acc).refuse("the sensor is no longer estimated here")
        self.estimator.forget(sensor)  # closes its adaptation worker, if any
        self.node.board.forget(sensor)
        for publisher in (one.deflection, one.force):
            if publisher is not None:
                try:
                    publisher.undeclare()
                except zenoh.ZError as error:
                    log.warning("sensor %s: undeclaring a publisher: %s", sensor, error)

    def flush(self) -> None:
        """Publish what every estimator still holds (a lag's last frames) and stop their
        adaptation workers: the stream ended here."""
        for estimates in self.estimator.flush():
            self.publish(self.sensors[estimates.deflection.sensor], estimates)
        self.estimator.close()

    def publish(self, one: _Sensor, result: Estimates) -> None:
        streams = one.status.streams
        source_ns, received_ns = _times_of(one.times, result.deflection.seq)
        # Force first: it is what the instrument is for (lowest latency).
        if one.force is not None and result.force is not None:
            payload = encode_frame(result.force)
            stamps = derived_stamps(source_ns, received_ns, time.time_ns())
            one.force.put(payload, attachment=stamps)
            streams["force"].observe(result.force.seq, result.force.n_samples)
        payload = encode_frame(result.deflection)
        one.deflection.put(
            payload, attachment=derived_stamps(source_ns, received_ns, time.time_ns())
        )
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
                if self.shard is not None and not self.shard.owns(name):
                    continue  # its shard answers
                if wanted.intersects(zenoh.KeyExpr(key)):
                    one = self.sensors.get(name)
                    model = one.estimator.model() if one is not None else self.model
                    query.reply(key, model.to_json(), encoding=_JSON)
        finally:
            query.drop()

    def on_control(self, call: ControlCall) -> None:
        """tare, characterize (over the next ``samples`` samples) and reset."""
        if self.shard is not None and not self.shard.owns(call.sensor):
            call.decline()  # its shard answers
            return
        self.take(call.sensor)  # a shard's: its frames may not have been seen yet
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


def _times_of(times: deque[tuple[int, int, int]], seq: int) -> tuple[int, int]:
    """(acquire's put, our receipt) of adc frame `seq`, forgetting the frames before it;
    (0, 0) if not known (the stamps then say so)."""
    while times and times[0][0] < seq:
        times.popleft()
    if times and times[0][0] == seq:
        return times[0][1], times[0][2]
    return 0, 0


def _pending(acc: Accumulator) -> ControlCall:
    assert isinstance(acc.token, ControlCall)
    return acc.token


def run_live(config: EstimateConfig) -> int:
    sensors = [] if config.sensor == "*" else [config.sensor]
    one_blas_thread()  # small products (start-up, gaps, swaps): threads would only cost
    # One sensor: a control loop's live path (a short slice, like its express force).
    with (
        Node(PROCESS, config.zenoh, sensors=sensors, live_path=bool(sensors)) as node,
        contextlib.ExitStack() as stack,  # a shard's inbox, closed before the node
    ):
        live = LiveEstimator(config, node)
        for sensor in sensors:
            live.sensor(sensor)  # publishers and status from the start (up waits for it)
        inbox: Inbox | ShardInbox
        if live.shard is None:
            inbox = node.inbox(keys.stream_key(config.sensor, keys.ADC), depth=256)
        else:  # only the sensors this shard owns (after the tokens: the shares come first)
            _join_shards(node, live)
            inbox = live.inbox = stack.enter_context(ShardInbox(node, live.on_seen))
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
        for samples in inbox.batches(MAX_BATCH):  # what has arrived; usually one
            live.on_batch(samples)
        live.flush()
        live.refresh_info()
    return 0


def _join_shards(node: Node, live: LiveEstimator) -> None:
    """Hold this shard's liveliness token and follow the others' (their changes are handled
    on the main thread): the tokens are the whole protocol."""
    assert live.shard is not None
    shard = live.shard
    token = keys.shard_token(shard.count, shard.index, host_name(), os.getpid())
    live.own_token = token
    # Kept referenced: a token object that goes is undeclared (held until the session closes).
    live.held.append(node.session.liveliness().declare_token(token))

    def changed(sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if not alive and not list(node.session.info.routers_zid()):
            # Every token goes when our router does: that is not the shards going away, and
            # the shares stay as they were (the data stops meanwhile anyway).
            return
        key = str(sample.key_expr)
        node.post(lambda: live.on_shard_token(key, alive))

    live.held.append(
        node.session.liveliness().declare_subscriber(
            keys.shard_tokens(shard.count), zenoh.handlers.Callback(changed), history=True
        )
    )
    log.info("shard %s: taking its share of every sensor seen", shard.label)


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
