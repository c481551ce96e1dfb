"""Offline re-estimation of a recording: `microforce estimate --input A.mcap --output B.mcap`.

Every message of the input is copied unchanged, except the derived channels
(``microforce/<s>/deflection`` and ``.../force`` of every sensor with an adc stream), which are
recomputed from the adc frames with the chosen model, mode and tuning. Each sensor's adc
frames go, in order, through the live estimator's core (`SensorEstimator`: the same intake,
continuity, gap bridging, lag, force model and model check), so the output is what the live
estimator would have published. With the smoother, each sensor's stream is cut into runs at
every discontinuity (the intake's continuity rule) and each run is RTS-smoothed by
`estimate_arrays`. A derived frame carries the seq and times of its adc frame and is logged
at the adc frame's log time (with a lag, the time of the adc frame that completed it).

The recording is read once, in log-time order, and written as it goes: memory does not grow
with its length (the live core keeps only its own bounded state). The RTS smoother needs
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

from microforce.bus import keys
from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.intake import Intake, Link
from microforce.bus.model import Model, paper_model
from microforce.bus.process import one_blas_thread
from microforce.bus.status import StreamStats
from microforce.estimate.adapt import AdaptSettings
from microforce.estimate.core import ADC_CHANNELS, Batch, SensorEstimator, derived_frame
from microforce.estimate.design import design
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.pipeline import DEFAULT_FORCE_MODEL, Settings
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


Derived = list[tuple[int, Frame]]
"""Derived frames ready to write, each with its log time."""


class _CausalJob:
    """One sensor through the live estimator's core, frame by frame, in order."""

    def __init__(self, sensor: str, model: Model, settings: Settings, adapt: AdaptSettings | None):
        self.sensor = sensor
        self.est = SensorEstimator(sensor, model, settings, adapt=adapt, adapt_in_line=True)
        self.frames = 0
        self.accepted = 0
        self.last_time = 0

    @property
    def stats(self) -> StreamStats:
        return self.est.own_intake.stats

    def take(self, log_time_ns: int, message: RecordedMessage) -> Derived:
        self.frames += 1
        self.last_time = log_time_ns
        payload = message.payload
        if not self.est.own_intake.repeats_last(payload):
            message.frame()  # a payload that is no frame ends the run (RecordingError)
        # The live intake's way: a frame shaped like the last one is judged on what can
        # differ, without decoding and checking its header again.
        result = self.est.accept(payload)
        if result is None:
            return []
        self.accepted += 1
        return self._keep(result, log_time_ns)

    def finish(self) -> Derived:
        out = self._keep(self.est.flush(), self.last_time)
        self.est.close()
        return out

    @staticmethod
    def _keep(batch: Batch, log_time_ns: int) -> Derived:
        out: Derived = []
        for estimates in batch.estimates:
            out.append((log_time_ns, estimates.deflection))
            if estimates.force is not None:
                out.append((log_time_ns, estimates.force))
        return out

    def model(self) -> Model:
        return self.est.model()

    def facts(self) -> dict[str, Any]:
        est, stats = self.est, self.stats
        info = est.info()
        return {
            "adc_frames": self.frames,
            "rejected": dict(stats.rejected_reasons),
            "gaps": stats.gaps,
            "resets": est.resets,
            "bridged_gaps": info["bridged_gaps"],
            "model": est.pipeline.model.name,
            "model_check": est.pipeline.check.run_result(),
            "force_steps": est.pipeline.force_steps,
            "fallback_episodes": est.pipeline.fallback_episodes,
            "adaptations": est.adapter.swaps if est.adapter is not None else 0,
        }


