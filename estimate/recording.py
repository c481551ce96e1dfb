"""Offline re-estimation of a recording: `microforce estimate --input A.mcap --output B.mcap`.

Every message of the input is copied unchanged, except the derived channels
(``microforce/<s>/deflection`` and ``.../force`` of every sensor with an adc stream), which are
recomputed from the adc frames with the chosen model, mode and tuning (optionally smoothed).
Each sensor's adc stream is cut into runs of accepted frames that follow each other (the
intake's continuity rule, `microforce.bus.intake`); a gap or a rejected frame restarts the
filter exactly as the live estimator does. A derived frame carries the seq and times of its
adc frame and is logged at the adc frame's log time.

The recording is read once, in log-time order, and written as it goes: memory does not grow
with its length. The causal filter carries its state from batch to batch of a run's frames
(the same result as `estimate_arrays` over each run, to rounding). The RTS smoother needs
what comes after a sample: it holds
at most `SMOOTH_WINDOW_SECS` of a run plus `SMOOTH_MARGIN_SECS` each side, and a longer run is
smoothed window by window, each over its margins (the filter started a margin earlier,
the smoother's backward pass a margin later: both forget their starting point within the
filter's start-up, ~50 ms here, far inside 0.5 s); a run no longer than one window is
smoothed whole, exactly. The output is written to ``<output>.partial`` and renamed at the
end: an input that fails writes nothing.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.bus import keys
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.model import Model, paper_model
from microforce.bus.status import StatusBoard
from microforce.estimate.core import SensorEstimator, derived_frame
from microforce.estimate.kalman import KalmanRunner, design
from microforce.estimate.offline import estimate_arrays
from microforce.record.layout import MODEL_METADATA_PREFIX
from microforce.record.models import Metadata, recorded_model
from microforce.record.reader import (
    RecordedMessage,
    RecordingInfo,
    read_info,
    read_messages,
    read_metadata,
)
from microforce.record.writer import SessionWriter

log = logging.getLogger("microforce")
DERIVED = (keys.DEFLECTION.name, keys.FORCE.name)


SMOOTH_WINDOW_SECS = 10.0
SMOOTH_MARGIN_SECS = 0.5
# adc frames per filter call: the filter's block engine is fastest on about a frame
# (0.5 µs a sample at 250; 3 µs at 16 000)
FILTER_BATCH_FRAMES = 1


@dataclass
class Summary:
    sensors: dict[str, dict[str, Any]] = field(default_factory=dict)
    copied_messages: int = 0
    written_frames: int = 0


def _model_for(sensor: str, metadata: Metadata, model: Model | None, source: Path) -> Model:
    """--model if given, else the model recorded for `sensor`, else the paper's (said)."""
    if model is not None:
        return model
    found = recorded_model(metadata, sensor, source=source)
    if found is None:
        log.warning("%s: no usable model recorded for %s; using the paper's", source, sensor)
        return paper_model()
    return found


