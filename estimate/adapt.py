"""`--adapt`: re-identify the plant and re-characterise the noise from the estimator's own data.

The estimator keeps the last `AdaptSettings.window_s` seconds of its input u = v_in_v and
measurement z (bounded ring buffers, cleared at every discontinuity). Every
`AdaptSettings.period_s` seconds, if the input excited the plant over that window (it moved:
`noise.input_moves`, and its steps or sweep reached the resonance: `excites`), it fits the
cantilever again with the paper's ARMAX orders (na = 4, nb = 3, nk = 1, nc = 4; the gauge
chain's low-pass taken as known from the model, as `identify --gauge-lowpass known` does) and
re-characterises the measurement noise from the fit's residuals. A fit that is unstable,
poor (`MIN_FIT_PERCENT`) or implausibly far from the model in use (`MAX_CHANGE`) is refused
and logged. An accepted one is swapped in at a frame boundary (`SensorEstimator.apply_model`:
each filter's state carried into the new design's coordinates, no reset).

The fit runs off the live data path: in a worker process (one at a time; a job is a copy of
the window, so memory stays bounded), polled once per frame. Offline (`estimate --input
--adapt`) it runs in line at the frame where it is due, so a re-estimated recording is
reproducible (live, the swap comes a fit's duration later).

What adaptation cannot fix: k1, the force calibration. The fit sees the voltage path k2·G
only; an error of k1 (or of volts_per_m) is invisible without a force reference (calibrated
weights), and so is anything the input does not excite (a constant input identifies nothing:
no fit is tried).
"""

from __future__ import annotations

import logging
import math
import multiprocessing
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError, MicroforceError
from microforce.bus.frame import Frame
from microforce.bus.model import model_from_json
from microforce.estimate.noise import input_moves

if TYPE_CHECKING:
    from microforce.estimate.core import Batch, SensorEstimator

log = logging.getLogger("microforce")
FloatArray = npt.NDArray[np.float64]
MIN_FIT_PERCENT = 80.0
MAX_CHANGE = 0.3
"""A fit whose resonance or static gain is more than 30 % from the model in use is refused."""
MAX_ITERATIONS = 30
EXCITATION_SAMPLES = 8192
"""Whether the input excites the plant is judged on the window's newest 0.33 s."""


@dataclass(frozen=True)
class AdaptSettings:
    """When and from how much data the plant is re-identified."""

    window_s: float = 4.0
    period_s: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and 0.5 <= self.window_s <= 60.0):
            raise ConfigError("the adaptation window must be 0.5..60 s")
        if not (math.isfinite(self.period_s) and self.period_s >= self.window_s / 4):
            raise ConfigError("the adaptation period must be at least a quarter of its window")


def excites(u: FloatArray, rate_hz: float, resonance_hz: float) -> bool:
    """Whether the input moved enough, fast enough, to identify the resonance: it moves
    (`input_moves`) and at least 1 % of its power lies above a third of the resonance."""
    if u.size < 1000 or not input_moves(u):
        return False
    x = u - np.mean(u)
    power = np.abs(np.fft.rfft(x)) ** 2
    freqs = np.fft.rfftfreq(x.size, 1.0 / rate_hz)
    total = float(np.sum(power[1:]))
    return total > 0 and float(np.sum(power[freqs > resonance_hz / 3])) >= 0.01 * total


