"""The models a recording holds, read one way for every command.

The recorder asks the live estimator for the model of each sensor it sees and stores it as
metadata ``microforce.model.<sensor>`` (the model file's JSON under ``json``). A model that
cannot be read (damaged, or of a schema this version does not know) is logged as an error,
one line, and left out: the recording's data stay usable, and the caller decides what to
use instead (and says so).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

from microforce.bus.errors import ModelError
from microforce.bus.model import Model, model_from_json
from microforce.record.layout import MODEL_METADATA_PREFIX

log = logging.getLogger("microforce")
Metadata = Mapping[str, Mapping[str, str]]


def recorded_models(metadata: Metadata, *, source: str | Path) -> dict[str, Model]:
    """Every readable model in a recording's metadata, by sensor."""
    models: dict[str, Model] = {}
    for name, record in metadata.items():
        if not name.startswith(MODEL_METADATA_PREFIX):
            continue
        sensor = name[len(MODEL_METADATA_PREFIX) :]
        model = _read(record, sensor, source)
        if model is not None:
            models[sensor] = model
    return models


def recorded_model(metadata: Metadata, sensor: str, *, source: str | Path) -> Model | None:
    """The model recorded for `sensor`, or None (none recorded, or unreadable: logged)."""
    record = metadata.get(MODEL_METADATA_PREFIX + sensor)
    return None if record is None else _read(record, sensor, source)


def _read(record: Mapping[str, str], sensor: str, source: str | Path) -> Model | None:
    text = record.get("json")
    if text is None:
        log.error("%s: the model of %s has no json entry; ignored", source, sensor)
        return None
    try:
        return model_from_json(text, source=f"{source} (model of {sensor})")
    except ModelError as error:
        log.error("%s: ignored the model of %s: %s", source, sensor, error)
        return None