class _SensorJob:
    """One sensor's adc stream, taken frame by frame: its intake, its current run and the
    derived frames it is ready to write."""

    def __init__(
        self,
        sensor: str,
        model: Model,
        *,
        mode: str,
        smoother: bool,
        random_walk_n2_per_sample: float | None,
    ) -> None:
        self.sensor = sensor
        self.model = model
        self.mode = mode
        self.smoother = smoother
        self.random_walk = random_walk_n2_per_sample
        self.design = design(model, mode, random_walk_n2_per_sample=random_walk_n2_per_sample)
        self.stats = StatusBoard("estimate").sensor(sensor).stream("adc", "in")
        self.intake = SensorEstimator(sensor, self.design).intake(self.stats)
        self.frames = 0
        self.runs = 0
        period_ns = model.period_s * 1e9
        self.window = round(SMOOTH_WINDOW_SECS * 1e9 / period_ns)
        self.margin = round(SMOOTH_MARGIN_SECS * 1e9 / period_ns)
        # causal: the filter of the current run and its sample index
        self.runner: KalmanRunner | None = None
        self.k = 0
        # smoother: frames of the current run not yet written, and the frames before them
        # kept as the window's leading margin (already written)
        self.pending: list[tuple[int, Frame]] = []
        self.lead: list[tuple[int, Frame]] = []

    def take(self, log_time_ns: int, frame: Frame) -> list[tuple[int, Frame]]:
        """One adc frame in; the derived frames ready to write (log time, frame)."""
        self.frames += 1
        accepted = self.intake.accept_frame(frame)
        out: list[tuple[int, Frame]] = []
        if accepted is None:
            out += self.end_run()
            return out
        if not accepted.continuity.follows:
            out += self.end_run()
            self.runs += 1
        self.pending.append((log_time_ns, frame))
        if not self.smoother:
            if len(self.pending) >= FILTER_BATCH_FRAMES:
                out += self._filter()
            return out
        if sum(f.n_samples for _t, f in self.pending) >= self.window + self.margin:
            out += self._smooth_window(final=False)
        return out

    def end_run(self) -> list[tuple[int, Frame]]:
        """The current run is over (a break, a rejected frame, the end): write its rest."""
        out: list[tuple[int, Frame]] = []
        if self.pending:
            out = self._smooth_window(final=True) if self.smoother else self._filter()
        self.runner = None
        self.k = 0
        self.lead = []
        return out

    def _filter(self) -> list[tuple[int, Frame]]:
        """The pending frames through the causal filter, in one call (its state carries on
        to the next batch of the run)."""
        d = self.design
        frames, self.pending = self.pending, []
        if self.runner is None:
            self.runner = KalmanRunner(d, rows=np.eye(d.n))
            self.k = 0
        u = np.concatenate([f.channels["v_in_v"] for _t, f in frames])
        z = d.measurement_m(np.concatenate([f.channels["v_out_v"] for _t, f in frames]))
        states = self.runner.process(u, z).values
        n = u.size
        sig = np.empty((n, d.rows.shape[0]))
        M = len(d.schedule.K)
        start_up = max(0, min(n, M - self.k))
        if start_up:
            sig[:start_up] = d.sigmas(d.schedule.P_post[self.k : self.k + start_up])
        sig[start_up:] = d.steady_sigmas()
        self.k += n
        return self._derived(frames, states @ d.rows.T, sig, 0)

    def _smooth_window(self, *, final: bool) -> list[tuple[int, Frame]]:
        """Smooth lead + pending; write the pending frames of the first `window` samples (all
        of them at the end of the run), keep the margin's worth before the rest as lead."""
        frames = self.lead + self.pending
        u = np.concatenate([f.channels["v_in_v"] for _t, f in frames])
        v = np.concatenate([f.channels["v_out_v"] for _t, f in frames])
        est = estimate_arrays(
            self.model, u, v, mode=self.mode, smoother=True,
            random_walk_n2_per_sample=self.random_walk,
        )  # fmt: skip
        skip = sum(f.n_samples for _t, f in self.lead)
        if final:
            emit = len(self.pending)
        else:
            emit, samples = 0, 0
            while emit < len(self.pending) and samples < self.window:
                samples += self.pending[emit][1].n_samples
                emit += 1
        outputs = np.stack([est["deflection_m"], est["force_n"] + self.model.offset_n], axis=1)[
            :, : self.design.rows.shape[0]
        ]
        sig = np.stack([est["sigma_m"], est["sigma_n"]], axis=1)[:, : self.design.rows.shape[0]]
        out = self._derived(self.pending[:emit], outputs, sig, skip)
        written, self.pending = self.pending[:emit], self.pending[emit:]
        lead: list[tuple[int, Frame]] = []
        for item in reversed(self.lead + written):
            if sum(f.n_samples for _t, f in lead) >= self.margin:
                break
            lead.insert(0, item)
        self.lead = lead
        return out

    def _derived(
        self,
        frames: list[tuple[int, Frame]],
        outputs: npt.NDArray[np.float64],
        sig: npt.NDArray[np.float64],
        start: int,
    ) -> list[tuple[int, Frame]]:
        """The deflection (and force) frames of `frames`, from rows `start`... of the
        outputs (δ, F before the offset) and their sigmas."""
        out: list[tuple[int, Frame]] = []
        force = self.design.C_force is not None
        for log_time_ns, frame in frames:
            part = slice(start, start + frame.n_samples)
            start += frame.n_samples
            out.append(
                (log_time_ns, derived_frame(
                    frame, {"deflection_m": np.ascontiguousarray(outputs[part, 0]),
                            "sigma_m": np.ascontiguousarray(sig[part, 0])},
                ))
            )  # fmt: skip
            if force:
                out.append(
                    (log_time_ns, derived_frame(
                        frame,
                        {"force_n": np.ascontiguousarray(outputs[part, 1] - self.model.offset_n),
                         "sigma_n": np.ascontiguousarray(sig[part, 1])},
                    ))
                )  # fmt: skip
        return out

    def facts(self) -> dict[str, Any]:
        return {
            "adc_frames": self.frames,
            "runs": self.runs,
            "rejected": dict(self.stats.rejected_reasons),
            "model": self.model.name,
        }


