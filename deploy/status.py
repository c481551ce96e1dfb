"""`microforce status`: the live processes and streams of every host, their rates and losses.

Gathers for ``--wait-secs`` (default 2 s, two status periods) from three sources, then prints
and exits (``--watch``: again and again until stopped):

- the liveliness tokens ``microforce/_proc/<process>/<host>/<pid>`` (a get, then a
  subscriber for what appears or vanishes meanwhile): which processes are alive, anywhere;
- the status messages on ``microforce/<s>/status/<process>`` (``microforce.status.v1``, one
  per process and sensor, about 1 Hz): states, per-stream rates, gaps, lost and rejected
  frames;
- the routers' admin space (``@/*/router``, where it is readable): the routers themselves,
  including a zenohd that holds no token, and how many sessions each serves.

``--json`` prints one object (``microforce.status-report.v1``) whose ``status`` entries are
the status messages exactly as published, so a tool may equally subscribe to the status keys.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass, field
from typing import Any, TextIO

import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, MessageError
from microforce.bus.messages import Status
from microforce.bus.process import Deadline, Stopper, run_main
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    open_session,
    zenoh_options_from_args,
)

log = logging.getLogger("microforce")
REPORT_SCHEMA = "microforce.status-report.v1"


@dataclass(frozen=True)
class StatusConfig:
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    sensor: str = "*"
    wait_secs: float = 2.0
    as_json: bool = False
    watch: bool = False

    def __post_init__(self) -> None:
        if not (0 < self.wait_secs <= 3600):
            raise ConfigError(f"--wait-secs must be in (0, 3600], got {self.wait_secs}")


def parse_args(argv: list[str] | None) -> StatusConfig:
    parser = parser_for("status", "live processes and streams of every host, rates and losses")
    parser.add_argument("--sensor", default="*", help="one sensor id (default: every sensor)")
    parser.add_argument(
        "--wait-secs",
        type=float,
        default=2.0,
        metavar="SECS",
        help="how long to gather before printing (default 2, two status periods)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object (for tools)")
    parser.add_argument(
        "--watch", action="store_true", help="print again every --wait-secs until stopped"
    )
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    if args.sensor != "*":
        keys.check_sensor(args.sensor)
    return StatusConfig(
        zenoh=zenoh_options_from_args(args),
        sensor=args.sensor,
        wait_secs=args.wait_secs,
        as_json=args.json,
        watch=args.watch,
    )


@dataclass
class ProcessView:
    """One process as seen from the network: its token and its latest status per sensor."""

    process: str
    host: str
    pid: int
    alive: bool = False
    status: dict[str, Status] = field(default_factory=dict)

    @property
    def ident(self) -> tuple[str, str, int]:
        return (self.process, self.host, self.pid)

    def as_json(self) -> dict[str, Any]:
        return {
            "process": self.process,
            "host": self.host,
            "pid": self.pid,
            "alive": self.alive,
            "status": [self.status[s].to_dict() for s in sorted(self.status)],
        }


def parse_liveliness_key(key: str) -> tuple[str, str, int] | None:
    """(process, host, pid) from ``microforce/_proc/<process>/<host>/<pid>``, else None."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != keys.ROOT or parts[1] != keys.PROCESS_SCOPE:
        return None
    try:
        return parts[2], parts[3], int(parts[4])
    except ValueError:
        return None


class Gatherer:
    """Accumulates what the network says about microforce processes."""

    def __init__(self) -> None:
        self.processes: dict[tuple[str, str, int], ProcessView] = {}
        self.routers: list[dict[str, Any]] = []
        self.malformed = 0

    def _view(self, process: str, host: str, pid: int) -> ProcessView:
        ident = (process, host, pid)
        view = self.processes.get(ident)
        if view is None:
            view = self.processes[ident] = ProcessView(process, host, pid)
        return view

    def token(self, key: str, *, alive: bool) -> None:
        ident = parse_liveliness_key(key)
        if ident is None:
            log.warning("ignored a liveliness token outside the key space: %s", key)
            return
        self._view(*ident).alive = alive

    def status(self, key: str, payload: bytes) -> None:
        try:
            message = Status.from_json(payload)
        except MessageError as error:
            self.malformed += 1
            log.error("ignored a malformed status message on %s: %s", key, error)
            return
        if message.replayed and message.process != "replay":
            return  # a recorded process's status published again: not a live process
        # Match the token's spelling of the host (keys sanitises it into one key chunk).
        token_host = keys.liveliness_key(message.process, message.host, message.pid).split("/")[3]
        view = self._view(message.process, token_host, message.pid)
        previous = view.status.get(message.sensor)
        if previous is None or previous.time_ns <= message.time_ns:
            view.status[message.sensor] = message

    def views(self) -> list[ProcessView]:
        return sorted(self.processes.values(), key=lambda v: (v.host, v.process, v.pid))

    def report(self) -> dict[str, Any]:
        views = self.views()
        return {
            "schema": REPORT_SCHEMA,
            "time_ns": time.time_ns(),
            "processes": [v.as_json() for v in views],
            "routers": self.routers,
            "totals": totals(views),
        }


