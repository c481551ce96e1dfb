"""`microforce report FILE.mcap -o DIR`: the paper's figures and table for one session.

Re-estimates the recording offline with the estimator's own filter
(`estimate.offline.estimate_arrays`: the paper's filter, ``deflection`` mode, and the
``force`` mode), then writes into DIR:

- ``step_response.png``, ``step_dynamic.png``, ``step_static.png``: measured, estimated and
  true deflection over the whole session, the 25 ms after the step, and 20 ms of the static
  window;
- ``noise_time.png``, ``noise_histogram.png``, ``noise_spectrum.png``: the measurement noise
  over the static window (measured − true deflection, or minus its mean without truth) and
  the estimator's error: time series, histogram against the Gaussian of the same variance,
  Welch spectrum;
- ``tradeoff.png``: static noise against transient error (force units) for the Kalman
  estimator and 2nd-order Butterworth low-pass filters of the raw deflection at several
  cut-offs;
- ``index.html`` (the table, and every figure with its caption) and ``report.json`` (the same
  numbers).

Every figure is a 150 dpi PNG and an SVG of the same name (`visualize.report_figures`), its
times counted from the input step. The numbers are computed apart from their rendering
(`visualize.report_data`); how each is computed is in docs/calibration.md and in
`compute`'s docstring. The report covers one window of the session, ``--start`` (default 0,
seconds from its first adc sample) for ``--duration`` (default `DEFAULT_WINDOW_SECS` or the
rest, at most `MAX_WINDOW_SECS`): the offline estimates and the spectra need the whole window
at once, so it is read chunk by chunk and only the window is kept (reading stops past it):
memory and time depend on the window, never on the recording's length.
"""

from __future__ import annotations

import contextlib
import html
import json
import math
import os
import pickle
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, OutputError
from microforce.bus.model import Model, load_model, paper_model
from microforce.bus.process import one_blas_thread, run_main
from microforce.visualize.report_data import (
    DEFAULT_CUTOFFS_HZ,
    FloatArray,
    ReportData,
    Series,
    complete,
    compute,
    measure,
    table_rows,
)
from microforce.visualize.report_figures import CAPTIONS, FIGURES, render, render_while

# The window reported on: a 20 s window at 25 kHz peaks near 340 MB, 60 s near 500 MB; a
# paper-style step session is seconds long.
DEFAULT_WINDOW_SECS = 20.0
MAX_WINDOW_SECS = 60.0

__all__ = ["FIGURES", "ReportData", "Series", "compute", "render", "table_rows", "write_html"]


@dataclass(frozen=True)
class ReportConfig:
    recording: Path
    output_dir: Path
    sensor: str | None = None
    model: Path | None = None
    step_at_s: float | None = None
    static_window_s: tuple[float, float] | None = None
    cutoffs_hz: tuple[float, ...] = DEFAULT_CUTOFFS_HZ
    start_s: float = 0.0
    duration_s: float | None = None
    as_json: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise ConfigError("--start must be a non-negative number of seconds")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and 0 < self.duration_s <= MAX_WINDOW_SECS
        ):
            raise ConfigError(
                f"--duration must be a positive number of seconds, at most {MAX_WINDOW_SECS:g} "
                "(the report's memory grows with its window); pick the window with --start"
            )
        if self.step_at_s is not None and not (
            math.isfinite(self.step_at_s) and self.step_at_s >= 0
        ):
            raise ConfigError("--step-at must be a non-negative number of seconds")
        if self.static_window_s is not None:
            start, end = self.static_window_s
            if not (math.isfinite(start) and math.isfinite(end) and 0 <= start < end):
                raise ConfigError("--static must be START:END seconds with START < END")
        if not self.cutoffs_hz or not all(c > 0 and math.isfinite(c) for c in self.cutoffs_hz):
            raise ConfigError("--cutoffs must be positive frequencies in Hz, e.g. 100,300,1000")


def _window(text: str) -> tuple[float, float]:
    try:
        start, end = (float(x) for x in text.split(":"))
    except ValueError:
        raise ConfigError(f"--static {text!r}: expected START:END in seconds") from None
    return start, end