class _SmoothJob:
    """One sensor, RTS-smoothed run by run (a run: accepted frames each the very next one,
    the intake's rule), a long run window by window over its margins."""

    def __init__(self, sensor: str, model: Model, mode: str, random_walk: float | None) -> None:
        self.sensor = sensor
        self.model_used = model
        self.mode = mode
        self.random_walk = random_walk
        self.force = design(model, mode, random_walk_n2_per_sample=random_walk).C_force is not None
        self.stats = StreamStats("adc", "in", sensor=sensor)
        self.intake = Intake(
            self.stats,
            sensor=sensor,
            require=ADC_CHANNELS,
            period_ns=model.period_s * 1e9,
            reject_clipped=True,
            require_finite=True,
        )
        self.frames = 0
        self.accepted = 0
        self.runs = 0
        self.window = round(SMOOTH_WINDOW_SECS / model.period_s)
        self.margin = round(SMOOTH_MARGIN_SECS / model.period_s)
        # frames of the current run not yet written, and those before them kept as the
        # window's leading margin (already written)
        self.pending: Derived = []
        self.lead: Derived = []
        self.pending_samples = 0  # Σ n_samples of `pending`, kept as frames come and go

    def take(self, log_time_ns: int, message: RecordedMessage) -> Derived:
        self.frames += 1
        frame = message.frame()
        accepted = self.intake.accept_frame(frame)
        if accepted is None:
            return self.finish()  # the rejected frame's samples are missing: a new run
        self.accepted += 1
        out: Derived = []
        if accepted.continuity.link is not Link.NEXT:
            out += self.finish()
            self.runs += 1
        self.pending.append((log_time_ns, frame))
        self.pending_samples += frame.n_samples
        if self.pending_samples >= self.window + self.margin:
            out += self._window(final=False)
        return out

    def finish(self) -> Derived:
        """The current run is over (a break, a rejected frame, the end): write its rest."""
        out = self._window(final=True) if self.pending else []
        self.lead = []
        return out

    def _window(self, *, final: bool) -> Derived:
        """Smooth lead + pending; write the pending frames of the first `window` samples (all
        of them at the end of the run); keep a margin's worth before the rest as the lead."""
        frames = self.lead + self.pending
        est = estimate_arrays(
            self.model_used,
            np.concatenate([f.channels["v_in_v"] for _t, f in frames]),
            np.concatenate([f.channels["v_out_v"] for _t, f in frames]),
            mode=self.mode,
            smoother=True,
            random_walk_n2_per_sample=self.random_walk,
        )
        start = sum(f.n_samples for _t, f in self.lead)
        emit, samples = len(self.pending), 0
        if not final:
            emit = 0
            while emit < len(self.pending) and samples < self.window:
                samples += self.pending[emit][1].n_samples
                emit += 1
        out: Derived = []
        for log_time_ns, frame in self.pending[:emit]:
            part = slice(start, start + frame.n_samples)
            start += frame.n_samples
            out.append((log_time_ns, derived_frame(
                frame, {"deflection_m": est["deflection_m"][part], "sigma_m": est["sigma_m"][part]}
            )))  # fmt: skip
            if self.force:
                out.append((log_time_ns, derived_frame(
                    frame, {"force_n": est["force_n"][part], "sigma_n": est["sigma_n"][part]}
                )))  # fmt: skip
        written, self.pending = self.pending[:emit], self.pending[emit:]
        self.pending_samples = sum(f.n_samples for _t, f in self.pending)
        lead: Derived = []
        held = 0
        for item in reversed(self.lead + written):
            if held >= self.margin:
                break
            lead.append(item)
            held += item[1].n_samples
        self.lead = lead[::-1]
        return out

    def model(self) -> Model:
        return self.model_used

    def facts(self) -> dict[str, Any]:
        return {
            "adc_frames": self.frames,
            "runs": self.runs,
            "rejected": dict(self.stats.rejected_reasons),
            "model": self.model_used.name,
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
    force_model: str | None = None,
    lag_ms: float = 0.0,
    adapt: AdaptSettings | None = None,
) -> Summary:
    """Re-estimate `input_path` into `output_path` (see the module docstring)."""
    # One BLAS thread: the block recursions' products are small, and OpenBLAS's threads made
    # them (the RTS smoother's backward pass above all) 2-4x slower on a busy 2-core machine.
    with one_blas_thread():
        return _reestimate(
            input_path,
            output_path,
            model=model,
            mode=mode,
            smoother=smoother,
            random_walk_n2_per_sample=random_walk_n2_per_sample,
            force_model=force_model,
            lag_ms=lag_ms,
            adapt=adapt,
        )


def _reestimate(
    input_path: Path,
    output_path: Path,
    *,
    model: Model | None,
    mode: str,
    smoother: bool,
    random_walk_n2_per_sample: float | None,
    force_model: str | None,
    lag_ms: float,
    adapt: AdaptSettings | None,
) -> Summary:
    info = read_info(input_path)
    metadata = read_metadata(input_path)
    sensors = _adc_sensors(info)
    jobs: dict[str, _CausalJob | _SmoothJob] = {}
    for sensor in sensors:
        used = _model_for(sensor, metadata, model, input_path)
        if smoother:
            jobs[sensor] = _SmoothJob(sensor, used, mode, random_walk_n2_per_sample)
        else:
            settings = Settings(
                mode=mode,
                force_model=force_model or DEFAULT_FORCE_MODEL,
                lag_samples=round(lag_ms * 1e-3 / used.period_s),
                random_walk_n2_per_sample=random_walk_n2_per_sample,
            )
            jobs[sensor] = _CausalJob(sensor, used, settings, adapt)
    adc_keys = {keys.stream_key(s, keys.ADC.name): s for s in sensors}
    derived_keys = {keys.stream_key(s, name) for s in sensors for name in DERIVED}
    summary = Summary()
    partial = output_path.with_name(output_path.name + ".partial")
    try:
        with SessionWriter(partial) as writer:
            for name, record in metadata.items():
                if not name.startswith(MODEL_METADATA_PREFIX):
                    writer.write_metadata(name, dict(record))  # copied unchanged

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
                    taken = jobs[adc_of].take(message.log_time_ns, message)
                    write_derived(taken, adc_of)
            for sensor, job in jobs.items():
                write_derived(job.finish(), sensor)
                summary.sensors[sensor] = job.facts()
                if job.frames and not job.accepted:
                    reasons = ", ".join(f"{k}: {v}" for k, v in job.stats.rejected_reasons.items())
                    raise RecordingError(f"{sensor}: every adc frame was rejected ({reasons})")
                # The model used (after adaptation, if any): written at the end, which MCAP
                # allows; a later metadata record of a name replaces an earlier one.
                writer.write_model(sensor, job.model().to_json())
            writer.write_metadata(
                "microforce.estimate",
                {
                    "input": str(input_path),
                    "mode": mode,
                    "force_model": (force_model or DEFAULT_FORCE_MODEL)
                    if mode == "force"
                    else None,
                    "lag_ms": lag_ms,
                    "adapt": adapt is not None,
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
