"""`microforce identify FILE.mcap -o MODEL.toml`: the cantilever's G from a recorded step or PRBS.

Reads one sensor's adc stream, forms the measured deflection y = (v_out_v − offset) /
volts_per_m (the offset is fitted) against the actuator voltage u = v_in_v, fits G by ARMAX
(default, the paper's method) or ARX with the paper's structure by default (na = 4, nb = 3,
nk = 1: numerator degree 3 over degree 4, a zero at z = 0), reports the fit and writes a model
file the estimator loads. See docs/calibration.md.

By default (``--gauge-lowpass auto``) a base model with a gauge low-pass has it taken as
known (``known``): the cantilever alone is identified (the input is prefiltered by the
low-pass, which commutes with G) and lowpass_hz is kept, so the estimator estimates δ itself
rather than its low-passed reading (24.5 µN RMS error during the ringing after the paper's
step, against 670 µN with ``include``; docs/calibration.md). ``include`` identifies V →
*measured* deflection, so G contains the chain's low-pass and the model is written with
gauge.lowpass_hz = 0, as the paper's was; ``auto`` does that when the base model has no
low-pass.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, ModelError, OutputError, RecordingError
from microforce.bus.model import Model, load_model
from microforce.bus.process import one_blas_thread, run_main
from microforce.estimate.noise import input_moves
from microforce.estimate.sysid import (
    METHODS,
    Fit,
    Orders,
    SessionArrays,
    add_window_arguments,
    check_window,
    identify,
    prefilter_lowpass,
    read_session,
    to_model,
)

log = logging.getLogger("microforce")
# The window of samples read and fitted: the recording itself is read chunk by chunk, so
# memory depends on the window only (the ARMAX fit holds ~0.4 KB per sample: 10 s peaks at
# ~290 MB, 20 s at ~390 MB), never on the recording's length.
DEFAULT_WINDOW_SECS = 10.0
MAX_WINDOW_SECS = 20.0
LOWPASS_CHOICES = ("auto", "include", "known")


@dataclass(frozen=True)
class IdentifyConfig:
    recording: Path
    output: Path | None = None
    sensor: str | None = None
    base_model: Path | None = None
    method: str = "armax"
    orders: Orders = field(default_factory=Orders)
    gauge_lowpass: str = "auto"
    start_s: float = 0.0
    duration_s: float | None = None
    max_iterations: int = 50
    alpha: float = 0.01
    as_json: bool = False

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"--method must be one of {', '.join(METHODS)}")
        if self.gauge_lowpass not in LOWPASS_CHOICES:
            raise ConfigError(f"--gauge-lowpass must be one of {', '.join(LOWPASS_CHOICES)}")
        check_window(self.start_s, self.duration_s, max_secs=MAX_WINDOW_SECS)
        if not 1 <= self.max_iterations <= 1000:
            raise ConfigError("--max-iterations must be 1..1000")


def parse_args(argv: list[str] | None) -> IdentifyConfig:
    parser = parser_for("identify", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("recording", type=Path, metavar="FILE.mcap")
    parser.add_argument(
        "-o", "--output", type=Path, default=None, metavar="MODEL.toml", help="model file to write"
    )
    parser.add_argument("--sensor", default=None, help="sensor id (default: the only one)")
    parser.add_argument(
        "--base-model",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="volts_per_m, k1, k2, noise and force tuning come from here (default: the paper's)",
    )
    parser.add_argument("--method", choices=METHODS, default="armax", help="default armax")
    parser.add_argument(
        "--order",
        type=int,
        default=4,
        help="model order N: na = N, nb = N-1, nk = 1, nc = N (default 4, the paper's)",
    )
    parser.add_argument("--na", type=int, default=None, help="poles (default: --order)")
    parser.add_argument("--nb", type=int, default=None, help="numerator terms (default N-1)")
    parser.add_argument("--nk", type=int, default=None, help="input delay, samples (default 1)")
    parser.add_argument("--nc", type=int, default=None, help="noise polynomial (default na)")
    parser.add_argument(
        "--gauge-lowpass",
        choices=LOWPASS_CHOICES,
        default="auto",
        help="known: the base model's low-pass is known, G is the cantilever alone; "
        "include: G contains the chain's low-pass (model lowpass_hz = 0); auto (default): "
        "known if the base model has a low-pass, else include",
    )
    add_window_arguments(parser, default_secs=DEFAULT_WINDOW_SECS, max_secs=MAX_WINDOW_SECS)
    parser.add_argument("--max-iterations", type=int, default=50, help="Gauss-Newton limit")
    parser.add_argument(
        "--alpha", type=float, default=0.01, help="significance of the whiteness test"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    na = args.na if args.na is not None else args.order
    orders = Orders(
        na=na,
        nb=args.nb if args.nb is not None else max(1, args.order - 1),
        nk=args.nk if args.nk is not None else 1,
        nc=args.nc if args.nc is not None else na,
    )
    if not 0 < args.alpha < 1:
        raise ConfigError("--alpha must be between 0 and 1")
    return IdentifyConfig(
        recording=args.recording,
        output=args.output,
        sensor=args.sensor,
        base_model=args.base_model,
        method=args.method,
        orders=orders,
        gauge_lowpass=args.gauge_lowpass,
        start_s=args.start,
        duration_s=args.duration,
        max_iterations=args.max_iterations,
        alpha=args.alpha,
        as_json=args.json,
    )


def check_unclipped(session: SessionArrays, path: Path) -> None:
    if session.clipped_frames:
        raise RecordingError(
            f"{path}: {session.clipped_frames} adc frames are clipped (a sample on an ADC "
            "rail); the values there are not the signal: lower the input or widen the range"
        )


@dataclass(frozen=True, eq=False)
class Identification:
    """The outcome of `identify`: the fit, the model built from it and its context."""

    fit: Fit
    model: Model
    session: SessionArrays
    gauge_lowpass: str
    alpha: float

    def to_dict(self) -> dict[str, Any]:
        fit = self.fit
        resonance = fit.resonance()
        num, den = fit.transfer_function()
        whiteness = fit.whiteness(alpha=self.alpha)
        return {
            "sensor": self.session.sensor,
            "method": fit.method,
            "orders": {
                "na": fit.orders.na,
                "nb": fit.orders.nb,
                "nk": fit.orders.nk,
                "nc": fit.orders.nc,
            },
            "gauge_lowpass": self.gauge_lowpass,
            "model_lowpass_hz": self.model.lowpass_hz,
            "n_samples": fit.n_samples,
            "period_s": fit.period_s,
            "fit_percent": fit.fit_percent,
            "resonance_hz": resonance.frequency_hz if resonance else None,
            "damping_ratio": resonance.damping_ratio if resonance else None,
            "static_gain_m_per_v": fit.static_gain,
            "offset_v": self.model.offset_v,
            "poles": [[float(p.real), float(p.imag)] for p in fit.poles()],
            "pole_magnitudes": [float(abs(p)) for p in fit.poles()],
            "zeros": [[float(z.real), float(z.imag)] for z in fit.zeros()],
            "numerator_m_per_v": [float(x) for x in num],
            "denominator": [float(x) for x in den],
            "noise_polynomial": [float(x) for x in fit.c],
            "residual_var_m2": fit.residual_var,
            "residual_whiteness": whiteness.to_dict(self.alpha),
            "iterations": fit.iterations,
            "converged": fit.converged,
            "stable": fit.stable,
        }


def run_identification(config: IdentifyConfig) -> Identification:
    """Read, fit and build the model (no output written)."""
    base = load_model(config.base_model)
    session = read_session(
        config.recording,
        config.sensor,
        start_s=config.start_s,
        duration_s=config.duration_s or DEFAULT_WINDOW_SECS,
    )

    check_unclipped(session, config.recording)
    if abs(session.period_s - base.period_s) > 1e-9 * base.period_s:
        log.info(
            "the recording samples at %.6g s, the base model at %.6g s: using the recording's",
            session.period_s,
            base.period_s,
        )
    u = session.v_in_v
    if not input_moves(u):
        raise ConfigError(
            f"{config.recording}: the input never moves beyond its noise: record a voltage "
            "step (e.g. --voltage step:15@0.05) or a PRBS to identify from"
        )
    y = session.v_out_v / base.volts_per_m
    lowpass_hz = 0.0
    treatment = config.gauge_lowpass
    if treatment == "auto":
        treatment = "known" if base.lowpass_hz > 0 else "include"
    if treatment == "known":
        if base.lowpass_hz == 0:
            raise ConfigError("--gauge-lowpass known: the base model has no low-pass (0 Hz)")
        lowpass_hz = base.lowpass_hz
        pole = math.exp(-2 * math.pi * lowpass_hz * session.period_s)
        u = prefilter_lowpass(u, pole)
    fit = identify(
        u,
        y,
        config.orders,
        period_s=session.period_s,
        method=config.method,
        max_iterations=config.max_iterations,
    )
    if not fit.stable:
        raise ModelError(
            f"the identified model is unstable (pole magnitudes "
            f"{', '.join(f'{abs(p):.4f}' for p in fit.poles())}): try another order or a "
            "longer recording"
        )
    log.info(
        "identified from %.6g s of sensor %s from %g s (the window: --start, --duration, at "
        "most %g s)",
        session.n_samples * session.period_s,
        session.sensor,
        config.start_s,
        MAX_WINDOW_SECS,
    )
    o = config.orders
    what = (
        "V -> measured deflection, including the gauge chain's low-pass (lowpass_hz = 0)"
        if treatment == "include"
        else f"V -> deflection, the gauge chain's {lowpass_hz:g} Hz low-pass taken as known"
    )
    description = (
        f"identified by {fit.method.upper()} (na={o.na} nb={o.nb} nk={o.nk} nc={fit.orders.nc}) "
        f"from {config.recording.name}, sensor {session.sensor}, {fit.n_samples} samples, fit "
        f"{fit.fit_percent:.2f} %; G is {what}; other fields from {base.name}"
    )
    model = to_model(fit, base, lowpass_hz=lowpass_hz, description=description)
    return Identification(fit, model, session, treatment, config.alpha)


def _summary(result: Identification, output: Path | None) -> str:
    data = result.to_dict()
    white = data["residual_whiteness"]
    lines = [
        f"{data['method'].upper()} na={data['orders']['na']} nb={data['orders']['nb']} "
        f"nk={data['orders']['nk']} nc={data['orders']['nc']} on {data['n_samples']} samples "
        f"of sensor {data['sensor']} ({data['iterations']} iterations, "
        f"{'converged' if data['converged'] else 'NOT converged'})",
        f"fit                 {data['fit_percent']:.2f} %",
        f"static gain         {data['static_gain_m_per_v']:.6g} m/V",
    ]
    if data["resonance_hz"] is not None:
        lines.append(f"resonance           {data['resonance_hz']:.2f} Hz")
        lines.append(f"damping ratio       {data['damping_ratio']:.5f}")
    else:
        lines.append("resonance           none (every pole is real)")
    lines.append(
        "poles               "
        + ", ".join(f"{complex(re, im):.5f}".strip("()") for re, im in data["poles"])
    )
    lines.append(
        f"residuals           var {data['residual_var_m2']:.4g} m², max |ρ| "
        f"{white['max_abs_autocorrelation']:.4f} (bound {white['bound']:.4f}), Ljung-Box p "
        f"{white['ljung_box_p']:.3g}: {'white' if white['white'] else 'NOT white'}"
    )
    lines.append(f"offset              {data['offset_v']:.6g} V")
    if output is not None:
        lines.append(f"model written to    {output}")
    return "\n".join(lines)


def run(config: IdentifyConfig) -> int:
    from microforce.bus.progress import busy

    # One BLAS thread: the fit's QR factors blocks of 1024 rows, which OpenBLAS's threads
    # only slow on a busy machine.
    with busy("identify"), one_blas_thread():
        result = run_identification(config)
    if config.output is not None:
        try:
            result.model.save(config.output)
        except OSError as error:
            raise OutputError(f"cannot write {config.output}: {error.strerror}") from error
    if config.as_json:
        data = result.to_dict()
        data["model_file"] = str(config.output) if config.output is not None else None
        print(json.dumps(data, allow_nan=False))
    else:
        print(_summary(result, config.output))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("identify", lambda: run(parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover - `python -m microforce.estimate.identify`
    raise SystemExit(main())
