"""Offline re-estimation of a recording: `microforce estimate --input A.mcap --output B.mcap`.

Every message of the input is copied unchanged, except the derived channels
(``microforce/<s>/deflection`` and ``.../force`` of every sensor with an adc stream), which are
recomputed from the adc frames with the chosen model, mode and tuning. Each sensor's adc
frames go, in order, through the live estimator's core (`SensorEstimator`: the same intake,
continuity, gap bridging, lag, force model and model check), so the output is what the live
estimator would have published. With the smoother, each sensor's stream is cut into runs at
every discontinuity (the intake's continuity rule) and each run is smoothed as one piece by
`estimate_arrays`. A derived frame carries the seq and times of its adc frame and is logged
at the adc frame's log time (with a lag, the time of the adc frame that completed it).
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
from microforce.bus.frame import Frame, decode_frame, encode_frame
from microforce.bus.intake import Intake, Link
from microforce.bus.model import Model, paper_model
from microforce.bus.status import StreamStats
from microforce.estimate.adapt import AdaptSettings
from microforce.estimate.core import ADC_CHANNELS, Batch, Rejection, SensorEstimator, derived_frame
from microforce.estimate.design import design
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.pipeline import DEFAULT_FORCE_MODEL, Settings
from microforce.record.layout import MODEL_METADATA_PREFIX
from microforce.record.models import Metadata, recorded_model
from microforce.record.reader import RecordedMessage, read_messages, read_metadata
from microforce.record.writer import SessionWriter

log = logging.getLogger("microforce")
DERIVED = (keys.DEFLECTION.name, keys.FORCE.name)


@dataclass
class _Run:
    """Consecutive accepted adc frames of one sensor."""

    frames: list[tuple[RecordedMessage, Frame]] = field(default_factory=list)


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
    messages = list(read_messages(input_path))  # whole file first: a bad one writes nothing
    metadata = read_metadata(input_path)
    adc_by_sensor: dict[str, list[tuple[RecordedMessage, Frame]]] = {}
    for message in messages:
        if not message.is_frame:
            continue
        try:
            info = keys.parse_key(message.key)
        except ConfigError:
            continue
        if info.kind == keys.ADC.name and info.prefix == "":
            adc_by_sensor.setdefault(info.sensor, []).append((message, message.frame()))
    derived_keys = {keys.stream_key(sensor, name) for sensor in adc_by_sensor for name in DERIVED}
    out: list[tuple[int, int, str, bytes, Frame | None]] = []
    summary = Summary()
    for order, message in enumerate(messages):
        if message.key in derived_keys:
            continue
        out.append((message.log_time_ns, order, message.key, message.payload, None))
    models: dict[str, Model] = {}
    for sensor, frames in adc_by_sensor.items():
        used = _model_for(sensor, metadata, model, input_path)
        settings = Settings(
            mode=mode,
            force_model=force_model or DEFAULT_FORCE_MODEL,
            lag_samples=round(lag_ms * 1e-3 / used.period_s),
            random_walk_n2_per_sample=random_walk_n2_per_sample,
        )
        frames.sort(key=lambda pair: pair[0].log_time_ns)
        if smoother:
            derived, facts = _smooth_sensor(
                sensor, frames, used, mode=mode, random_walk_n2_per_sample=random_walk_n2_per_sample
            )
            models[sensor] = used
        else:
            derived, facts, final = _estimate_sensor(sensor, frames, used, settings, adapt)
            models[sensor] = final
        summary.sensors[sensor] = facts
        for log_time_ns, frame in derived:
            key = keys.stream_key(sensor, "force" if "force_n" in frame.channels else "deflection")
            out.append((log_time_ns, len(messages) + len(out), key, encode_frame(frame), frame))
    out.sort(key=lambda item: (item[0], item[1]))
    with SessionWriter(output_path) as writer:
        for name, record in metadata.items():
            if not name.startswith(MODEL_METADATA_PREFIX):
                writer.write_metadata(name, dict(record))  # copied unchanged
        for sensor, used in models.items():
            writer.write_model(sensor, used.to_json())
        writer.write_metadata(
            "microforce.estimate",
            {
                "input": str(input_path),
                "mode": mode,
                "force_model": (force_model or DEFAULT_FORCE_MODEL) if mode == "force" else None,
                "lag_ms": lag_ms,
                "adapt": adapt is not None,
                "smoother": smoother,
                "random_walk_n2_per_sample": random_walk_n2_per_sample,
                "sensors": summary.sensors,
            },
        )
        by_key = {m.key: m.encoding for m in messages}
        for log_time_ns, _order, key, payload, new in out:
            if new is not None:
                writer.write_frame(key, payload, log_time_ns=log_time_ns, frame=new)
                summary.written_frames += 1
            elif by_key.get(key) == "json":
                writer.write_json(key, payload, log_time_ns=log_time_ns)
                summary.copied_messages += 1
            else:
                original = decode_frame(payload)
                writer.write_frame(key, payload, log_time_ns=log_time_ns, frame=original)
                summary.copied_messages += 1
    log.info(
        "re-estimated %d sensor(s) of %s into %s (%s mode%s): %s",
        len(adc_by_sensor),
        input_path,
        output_path,
        mode,
        ", smoothed" if smoother else "",
        json.dumps(summary.sensors),
    )
    return summary


def _estimate_sensor(
    sensor: str,
    frames: list[tuple[RecordedMessage, Frame]],
    model: Model,
    settings: Settings,
    adapt: AdaptSettings | None,
) -> tuple[list[tuple[int, Frame]], dict[str, Any], Model]:
    """The live estimator's core over the recorded frames, in order."""
    est = SensorEstimator(sensor, model, settings, adapt=adapt, adapt_in_line=True)
    stats = est.own_intake.stats
    derived: list[tuple[int, Frame]] = []
    accepted = 0

    def keep(batch: Batch, log_time_ns: int) -> None:
        for estimates in batch.estimates:
            derived.append((log_time_ns, estimates.deflection))
            if estimates.force is not None:
                derived.append((log_time_ns, estimates.force))

    last_time = 0
    for message, frame in frames:
        result = est.process_frame(frame)
        last_time = message.log_time_ns
        if isinstance(result, Rejection):
            continue
        accepted += 1
        keep(result, message.log_time_ns)
    keep(est.flush(), last_time)
    est.close()
    if frames and accepted == 0:
        reasons = ", ".join(f"{k}: {v}" for k, v in stats.rejected_reasons.items())
        raise RecordingError(f"{sensor}: every adc frame was rejected ({reasons})")
    info = est.info()
    facts = {
        "adc_frames": len(frames),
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
    return derived, facts, est.model()


def _smooth_sensor(
    sensor: str,
    frames: list[tuple[RecordedMessage, Frame]],
    model: Model,
    *,
    mode: str,
    random_walk_n2_per_sample: float | None,
) -> tuple[list[tuple[int, Frame]], dict[str, Any]]:
    """Each run of contiguous accepted frames (the intake's rule), RTS-smoothed."""
    stats = StreamStats("adc", "in", sensor=sensor)
    intake = Intake(
        stats,
        sensor=sensor,
        require=ADC_CHANNELS,
        period_ns=model.period_s * 1e9,
        reject_clipped=True,
        require_finite=True,
    )
    d = design(model, mode, random_walk_n2_per_sample=random_walk_n2_per_sample)
    runs: list[_Run] = []
    for message, frame in frames:
        accepted = intake.accept_frame(frame)
        if accepted is None:
            continue
        if accepted.continuity.link is not Link.NEXT or not runs:
            runs.append(_Run())
        runs[-1].frames.append((message, frame))
    if frames and not runs:
        reasons = ", ".join(f"{k}: {v}" for k, v in stats.rejected_reasons.items())
        raise RecordingError(f"{sensor}: every adc frame was rejected ({reasons})")
    derived: list[tuple[int, Frame]] = []
    for run in runs:
        u = np.concatenate([f.channels["v_in_v"] for _m, f in run.frames])
        v = np.concatenate([f.channels["v_out_v"] for _m, f in run.frames])
        est = estimate_arrays(
            model,
            u,
            v,
            mode=mode,
            smoother=True,
            random_walk_n2_per_sample=random_walk_n2_per_sample,
        )
        start = 0
        for message, frame in run.frames:
            part = slice(start, start + frame.n_samples)
            start += frame.n_samples
            derived.append(
                (
                    message.log_time_ns,
                    derived_frame(
                        frame,
                        {
                            "deflection_m": est["deflection_m"][part],
                            "sigma_m": est["sigma_m"][part],
                        },
                    ),
                )
            )
            if d.C_force is not None:
                derived.append(
                    (
                        message.log_time_ns,
                        derived_frame(
                            frame,
                            {"force_n": est["force_n"][part], "sigma_n": est["sigma_n"][part]},
                        ),
                    )
                )
    facts = {
        "adc_frames": len(frames),
        "runs": len(runs),
        "rejected": dict(stats.rejected_reasons),
        "model": model.name,
    }
    return derived, facts
