"""The estimator's pure core: adc frames in, deflection and force frames out, per sensor.

No Zenoh here: a sensor's adc frames go through its `intake` (`microforce.bus.intake`:
decoded, checked, placed in the stream, counted; a frame it cannot filter is rejected there
under its reason: ``malformed``, ``sensor``, ``time``, ``channels``, ``period``, ``clipped``,
``non_finite``), then `SensorEstimator.process` runs the filter over each accepted frame and
returns the derived frames, so it is tested with plain lists of frames. The live shell
(estimate/cli.py) and the offline re-estimation (estimate/recording.py) both use it.

Continuity (documented in docs/estimator.md): the filter state is carried from one frame to
the next only when the intake says the new frame follows the last one. After a gap, a seq
going back, a clock step or a rejected frame, the next accepted frame *resets* the filter:
it restarts from the plant's equilibrium under that frame's first input, with the start-up
prior P0 and the time-varying gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from microforce.bus import keys
from microforce.bus.frame import Frame
from microforce.bus.intake import Accepted, Intake
from microforce.bus.model import Model
from microforce.bus.status import StreamStats
from microforce.estimate.kalman import Design, KalmanRunner, design

FloatArray = npt.NDArray[np.float64]
ADC_CHANNELS = ("v_in_v", "v_out_v")


@dataclass(frozen=True)
class Estimates:
    """The derived frames of one adc frame (force is None in deflection mode)."""

    deflection: Frame
    force: Frame | None
    reset: bool  # the filter was (re)started at this frame


@dataclass
class Accumulator:
    """Collects a statistic over the next `samples` samples (tare, characterize)."""

    command: str
    samples: int
    total: float = 0.0
    total_sq: float = 0.0
    count: int = 0
    token: object = None  # what the shell needs to reply (the pending query)

    def add(self, values: FloatArray) -> None:
        take = values[: self.samples - self.count]
        self.total += float(np.sum(take))
        self.total_sq += float(np.dot(take, take))
        self.count += int(take.size)

    @property
    def done(self) -> bool:
        return self.count >= self.samples


@dataclass
class SensorEstimator:
    """The estimator of one sensor: its design, filter state, offsets and counters."""

    sensor: str
    design: Design
    block: int = 50
    resets: int = 0
    frames: int = 0
    runner: KalmanRunner = field(init=False)
    offset_n: float = field(init=False)
    _restart: bool = field(default=False, init=False)
    _pending: list[Accumulator] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        keys.check_sensor(self.sensor)
        self.runner = KalmanRunner(self.design, block=self.block)
        self.offset_n = self.design.model.offset_n

    @property
    def mode(self) -> str:
        return self.design.mode

    def model(self) -> Model:
        """The model in use: the design's, with the current force offset and R."""
        return self.design.model.with_values(offset_n=self.offset_n)

    # --- the data path ---------------------------------------------------------------------
    def intake(self, stats: StreamStats) -> Intake:
        """The intake of this sensor's adc stream: the frames this estimator can filter
        (both channels, the model's period, not clipped, finite); every other is rejected
        and counted under its reason (`microforce.bus.intake.REASONS`)."""
        return Intake(
            stats,
            sensor=self.sensor,
            require=ADC_CHANNELS,
            period_ns=self.design.model.period_s * 1e9,
            reject_clipped=True,
            require_finite=True,
        )

    def reset(self) -> None:
        """Restart the filter at the next frame (the `reset` command)."""
        self._restart = True

    def process(self, accepted: Accepted) -> Estimates:
        """Filter one accepted adc frame. The state is carried over only from the frame
        just before (`Continuity.follows`); after a gap, a clock step, a seq going back or
        a reset, the filter restarts at this frame."""
        frame = accepted.frame
        reset = self._restart or not accepted.continuity.follows
        if reset:
            if self.runner.x_prior is not None:
                self.resets += 1
            self.runner.reset()
            self._restart = False
        self.frames += 1
        u = np.ascontiguousarray(frame.channels["v_in_v"], dtype=np.float64)
        z = self.design.measurement_m(frame.channels["v_out_v"])
        out = self.runner.process(u, z)
        deflection = derived_frame(
            frame, {"deflection_m": out.values[:, 0], "sigma_m": out.sigmas[:, 0]}
        )
        force = None
        if self.design.C_force is not None:
            raw_force = out.values[:, 1]
            for acc in self._pending:
                if acc.command == "tare":
                    acc.add(raw_force)
            tared = raw_force - self.offset_n if self.offset_n else raw_force
            force = derived_frame(frame, {"force_n": tared, "sigma_n": out.sigmas[:, 1]})
        for acc in self._pending:
            if acc.command == "characterize":
                acc.add(np.asarray(out.innovation_m) ** 2)
        return Estimates(deflection, force, reset)

    # --- commands --------------------------------------------------------------------------
    def start(self, command: str, samples: int, token: object = None) -> Accumulator:
        """Begin a tare or characterize over the next `samples` samples."""
        acc = Accumulator(command, samples, token=token)
        self._pending.append(acc)
        return acc

    @property
    def has_pending(self) -> bool:
        return bool(self._pending)

    def finished(self) -> list[tuple[Accumulator, dict[str, object]]]:
        """Complete every finished command; return each with its reply."""
        done = [acc for acc in self._pending if acc.done]
        self._pending = [acc for acc in self._pending if not acc.done]
        return [(acc, self._complete(acc)) for acc in done]

    def _complete(self, acc: Accumulator) -> dict[str, object]:
        if acc.command == "tare":
            self.offset_n = acc.total / acc.count
            return {"ok": True, "offset_n": self.offset_n, "samples": acc.count}
        # characterize: E[ν²] = H P⁻ Hᵀ + R in steady state, so R = mean(ν²) - H P⁻ Hᵀ.
        d = self.design
        innovation_var = acc.total / acc.count
        predicted = float((d.H @ d.P_prior @ d.H.T)[0, 0])
        r_new = innovation_var - predicted
        if not (math.isfinite(r_new) and r_new > 0):
            return {"ok": False, "error": f"innovation variance {innovation_var:g} m² too small"}
        previous = d.R
        self.apply_design(d.with_measurement_var(r_new))
        return {
            "ok": True,
            "measurement_noise_var_m2": r_new,
            "previous_measurement_noise_var_m2": previous,
            "innovation_var_m2": innovation_var,
            "samples": acc.count,
        }

    def apply_design(self, new: Design) -> None:
        """Swap in another design of the same states without a reset: the state estimate is
        kept and the new steady-state gain applies at once (`characterize`)."""
        x_prior, converged = self.runner.x_prior, self.runner.k
        self.design = new
        self.runner = KalmanRunner(new, block=self.block)
        if x_prior is not None:
            self.runner.x_prior = x_prior
            self.runner.k = max(converged, len(new.schedule.K))

    def cancel_pending(self) -> list[Accumulator]:
        pending, self._pending = self._pending, []
        return pending

    def info(self) -> dict[str, object]:
        d = self.design
        return {
            "mode": d.mode,
            "model": d.model.name,
            "resets": self.resets,
            "converged": self.runner.converged,
            "offset_n": self.offset_n,
            "measurement_noise_var_m2": d.R,
            "random_walk_n2_per_sample": d.random_walk_n2_per_sample
            if d.C_force is not None
            else None,
            "steady_sigma_m": float(d.steady_sigmas()[0]),
            "steady_sigma_n": float(d.steady_sigmas()[1]) if d.C_force is not None else None,
            "startup_samples": len(d.schedule.K),
        }


