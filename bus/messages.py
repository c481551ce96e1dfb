"""The JSON wire messages: a process's status, and the one control protocol.

Each is a frozen dataclass with `to_json` and `from_json`, versioned by its ``schema`` string
(used as the Zenoh encoding's schema and as the MCAP schema name), like the frame.
`from_json` checks the schema and every field's type and raises `MessageError` (a
ValueError) naming what is wrong; fields it does not know are ignored, so a reader keeps
working when a later version adds some.

``microforce.status.v1`` on ``microforce/<s>/status/<process>``, about once a second::

    {"schema": "microforce.status.v1", "process": "estimate", "sensor": "s1",
     "host": "lab-pc", "pid": 1234, "time_ns": ..., "uptime_s": 12.0, "state": "running",
     "replayed": false,
     "streams": {"adc": {"direction": "in", "frames": 1200, "samples": 300000,
                         "rate_hz": 25000.0, "gaps": 0, "lost_frames": 0,
                         "out_of_order": 0, "rejected": 0, "clock_steps": 0,
                         "rejected_reasons": {}, "last_seq": 1199}, ...},
     "info": {...}}

``microforce.control.v1``, a query's payload on ``microforce/<s>/control/<process>``::

    {"schema": "microforce.control.v1", "command": "tare", "args": {"samples": 25000}}

answered (always with an ordinary reply, on the sensor's own control key) by
``microforce.control-reply.v1``::

    {"schema": "microforce.control-reply.v1", "process": "estimate", "sensor": "s1",
     "command": "tare", "ok": true, "error": null, "result": {"offset_n": 1.2e-5, ...}}
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from microforce.bus.errors import MessageError

STATUS_SCHEMA = "microforce.status.v1"
CONTROL_SCHEMA = "microforce.control.v1"
CONTROL_REPLY_SCHEMA = "microforce.control-reply.v1"

STATES = ("starting", "running", "finished", "stopped", "failed")
"""A process's state: ``finished`` (its work is done), ``stopped`` (asked to stop) and
``failed`` (it ends with an error) are final."""
FINAL_STATES = ("finished", "stopped", "failed")

_T = TypeVar("_T")


def _load(payload: bytes | str, schema: str) -> dict[str, Any]:
    try:
        data = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as error:
        raise MessageError(f"not JSON: {error}") from None
    if not isinstance(data, dict):
        raise MessageError(f"not a JSON object (a {type(data).__name__})")
    found = data.get("schema")
    if found != schema:
        raise MessageError(f"schema is {found!r}, not {schema!r}")
    return data


def _dump(data: Mapping[str, Any]) -> bytes:
    return json.dumps(data, allow_nan=False, separators=(",", ":")).encode("utf-8")


def _get(data: Mapping[str, Any], name: str, kind: type[_T], default: Any = ...) -> _T:
    """`data[name]` if it is a `kind` (an int is a float too; a bool is never an int)."""
    if name not in data or data[name] is None:
        if default is ...:
            raise MessageError(f"{name} is missing")
        return default  # type: ignore[no-any-return]
    value = data[name]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise MessageError(f"{name} is not a {kind.__name__}: {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise MessageError(f"{name} is not finite")
    return value


@dataclass(frozen=True)
class StreamStatus:
    """One stream's counters, as a process reports them."""

    direction: str  # "in" (received) or "out" (published)
    frames: int = 0
    samples: int = 0
    rate_hz: float = 0.0
    gaps: int = 0
    lost_frames: int = 0
    out_of_order: int = 0
    rejected: int = 0
    clock_steps: int = 0
    rejected_reasons: Mapping[str, int] = field(default_factory=dict)
    last_seq: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "direction": self.direction,
            "frames": self.frames,
            "samples": self.samples,
            "rate_hz": round(self.rate_hz, 3),
            "gaps": self.gaps,
            "lost_frames": self.lost_frames,
            "out_of_order": self.out_of_order,
            "rejected": self.rejected,
            "clock_steps": self.clock_steps,
            "rejected_reasons": dict(self.rejected_reasons),
            "last_seq": self.last_seq,
        }

    @classmethod
    def from_dict(cls, data: Any, name: str) -> StreamStatus:
        if not isinstance(data, dict):
            raise MessageError(f"stream {name} is not an object")
        reasons = _get(data, "rejected_reasons", dict, {})
        if not all(isinstance(k, str) and isinstance(v, int) for k, v in reasons.items()):
            raise MessageError(f"stream {name}: rejected_reasons must map reasons to counts")
        direction = _get(data, "direction", str)
        if direction not in ("in", "out"):
            raise MessageError(f"stream {name}: direction must be in or out, not {direction!r}")
        counts = {
            key: _get(data, key, int, 0)
            for key in ("frames", "samples", "gaps", "lost_frames", "out_of_order")
        }
        return cls(
            direction=direction,
            rate_hz=_get(data, "rate_hz", float, 0.0),
            rejected=_get(data, "rejected", int, 0),
            clock_steps=_get(data, "clock_steps", int, 0),
            rejected_reasons=reasons,
            last_seq=_get(data, "last_seq", int, None),
            **counts,
        )