def _adc_sensors(info: RecordingInfo) -> list[str]:
    sensors = []
    for key in info.encodings:
        try:
            parsed = keys.parse_key(key)
        except ConfigError:
            continue
        if parsed.kind == keys.ADC.name and parsed.prefix == "":
            sensors.append(parsed.sensor)
    return sorted(set(sensors))


def reestimate(
    input_path: Path,
    output_path: Path,
    *,
    model: Model | None = None,
    mode: str = "force",
    smoother: bool = False,
    random_walk_n2_per_sample: float | None = None,
) -> Summary:
    """Re-estimate `input_path` into `output_path` (see the module docstring)."""
    info = read_info(input_path)
    metadata = read_metadata(input_path)
    sensors = _adc_sensors(info)
    jobs = {
        s: _SensorJob(
            s, _model_for(s, metadata, model, input_path), mode=mode, smoother=smoother,
            random_walk_n2_per_sample=random_walk_n2_per_sample,
        )
        for s in sensors
    }  # fmt: skip
    adc_keys = {keys.stream_key(s, keys.ADC.name): s for s in sensors}
    derived_keys = {keys.stream_key(s, name) for s in sensors for name in DERIVED}
    summary = Summary()
    partial = output_path.with_name(output_path.name + ".partial")
    try:
        with SessionWriter(partial) as writer:
            for name, record in metadata.items():
                if not name.startswith(MODEL_METADATA_PREFIX):
                    writer.write_metadata(name, dict(record))  # copied unchanged
            for sensor, job in jobs.items():
                writer.write_model(sensor, job.model.to_json())

            channels: dict[tuple[str, str], int] = {}

            def write_derived(items: list[tuple[int, Frame]], sensor: str) -> None:
                for log_time_ns, frame in items:
                    stream = "force" if "force_n" in frame.channels else "deflection"
                    channel = channels.get((sensor, stream))
                    if channel is None:
                        channel = writer.channel(keys.stream_key(sensor, stream))
                        channels[(sensor, stream)] = channel
                    writer.write_message(
                        channel, encode_frame(frame), log_time_ns, frame.t0_ns, frame.seq
                    )
                    summary.written_frames += 1

            for message in read_messages(input_path):
                if message.key in derived_keys:
                    continue
                _copy(writer, message)
                summary.copied_messages += 1
                adc_of = adc_keys.get(message.key)
                if adc_of is not None:
                    taken = jobs[adc_of].take(message.log_time_ns, message.frame())
                    write_derived(taken, adc_of)
            for sensor, job in jobs.items():
                write_derived(job.end_run(), sensor)
                summary.sensors[sensor] = job.facts()
                if job.frames and not job.stats.frames:
                    reasons = ", ".join(f"{k}: {v}" for k, v in job.stats.rejected_reasons.items())
                    raise RecordingError(f"{sensor}: every adc frame was rejected ({reasons})")
            writer.write_metadata(
                "microforce.estimate",
                {
                    "input": str(input_path),
                    "mode": mode,
                    "smoother": smoother,
                    "random_walk_n2_per_sample": random_walk_n2_per_sample,
                    "sensors": summary.sensors,
                },
            )
        partial.replace(output_path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    log.info(
        "re-estimated %d sensor(s) of %s into %s (%s mode%s): %s",
        len(jobs),
        input_path,
        output_path,
        mode,
        ", smoothed" if smoother else "",
        json.dumps(summary.sensors),
    )
    return summary


def _copy(writer: SessionWriter, message: RecordedMessage) -> None:
    """A message of the input, unchanged, with its times."""
    channel = writer.channel(message.key, message.encoding)
    writer.write_message(
        channel, message.payload, message.log_time_ns, message.publish_time_ns, message.sequence
    )