def derived_frame(adc: Frame, channels: dict[str, FloatArray]) -> Frame:
    """A derived frame carrying the seq and times of the adc frame it comes from.

    Every field but the channels comes from `adc`, already validated, and the channels are
    the filter's float64 outputs of adc's length under fixed names; so the frame is built
    without running `Frame`'s validation again (a third of the frame path's per-frame cost).
    tests/unit/test_estimator_core.py checks it equals a validated Frame.
    """
    frame = object.__new__(Frame)
    put = object.__setattr__
    put(frame, "sensor", adc.sensor)
    put(frame, "seq", adc.seq)
    put(frame, "t0_ns", adc.t0_ns)
    put(frame, "period_ns", adc.period_ns)
    put(frame, "channels", MappingProxyType(channels))
    put(frame, "flags", 0)
    put(frame, "n_samples", adc.n_samples)
    return frame


def new_estimator(
    sensor: str,
    model: Model,
    mode: str,
    *,
    random_walk_n2_per_sample: float | None = None,
    block: int = 50,
) -> SensorEstimator:
    """A sensor's estimator for `model` in `mode` (the design is shared between sensors)."""
    d = design(model, mode, random_walk_n2_per_sample=random_walk_n2_per_sample)
    return SensorEstimator(sensor, d, block=block)
