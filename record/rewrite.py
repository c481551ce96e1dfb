"""Writing a new recording from existing ones (`filter`, `merge`): the messages unchanged,
with their times and sequence, the metadata carried over, and a record of what was done.

The ``microforce.stats`` record of a source describes the source's live counts, not the new
file, and is not carried over (`microforce info` counts the new file); a
``microforce.derived`` record names the command and the sources instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from microforce.bus.errors import ConfigError
from microforce.record.layout import STATS_METADATA
from microforce.record.reader import RecordedMessage
from microforce.record.writer import SessionWriter

DERIVED_METADATA = "microforce.derived"


def check_output(output: Path, sources: list[Path], *, overwrite: bool) -> None:
    """-o must be a new .mcap file in an existing directory, and none of the sources."""
    if output.suffix != ".mcap":
        raise ConfigError(f"-o {output}: the output must end in .mcap")
    if not output.parent.is_dir():
        raise ConfigError(f"-o {output}: directory {output.parent} does not exist")
    for source in sources:
        if not source.is_file():
            raise ConfigError(f"{source}: no such file")
        if output.exists() and output.resolve() == source.resolve():
            raise ConfigError(f"-o {output}: is one of the inputs")
    if output.exists() and not overwrite:
        raise ConfigError(f"-o {output}: exists; give --overwrite to replace it")


def copy_metadata(writer: SessionWriter, metadata: Mapping[str, Mapping[str, str]]) -> None:
    for name, record in metadata.items():
        if name != STATS_METADATA:
            writer.write_metadata(name, dict(record))


def write_derived(writer: SessionWriter, command: str, **facts: Any) -> None:
    writer.write_metadata(DERIVED_METADATA, {"command": command, **facts})


def copy_message(writer: SessionWriter, message: RecordedMessage) -> None:
    writer.write_raw(
        message.key,
        message.encoding,
        message.payload,
        log_time_ns=message.log_time_ns,
        publish_time_ns=message.publish_time_ns,
        sequence=message.sequence,
    )
