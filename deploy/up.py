"""`microforce up`: the whole pipeline on this host, each part its own OS process.

Starts a router on a free 127.0.0.1 port, then acquire, estimate, record (with -o) and
visualize (unless --no-viz), all clients of that router. It ends by itself after --duration,
or on SIGINT/SIGTERM, in pipeline order: acquire stops first; each downstream process is
stopped only once its status shows it has handled the last frame (bounded wait), so the
recording and the estimate are complete; the router goes last.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import logging
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from microforce.acquire.cli import add_scenario_arguments
from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.localrouter import free_port
from microforce.bus.process import Deadline, Stopper, has_display, run_main, stop_child
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.status import decode_status

log = logging.getLogger("microforce")
DRAIN_SECS = 15.0
SCENARIO_FLAGS = (
    "sensor",
    "duration",
    "seed",
    "pace",
    "voltage",
    "force",
    "model",
    "frame_ms",
    "noise_scale",
    "noise_shape",
    "noise_corner_hz",
    "mismatch_gain",
    "mismatch_resonance",
    "mismatch_damping",
    "vout_adc_bits",
    "vout_range_v",
    "vin_adc_bits",
    "vin_range_v",
    "clock_jitter_ns",
)


@dataclass(frozen=True)
class Child:
    """One process of the pipeline, and the streams it must have handled before it stops."""

    name: str
    argv: tuple[str, ...]
    inputs: tuple[str, ...] = ()


@dataclass(frozen=True)
class UpConfig:
    sensor: str
    scenario_argv: tuple[str, ...]
    output: Path | None = None
    viewer: bool = True
    rrd_path: Path | None = None
    listen: tuple[str, ...] = ()
    estimator_argv: tuple[str, ...] = ()
    children: tuple[Child, ...] = field(default_factory=tuple)


def scenario_argv(args: argparse.Namespace, defaults: dict[str, Any]) -> tuple[str, ...]:
    """The scenario flags that differ from their defaults, to pass on to acquire."""
    out: list[str] = []
    for name in SCENARIO_FLAGS:
        value = getattr(args, name)
        default = defaults.get(name)
        if value is not None and value != default:
            out += [f"--{name.replace('_', '-')}", str(value)]
    return tuple(out)


def parse_args(argv: list[str] | None) -> UpConfig:
    parser = parser_for("up", "the whole pipeline on this host, as separate processes")
    add_scenario_arguments(parser)
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        default=None,
        metavar="FILE.mcap",
        help="record the session to this MCAP file",
    )
    parser.add_argument("--no-viz", action="store_true", help="leave the Rerun viewer out")
    parser.add_argument(
        "--save-rrd",
        type=Path,
        default=None,
        metavar="FILE.rrd",
        help="where the viewer saves when there is no display "
        "(default: next to -o, or microforce-up.rrd)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="also let other hosts reach this pipeline's router here",
    )
    parser.add_argument(
        "--estimator-mode",
        choices=("force", "deflection"),
        default=None,
        help="the estimator's mode (default: the estimator's default)",
    )
    defaults = vars(parser.parse_args([]))
    args = parser.parse_args(argv)
    keys.check_sensor(args.sensor)
    if args.output is not None and args.output.suffix != ".mcap":
        raise ConfigError(f"-o {args.output}: the recording must end in .mcap")
    from microforce.acquire.cli import front_end_from_args

    front_end_from_args(args)  # validate the scenario here: one error, before any child starts
    rrd = args.save_rrd
    if rrd is None and not has_display():
        rrd = args.output.with_suffix(".rrd") if args.output else Path("microforce-up.rrd")
    estimator = ("--estimator-mode", args.estimator_mode) if args.estimator_mode else ()
    return UpConfig(
        sensor=args.sensor,
        scenario_argv=scenario_argv(args, defaults),
        output=args.output,
        viewer=not args.no_viz,
        rrd_path=rrd,
        listen=tuple(args.listen),
        estimator_argv=estimator,
    )


def pipeline(config: UpConfig) -> list[Child]:
    """The children to start, in pipeline order (router excluded)."""
    deflection_only = config.estimator_argv == ("--estimator-mode", "deflection")
    children = [
        Child("acquire", ("acquire", *config.scenario_argv)),
        Child(
            "estimate",
            ("estimate", "--sensor", config.sensor, *config.estimator_argv),
            inputs=("adc",),
        ),
    ]
    if config.output is not None:
        streams = ("adc", "truth", "deflection") + (() if deflection_only else ("force",))
        children.append(
            Child(
                "record",
                # --sensor: record's status names the sensor before data flows (the wait below)
                ("record", "-o", str(config.output), "--sensor", config.sensor),
                inputs=streams,  # deflection mode publishes no force
            )
        )
    if config.viewer:
        save = ("--save", str(config.rrd_path)) if config.rrd_path else ()
        children.append(Child("visualize", ("visualize", "--sensor", config.sensor, *save)))
    return children


def _die_with_parent() -> None:
    """In the child: get SIGTERM if `up` itself dies (Linux prctl PR_SET_PDEATHSIG)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)


