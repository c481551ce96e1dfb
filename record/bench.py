"""`microforce bench recorder`: sustained recording throughput with zero loss, and size.

A real `microforce record` process records ``--streams`` adc streams (one per sensor,
``b000``...; realistic frames from the simulated front end: a 10 V 50 Hz sine drive, the
paper's noise, 16- and 24-bit ADCs) that this process publishes through a local router as
fast as the recorder takes them (BLOCK: the publisher slows to the recorder, nothing is
dropped), for ``--secs`` seconds. Then the file is read back: every stream must hold every
frame published, seq consecutive (``lost_frames`` must be 0).

Figures:
- ``samples_per_s``: stream-samples (one time point of one stream, two channel values)
  written per second, from the file's first to last receive time; ``goal_samples_per_s``:
  400 streams at 25 kHz; ``streams_at_25khz``: how many 25 kHz streams that sustains.
- ``bytes_per_sample``: file size / stream-samples (zstd, ``compression_ratio`` against the
  frame bytes).
- ``baseline_samples_per_s``: the raw Python mcap Writer (same chunk size and compression)
  writing the same payloads in this process, no Zenoh, no validation; ``ratio`` = the
  recorder over it. ``core_samples_per_s`` / ``core_ratio``: the recorder's own code
  (`Recorder.handle`: decode, validate, count, write to a file) in this process, no Zenoh.
- ``mcap_core_frames``: the adc frames @mcap/core (the TypeScript reader, tests/js) reads
  back from the file, every CRC checked (null, with why, when it is not installed).
- ``recorder_cpu_us_per_frame`` and ``publisher_cpu_us_per_frame``: CPU time (all threads)
  the recorder process and this publishing process spent per frame while publishing: what
  the figures above cost, independent of how loaded the machine is; ``machine_load_1m``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from io import BytesIO
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from microforce.bus import keys
from microforce.bus.cli import parser_for
from microforce.bus.errors import NoAnswerError
from microforce.bus.frame import FIXED_HEADER, encode_frame
from microforce.bus.localrouter import local_router
from microforce.bus.process import host_name, stop_child
from microforce.bus.procinfo import Usage, usage
from microforce.bus.session import ZenohOptions, flush, open_session
from microforce.bus.watch import StatusWatch
from microforce.record.reader import read_messages
from microforce.record.replay import matched

RATE_HZ = 25_000
GOAL_STREAMS = 400
SEQ_T0 = struct.Struct("<Qq")  # seq and t0_ns, at offset 8 of a frame
POOL = 64  # distinct frames per stream: more than a chunk holds, so zstd sees no repeats


def parse(argv: list[str]) -> argparse.Namespace:
    parser = parser_for("bench recorder", "sustained recording throughput and size")
    parser.add_argument("--streams", type=int, default=GOAL_STREAMS)
    parser.add_argument("--frame-samples", type=int, default=2500, help="samples per frame")
    parser.add_argument("--secs", type=float, default=10.0, help="publishing time")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    return parser.parse_args(argv)


def frame_pool(frame_samples: int) -> list[bytes]:
    from microforce.acquire.frontend import FrontEnd, FrontEndConfig
    from microforce.acquire.profiles import parse_profile

    front = FrontEnd(
        FrontEndConfig(
            sensor="b000",
            voltage=parse_profile("sine:10:50"),
            frame_samples=frame_samples,
            seed=1,
        ),
        start_ns=time.time_ns(),
    )
    return [encode_frame(front.next_frames()[0]) for _ in range(POOL)]


def for_sensor(template: bytes, sensor: str) -> bytearray:
    """The template frame, renamed to `sensor` (same length: the ids are 4 characters)."""
    out = bytearray(template)
    start = FIXED_HEADER.size
    out[start : start + len(sensor)] = sensor.encode("ascii")
    return out


def baseline(payloads: list[bytes], frame_samples: int, secs: float, compression: str) -> float:
    """Raw mcap Writer throughput on the same payloads, samples/s."""
    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(
        compression, CompressionType.NONE
    )
    writer = Writer(BytesIO(), chunk_size=256 << 10, compression=kind)
    writer.start()
    schema = writer.register_schema("x", "x", b"")
    channels = [writer.register_channel(f"c{i}", "x", schema) for i in range(GOAL_STREAMS)]
    count = 0
    start = time.perf_counter()
    while time.perf_counter() - start < secs:
        for i, payload in enumerate(payloads):
            writer.add_message(channels[i % len(channels)], log_time=count, data=payload,
                               publish_time=count)  # fmt: skip
            count += 1
    elapsed = time.perf_counter() - start
    writer.finish()
    return count * frame_samples / elapsed


def core_rate(payloads: list[bytes], frame_samples: int, secs: float, workdir: Path) -> float:
    """The recorder's own code (validate, count, write) on the same payloads, in-process,
    to a file: samples/s without Zenoh, the router or the publisher sharing the CPU."""
    from microforce.bus.status import StatusBoard
    from microforce.record.recorder import Recorder, SegmentedWriter

    writer = SegmentedWriter(workdir / "core.mcap", run_metadata={}, chunk_size=256 << 10)
    recorder = Recorder(writer, StatusBoard("record"))
    streams = [(f"{keys.ROOT}/b{i:03d}/adc", f"b{i:03d}") for i in range(GOAL_STREAMS)]
    period = frame_samples * 40_000
    t0 = time.time_ns()
    count = 0
    start = time.perf_counter()
    while time.perf_counter() - start < secs:
        seq = count // GOAL_STREAMS
        index = count % GOAL_STREAMS
        payload = for_sensor(payloads[(seq + 7 * index) % len(payloads)], streams[index][1])
        SEQ_T0.pack_into(payload, 8, seq, t0 + seq * period)  # consecutive: no clock step
        recorder.handle(streams[index][0], bytes(payload), time.time_ns())
        count += 1
    elapsed = time.perf_counter() - start
    writer.finish()
    return count * frame_samples / elapsed


def run(argv: list[str]) -> dict[str, Any]:
    args = parse(argv)
    n = args.frame_samples
    pool = frame_pool(n)
    sensors = [f"b{i:03d}" for i in range(args.streams)]
    workdir = Path(tempfile.mkdtemp(prefix="microforce-bench-recorder-"))
    output = workdir / "bench.mcap"
    published: dict[str, int] = {}
    with local_router() as endpoint:
        recorder = subprocess.Popen(
            [sys.executable, "-m", "microforce", "record", "-o", str(output), "--connect",
             endpoint, "--key", f"{keys.ROOT}/*/adc", "--compression", args.compression],
            stdin=subprocess.DEVNULL,
            stderr=open(workdir / "record.err", "wb"),  # noqa: SIM115 - closed with the process
        )  # fmt: skip
        try:
            with open_session(ZenohOptions(mode="client", connect=(endpoint,))) as session:
                status = StatusWatch(session, keys.status_key("*", "record"))
                token = keys.liveliness_key("record", host_name(), recorder.pid)
                _wait(lambda: any(r.ok for r in session.liveliness().get(token, timeout=1)), 20)
                pubs = [keys.declare_stream_publisher(session, s, keys.ADC) for s in sensors]
                _wait(lambda: all(matched(p) for p in pubs), 20)
                frames = {s: [for_sensor(p, s) for p in pool] for s in sensors}
                period = n * 40_000
                t0 = time.time_ns()
                seq = 0
                cpu_before = (usage(recorder.pid), usage(os.getpid()))
                start = time.monotonic()
                while time.monotonic() - start < args.secs:
                    for index, sensor in enumerate(sensors):
                        # Neighbours in a chunk carry different data, as real sensors do.
                        payload = frames[sensor][(seq + 7 * index) % POOL]
                        SEQ_T0.pack_into(payload, 8, seq, t0 + seq * period)
                        pubs[index].put(bytes(payload))
                    seq += 1
                for sensor in sensors:
                    published[sensor] = seq
                flush(session)
                last = _final_seqs(status, sensors, seq - 1, timeout_secs=60)
                cpu_after = (usage(recorder.pid), usage(os.getpid()))
                for pub in pubs:
                    pub.undeclare()
        finally:
            stop_child(recorder, 60, name="the recorder")
    lost, counted = 0, 0
    first_log, last_log = None, None
    expected = dict.fromkeys(sensors, 0)
    out_of_order = 0
    for message in read_messages(output):
        if not message.is_frame:
            continue
        sensor = message.key.split("/")[1]
        if message.sequence != expected[sensor]:
            out_of_order += 1
        expected[sensor] = message.sequence + 1
        counted += 1
        first_log = message.log_time_ns if first_log is None else first_log
        last_log = message.log_time_ns
    lost = sum(published.values()) - counted
    mcap_core = _read_with_mcap_core(output)
    size = output.stat().st_size
    samples = counted * n
    span_s = ((last_log or 0) - (first_log or 0)) / 1e9 or float("nan")
    rate = samples / span_s
    base = baseline(pool, n, secs=3.0, compression=args.compression)
    core = core_rate(pool, n, 3.0, workdir)
    frame_bytes = len(pool[0])
    result = {
        "streams": args.streams,
        "compression": args.compression,
        "frame_samples": n,
        "frames_published": sum(published.values()),
        "frames_recorded": counted,
        "lost_frames": lost + out_of_order,
        "recorder_last_seq_seen": last,
        "samples_per_s": round(rate),
        "goal_samples_per_s": GOAL_STREAMS * RATE_HZ,
        "streams_at_25khz": round(rate / RATE_HZ, 1),
        "messages_per_s": round(counted / span_s),
        "bytes_per_sample": round(size / samples, 3),
        "compression_ratio": round(counted * frame_bytes / size, 3),
        "file_bytes": size,
        "baseline_samples_per_s": round(base),
        "ratio": round(rate / base, 3),
        "core_samples_per_s": round(core),
        "core_ratio": round(core / base, 3),
        "recorder_cpu_us_per_frame": _cpu_per_frame(cpu_before[0], cpu_after[0], counted),
        "publisher_cpu_us_per_frame": _cpu_per_frame(cpu_before[1], cpu_after[1], counted),
        "machine_load_1m": round(os.getloadavg()[0], 2),
        **mcap_core,
    }
    shutil.rmtree(workdir, ignore_errors=True)
    return result


def _read_with_mcap_core(path: Path) -> dict[str, Any]:
    """The file read back whole by @mcap/core (tests/js, when installed: `npm ci --prefix
    tests/js`), every CRC checked: the frames it read (indexed), or why it could not."""
    script = Path(__file__).resolve().parents[1] / "tests" / "js" / "count.mjs"
    node = shutil.which("node")
    if node is None or not (script.parent / "node_modules" / "@mcap" / "core").is_dir():
        return {"mcap_core_frames": None, "mcap_core": "not installed (npm ci --prefix tests/js)"}
    result = subprocess.run(
        [node, "--max-old-space-size=4096", str(script), str(path)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    if result.returncode != 0:
        lines = result.stderr.strip().splitlines()
        return {"mcap_core_frames": None, "mcap_core": lines[-1] if lines else "failed"}
    indexed = json.loads(result.stdout)["indexed"]
    frames = sum(n for topic, n in indexed.items() if topic.endswith("/adc"))
    return {"mcap_core_frames": frames, "mcap_core": "read whole, CRCs checked"}


def _cpu_per_frame(before: Usage | None, after: Usage | None, frames: int) -> float | None:
    if before is None or after is None or frames == 0:
        return None
    return round((after.cpu_secs - before.cpu_secs) / frames * 1e6, 2)


def _wait(predicate: Any, timeout_secs: float) -> None:
    deadline = time.monotonic() + timeout_secs
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError("bench recorder: timed out waiting for the recorder")
        time.sleep(0.05)


def _final_seqs(status: StatusWatch, sensors: list[str], final: int, *, timeout_secs: float) -> int:
    """Wait until the recorder's status shows `final` for every stream; the lowest seen."""

    def lowest() -> int:
        seen = [status.last_seq("record", "adc", sensor) for sensor in sensors]
        return min(-1 if s is None else s for s in seen)

    with contextlib.suppress(NoAnswerError):
        status.wait(
            lambda _w: True if lowest() >= final else None,
            timeout_secs=timeout_secs,
            what=f"every stream recorded up to seq {final}",
        )
    return lowest()


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    print(run(sys.argv[1:]))
