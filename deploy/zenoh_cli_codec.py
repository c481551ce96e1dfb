"""A zenoh-cli decoder for microforce payloads: ``zenoh subscribe ... --decoder microforce``.

zenoh-cli (PyPI ``zenoh-cli``) loads decoders from the entry-point group
``zenoh_cli.codecs.decoders``; each is called as ``decoder(key_expr, payload: bytes) -> str``
and its string is printed (by default as the whole line). microforce registers this one in
pyproject.toml::

    zenoh --mode client --connect tcp/ROUTER:7447 \\
        subscribe -k 'microforce/*/force' --decoder microforce

prints one line per frame, e.g.::

    microforce/s1/force seq=812 t0=2026-12-13T13:35:08.120000Z n=250 @25000 Hz \\
        force_n: mean=+1.002 mN min=+0.981 mN max=+1.020 mN  sigma_n: mean=+11.93 µN ...

Frame streams (adc, truth, deflection, force) are decoded with `bus.decode_frame`; status and
model payloads (JSON) are printed as one line of JSON. A payload that is neither raises, and
zenoh-cli logs the error and skips it.
"""

from __future__ import annotations

import datetime as dt
import json

import numpy as np

from microforce.bus import keys
from microforce.bus.errors import ConfigError
from microforce.bus.frame import decode_frame

UNITS = {"_n": "N", "_m": "m", "_v": "V", "_hz": "Hz", "_s": "s"}
PREFIXES = ((1e-9, "n"), (1e-6, "µ"), (1e-3, "m"), (1.0, ""), (1e3, "k"), (1e6, "M"))


def _unit(channel: str) -> str:
    for suffix, unit in UNITS.items():
        if channel.endswith(suffix):
            return unit
    return ""


def engineering(value: float, unit: str) -> str:
    """``0.001002, "N"`` -> ``+1.002 mN``: three or four significant digits, SI prefix."""
    if not unit or not np.isfinite(value) or value == 0:
        return f"{value:+.4g}{' ' + unit if unit else ''}"
    scale, prefix = PREFIXES[0]
    for candidate, name in PREFIXES:
        if abs(value) >= candidate:
            scale, prefix = candidate, name
    return f"{value / scale:+.4g} {prefix}{unit}"


def _time(t_ns: int) -> str:
    moment = dt.datetime.fromtimestamp(t_ns / 1e9, tz=dt.UTC)
    return moment.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def format_frame(key: str, payload: bytes) -> str:
    frame = decode_frame(payload)
    rate_hz = 1e9 / frame.period_ns
    parts = [f"{key} seq={frame.seq} t0={_time(frame.t0_ns)} n={frame.n_samples} @{rate_hz:g} Hz"]
    for name, values in frame.channels.items():
        unit = _unit(name)
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            parts.append(f"{name}: no finite sample")
            continue
        parts.append(
            f"{name}: mean={engineering(float(finite.mean()), unit)} "
            f"min={engineering(float(finite.min()), unit)} "
            f"max={engineering(float(finite.max()), unit)}"
        )
    return "  ".join(parts)


def decode(key: object, payload: bytes) -> str:
    """The zenoh-cli decoder: a readable line for any microforce payload."""
    text_key = str(key)
    try:
        kind = keys.parse_key(text_key).kind
    except ConfigError:
        kind = ""
    if kind in keys.STREAMS:
        return format_frame(text_key, payload)
    # status, model and control replies are JSON; print them on one line.
    return f"{text_key} {json.dumps(json.loads(payload), separators=(',', ':'))}"
