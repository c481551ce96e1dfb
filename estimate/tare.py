"""`microforce tare`: zero the force offset, live (a query to the estimator) or offline.

Live::

    microforce tare --sensor s1 --samples 2500 [--model M.toml]

sends ``{"command": "tare", "samples": N}`` to the estimator's control queryable
(``microforce/<s>/control/estimate``); the estimator averages its force estimate over the next
N samples, takes that as the new offset, reports it in its status (so a recorder records it)
and replies ``{"ok": true, "offset_n": ..., "samples": N}``. With ``--model`` the offset is
also stored in that model file (force.offset_n).

Offline::

    microforce tare FILE.mcap --model M.toml --samples 2500 [--start SECS]

runs the estimator's offline filter (force mode) over the recording with M.toml, averages
the estimated force over N samples from --start, and stores the offset in M.toml.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.control import ask
from microforce.bus.errors import ConfigError, MessageError, OutputError
from microforce.bus.messages import ControlRequest
from microforce.bus.model import Model, load_model
from microforce.bus.process import Stopper, run_main
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    open_session,
    zenoh_options_from_args,
)

log = logging.getLogger("microforce")
DEFAULT_SAMPLES = 2500
CONTROL_PROCESS = "estimate"


def send_command(
    session: zenoh.Session,
    sensor: str,
    command: str,
    *,
    timeout_secs: float,
    process: str = CONTROL_PROCESS,
    **args: Any,
) -> dict[str, Any]:
    """Send one command to a process's control key on an open session; its result.
    `NoAnswerError` if nobody answered, `CommandRefusedError` if it was refused."""
    (reply, *_others) = ask(
        session,
        sensor=sensor,
        process=process,
        request=ControlRequest(command, args),
        timeout_secs=timeout_secs,
    )
    return dict(reply.result)


def control_query(
    options: ZenohOptions,
    sensor: str,
    command: str,
    *,
    timeout_secs: float,
    process: str = CONTROL_PROCESS,
    **args: Any,
) -> dict[str, Any]:
    """Open a session, send one command (`send_command`) and return its result."""
    stopper = Stopper().install()
    try:
        with open_session(options) as session, stopper.waiting():
            return send_command(
                session, sensor, command, timeout_secs=timeout_secs, process=process, **args
            )
    finally:
        stopper.restore()


@dataclass(frozen=True)
class TareConfig:
    recording: Path | None = None
    model: Path | None = None
    sensor: str | None = None  # live: default s1; offline: default the recording's only one
    samples: int = DEFAULT_SAMPLES
    start_s: float = 0.0
    timeout_secs: float | None = None
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    as_json: bool = False

    def __post_init__(self) -> None:
        if self.sensor is not None:
            keys.check_sensor(self.sensor)
        if not 1 <= self.samples <= 100_000_000:
            raise ConfigError(f"--samples must be 1..1e8, got {self.samples}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise ConfigError("--start must be a non-negative number of seconds")
        if self.timeout_secs is not None and not (
            math.isfinite(self.timeout_secs) and self.timeout_secs > 0
        ):
            raise ConfigError("--timeout must be a positive number of seconds")
        if self.recording is not None and self.model is None:
            raise ConfigError("offline tare needs --model MODEL.toml (the model to filter with)")


def parse_args(argv: list[str] | None) -> TareConfig:
    parser = parser_for("tare", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument(
        "recording",
        type=Path,
        nargs="?",
        default=None,
        metavar="FILE.mcap",
        help="tare offline from this recording (default: ask the live estimator)",
    )
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="store force.offset_n in this model file (offline: also the model to filter with)",
    )
    parser.add_argument("--sensor", default=None, help="sensor id (default s1; offline: the only)")
    parser.add_argument(
        "--samples",
        type=int,
        default=DEFAULT_SAMPLES,
        help=f"average over N samples (default {DEFAULT_SAMPLES} = 0.1 s at 25 kHz)",
    )
    parser.add_argument("--start", type=float, default=0.0, metavar="SECS", help="offline start")
    parser.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="SECS",
        help="live: how long to wait for the reply (default 10 s + the averaging time)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    return TareConfig(
        recording=args.recording,
        model=args.model,
        sensor=args.sensor,
        samples=args.samples,
        start_s=args.start,
        timeout_secs=args.timeout,
        zenoh=zenoh_options_from_args(args),
        as_json=args.json,
    )


def store_offset(path: Path, offset_n: float) -> Model:
    """Write force.offset_n into a model file (the rest unchanged)."""
    model = load_model(path).with_values(offset_n=float(offset_n))
    try:
        model.save(path)
    except OSError as error:
        raise OutputError(f"cannot write {path}: {error.strerror}") from error
    return model


def offline_offset(
    model: Model, v_in_v: np.ndarray, v_out_v: np.ndarray, *, first: int, samples: int
) -> dict[str, float]:
    """The force offset: the mean estimated force over samples first..first+samples."""
    from microforce.estimate.offline import estimate_arrays

    if first + samples > v_in_v.size:
        raise ConfigError(
            f"the recording has {v_in_v.size} samples; cannot average {samples} from {first}"
        )
    out = estimate_arrays(model, v_in_v, v_out_v, mode="force")
    force = np.asarray(out["force_n"], dtype=np.float64)[first : first + samples]
    # force_n already has the model's offset removed: the new offset adds what is left.
    return {
        "offset_n": float(model.offset_n + np.mean(force)),
        "residual_mean_n": float(np.mean(force)),
        "std_n": float(np.std(force)),
    }


def run(config: TareConfig) -> int:
    if config.recording is not None:
        from microforce.estimate.sysid import read_session

        assert config.model is not None  # checked in TareConfig
        model = load_model(config.model)
        session = read_session(config.recording, config.sensor)
        if session.clipped_frames:
            raise ConfigError(f"{config.recording}: {session.clipped_frames} adc frames clipped")
        first = round(config.start_s / session.period_s)
        found = offline_offset(
            model, session.v_in_v, session.v_out_v, first=first, samples=config.samples
        )
        store_offset(config.model, found["offset_n"])
        result: dict[str, Any] = {
            "source": str(config.recording),
            "sensor": session.sensor,
            "samples": config.samples,
            "previous_offset_n": model.offset_n,
            **found,
            "model_file": str(config.model),
        }
    else:
        timeout = config.timeout_secs
        if timeout is None:
            timeout = 10.0 + config.samples * 4e-5 * 2
        sensor = config.sensor or "s1"
        reply = control_query(
            config.zenoh, sensor, "tare", timeout_secs=timeout, samples=config.samples
        )
        if "offset_n" not in reply or not isinstance(reply["offset_n"], int | float):
            raise MessageError(f"the estimator's tare reply has no offset_n: {reply}")
        result = {"source": "live", "sensor": sensor, **reply}
        if config.model is not None:
            store_offset(config.model, float(reply["offset_n"]))
            result["model_file"] = str(config.model)
    if config.as_json:
        print(json.dumps(result, allow_nan=False))
    else:
        line = f"sensor {result['sensor']}: force offset {result['offset_n'] * 1e6:.3f} µN"
        line += f" over {result.get('samples', config.samples)} samples"
        if "model_file" in result:
            line += f", stored in {result['model_file']}"
        print(line)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("tare", lambda: run(parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover - `python -m microforce.estimate.tare`
    raise SystemExit(main())