@dataclass(frozen=True)
class Status:
    """What one process says about one sensor (``microforce.status.v1``)."""

    process: str
    sensor: str
    host: str
    pid: int
    time_ns: int
    uptime_s: float
    state: str
    streams: Mapping[str, StreamStatus] = field(default_factory=dict)
    info: Mapping[str, Any] = field(default_factory=dict)
    replayed: bool = False
    """Published by `microforce replay` from a recording, not by a live process."""

    @property
    def final(self) -> bool:
        return self.state in FINAL_STATES

    def stream(self, name: str) -> StreamStatus | None:
        return self.streams.get(name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": STATUS_SCHEMA,
            "process": self.process,
            "sensor": self.sensor,
            "host": self.host,
            "pid": self.pid,
            "time_ns": self.time_ns,
            "uptime_s": round(self.uptime_s, 3),
            "state": self.state,
            "replayed": self.replayed,
            "streams": {name: s.to_dict() for name, s in self.streams.items()},
            "info": dict(self.info),
        }

    def to_json(self) -> bytes:
        # Info values come from many places; one that JSON cannot hold is written as text.
        return json.dumps(
            self.to_dict(), allow_nan=False, separators=(",", ":"), default=str
        ).encode("utf-8")

    @classmethod
    def from_json(cls, payload: bytes | str) -> Status:
        """Parse a status payload; `MessageError` for anything that is not a valid one."""
        return cls.from_dict(_load(payload, STATUS_SCHEMA))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Status:
        streams = _get(data, "streams", dict, {})
        state = _get(data, "state", str)
        if state not in STATES:
            raise MessageError(f"state must be one of {', '.join(STATES)}, not {state!r}")
        return cls(
            process=_get(data, "process", str),
            sensor=_get(data, "sensor", str),
            host=_get(data, "host", str),
            pid=_get(data, "pid", int),
            time_ns=_get(data, "time_ns", int),
            uptime_s=_get(data, "uptime_s", float, 0.0),
            state=state,
            streams={str(n): StreamStatus.from_dict(s, str(n)) for n, s in streams.items()},
            info=_get(data, "info", dict, {}),
            replayed=_get(data, "replayed", bool, False),
        )


@dataclass(frozen=True)
class ControlRequest:
    """A command for a process (``microforce.control.v1``)."""

    command: str
    args: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> bytes:
        return _dump({"schema": CONTROL_SCHEMA, "command": self.command, "args": dict(self.args)})

    @classmethod
    def from_json(cls, payload: bytes | str) -> ControlRequest:
        data = _load(payload, CONTROL_SCHEMA)
        command = _get(data, "command", str)
        if not command:
            raise MessageError("command is empty")
        return cls(command=command, args=_get(data, "args", dict, {}))

    def arg(self, name: str, kind: type[_T], default: Any = ...) -> _T:
        """One argument of the command, checked for its type (`MessageError` otherwise)."""
        return _get(self.args, name, kind, default)


@dataclass(frozen=True)
class ControlReply:
    """A process's answer to a command (``microforce.control-reply.v1``)."""

    process: str
    sensor: str
    command: str
    ok: bool
    error: str | None = None
    result: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> bytes:
        return _dump(
            {
                "schema": CONTROL_REPLY_SCHEMA,
                "process": self.process,
                "sensor": self.sensor,
                "command": self.command,
                "ok": self.ok,
                "error": self.error,
                "result": dict(self.result),
            }
        )

    @classmethod
    def from_json(cls, payload: bytes | str) -> ControlReply:
        data = _load(payload, CONTROL_REPLY_SCHEMA)
        return cls(
            process=_get(data, "process", str),
            sensor=_get(data, "sensor", str),
            command=_get(data, "command", str),
            ok=_get(data, "ok", bool),
            error=_get(data, "error", str, None),
            result=_get(data, "result", dict, {}),
        )
