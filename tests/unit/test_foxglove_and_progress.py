"""The pure parts of the Foxglove messages and of the progress helper: decimation keeps
every Nth sample across frame boundaries, a message round-trips through its own schema, and
progress off a terminal is a log line every few seconds."""

from __future__ import annotations

import io
import logging
import time

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from microforce.bus.errors import RecordingError
from microforce.bus.frame import Frame
from microforce.bus.progress import Progress, busy
from microforce.record.foxglove_messages import (
    Decimator,
    decimation_for,
    field_name,
    frame_messages,
    message_name,
    sample_schema,
)

pytestmark = pytest.mark.unit


def test_decimation_keeps_every_nth_sample_across_frames() -> None:
    decimator = Decimator(3)
    picked: list[int] = []
    start = 0
    for size in (4, 5, 1, 7, 2):
        picked += [start + i for i in decimator.indices(size)]
        start += size
    assert picked == list(range(0, start, 3))
    assert decimation_for(40_000, 1000.0) == 25
    assert decimation_for(40_000, 0.0) == 1
    assert decimation_for(40_000, 30_000.0) == 1


def test_a_sample_message_decodes_from_its_schema_alone() -> None:
    schema = sample_schema("microforce/s1/force", ("force_n", "sigma_n"))
    assert schema.name == "microforce.foxglove.ForceSample"
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    decode = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    rng = np.random.default_rng(5)
    frame = Frame(
        "s1", 9, 1_000_000_000, 40_000, {"force_n": rng.normal(size=7), "sigma_n": rng.random(7)}
    )
    out = list(frame_messages(schema, frame, Decimator(2)))
    assert [t for t, _ in out] == [1_000_000_000 + i * 40_000 for i in (0, 2, 4, 6)]
    for (t_ns, data), index in zip(out, (0, 2, 4, 6), strict=True):
        message = decode.FromString(data)
        assert (message.t_ns, message.frame_seq) == (t_ns, 9)
        assert message.force_n == frame.channels["force_n"][index]
        assert message.sigma_n == frame.channels["sigma_n"][index]
    other = Frame("s1", 10, 2_000_000_000, 40_000, {"force_n": np.zeros(3)})
    with pytest.raises(RecordingError, match="channels changed"):
        list(frame_messages(schema, other, Decimator(1)))


def test_names_become_protobuf_names() -> None:
    assert message_name("microforce/s1/adc") == "AdcSample"
    assert message_name("rp/microforce/s2/truth") == "TruthSample"
    assert message_name("lab/bench-3/x") == "XSample"
    assert field_name("v-out") == "v_out" and field_name("3d") == "c_3d"


def test_progress_off_a_terminal_is_a_line_every_few_seconds(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="microforce")
    stream = io.StringIO()  # not a terminal
    with Progress("merge", total=10, unit="msg", stream=stream, line_secs=0.05) as progress:
        for _ in range(10):
            progress.update()
            time.sleep(0.02)
    lines = [r.getMessage() for r in caplog.records]
    assert lines and all(line.startswith("merge: ") for line in lines)
    assert lines[-1].startswith("merge: 100% (10/10 msg")
    assert stream.getvalue() == ""  # no bar drawn off a terminal
    caplog.clear()
    with busy("identify"):
        pass
    assert not caplog.records  # a short step says nothing
