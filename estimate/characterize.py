"""`microforce characterize FILE.mcap`: the measurement and generator noise of a no-input recording.

Prints the statistics of the measurement noise (on δ, in metres) and of the voltage
generator's noise (on V): mean, variance, normality, whiteness and spectrum, with the flags
``non_gaussian`` and ``coloured`` (estimate/noise.py says how they are decided).
``--update MODEL.toml`` writes noise.measurement_var_m2 and noise.input_var_v2 into a model
file: the estimator's R and Q (Q = B Bᵀ σ²_V). ``--live`` asks the running estimator to
re-characterise from its next ``--samples`` samples instead (a query on
``microforce/<s>/control/estimate``, payload ``{"command": "characterize", "samples": N}``),
and with ``--every SECS`` keeps asking, periodically, until stopped (or ``--count`` times):
the paper's periodic re-characterisation. See docs/calibration.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, MessageError, OutputError
from microforce.bus.model import Model, load_model
from microforce.bus.process import Stopper, run_main
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    open_session,
    zenoh_options_from_args,
)
from microforce.estimate.noise import NoiseReport, characterize_arrays
from microforce.estimate.sysid import add_window_arguments, check_window, read_session
from microforce.estimate.tare import send_command

# The window of samples read and characterised: the recording itself is read chunk by chunk,
# so memory depends on the window only (a few arrays of it: 60 s is ~1.5 M samples), never on
# the recording's length.
DEFAULT_WINDOW_SECS = 60.0
MAX_WINDOW_SECS = 60.0

DEFAULT_LIVE_SAMPLES = 25_000


@dataclass(frozen=True)
class CharacterizeConfig:
    recording: Path | None = None
    live: bool = False
    sensor: str | None = None
    model: Path | None = None
    update: Path | None = None
    start_s: float = 0.0
    duration_s: float | None = None
    alpha: float = 0.001
    lags: int = 25
    samples: int = DEFAULT_LIVE_SAMPLES
    timeout_secs: float | None = None
    every_secs: float | None = None
    count: int | None = None
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    as_json: bool = False

    def __post_init__(self) -> None:
        if self.recording is None and not self.live:
            raise ConfigError("give a recording FILE.mcap, or --live to ask the estimator")
        if self.recording is not None and self.live:
            raise ConfigError("give either a recording or --live, not both")
        if not 0 < self.alpha < 1:
            raise ConfigError("--alpha must be between 0 and 1")
        if not 1 <= self.lags <= 1000:
            raise ConfigError("--lags must be 1..1000")
        check_window(self.start_s, self.duration_s, max_secs=MAX_WINDOW_SECS)
        if not 1000 <= self.samples <= 100_000_000:
            raise ConfigError("--samples must be 1000..1e8")
        if (self.every_secs is not None or self.count is not None) and not self.live:
            raise ConfigError("--every and --count need --live")
        if self.every_secs is not None and not (
            math.isfinite(self.every_secs) and self.every_secs > 0
        ):
            raise ConfigError("--every must be a positive number of seconds")
        if self.count is not None and self.count < 1:
            raise ConfigError("--count must be at least 1")


def parse_args(argv: list[str] | None) -> CharacterizeConfig:
    parser = parser_for("characterize", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("recording", type=Path, nargs="?", default=None, metavar="FILE.mcap")
    parser.add_argument(
        "--live", action="store_true", help="ask the running estimator instead of a recording"
    )
    parser.add_argument("--sensor", default=None, help="sensor id (default: the only one / s1)")
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="volts_per_m comes from here (default: --update's file, else the paper's)",
    )
    parser.add_argument(
        "--update",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="write the variances into this model file's [noise]",
    )
    add_window_arguments(parser, default_secs=DEFAULT_WINDOW_SECS, max_secs=MAX_WINDOW_SECS)
    parser.add_argument("--alpha", type=float, default=0.001, help="significance of the tests")
    parser.add_argument("--lags", type=int, default=25, help="autocorrelation lags tested")
    parser.add_argument(
        "--samples",
        type=int,
        default=DEFAULT_LIVE_SAMPLES,
        help=f"--live: samples to characterise from (default {DEFAULT_LIVE_SAMPLES})",
    )
    parser.add_argument("--timeout", type=float, default=None, metavar="SECS", help="--live wait")
    parser.add_argument(
        "--every",
        type=float,
        default=None,
        metavar="SECS",
        help="--live: re-characterise every SECS seconds until stopped (one line each)",
    )
    parser.add_argument(
        "--count",
        type=int,
        default=None,
        help="--live: stop after this many (default 1, or until stopped with --every)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    return CharacterizeConfig(
        recording=args.recording,
        live=args.live,
        sensor=args.sensor,
        model=args.model,
        update=args.update,
        start_s=args.start,
        duration_s=args.duration,
        alpha=args.alpha,
        lags=args.lags,
        samples=args.samples,
        timeout_secs=args.timeout,
        every_secs=args.every,
        count=args.count,
        zenoh=zenoh_options_from_args(args),
        as_json=args.json,
    )


def update_model(path: Path, measurement_var_m2: float, input_var_v2: float) -> Model:
    """Write the two variances into a model file (the rest unchanged)."""
    model = load_model(path).with_values(
        measurement_var_m2=float(measurement_var_m2), input_var_v2=float(input_var_v2)
    )
    try:
        model.save(path)
    except OSError as error:
        raise OutputError(f"cannot write {path}: {error.strerror}") from error
    return model


def characterize_recording(config: CharacterizeConfig) -> tuple[NoiseReport, str]:
    assert config.recording is not None
    model = load_model(config.model or config.update)
    session = read_session(
        config.recording,
        config.sensor,
        start_s=config.start_s,
        duration_s=config.duration_s or DEFAULT_WINDOW_SECS,
    )
    if session.clipped_frames:
        raise ConfigError(f"{config.recording}: {session.clipped_frames} adc frames clipped")
    report = characterize_arrays(
        session.v_in_v,
        session.v_out_v,
        volts_per_m=model.volts_per_m,
        period_s=session.period_s,
        alpha=config.alpha,
        lags=config.lags,
    )
    return report, session.sensor


def _line(name: str, noise: dict[str, Any], unit: str) -> list[str]:
    white = noise["whiteness"]
    return [
        f"{name}: mean {noise[f'mean_{unit}']:.4g}, variance {noise[f'var_{unit}2']:.4g}, "
        f"σ {noise[f'std_{unit}']:.4g} ({noise['n_samples']} samples)",
        f"  normality: skewness {noise['skewness']:.3f}, excess kurtosis "
        f"{noise['excess_kurtosis']:.3f}, K² p {noise['normality']['p']:.3g}"
        f" -> {'NON-GAUSSIAN' if noise['non_gaussian'] else 'gaussian'}",
        f"  whiteness: max |ρ| {white['max_abs_autocorrelation']:.4f} (bound "
        f"{white['bound']:.4f}), Ljung-Box p {white['ljung_box_p']:.3g}"
        f" -> {'COLOURED' if noise['coloured'] else 'white'}",
        f"  spectrum: flatness {noise['spectrum']['flatness']:.3f}, low/high band "
        f"{noise['spectrum']['low_to_high_ratio']:.3f}"
        + ("  (below the ADC's resolution!)" if noise["resolution_limited"] else ""),
    ]


def live_result(config: CharacterizeConfig, sensor: str, reply: dict[str, Any]) -> dict[str, Any]:
    """Check one live reply, store it if asked, and return what to print."""
    if not isinstance(reply.get("measurement_noise_var_m2"), int | float):
        raise MessageError(f"the estimator's reply has no measurement_noise_var_m2: {reply}")
    result: dict[str, Any] = {"source": "live", "sensor": sensor, **reply}
    if config.update is not None:
        current = load_model(config.update)
        update_model(
            config.update,
            float(reply["measurement_noise_var_m2"]),
            float(reply.get("input_noise_var_v2", current.input_var_v2)),
        )
        result["model_file"] = str(config.update)
    return result


def run_live(config: CharacterizeConfig) -> int:
    """Ask the estimator once, or every --every seconds until stopped or --count replies."""
    sensor = config.sensor or "s1"
    timeout = config.timeout_secs or 10.0 + config.samples * 4e-5 * 2
    count = config.count if config.count is not None else (None if config.every_secs else 1)
    stopper = Stopper().install()
    done = 0
    try:
        with open_session(config.zenoh) as session:
            while count is None or done < count:
                with stopper.waiting():
                    reply = send_command(
                        session,
                        sensor,
                        "characterize",
                        timeout_secs=timeout,
                        samples=config.samples,
                    )
                result = live_result(config, sensor, reply)
                done += 1
                if config.as_json:
                    print(json.dumps(result, allow_nan=False), flush=True)
                else:
                    print(
                        f"sensor {sensor} (live): measurement noise variance "
                        f"{result['measurement_noise_var_m2']:.4g} m²"
                        + (f", stored in {config.update}" if config.update else ""),
                        flush=True,
                    )
                if (count is None or done < count) and not stopper.sleep(config.every_secs or 0):
                    break
    finally:
        stopper.restore()
    return 0


def run(config: CharacterizeConfig) -> int:
    if config.live:
        return run_live(config)
    from microforce.bus.progress import busy

    with busy("characterize"):
        report, sensor = characterize_recording(config)
    data = report.to_dict()
    result = {"source": str(config.recording), "sensor": sensor, **data}
    if config.update is not None:
        update_model(config.update, report.measurement_var_m2, report.input_var_v2)
        result["model_file"] = str(config.update)
    if config.as_json:
        print(json.dumps(result, allow_nan=False))
        return 0
    lines = [f"sensor {sensor}: noise of {config.recording}"]
    lines += _line("measurement noise (m, on δ)", data["measurement"], "m")
    lines += _line("generator noise (V, on V)", data["input"], "v")
    if config.update is not None:
        lines.append(f"R and Q written to {config.update}")
    print("\n".join(lines))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("characterize", lambda: run(parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover - `python -m microforce.estimate.characterize`
    raise SystemExit(main())
