"""The Zenoh key space of microforce, declared once, each key with its quality of service.

No other module spells a key expression: they all call the functions here.

| key                                   | payload              | QoS                        |
|---------------------------------------|----------------------|----------------------------|
| microforce/<s>/adc                    | frame v_in_v, v_out_v| reliable, BLOCK, data_high |
| microforce/<s>/truth                  | frame deflection_m, force_n | reliable, BLOCK     |
| microforce/<s>/deflection             | frame deflection_m, sigma_m | reliable, BLOCK     |
| microforce/<s>/force                  | frame force_n, sigma_n      | reliable, BLOCK, data_high |
| microforce/<s>/status/<process>       | JSON status, ~1 Hz   | reliable, DROP (newest wins)|
| microforce/<s>/model                  | JSON (queryable)     |                            |
| microforce/<s>/control/<process>      | queryable: commands  |                            |
| microforce/_proc/<process>/<host>/<pid> | liveliness token   |                            |
| microforce/_shard/estimate/<n>/<i>/<host>/<pid> | liveliness token: shard i of n |              |
| a key of an inbox's subscription, `_wake` chunks | empty marked put | session-local, DROP   |
| @/*/router                            | the routers' admin space (get) | background priority |
| @/<zid>/peer                          | a linked peer's admin space (get) | background priority |
| microforce/_bench/<name>              | benchmark probes     | reliable, BLOCK, data_high |

A publisher on the live path of one sensor (acquire's adc, the estimator's force for one
sensor) is also express (`declare_stream_publisher(..., express=True)`): see there.

Sensor ids starting with '_' are reserved: ``microforce/_proc`` holds the liveliness tokens
(``_shard`` the estimator shards'),
``_wake`` the inboxes' local wake-ups, ``_bench`` the benchmarks' probes.
"""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

from microforce.bus.errors import ConfigError
from microforce.bus.frame import SENSOR_PATTERN

ROOT = "microforce"
PROCESS_SCOPE = "_proc"


@dataclass(frozen=True)
class Stream:
    """A frame stream: its key suffix, its channels and how it is published."""

    name: str
    channels: tuple[str, ...]
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    reliability: zenoh.Reliability


def _data_stream(name: str, *channels: str, priority: zenoh.Priority) -> Stream:
    # Loss on these paths matters: BLOCK slows the publisher instead of dropping silently.
    return Stream(
        name,
        channels,
        zenoh.CongestionControl.BLOCK,
        priority,
        zenoh.Reliability.RELIABLE,
    )


ADC = _data_stream("adc", "v_in_v", "v_out_v", priority=zenoh.Priority.DATA_HIGH)
TRUTH = _data_stream("truth", "deflection_m", "force_n", priority=zenoh.Priority.DATA)
DEFLECTION = _data_stream("deflection", "deflection_m", "sigma_m", priority=zenoh.Priority.DATA)
FORCE = _data_stream("force", "force_n", "sigma_n", priority=zenoh.Priority.DATA_HIGH)

STREAMS: dict[str, Stream] = {s.name: s for s in (ADC, TRUTH, DEFLECTION, FORCE)}

STATUS_CONGESTION = zenoh.CongestionControl.DROP
"""Status is a snapshot: on a congested network the next one replaces it."""
ROUTER_ADMIN = "@/*/router"


def peer_admin(zid: str) -> str:
    """``@/<zid>/peer``: one peer's admin space (`flush` asks a directly linked peer)."""
    return f"@/{zid}/peer"


ADMIN_PRIORITY = zenoh.Priority.BACKGROUND
"""A query to the routers' admin space leaves after everything queued at the data
priorities (`microforce.bus.session.flush` relies on it)."""
WAKE_CHUNK = "_wake"


def check_sensor(sensor: str) -> str:
    """Return `sensor` if it is a valid sensor id, else raise ConfigError."""
    if not SENSOR_PATTERN.fullmatch(sensor):
        raise ConfigError(
            f"invalid sensor id {sensor!r}: use 1-64 letters, digits, '-' or '_' "
            "(not starting with '_', which is reserved)"
        )
    return sensor


def _selector(sensor: str) -> str:
    """A sensor id or the wildcard '*' (every sensor)."""
    return sensor if sensor == "*" else check_sensor(sensor)


def stream_key(sensor: str, stream: Stream | str) -> str:
    """``microforce/<sensor>/<stream>``; sensor may be '*' to subscribe to every sensor."""
    name = stream if isinstance(stream, str) else stream.name
    if name not in STREAMS:
        raise ConfigError(f"unknown stream {name!r}; known: {', '.join(STREAMS)}")
    return f"{ROOT}/{_selector(sensor)}/{name}"


def status_key(sensor: str, process: str) -> str:
    """``microforce/<sensor>/status/<process>``; either part may be '*'."""
    return f"{ROOT}/{_selector(sensor)}/status/{process}"


def model_key(sensor: str) -> str:
    """``microforce/<sensor>/model``: the estimator's queryable for the model in use."""
    return f"{ROOT}/{_selector(sensor)}/model"


def control_key(sensor: str, process: str) -> str:
    """``microforce/<sensor>/control/<process>``: a process's command queryable."""
    return f"{ROOT}/{_selector(sensor)}/control/{process}"


def sensor_keys(sensor: str) -> str:
    """``microforce/<sensor>/**``: every key of one sensor (what `record --sensor` records)."""
    return f"{ROOT}/{_selector(sensor)}/**"


