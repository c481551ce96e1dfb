"""info, cat, filter, merge and the Foxglove export, on a real session recorded twice by
real recorders (one of them rotating), checked against the recording itself and against
readers that are not ours (mcap's protobuf decoder)."""

from __future__ import annotations

import hashlib
import json
import random
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from microforce import record
from microforce.bus.localrouter import free_port, port_open
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from microforce.record.reader import read_messages, read_metadata
from tests.conftest import Launcher, wait_until

pytestmark = pytest.mark.e2e
STREAMS = ("adc", "truth", "deflection", "force")
KEYS = tuple(f"microforce/s1/{s}" for s in STREAMS)
LAST_SEQ = 299  # 3 s of 10 ms frames


@dataclass(frozen=True)
class Session:
    whole: Path
    segments: list[Path]
    tmp: Path
    launcher: Launcher


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Session]:
    """One real 3 s session (acquire, estimate), recorded whole and rotated every 64 KiB."""
    tmp = tmp_path_factory.mktemp("verbs")
    launcher = Launcher(tmp)
    try:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        router = launcher.start("router", "--listen", endpoint)
        wait_until(lambda: port_open(port) or router.popen.poll() is not None, 15, "router")
        net = ("--connect", endpoint)
        whole, rotated = tmp / "whole.mcap", tmp / "rot.mcap"
        with open_session(ZenohOptions(mode="client", connect=(endpoint,))) as zs:
            watch = StatusWatch(zs)
            recorders = [
                launcher.start("record", "-o", str(whole), "--sensor", "s1", *net),
                launcher.start(
                    "record", "-o", str(rotated), "--sensor", "s1", "--rotate-size", "64K", *net
                ),
            ]
            launcher.start("estimate", "--sensor", "s1", *net)

            def recorded(pid: int) -> bool:
                status = next((s for s in watch.all() if s.pid == pid), None)
                if status is None:
                    return False
                return all(
                    name in status.streams and status.streams[name].last_seq == LAST_SEQ
                    for name in STREAMS
                )

            wait_until(
                lambda: sum(1 for s in watch.all() if s.process in ("record", "estimate")) >= 3,
                30,
                "the recorders and the estimator",
            )
            acquire = launcher.start(
                "acquire", "--duration", "3", "--seed", "2", "--force", "step:1e-3@1.5", *net
            )
            assert acquire.wait(60) == 0, acquire.stderr()
            wait_until(lambda: all(recorded(r.pid) for r in recorders), 30, "every frame stored")
            for proc in recorders:
                assert proc.stop() == 0, proc.stderr()
            watch.close()
        segments = sorted(tmp.glob("rot*.mcap"))
        yield Session(whole, segments, tmp, launcher)
    finally:
        launcher.stop_all()


def run_json(s: Session, *args: str) -> Any:
    result = s.launcher.run(*args)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def payloads(path: Path, key: str) -> list[bytes]:
    return [m.payload for m in read_messages(path, keys=[key])]


def test_info_counts_equal_the_exported_arrays(session: Session) -> None:
    info = run_json(session, "info", str(session.whole), "--json")
    out = session.tmp / "whole.npz"
    result = session.launcher.run("export", str(session.whole), "-o", str(out))
    assert result.returncode == 0, result.stderr
    with np.load(out) as npz:
        for key in KEYS:
            stream = info["streams"][key]
            seq = npz[f"{key}/frame_seq"]
            assert stream["frames"] == seq.shape[0] == LAST_SEQ + 1
            assert stream["samples"] == npz[f"{key}/t_ns"].shape[0]
            assert stream["gaps"] == int(np.count_nonzero(np.diff(seq.astype(np.int64)) != 1))
            np.testing.assert_allclose(stream["rate_hz"], 25000.0, rtol=1e-9)
    np.testing.assert_allclose(info["duration_s"], 3.0, rtol=1e-9)
    assert info["sensors"] == ["s1"] and info["run"]["command"][:2] == ["microforce", "record"]
    assert "microforce/s1/status/acquire" in info["status"]
    # The recorder's own stats: the rate over the file, not the last second's (0 at the end).
    stats = json.loads(read_metadata(session.whole)["microforce.stats"]["streams"])
    for name in STREAMS:
        np.testing.assert_allclose(stats[f"s1/{name}"]["rate_hz"], 25000.0, rtol=1e-6)


def test_merge_of_the_rotated_segments_equals_the_whole_recording(session: Session) -> None:
    assert len(session.segments) >= 3  # rotation really happened
    shuffled = list(session.segments)
    random.Random(3).shuffle(shuffled)
    merged = session.tmp / "merged.mcap"
    result = session.launcher.run("merge", *map(str, shuffled), "-o", str(merged))
    assert result.returncode == 0, result.stderr
    for key in KEYS:
        assert payloads(merged, key) == payloads(session.whole, key), key
    info = run_json(session, "info", str(merged), "--json")
    assert all(info["streams"][k]["gaps"] == 0 for k in KEYS)


