"""`Estimator`: the estimator in-process, adc frames in, deflection and force frames out.

For a control loop that cannot afford any hop: feed it the adc frames (or their payloads) as
they come and it hands back each frame's derived frames the moment they are complete (at
once without a lag), on the caller's thread::

    from microforce.estimate import Estimator

    estimator = Estimator(force_model="random-walk")
    for estimates in estimator.feed(adc_frame):
        use(estimates.force)            # a Frame: force_n, sigma_n, the adc frame's seq and times

It is the live `microforce estimate` without Zenoh: that process is this class in a thin shell
(estimate/cli.py), so both give the same frames for the same adc frames. Each sensor has its
own intake (the checks and the continuity rule of `bus.intake`; a rejected frame is counted
in that sensor's `stats` and yields nothing) and its own `SensorEstimator`. `feed_many` takes
frames that arrived together: with the random-walk force model (or in deflection mode) each
sensor's consecutive frames are filtered on its steady path, one compiled call a frame (or,
before the filter has converged, in one pass of its pipeline, `runs`), which is how an
estimator that fell behind catches up. The step-detecting models (`switch`, `piecewise`)
and `adapt` filter them one by one: their estimates depend on how the samples are cut
(weights and hand-overs at the pushes' bounds), and the same adc frames must give the same
force frames however they arrived.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from microforce.bus.errors import ConfigError, FrameError
from microforce.bus.frame import Frame, decode_frame
from microforce.bus.intake import Accepted, Intake
from microforce.bus.keys import check_sensor
from microforce.bus.model import Model, load_model
from microforce.bus.status import StreamStats
from microforce.estimate.adapt import AdaptSettings
from microforce.estimate.core import Batch, Estimates, SensorEstimator, new_estimator
from microforce.estimate.design import MODES
from microforce.estimate.pipeline import FORCE_MODELS

log = logging.getLogger("microforce")

MAX_RUN_SAMPLES = 2500
"""The longest run of a sensor's frames filtered in one pass (0.1 s at 25 kHz)."""

Adc = Frame | bytes | bytearray | memoryview


def runs(frames: list[Accepted], *, max_samples: int = MAX_RUN_SAMPLES) -> list[list[Accepted]]:
    """`frames` (of one sensor, in order) cut into runs of frames that each follow the one
    before (`Continuity.follows`) with the same sample period, of at most `max_samples`
    samples (a longer frame is a run of its own): a frame that does not follow (a gap, a
    restarted stream) starts a run, so a restart or a bridge happens where it would have."""
    out: list[list[Accepted]] = []
    samples = 0
    for one in frames:
        run = out[-1] if out else None
        if (
            run is not None
            and one.continuity.follows
            and one.frame.period_ns == run[-1].frame.period_ns
            and samples + one.frame.n_samples <= max_samples
        ):
            run.append(one)
            samples += one.frame.n_samples
        else:
            out.append([one])
            samples = one.frame.n_samples
    return out


@dataclass
class _Sensor:
    intake: Intake
    estimator: SensorEstimator


