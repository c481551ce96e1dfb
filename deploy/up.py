"""`microforce up`: the whole pipeline on this host, each part its own OS process.

Starts a router on tcp/127.0.0.1:7447 (a free port if that one is taken, and says which),
then acquire, estimate, record (with -o) and visualize (unless --no-viz), all clients of that
router (``--topology router``, the default). ``--topology direct`` is the low-latency one
(deploy/README.md, "Direct links"): acquire and estimate are Zenoh peers linked directly
(the estimator listens on a free port of 127.0.0.1, which `up` prints for a controller to
link to), both also linked to the router, which serves the recorder, the viewer and status.
It ends by itself after --duration, or on SIGINT/SIGTERM, in pipeline order: acquire stops
first; each downstream process is stopped only once its status shows it has handled the last
frame (bounded wait), so the recording and the estimate are complete; the router goes last.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import logging
import signal
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

from microforce.acquire.cli import add_scenario_arguments
from microforce.acquire.options import SIM_ONLY
from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, NoAnswerError
from microforce.bus.localrouter import free_port, port_open
from microforce.bus.messages import Status
from microforce.bus.process import Stopper, has_display, run_main, stop_child
from microforce.bus.session import DEFAULT_ROUTER, ZenohOptions, open_session
from microforce.bus.watch import StatusWatch

log = logging.getLogger("microforce")
DRAIN_SECS = 15.0
DEFAULT_PORT = 7447
TOPOLOGIES = ("router", "direct")
# The simulator's scenario, passed on to acquire: what up shares with every source, then
# what only the simulator takes.
SCENARIO_FLAGS = (
    "sensor",
    "duration",
    "pace",
    "model",
    "frame_ms",
    "clock_jitter_ns",
    *SIM_ONLY,
)


@dataclass(frozen=True)
class Child:
    """One process of the pipeline, and the streams it must have handled before it stops."""

    name: str
    argv: tuple[str, ...]
    inputs: tuple[str, ...] = ()
    network: tuple[str, ...] = ()  # its Zenoh flags


@dataclass(frozen=True)
class Endpoints:
    """Where the pipeline's processes meet: the router, and (direct topology) the
    estimator's own listener."""

    router: str
    estimator: str | None = None

    def flags(self, name: str) -> tuple[str, ...]:
        """The Zenoh flags of the child `name`."""
        to_router = ("--connect", self.router)
        if self.estimator is None or name not in ("acquire", "estimate"):
            return to_router
        if name == "estimate":
            return ("--mode", "peer", "--listen", self.estimator, *to_router)
        return ("--mode", "peer", *to_router, "--connect", self.estimator)


@dataclass(frozen=True)
class UpConfig:
    sensor: str
    scenario_argv: tuple[str, ...]
    output: Path | None = None
    overwrite: bool = False
    viewer: bool = True
    rrd_path: Path | None = None
    listen: tuple[str, ...] = ()
    estimator_argv: tuple[str, ...] = ()
    topology: str = "router"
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
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing recording at -o"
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
    parser.add_argument(
        "--topology",
        choices=TOPOLOGIES,
        default="router",
        help="router: every process a client of the router (default); direct: acquire and "
        "estimate linked directly as Zenoh peers, for the lowest latency (deploy/README.md)",
    )
    defaults = vars(parser.parse_args([]))
    args = parser.parse_args(argv)
    keys.check_sensor(args.sensor)
    if args.output is not None and args.output.suffix != ".mcap":
        raise ConfigError(f"-o {args.output}: the recording must end in .mcap")
    if args.output is not None and not args.overwrite:
        from microforce.record.recorder import refuse_existing

        refuse_existing(args.output)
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
        overwrite=args.overwrite,
        viewer=not args.no_viz,
        rrd_path=rrd,
        listen=tuple(args.listen),
        estimator_argv=estimator,
        topology=args.topology,
    )