def _cutoffs(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--cutoffs {text!r}: expected Hz values separated by commas") from None


def parse_args(argv: list[str] | None) -> ReportConfig:
    parser = parser_for("report", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("recording", type=Path, metavar="FILE.mcap")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="DIR")
    parser.add_argument("--sensor", default=None, help="sensor id (default: the only one)")
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="MODEL.toml",
        help="the estimator's model (default: the recording's, else the paper's)",
    )
    parser.add_argument(
        "--step-at",
        type=float,
        default=None,
        metavar="SECS",
        help="time of the input step (default: where the input first moves half its range)",
    )
    parser.add_argument(
        "--static",
        type=_window,
        default=None,
        metavar="START:END",
        help="the static window, seconds (default: the last 40 %% after the step)",
    )
    parser.add_argument(
        "--cutoffs",
        type=_cutoffs,
        default=DEFAULT_CUTOFFS_HZ,
        metavar="HZ,HZ,...",
        help="low-pass cut-offs compared with the Kalman estimator",
    )
    parser.add_argument(
        "--start",
        type=float,
        default=0.0,
        metavar="SECS",
        help="window start (from the first adc sample)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="SECS",
        help=f"window length (default {DEFAULT_WINDOW_SECS:g} s or the rest, at most "
        f"{MAX_WINDOW_SECS:g} s): memory and time are bounded by the window, not the recording",
    )
    parser.add_argument("--json", action="store_true", help="print the numbers as one JSON object")
    args = parser.parse_args(argv)
    return ReportConfig(
        recording=args.recording,
        output_dir=args.output,
        sensor=args.sensor,
        model=args.model,
        step_at_s=args.step_at,
        static_window_s=args.static,
        cutoffs_hz=args.cutoffs,
        start_s=args.start,
        duration_s=args.duration,
        as_json=args.json,
    )


# --- the page ------------------------------------------------------------------------------