def liveliness_key(process: str, host: str, pid: int) -> str:
    """The liveliness token a running process holds."""
    return f"{ROOT}/{PROCESS_SCOPE}/{process}/{_token(host)}/{pid}"


LIVELINESS_ALL = f"{ROOT}/{PROCESS_SCOPE}/**"
SHARD_SCOPE = "_shard"


def shard_token(count: int, index: int, host: str, pid: int) -> str:
    """The liveliness token an estimator holds as shard `index` of `count` (--shard I/N)."""
    return f"{ROOT}/{SHARD_SCOPE}/estimate/{count}/{index}/{_token(host)}/{pid}"


def shard_tokens(count: int) -> str:
    """The liveliness tokens of every shard of `count` (what each shard watches)."""
    return f"{ROOT}/{SHARD_SCOPE}/estimate/{count}/**"


def shard_of_token(key: str) -> int | None:
    """The shard index a `shard_token` key names, or None if it is not one."""
    parts = key.split("/")
    if len(parts) != 7 or parts[:3] != [ROOT, SHARD_SCOPE, "estimate"]:
        return None
    try:
        return int(parts[4])
    except ValueError:
        return None


ALL_KEYS = f"{ROOT}/**"


@dataclass(frozen=True)
class KeyInfo:
    """What a microforce key names. `prefix` is what stands before ``microforce/`` (replay's
    --key-prefix), with its trailing '/'; kind is a stream name, 'status', 'model' or 'control'."""

    prefix: str
    sensor: str
    kind: str
    process: str | None


def parse_key(key: str) -> KeyInfo:
    """Split a microforce key (optionally behind a prefix); raise ConfigError otherwise."""
    parts = key.split("/")
    for start in range(len(parts) - 2):
        if parts[start] != ROOT:
            continue
        prefix = "/".join(parts[:start]) + ("/" if start else "")
        rest = parts[start + 1 :]
        sensor, kind = rest[0], rest[1]
        if kind in STREAMS and len(rest) == 2:
            return KeyInfo(prefix, sensor, kind, None)
        if kind in ("status", "control") and len(rest) == 3:
            return KeyInfo(prefix, sensor, kind, rest[2])
        if kind == "model" and len(rest) == 2:
            return KeyInfo(prefix, sensor, kind, None)
    raise ConfigError(f"not a microforce key: {key!r}")


def wake_key(key_expr: str) -> str:
    """A concrete key inside `key_expr`, its wildcard chunks replaced by the reserved
    ``_wake`` chunk, for an inbox's local wake-ups (put with `put_wake`)."""
    chunks = [
        WAKE_CHUNK if c in ("*", "**") else c.replace("$*", "") or WAKE_CHUNK
        for c in key_expr.split("/")
    ]
    key = "/".join(chunks)
    if not zenoh.KeyExpr(key_expr).intersects(zenoh.KeyExpr(key)):
        raise ConfigError(f"no concrete key found inside {key_expr!r}")
    return key


def put_wake(session: zenoh.Session, key: str, mark: bytes) -> None:
    """An empty put marked by `mark` that never leaves this session."""
    session.put(
        key,
        b"",
        attachment=mark,
        allowed_destination=zenoh.Locality.SESSION_LOCAL,
        congestion_control=zenoh.CongestionControl.DROP,
    )


def put_status(session: zenoh.Session, key: str, payload: bytes) -> None:
    """Put one status message (``microforce.status.v1``) with status's QoS."""
    from microforce.bus.messages import STATUS_SCHEMA

    session.put(
        key,
        payload,
        encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(STATUS_SCHEMA),
        congestion_control=STATUS_CONGESTION,
    )


def declare_status_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher of status messages on `key` (replay republishes recorded status)."""
    from microforce.bus.messages import STATUS_SCHEMA

    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(STATUS_SCHEMA),
        congestion_control=STATUS_CONGESTION,
    )


def declare_frame_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher of frames on a key outside the stream names (replay of a foreign key),
    with the data streams' QoS."""
    from microforce.bus.frame import ENCODING

    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(ENCODING),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def bench_key(name: str) -> str:
    """``microforce/_bench/<name>``: a benchmark's probe stream."""
    return f"{ROOT}/_bench/{name}"


def declare_bench_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A benchmark probe with the adc stream's QoS (what a probe stands in for)."""
    return session.declare_publisher(
        key,
        congestion_control=ADC.congestion_control,
        priority=ADC.priority,
        reliability=ADC.reliability,
    )


def _token(text: str) -> str:
    """A host name made safe as one key chunk."""
    safe = "".join(c if c.isalnum() or c in "-_." else "-" for c in text)
    return safe or "unknown"


def declare_stream_publisher(
    session: zenoh.Session,
    sensor: str,
    stream: Stream,
    *,
    key_prefix: str = "",
    express: bool = False,
) -> zenoh.Publisher:
    """A publisher for one stream of one sensor, with the stream's QoS and encoding.

    `express`: each put is sent at once, never held back to be batched with what follows.
    On a loaded machine Zenoh batches when its sending thread runs late: the direct
    topology's force p99 was 11-15 ms with acquire's adc and the estimator's force express,
    19-26 ms without (docs/latency.md). But a publisher of many streams loses throughput
    (`bench recorder`, 400 streams: 2.0 M samples/s express, 3.5 M batched), so only the
    live path of one sensor asks for it."""
    from microforce.bus.frame import ENCODING

    return session.declare_publisher(
        key_prefix + stream_key(sensor, stream),
        encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(ENCODING),
        congestion_control=stream.congestion_control,
        priority=stream.priority,
        reliability=stream.reliability,
        express=express,
    )