def pipeline(config: UpConfig, endpoints: Endpoints) -> list[Child]:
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
                (
                    "record",
                    "-o",
                    str(config.output),
                    "--sensor",
                    config.sensor,
                    *(("--overwrite",) if config.overwrite else ()),
                ),
                inputs=streams,  # deflection mode publishes no force
            )
        )
    if config.viewer:
        save = ("--save", str(config.rrd_path)) if config.rrd_path else ()
        children.append(Child("visualize", ("visualize", "--sensor", config.sensor, *save)))
    return [replace(child, network=endpoints.flags(child.name)) for child in children]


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

    def alive(self, name: str) -> Callable[[], bool]:
        return lambda: self.procs[name].poll() is None and not self.stopper.requested

    def stop(self, name: str, timeout_secs: float = 15.0) -> int | None:
        # Longer than a child's final flush (bus.session.FLUSH_SECS), so it is not cut short.
        proc = self.procs.get(name)
        if proc is None:
            return None
        stop_child(proc, timeout_secs, name=name)
        if proc.returncode != 0:
            log.error("%s exited with status %s", name, proc.returncode)
        return proc.returncode


def router_endpoint() -> str:
    """tcp/127.0.0.1:7447 (where every command looks by default) when it is free, else a
    free port (then every other tool needs ``--connect``)."""
    port = DEFAULT_PORT if not port_open(DEFAULT_PORT) else free_port()
    return f"tcp/127.0.0.1:{port}"


def run(config: UpConfig) -> int:
    stopper = Stopper().install()
    supervisor = Supervisor(config, stopper)
    endpoint = router_endpoint()
    direct = f"tcp/127.0.0.1:{free_port()}" if config.topology == "direct" else None
    children = pipeline(config, Endpoints(endpoint, direct))
    failed = False
    try:
        supervisor.spawn(
            "router",
            ("router", "--listen", endpoint, *[a for e in config.listen for a in ("--listen", e)]),
        )
        if endpoint == DEFAULT_ROUTER:
            log.info("the router is at %s, where every tool looks by default", endpoint)
        else:
            log.warning(
                "%s is taken: the router is at %s; give other tools --connect %s",
                DEFAULT_ROUTER,
                endpoint,
                endpoint,
            )
        options = ZenohOptions(mode="client", connect=(endpoint,))
        with (
            open_session(options) as session,
            StatusWatch(session, keys.status_key(config.sensor, "*")) as watch,
        ):
            # Downstream first, so every consumer is subscribed before the first frame.
            for child in reversed(children):
                supervisor.spawn(child.name, (*child.argv, *child.network))
                if child.name == "estimate" and direct is not None:
                    log.info(
                        "direct topology: acquire and estimate are linked on %s; a controller "
                        "links there too (--mode peer --connect %s)",
                        direct,
                        direct,
                    )
                if child.name != "acquire":
                    try:
                        watch.wait(
                            partial(StatusWatch.latest, process=child.name),
                            timeout_secs=20,
                            what=f"{child.name} started",
                            alive=supervisor.alive(child.name),
                        )
                    except NoAnswerError:
                        if supervisor.procs[child.name].poll() is not None:
                            raise ConfigError(
                                f"{child.name} exited at start-up; see its error"
                            ) from None
                        if not stopper.requested:
                            raise
            acquire = supervisor.procs["acquire"]
            while acquire.poll() is None and stopper.sleep(0.1):
                pass
            if stopper.requested:
                supervisor.stop("acquire")
            failed |= acquire.returncode not in (0, None)
            final = _final_seq(watch)
            for child in children[1:]:
                _drain(supervisor, watch, child, final)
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


def _final_seq(watch: StatusWatch) -> int | None:
    """The last adc seq acquire published, from its final status (bounded wait)."""

    def final(w: StatusWatch) -> Status | None:
        status = w.latest("acquire")
        return status if status is not None and status.final else None

    with contextlib.suppress(NoAnswerError):
        watch.wait(final, timeout_secs=3, what="acquire's final status")
    return watch.last_seq("acquire", "adc")


def _drain(supervisor: Supervisor, watch: StatusWatch, child: Child, final: int | None) -> None:
    """Wait (bounded) until `child` has handled the last frame of each of its inputs."""
    if final is None or not child.inputs:
        return

    def done(w: StatusWatch) -> bool | None:
        seen = [w.last_seq(child.name, s) for s in child.inputs]
        return True if all(s is not None and s >= final for s in seen) else None

    with contextlib.suppress(NoAnswerError):
        watch.wait(
            done,
            timeout_secs=DRAIN_SECS,
            what=f"{child.name} at seq {final}",
            alive=lambda: supervisor.procs[child.name].poll() is None,
        )


def main(argv: list[str] | None = None) -> int:
    return run_main("up", lambda: run(parse_args(argv)))