def write_html(data: ReportData, output_dir: Path, figures: list[Path]) -> Path:
    columns = ["measured", "estimated (Kalman, paper's filter)", "estimated (force mode)"]
    if data.truth is not None:
        columns.append("truth")
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join(
        f"<tr><th>{html.escape(label)}</th>{''.join(f'<td>{v}</td>' for v in values)}</tr>"
        for label, values in table_rows(data)
    )
    images = "".join(
        f'<figure id="{p.stem}"><img src="{p.name}" alt="{html.escape(CAPTIONS[p.name])}">'
        f"<figcaption>Figure {number}. {html.escape(CAPTIONS[p.name])} "
        f'(<a href="{p.stem}.svg">SVG</a>, <a href="{p.name}">PNG</a>)</figcaption></figure>'
        for number, p in enumerate(figures, start=1)
    )
    step = "none" if data.step is None else f"{data.step * data.period_s:g} s"
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>microforce report: {html.escape(Path(data.recording).name)}</title>
<style>
body {{ font-family: sans-serif; max-width: 980px; margin: 2em auto; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #bbb; padding: 4px 8px; }}
td {{ text-align: right; }} figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }}
figcaption {{ font-size: 0.9em; color: #333; }}
</style></head><body>
<h1>microforce report</h1>
<p>Recording <code>{html.escape(data.recording)}</code>,
sensor <code>{html.escape(data.sensor)}</code>,
model <code>{html.escape(data.model_name)}</code>; {data.t_s.size} samples at
{1 / data.period_s:g} Hz; step at {step}; static window
{data.static.start * data.period_s:g}–{data.static.stop * data.period_s:g} s.
Estimates are recomputed offline with the estimator's filter; the definitions are in
docs/calibration.md.</p>
<table><tr><th></th>{head}</tr>{body}</table>
{images}
</body></html>
"""
    path = output_dir / "index.html"
    path.write_text(page, encoding="utf-8")
    return path


# --- the command -----------------------------------------------------------------------------
def recording_model(path: Path, sensor: str) -> Model | None:
    """The model stored in the recording's metadata for `sensor`, if any."""
    from microforce.record.models import recorded_model
    from microforce.record.reader import read_metadata

    return recorded_model(read_metadata(path), sensor, source=path)


def _force_mode(
    estimate: Callable[..., dict[str, FloatArray]],
    model: Model,
    v_in_v: FloatArray,
    v_out_v: FloatArray,
) -> dict[str, FloatArray]:
    """The force-mode estimate's two series `complete` uses (what crosses the pipe)."""
    force = estimate(model, v_in_v, v_out_v, mode="force")
    return {"deflection_m": force["deflection_m"], "force_n": force["force_n"]}


class Forked:
    """`fn()` in a forked child, its result pickled back through a pipe (`result`).

    The child only computes and writes (its signals at their defaults); `close` stops and
    reaps it if its result was not taken (this process interrupted or failed). An exception
    in the child is raised again here (as OutputError if it does not survive pickling).
    """

    def __init__(self, fn: Callable[[], object]) -> None:
        read_fd, write_fd = os.pipe()
        self._pid = os.fork()
        if self._pid == 0:  # pragma: no cover - the child; coverage does not follow a fork
            os.close(read_fd)
            status = 1
            try:
                signal.signal(signal.SIGINT, signal.SIG_DFL)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                with os.fdopen(write_fd, "wb") as pipe:
                    try:
                        outcome: tuple[bool, object] = (True, fn())
                    except Exception as error:  # raised again in the parent
                        outcome = (False, error)
                    try:
                        payload = pickle.dumps(outcome, protocol=pickle.HIGHEST_PROTOCOL)
                    except Exception as error:  # an exception that does not pickle
                        payload = pickle.dumps((False, OutputError(f"report: {error}")))
                    pipe.write(payload)
                status = 0
            except BaseException as error:
                print(f"report: {error}", file=sys.stderr, flush=True)
            finally:
                os._exit(status)
        os.close(write_fd)
        self._pipe = os.fdopen(read_fd, "rb")
        self._reaped = False

    def result(self) -> Any:
        outcome: tuple[bool, Any] | None = None
        try:
            outcome = pickle.load(self._pipe)  # read as it arrives: no copy of the bytes
        except (EOFError, pickle.UnpicklingError):
            outcome = None  # the child died before it wrote all of it
        finally:
            self._pipe.close()
            _pid, status = os.waitpid(self._pid, 0)
            self._reaped = True
        code = os.waitstatus_to_exitcode(status)
        if code != 0 or outcome is None:
            raise OutputError(f"report: the force-mode estimate failed (status {code})")
        ok, value = outcome
        if not ok:
            raise value
        return value

    def close(self) -> None:
        if not self._reaped:
            self._pipe.close()
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._pid, signal.SIGTERM)
            os.waitpid(self._pid, 0)
            self._reaped = True


def run(config: ReportConfig) -> int:
    from microforce.bus.progress import busy

    # One BLAS thread: the offline estimates' block products are small, and OpenBLAS's
    # threads only slow them on a busy machine (estimate/recording.py says by how much).
    with busy("report"), one_blas_thread():
        return _run(config)


def _run(config: ReportConfig) -> int:
    # The compiled kernels are loaded here, once, before any fork: both processes use them.
    from microforce.estimate.offline import estimate_arrays
    from microforce.estimate.sysid import read_session

    duration_s = DEFAULT_WINDOW_SECS if config.duration_s is None else config.duration_s
    session = read_session(
        config.recording, config.sensor, start_s=config.start_s, duration_s=duration_s
    )
    if session.clipped_frames:
        raise ConfigError(f"{config.recording}: {session.clipped_frames} adc frames clipped")
    if config.model is not None:
        model = load_model(config.model)
    else:
        model = recording_model(config.recording, session.sensor) or paper_model()
    if abs(model.period_s - session.period_s) > 1e-9 * session.period_s:
        raise ConfigError(
            f"the model samples at {model.period_s:g} s, the recording at {session.period_s:g} s"
        )
    processes = min(2, len(os.sched_getaffinity(0)))
    # Where there are two cores, the force mode (the longer of the two estimates) runs in a
    # forked process while this one runs the paper's filter; then a second child draws most
    # figures while this one finishes the numbers and draws the rest (`render_while`).
    force = (
        Forked(lambda: _force_mode(estimate_arrays, model, session.v_in_v, session.v_out_v))
        if processes >= 2
        else None
    )
    try:
        part = measure(
            model,
            session.v_in_v,
            session.v_out_v,
            truth_deflection_m=session.truth_deflection_m,
            step_at_s=config.step_at_s,
            static_window_s=config.static_window_s,
            recording=str(config.recording),
            sensor=session.sensor,
        )
        try:
            config.output_dir.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ConfigError(f"-o {config.output_dir}: {error.strerror}") from error

        def finish() -> ReportData:
            return complete(
                part,
                model,
                session.v_in_v,
                session.v_out_v,
                truth_force_n=session.truth_force_n,
                cutoffs_hz=config.cutoffs_hz,
                force_estimate=None if force is None else force.result(),
            )

        data, figures = render_while(part, config.output_dir, finish, processes=processes)
    finally:
        if force is not None:
            force.close()
    page = write_html(data, config.output_dir, figures)
    numbers = data.to_dict()
    # The window reported on, in seconds from the recording's first adc sample (the step
    # and static windows above are counted from its start).
    numbers["window_s"] = [config.start_s, config.start_s + data.t_s.size * data.period_s]
    numbers["figures"] = [p.name for p in figures]
    numbers["html"] = page.name
    (config.output_dir / "report.json").write_text(
        json.dumps(numbers, allow_nan=False, indent=1), encoding="utf-8"
    )
    if config.as_json:
        print(json.dumps(numbers, allow_nan=False))
    else:
        print(
            f"noise reduction {data.noise_reduction:.1f}x, worst-case force error "
            f"{data.kalman.worst_force_error_n * 1e6:.2f} µN (raw "
            f"{data.measured.worst_force_error_n * 1e6:.0f} µN); report in {page}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("report", lambda: run(parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover - `python -m microforce.visualize.report`
    raise SystemExit(main())
