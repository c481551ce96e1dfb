"""`microforce merge A.mcap B.mcap ... -o OUT.mcap`: recordings (a rotated recording's
segments, or recordings of the same session) back into one.

The inputs' messages are merged by receive time (log_time; ties keep the inputs' order), a
k-way merge that holds one message per input: bounded memory for any size. A frame already
written (the same key, seq and acquisition time) is a duplicate and dropped, counted: two
recorders of one session overlap, rotated segments do not. Duplicates are looked for among
the last `DUPLICATE_WINDOW` frames of each stream, where overlapping recordings put them
(their receive times differ by the network's latency, not by minutes). The run metadata is
the first input's, the models are every input's (a later one replaces an earlier one of the
same sensor); a ``microforce.derived`` record names the inputs. The report says, per stream,
the gaps left: a segment missing from the inputs shows there.
"""

from __future__ import annotations

import heapq
import logging
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError, FrameError
from microforce.bus.frame import decode_header
from microforce.bus.process import run_main
from microforce.bus.progress import Progress
from microforce.record.layout import RUN_METADATA
from microforce.record.reader import RecordedMessage, read_info, read_messages, read_metadata
from microforce.record.rewrite import check_output, copy_message, copy_metadata, write_derived
from microforce.record.summary import Summary
from microforce.record.writer import SessionWriter

log = logging.getLogger("microforce")
DUPLICATE_WINDOW = 4096
"""Frames per stream remembered to recognise a duplicate (a few seconds at 25 kHz in 250-sample
frames; the memory is bounded by this times the number of streams)."""


@dataclass(frozen=True)
class MergeConfig:
    sources: tuple[Path, ...]
    output: Path
    overwrite: bool = False
    progress: bool = True


def parse_args(argv: list[str] | None) -> MergeConfig:
    parser = parser_for("merge", "recordings (rotated segments) back into one")
    parser.add_argument("sources", type=Path, nargs="+", metavar="IN.mcap")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.mcap")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing -o")
    parser.add_argument("--no-progress", action="store_true", help="no progress on stderr")
    args = parser.parse_args(argv)
    sources = tuple(args.sources)
    if len({s.resolve() for s in sources}) != len(sources):
        raise ConfigError("an input is given twice")
    check_output(args.output, list(sources), overwrite=args.overwrite)
    return MergeConfig(sources, args.output, args.overwrite, progress=not args.no_progress)


class Duplicates:
    """Recognises a frame seen among the last `window` frames of its stream."""

    def __init__(self, window: int = DUPLICATE_WINDOW) -> None:
        self.window = window
        self.seen: dict[str, OrderedDict[tuple[int, int], None]] = {}
        self.dropped = 0

    def is_duplicate(self, message: RecordedMessage) -> bool:
        try:
            header = decode_header(message.payload)
        except FrameError:
            return False  # counted as damaged by whoever decodes it
        ident = (header.seq, header.t0_ns)
        recent = self.seen.setdefault(message.key, OrderedDict())
        if ident in recent:
            self.dropped += 1
            return True
        recent[ident] = None
        if len(recent) > self.window:
            recent.popitem(last=False)
        return False


def merged(sources: tuple[Path, ...]) -> Iterator[RecordedMessage]:
    """Every message of every source, by log time (ties: the sources' order)."""
    streams = [read_messages(source) for source in sources]
    yield from heapq.merge(*streams, key=lambda m: m.log_time_ns)


def run(config: MergeConfig) -> int:
    total = 0
    metadata: dict[str, dict[str, str]] = {}
    for index, source in enumerate(config.sources):
        total += sum(read_info(source).counts.values())
        for name, record in read_metadata(source).items():
            if name == RUN_METADATA and index > 0:
                continue  # the first input's run describes the merged session
            metadata[name] = dict(record)
    duplicates = Duplicates()
    written = Summary()
    with (
        SessionWriter(config.output) as writer,
        Progress("merge", total=total, unit="msg", enabled=config.progress) as progress,
    ):
        copy_metadata(writer, metadata)
        write_derived(writer, "merge", sources=[str(s) for s in config.sources])
        for message in progress.track(merged(config.sources)):
            if message.is_frame and duplicates.is_duplicate(message):
                continue
            copy_message(writer, message)
            written.add(message)
    for key, count in sorted(written.streams.items()):
        (log.warning if count.gaps else log.info)(
            "%s: %d frames (seq %s..%s), %d gap(s), %d frame(s) missing",
            key,
            count.frames,
            count.first_seq,
            count.last_seq,
            count.gaps,
            count.lost_frames,
        )
    log.info(
        "wrote %s: %d messages from %d file(s), %d duplicate frame(s) dropped",
        config.output,
        written.messages,
        len(config.sources),
        duplicates.dropped,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("merge", lambda: run(parse_args(argv)))