class Supervisor:
    """Starts children, watches their status, stops them in order."""

    def __init__(self, config: UpConfig, stopper: Stopper) -> None:
        self.config = config
        self.stopper = stopper
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.status: dict[str, dict[str, Any]] = {}

    def spawn(self, name: str, argv: tuple[str, ...]) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "microforce", *argv],
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C reaches `up` only; it stops the children in order
            preexec_fn=_die_with_parent,  # noqa: PLW1509 - only prctl, no threads involved
        )
        self.procs[name] = proc
        log.info("started %s (pid %d)", name, proc.pid)
        return proc

    def poll_status(self, sub: zenoh.Subscriber[Any]) -> None:
        sample = sub.try_recv()
        while sample is not None:
            try:
                message = decode_status(sample.payload.to_bytes())
                self.status[message["process"]] = message
            except ValueError as error:
                log.error("ignored a malformed status message on %s: %s", sample.key_expr, error)
            sample = sub.try_recv()

    def last_seq(self, process: str, stream: str) -> int | None:
        streams = self.status.get(process, {}).get("streams", {})
        value = streams.get(stream, {}).get("last_seq")
        return value if isinstance(value, int) else None

    def stop(self, name: str, timeout_secs: float = 15.0) -> int | None:
        # Longer than a child's final flush (bus.session.FLUSH_SECS), so it is not cut short.
        proc = self.procs.get(name)
        if proc is None:
            return None
        stop_child(proc, timeout_secs, name=name)
        if proc.returncode != 0:
            log.error("%s exited with status %s", name, proc.returncode)
        return proc.returncode


def run(config: UpConfig) -> int:
    stopper = Stopper().install()
    supervisor = Supervisor(config, stopper)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    children = pipeline(config)
    failed = False
    try:
        supervisor.spawn(
            "router",
            ("router", "--listen", endpoint, *[a for e in config.listen for a in ("--listen", e)]),
        )
        options = ZenohOptions(mode="client", connect=(endpoint,))
        with open_session(options) as session:
            status_sub = session.declare_subscriber(
                keys.status_key(config.sensor, "*"), zenoh.handlers.FifoChannel(1024)
            )
            # Downstream first, so every consumer is subscribed before the first frame.
            for child in reversed(children):
                supervisor.spawn(child.name, (*child.argv, "--connect", endpoint))
                if child.name != "acquire":
                    ready = Deadline(20)
                    while child.name not in supervisor.status and not ready.expired():
                        supervisor.poll_status(status_sub)
                        if supervisor.procs[child.name].poll() is not None:
                            raise ConfigError(f"{child.name} exited at start-up; see its error")
                        stopper.sleep(0.05)
            acquire = supervisor.procs["acquire"]
            while acquire.poll() is None and not stopper.requested:
                supervisor.poll_status(status_sub)
                stopper.sleep(0.1)
            if stopper.requested:
                supervisor.stop("acquire")
            failed |= acquire.returncode not in (0, None)
            final = _final_seq(supervisor, status_sub)
            for child in children[1:]:
                _drain(supervisor, status_sub, child, final)
                failed |= supervisor.stop(child.name) not in (0, None)
            if config.output:
                log.info("recorded to %s", config.output)
            if config.viewer and config.rrd_path:
                log.info("viewer recording saved to %s", config.rrd_path)
    finally:
        for name in reversed(list(supervisor.procs)):
            supervisor.stop(name)
        stopper.restore()
    return 1 if failed else 0


def _final_seq(supervisor: Supervisor, sub: zenoh.Subscriber[Any]) -> int | None:
    """The last adc seq acquire published, from its final status (bounded wait)."""
    deadline = Deadline(3)
    while not deadline.expired():
        supervisor.poll_status(sub)
        status = supervisor.status.get("acquire", {})
        if status.get("state") in ("finished", "stopped"):
            return supervisor.last_seq("acquire", "adc")
        time.sleep(0.05)
    return supervisor.last_seq("acquire", "adc")


def _drain(
    supervisor: Supervisor, sub: zenoh.Subscriber[Any], child: Child, final: int | None
) -> None:
    if final is None or not child.inputs:
        return
    deadline = Deadline(DRAIN_SECS)
    while not deadline.expired():
        supervisor.poll_status(sub)
        seen = [supervisor.last_seq(child.name, s) for s in child.inputs]
        if all(s is not None and s >= final for s in seen):
            return
        if supervisor.procs[child.name].poll() is not None:
            return
        time.sleep(0.05)
    log.error(
        "%s had not handled the last frame (seq %d) after %.0f s; stopping it anyway",
        child.name,
        final,
        DRAIN_SECS,
    )


def main(argv: list[str] | None = None) -> int:
    return run_main("up", lambda: run(parse_args(argv)))