class Estimator:
    """The estimator of every sensor it is fed, in-process (see the module docstring).

    `model`: a `Model` or a model file (default: the paper's); `mode` ``force`` or
    ``deflection``; `force_model`, `lag_ms`, `random_walk_n2_per_sample`, `block` and `adapt`
    as `microforce estimate`'s flags of the same names (docs/estimator.md). `stats` gives the
    counters of a sensor's adc stream (the live process passes its status board's); by
    default each sensor gets its own, in `stats_of`.
    """

    def __init__(
        self,
        *,
        model: Model | str | None = None,
        mode: str = "force",
        force_model: str | None = None,
        lag_ms: float = 0.0,
        random_walk_n2_per_sample: float | None = None,
        block: int = 50,
        adapt: AdaptSettings | None = None,
        stats: Callable[[str], StreamStats] | None = None,
    ) -> None:
        if mode not in MODES:
            raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if force_model is not None and force_model not in FORCE_MODELS:
            raise ConfigError(
                f"force_model must be one of {', '.join(FORCE_MODELS)}, got {force_model!r}"
            )
        self.model = model if isinstance(model, Model) else load_model(model)
        self.mode = mode
        self.force_model = force_model
        self.lag_samples = round(lag_ms * 1e-3 / self.model.period_s)
        self.random_walk_n2_per_sample = random_walk_n2_per_sample
        self.block = block
        self.adapt = adapt
        self._stats = stats
        self.stats_of: dict[str, StreamStats] = {}
        self._sensors: dict[str, _Sensor] = {}
        self.malformed = 0
        """Payloads fed without a sensor that did not decode (nothing to count them under)."""
        # Whether a run of frames filtered in one pass gives what frame by frame gives.
        exact = mode == "deflection" or (force_model == "random-walk" and adapt is None)
        self.max_run_samples = MAX_RUN_SAMPLES if exact else 0

    # --- sensors ---------------------------------------------------------------------------
    @property
    def sensors(self) -> dict[str, SensorEstimator]:
        """The estimator of each sensor fed so far."""
        return {name: one.estimator for name, one in self._sensors.items()}

    def sensor(self, name: str) -> SensorEstimator:
        """The estimator of sensor `name`, made (with its intake) the first time."""
        return self._sensor(name).estimator

    def _sensor(self, name: str) -> _Sensor:
        found = self._sensors.get(name)
        if found is None:
            est = new_estimator(
                check_sensor(name),
                self.model,
                self.mode,
                random_walk_n2_per_sample=self.random_walk_n2_per_sample,
                block=self.block,
                lag_samples=self.lag_samples,
                force_model=self.force_model,
                adapt=self.adapt,
            )
            stats = self._stats(name) if self._stats else StreamStats("adc", "in", sensor=name)
            self.stats_of[name] = stats
            found = self._sensors[name] = _Sensor(est.intake(stats), est)
        return found

    def forget(self, name: str) -> None:
        """Drop sensor `name` (its state and counters): fed again, it starts afresh."""
        one = self._sensors.pop(name, None)
        self.stats_of.pop(name, None)
        if one is not None:
            one.estimator.close()

    # --- the data path ---------------------------------------------------------------------
    def feed(self, adc: Adc, *, sensor: str | None = None) -> list[Estimates]:
        """One adc frame (a `Frame` or its payload): the derived frames now complete, oldest
        first (one with no lag; none for a rejected frame, counted). `sensor`: the sensor
        the frame must be of (the one its key names, live); default: the frame's own."""
        return self.feed_many([adc], sensors=None if sensor is None else [sensor])

    def feed_many(
        self, adcs: Iterable[Adc], *, sensors: Iterable[str] | None = None
    ) -> list[Estimates]:
        """Frames that arrived together, in arrival order (optionally each with the sensor
        it must be of): each sensor's consecutive frames filtered in one pass; the derived
        frames now complete, each sensor's oldest first."""
        taken: dict[str, list[Accepted]] = {}
        names = iter(sensors) if sensors is not None else None
        for adc in adcs:
            name = next(names) if names is not None else None
            accepted = self._accept(adc, name)
            if accepted is not None:
                taken.setdefault(accepted.frame.sensor, []).append(accepted)
        out: list[Estimates] = []
        for released in self.filter_many(taken).values():
            out += released
        return out

    def filter_many(self, taken: dict[str, list[Accepted]]) -> dict[str, list[Estimates]]:
        """`filter` for several sensors' accepted frames (those that arrived together)."""
        return {name: self.filter(name, frames) for name, frames in taken.items()}

    def filter(self, name: str, frames: list[Accepted]) -> list[Estimates]:
        """Frames of sensor `name` its intake accepted, in order, filtered a run at a time."""
        est = self._sensors[name].estimator
        out: list[Estimates] = []
        for run in runs(frames, max_samples=self.max_run_samples):
            result = est.process_frames(run)
            self._warn_restart(name, est, run, result)
            out += result.estimates
        return out

    @staticmethod
    def _warn_restart(name: str, est: SensorEstimator, run: list[Accepted], result: Batch) -> None:
        if result.reset and est.frames > len(run):
            first = run[0]
            log.warning(
                "%s: filter restarted at seq %d (%s before)",
                name,
                first.frame.seq,
                first.continuity.link.value,
            )

    def accept(self, adc: Adc, *, sensor: str | None = None) -> Accepted | None:
        """Take one adc frame in through its sensor's intake (decoded, checked, placed,
        counted) without filtering it yet; None if rejected."""
        return self._accept(adc, sensor)

    def _accept(self, adc: Adc, sensor: str | None) -> Accepted | None:
        if sensor is not None:
            intake = self._sensor(sensor).intake
            return intake.accept_frame(adc) if isinstance(adc, Frame) else intake.accept(adc)
        if not isinstance(adc, Frame):
            try:
                adc = decode_frame(adc)
            except FrameError as error:
                self.malformed += 1
                log.error("rejected an adc payload: %s", error)
                return None
        return self._sensor(adc.sensor).intake.accept_frame(adc)

    def flush(self) -> list[Estimates]:
        """Release what every sensor's lag still holds (the stream ended)."""
        out: list[Estimates] = []
        for one in self._sensors.values():
            out += one.estimator.flush().estimates
        return out

    def close(self) -> None:
        """Stop every sensor's adaptation worker, if any."""
        for one in self._sensors.values():
            one.estimator.close()

    def __enter__(self) -> Estimator:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