def identify_job(u: FloatArray, z: FloatArray, base_json: str) -> tuple[str | None, dict[str, Any]]:
    """Fit the cantilever and the noise on (u, z) against the model `base_json`: the new
    model as JSON (or None, refused) and what was found. Runs in a worker process."""
    from microforce.estimate.design import design, innovation_terms
    from microforce.estimate.runner import KalmanRunner
    from microforce.estimate.sysid import Orders, identify, prefilter_lowpass, to_model

    base = model_from_json(base_json, source="the model in use")
    facts: dict[str, Any] = {"samples": int(u.size)}
    x = u
    if base.lowpass_hz > 0:
        x = prefilter_lowpass(u, base.lowpass_pole)
    try:
        fit = identify(
            x, z, Orders(), period_s=base.period_s, method="armax", max_iterations=MAX_ITERATIONS
        )
    except (MicroforceError, ValueError, np.linalg.LinAlgError) as error:
        facts["refused"] = f"the fit failed: {error}"
        return None, facts
    resonance = fit.resonance()
    facts |= {
        "fit_percent": round(fit.fit_percent, 3),
        "static_gain_m_per_v": fit.static_gain,
        "resonance_hz": None if resonance is None else resonance.frequency_hz,
        "damping_ratio": None if resonance is None else resonance.damping_ratio,
    }
    old_res = base.resonance()
    problems = []
    if not fit.stable:
        problems.append("unstable")
    if fit.fit_percent < MIN_FIT_PERCENT:
        problems.append(f"fit {fit.fit_percent:.1f} % < {MIN_FIT_PERCENT:g} %")
    if resonance is None or abs(resonance.frequency_hz / old_res.frequency_hz - 1) > MAX_CHANGE:
        problems.append("resonance implausibly far from the model's")
    gain_ratio = fit.static_gain / base.static_gain_m_per_v
    if not (1 - MAX_CHANGE <= gain_ratio <= 1 + MAX_CHANGE):
        problems.append(f"static gain ×{gain_ratio:.3f} of the model's")
    if problems:
        facts["refused"] = "; ".join(problems)
        return None, facts
    # The measurement noise: the new model's own filter over the window, its innovations
    # read without bias (design.innovation_terms), twice (α depends a little on R).
    r_new = base.measurement_var_m2
    settle = min(u.size // 4, round(0.25 / base.period_s))
    for _ in range(2):
        trial = to_model(
            fit,
            base.with_values(measurement_var_m2=r_new),
            lowpass_hz=base.lowpass_hz,
            description="",
        )
        d = design(trial, "deflection")
        runner = KalmanRunner(d)
        runner.start_converged(d.initial_state(float(u[0])))
        innovations = runner.process(u, z - fit.offset).innovation_m[settle:]
        alpha, beta = innovation_terms(d)
        r_new = (float(np.mean(innovations**2)) - beta) / alpha
    if not (0.2 * base.measurement_var_m2 <= r_new <= 5 * base.measurement_var_m2):
        facts["measurement_noise_refused"] = r_new
        r_new = base.measurement_var_m2  # implausible: keep the model's
    facts["measurement_noise_var_m2"] = r_new
    model = to_model(
        fit,
        base.with_values(measurement_var_m2=r_new),
        lowpass_hz=base.lowpass_hz,
        description=f"adapted on line from {u.size} samples ({base.name})",
    )
    # The fitted output offset includes whatever constant force was on the tip: keep the
    # model's offsets (tare sets those).
    model = model.with_values(
        offset_v=base.offset_v, offset_n=base.offset_n, name=f"{base.name.split('+')[0]}+adapted"
    )
    return model.to_json(), facts


class Adapter:
    """The adaptation of one sensor's estimator (see the module docstring)."""

    def __init__(self, settings: AdaptSettings, *, rate_hz: float, label: str = "") -> None:
        self.settings = settings
        self.rate_hz = rate_hz
        self.label = label
        size = round(settings.window_s * rate_hz)
        self._u = np.zeros(size)
        self._z = np.zeros(size)
        self._filled = 0
        self._head = 0  # where the next sample goes
        self._since = 0  # samples since the last attempt
        self._worker: _Worker | None = None
        self._running = False
        self.swaps = 0
        self.attempts = 0
        self.refused = 0
        self.last: dict[str, Any] = {}

    def clear(self) -> None:
        """A discontinuity: the window starts again."""
        self._filled = 0
        self._head = 0

    def feed(self, u: FloatArray, z: FloatArray) -> None:
        size = self._u.size
        n = u.size
        if n >= size:
            self._u[:] = u[-size:]
            self._z[:] = z[-size:]
            self._head, self._filled = 0, size
        else:
            idx = (self._head + np.arange(n)) % size
            self._u[idx] = u
            self._z[idx] = z
            self._head = (self._head + n) % size
            self._filled = min(size, self._filled + n)
        self._since += n

    def window(self) -> tuple[FloatArray, FloatArray]:
        """The buffered samples, oldest first (copies)."""
        size = self._u.size
        if self._filled < size:
            return self._u[: self._filled].copy(), self._z[: self._filled].copy()
        order = (self._head + np.arange(size)) % size
        return self._u[order], self._z[order]

    def due(self, resonance_hz: float) -> bool:
        if self._running or self._filled < self._u.size:
            return False
        if self._since < round(self.settings.period_s * self.rate_hz):
            return False
        self._since = 0
        # The test reads the newest EXCITATION_SAMPLES only: a few hundred µs on the data path.
        u, _ = self.window()
        return excites(u[-EXCITATION_SAMPLES:], self.rate_hz, resonance_hz)

    def feed_and_poll(self, est: SensorEstimator, frame: Frame, *, wait: bool) -> Batch | None:
        """Feed one accepted adc frame; start a fit when due; apply a finished one. With
        `wait` the fit runs in line (offline)."""
        u = np.asarray(frame.channels["v_in_v"], dtype=np.float64)
        z = est.design.measurement_m(frame.channels["v_out_v"])
        self.feed(u, z)
        model = est.pipeline.model
        if self.due(model.resonance().frequency_hz):
            self.attempts += 1
            uu, zz = self.window()
            if wait:
                return self._apply(est, *identify_job(uu, zz, model.to_json()))
            if self._worker is None:
                self._worker = _Worker()
            self._worker.submit(uu, zz, model.to_json())
            self._running = True
        if self._running and self._worker is not None:
            result = self._worker.poll()
            if result is None:
                return None
            self._running = False
            if isinstance(result, str):
                log.error("%s: the adaptation worker failed: %s", self.label, result)
                return None
            return self._apply(est, *result)
        return None

    def _apply(
        self, est: SensorEstimator, found: str | None, facts: dict[str, Any]
    ) -> Batch | None:
        self.last = facts
        if found is None:
            self.refused += 1
            log.warning("%s: adaptation refused: %s", self.label, facts.get("refused"))
            return None
        model = model_from_json(found, source="the adapted model")
        self.swaps += 1
        log.info(
            "%s: adapted: resonance %.2f Hz, damping %.4f, static gain %.5g m/V, fit %.2f %%",
            self.label,
            facts.get("resonance_hz") or float("nan"),
            facts.get("damping_ratio") or float("nan"),
            facts.get("static_gain_m_per_v") or float("nan"),
            facts.get("fit_percent") or float("nan"),
        )
        return est.apply_model(model.with_values(offset_n=est.offset_n))

    def close(self) -> None:
        """Stop the worker (a fit in progress is abandoned: the estimator is stopping)."""
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
            self._running = False

    def info(self) -> dict[str, Any]:
        return {
            "adaptations": self.swaps,
            "adaptation_attempts": self.attempts,
            "adaptations_refused": self.refused,
            "adaptation_running": self._running,
            "last_adaptation": self.last,
        }


class _Worker:
    """One worker process running `identify_job`s sent over a pipe, one at a time.

    Spawned, not forked (a fork of a process holding a Zenoh session and its threads is
    unsafe), and a daemon, so it never outlives the estimator; `stop` ends it at once, a fit
    in progress included (a stopping estimator does not wait for it)."""

    def __init__(self) -> None:
        context = multiprocessing.get_context("spawn")
        self._conn, child = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(child,), name="microforce-adapt", daemon=True
        )
        self._process.start()
        child.close()

    def submit(self, u: FloatArray, z: FloatArray, base_json: str) -> None:
        self._conn.send((u, z, base_json))

    def poll(self) -> tuple[str | None, dict[str, Any]] | str | None:
        """The finished job's result, its error as a string, or None while it runs."""
        if not self._conn.poll():
            if not self._process.is_alive():
                return "the worker process died"
            return None
        try:
            result: tuple[str | None, dict[str, Any]] | str = self._conn.recv()
        except (EOFError, OSError) as error:
            return f"the worker's pipe broke: {error}"
        return result

    def stop(self) -> None:
        self._process.terminate()
        self._process.join(timeout=5)
        self._conn.close()


def _serve(conn: Connection) -> None:
    """The worker process's loop: a job in, its result (or its error) out, until EOF."""
    while True:
        try:
            u, z, base_json = conn.recv()
        except (EOFError, OSError):
            return
        try:
            conn.send(identify_job(u, z, base_json))
        except Exception as error:
            conn.send(f"{type(error).__name__}: {error}")