def totals(views: list[ProcessView]) -> dict[str, int]:
    """Sums over every input stream: what was lost or rejected anywhere."""
    out = {"processes": len(views), "alive": sum(v.alive for v in views)}
    out.update(gaps=0, lost_frames=0, rejected=0, out_of_order=0)
    for view in views:
        for message in view.status.values():
            for stream in message.streams.values():
                if stream.direction == "in":
                    out["gaps"] += stream.gaps
                    out["lost_frames"] += stream.lost_frames
                    out["rejected"] += stream.rejected
                    out["out_of_order"] += stream.out_of_order
    return out


def _router_summary(payload: bytes) -> dict[str, Any] | None:
    try:
        data = json.loads(payload)
    except ValueError:
        return None
    if not isinstance(data, dict):
        return None
    sessions = data.get("sessions")
    return {
        "zid": data.get("zid"),
        "locators": data.get("locators", []),
        "sessions": len(sessions) if isinstance(sessions, list) else None,
    }


def gather(session: zenoh.Session, config: StatusConfig, stopper: Stopper) -> Gatherer:
    """One round: subscribe, ask, collect for config.wait_secs; what was gathered."""
    gatherer = Gatherer()
    status_sub = session.declare_subscriber(
        keys.status_key(config.sensor, "*"), zenoh.handlers.FifoChannel(4096)
    )
    token_sub = session.liveliness().declare_subscriber(
        keys.LIVELINESS_ALL, zenoh.handlers.FifoChannel(4096), history=True
    )
    try:
        timeout = min(config.wait_secs, 2.0)
        for reply in session.liveliness().get(keys.LIVELINESS_ALL, timeout=timeout):
            if reply.ok is not None:
                gatherer.token(str(reply.ok.key_expr), alive=True)
        for reply in session.get("@/*/router", timeout=timeout):
            if reply.ok is not None:
                summary = _router_summary(reply.ok.payload.to_bytes())
                if summary is not None:
                    gatherer.routers.append(summary)
        deadline = Deadline(config.wait_secs)
        while not deadline.expired() and not stopper.requested:
            drained = False
            sample = token_sub.try_recv()
            while sample is not None:
                drained = True
                alive = sample.kind == zenoh.SampleKind.PUT
                gatherer.token(str(sample.key_expr), alive=alive)
                sample = token_sub.try_recv()
            sample = status_sub.try_recv()
            while sample is not None:
                drained = True
                gatherer.status(str(sample.key_expr), sample.payload.to_bytes())
                sample = status_sub.try_recv()
            if not drained:
                stopper.sleep(0.02)
    finally:
        token_sub.undeclare()
        status_sub.undeclare()
    return gatherer


def _fmt_rate(value: object) -> str:
    if not isinstance(value, int | float):
        return "-"
    return f"{value / 1000:.1f}k" if value >= 1000 else f"{value:.0f}"


def format_table(gatherer: Gatherer) -> str:
    """What was gathered as a fixed-width table, one line per stream (or per process)."""
    header = (
        "HOST",
        "PROCESS",
        "PID",
        "ALIVE",
        "STATE",
        "SENSOR",
        "STREAM",
        "DIR",
        "RATE/s",
        "FRAMES",
        "GAPS",
        "LOST",
        "REJECTED",
    )
    rows: list[tuple[str, ...]] = []
    views = gatherer.views()
    for view in views:
        base = (view.host, view.process, str(view.pid), "yes" if view.alive else "no")
        if not view.status:
            rows.append((*base, "-", "-", "-", "-", "-", "-", "-", "-", "-"))
        for sensor in sorted(view.status):
            message = view.status[sensor]
            if not message.streams:
                rows.append((*base, message.state, sensor, "-", "-", "-", "-", "-", "-", "-"))
            for name, stream in sorted(message.streams.items()):
                rows.append(
                    (
                        *base,
                        message.state,
                        sensor,
                        name,
                        stream.direction,
                        _fmt_rate(stream.rate_hz),
                        str(stream.frames),
                        str(stream.gaps),
                        str(stream.lost_frames),
                        str(stream.rejected),
                    )
                )
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    out = ["  ".join(c.ljust(w) for c, w in zip(header, widths, strict=True)).rstrip(), *lines]
    if not rows:
        out.append("(no microforce process found)")
    t = totals(views)
    out.append(
        f"{t['alive']} alive of {t['processes']} process(es); inputs: {t['gaps']} gap(s), "
        f"{t['lost_frames']} lost frame(s), {t['rejected']} rejected, "
        f"{t['out_of_order']} out of order"
    )
    for router in gatherer.routers:
        locators = ", ".join(str(x) for x in router.get("locators") or []) or "?"
        out.append(f"router {router.get('zid')} at {locators}: {router.get('sessions')} session(s)")
    return "\n".join(out)


def emit(gatherer: Gatherer, config: StatusConfig, out: TextIO) -> None:
    if config.as_json:
        out.write(json.dumps(gatherer.report(), default=str) + "\n")
    else:
        out.write(format_table(gatherer) + "\n")
        if config.watch:
            out.write("\n")
    out.flush()


def run(config: StatusConfig) -> int:
    stopper = Stopper().install()
    try:
        with open_session(config.zenoh) as session:
            while True:
                gathered = gather(session, config, stopper)
                if stopper.requested:
                    break
                emit(gathered, config, sys.stdout)
                if not config.watch:
                    break
    finally:
        stopper.restore()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("status", lambda: run(parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