def test_merge_drops_the_frames_two_files_share(session: Session) -> None:
    part = session.tmp / "part.mcap"
    assert (
        session.launcher.run(
            "filter", str(session.whole), "-o", str(part), "--start", "1", "--end", "2"
        ).returncode
        == 0
    )
    merged = session.tmp / "with-part.mcap"
    result = session.launcher.run("merge", str(session.whole), str(part), "-o", str(merged))
    assert result.returncode == 0, result.stderr
    assert "400 duplicate frame(s) dropped" in result.stderr  # 100 frames of 4 streams
    for key in KEYS:
        assert payloads(merged, key) == payloads(session.whole, key), key


def test_filter_keeps_exactly_the_frames_in_the_window(session: Session) -> None:
    out = session.tmp / "window.mcap"
    result = session.launcher.run(
        "filter", str(session.whole), "-o", str(out), "--start", "0.75", "--end", "2.25",
        "--key", KEYS[3], "--key", KEYS[0],
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    frames = [m for m in read_messages(session.whole) if m.is_frame]
    origin = min(m.publish_time_ns for m in frames)
    for key in KEYS:
        wanted = [
            m.payload
            for m in frames
            if m.key == key and 0.75e9 <= m.publish_time_ns - origin < 2.25e9
        ]
        got = payloads(out, key) if key in (KEYS[0], KEYS[3]) else []
        assert got == (wanted if key in (KEYS[0], KEYS[3]) else []), key
    assert len(payloads(out, KEYS[3])) == 150


def test_the_foxglove_export_decodes_with_mcaps_protobuf_reader(session: Session) -> None:
    out = session.tmp / "foxglove.mcap"
    result = session.launcher.run(
        "export", str(session.whole), "-o", str(out), "--format", "foxglove"
    )
    assert result.returncode == 0, result.stderr
    force = record.load(session.whole).stream("s1", "force")
    t_ns, values, sigma = [], [], []
    with open(out, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert schemas[KEYS[3]].encoding == "protobuf"
        assert schemas[KEYS[3]].name == "microforce.foxglove.ForceSample"
        for _schema, _channel, message, decoded in reader.iter_decoded_messages(topics=[KEYS[3]]):
            assert message.log_time == decoded.t_ns  # the acquisition timeline
            t_ns.append(decoded.t_ns)
            values.append(decoded.force_n)
            sigma.append(decoded.sigma_n)
    order = np.argsort(t_ns, kind="stable")
    np.testing.assert_array_equal(np.asarray(t_ns)[order], force.t_ns)
    np.testing.assert_array_equal(np.asarray(values)[order], force.channels["force_n"])
    np.testing.assert_array_equal(np.asarray(sigma)[order], force.channels["sigma_n"])
    info = run_json(session, "info", str(session.whole), "--json")
    assert len(t_ns) == info["streams"][KEYS[3]]["samples"]


def test_the_foxglove_export_decimates_only_when_asked(session: Session) -> None:
    out = session.tmp / "foxglove-1k.mcap"
    result = session.launcher.run(
        "export", str(session.whole), "-o", str(out), "--max-rate-hz", "1000", "--key", KEYS[3]
    )
    assert result.returncode == 0, result.stderr
    force = record.load(session.whole).stream("s1", "force")
    with open(out, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        kept = [(d.t_ns, d.force_n) for *_, d in reader.iter_decoded_messages()]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(metadata["microforce.export"]["one_sample_in"]) == {KEYS[3]: 25}
    np.testing.assert_array_equal([t for t, _ in kept], force.t_ns[::25])
    np.testing.assert_array_equal([v for _, v in kept], force.channels["force_n"][::25])


def test_cat_prints_frames_as_lines(session: Session) -> None:
    result = session.launcher.run(
        "cat", str(session.whole), "--key", KEYS[3], "--json", "--limit", "3"
    )
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    force = record.load(session.whole).stream("s1", "force")
    assert [line["seq"] for line in lines] == [0, 1, 2]
    np.testing.assert_array_equal(lines[0]["force_n"], force.channels["force_n"][:250])
    np.testing.assert_array_equal(lines[0]["t_ns"], force.t_ns[:250])
    text = session.launcher.run("cat", str(session.whole), "--limit", "5")
    assert text.returncode == 0 and len(text.stdout.splitlines()) == 5


def test_record_refuses_an_existing_file(session: Session) -> None:
    before = hashlib.sha256(session.whole.read_bytes()).hexdigest()
    result = session.launcher.run(
        "record", "-o", str(session.whole), "--connect", "tcp/127.0.0.1:1"
    )
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert "exists" in line and "--overwrite" in line, line
    assert hashlib.sha256(session.whole.read_bytes()).hexdigest() == before
    up = session.launcher.run("up", "-o", str(session.whole), "--duration", "1")
    assert up.returncode == 2 and "--overwrite" in up.stderr
    assert hashlib.sha256(session.whole.read_bytes()).hexdigest() == before
