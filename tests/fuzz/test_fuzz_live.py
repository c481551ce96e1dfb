"""Live fuzzing: mutated adc payloads on a live sensor's key, mutated status messages and
mutated control requests, at the real estimator, recorder, visualiser and a replay under
control; none of them may be stopped, and each still takes valid frames afterwards.

The payloads come from a seeded mutator (hypothesis drives the in-process targets; here the
cases are sent over a real router, so they are generated up front): MICROFORCE_FUZZ_EXAMPLES
of each kind under `make fuzz`, a short slice in the suite.
"""

from __future__ import annotations

import json
import os
import random
import struct
from pathlib import Path

import numpy as np
import pytest

from microforce.bus import keys
from microforce.bus.frame import FIXED_HEADER, Frame, encode_frame
from microforce.bus.messages import Status
from microforce.bus.session import ZenohOptions, flush, open_session
from microforce.bus.watch import StatusWatch
from microforce.record.writer import SessionWriter
from tests.conftest import Launcher, Router, wait_until

pytestmark = [pytest.mark.fuzz, pytest.mark.integration]
CASES = max(300, int(os.environ.get("MICROFORCE_FUZZ_EXAMPLES", "0")))
PERIOD_NS = 40_000


def adc_frame(seq: int, t0_ns: int, sensor: str = "s1") -> bytes:
    rng = np.random.default_rng(seq)
    return encode_frame(
        Frame(
            sensor=sensor, seq=seq, t0_ns=t0_ns + seq * 250 * PERIOD_NS, period_ns=PERIOD_NS,
            channels={"v_in_v": rng.standard_normal(250) * 0.01,
                      "v_out_v": rng.standard_normal(250) * 1e-4},
        )
    )  # fmt: skip


FIELDS = [(4, "<B"), (5, "<B"), (6, "<H"), (8, "<Q"), (16, "<q"), (24, "<q"), (32, "<I"),
          (36, "<H"), (38, "<B")]  # fmt: skip


def mutate(r: random.Random, base: bytes) -> bytes:
    """Bit flips, random bytes, extreme header fields, cuts, tails and NaN/inf samples."""
    data = bytearray(base)
    for _ in range(r.randint(1, 5)):
        kind = r.choice(("flip", "byte", "field", "field", "cut", "extend", "nan"))
        if not data:
            break
        if kind == "flip":
            data[r.randrange(len(data))] ^= 1 << r.randrange(8)
        elif kind == "byte":
            data[r.randrange(len(data))] = r.randrange(256)
        elif kind == "field" and len(data) >= FIXED_HEADER.size:
            offset, fmt = r.choice(FIELDS)
            bits = 8 * struct.calcsize(fmt)
            if fmt[-1] == "q":
                value = r.choice([-(1 << 63), (1 << 63) - 1, -1, r.randrange(-(1 << 63), 1 << 63)])
            else:
                value = r.choice([0, (1 << bits) - 1, r.randrange(1 << bits)])
            struct.pack_into(fmt, data, offset, value)
        elif kind == "cut":
            del data[r.randrange(len(data)) :]
        elif kind == "extend":
            data += r.randbytes(r.randint(1, 64))
        elif kind == "nan" and len(data) > 80:
            at = r.randrange(64, len(data) - 8) // 8 * 8
            data[at : at + 8] = struct.pack("<d", r.choice([np.nan, np.inf, -np.inf]))
    return bytes(data)


def test_no_payload_stops_a_process_that_reads_the_network(
    launcher: Launcher, router: Router, tmp_path: Path
) -> None:
    """After CASES mutated adc frames, status messages and control requests, the estimator,
    recorder, visualiser and replay still run, and record and estimate valid frames."""
    net = ["--connect", router.endpoint]
    source = tmp_path / "source.mcap"
    with SessionWriter(source) as writer:
        for seq in range(50):
            payload = adc_frame(seq, 1_700_000_000_000_000_000, sensor="r1")
            t0 = 1_700_000_000_000_000_000 + seq * 250 * PERIOD_NS
            frame = Frame("r1", seq, t0, PERIOD_NS, {"v_in_v": np.zeros(1)})  # times only
            writer.write_frame("microforce/r1/adc", payload, log_time_ns=t0, frame=frame)
    procs = {
        "record": launcher.start("record", "-o", str(tmp_path / "rec.mcap"), *net),
        "estimate": launcher.start("estimate", "--sensor", "s1", *net),
        "visualize": launcher.start("visualize", "--save", str(tmp_path / "v.rrd"), *net),
        "replay": launcher.start("replay", str(source), "--loop", "--speed", "0.5", *net),
    }
    r = random.Random(13)
    t0 = 1_700_000_000_000_000_000
    valid = [adc_frame(seq, t0) for seq in range(4)]
    good_status = Status(process="acquire", sensor="s1", host="h", pid=1, time_ns=1,
                         uptime_s=0.0, state="running", streams={}, info={}).to_json()  # fmt: skip
    good_control = json.dumps({"command": "status", "args": {}}).encode()
    with open_session(ZenohOptions(mode="client", connect=(router.endpoint,))) as session:
        watch = StatusWatch(session, keys.status_key("*", "*"))
        adc = keys.declare_stream_publisher(session, "s1", keys.ADC)
        wait_until(
            lambda: all(watch.latest(p) is not None for p in ("estimate", "replay")),
            60, "the estimator and the replay running",
        )  # fmt: skip
        # The recorder and the visualiser say so in their log once they take data (they
        # publish no status before a sensor shows up): fuzz only what is running.
        wait_until(lambda: "recording" in procs["record"].stderr(), 60, "the recorder running")
        wait_until(lambda: "showing" in procs["visualize"].stderr(), 60, "the visualiser up")
        for index in range(CASES):
            adc.put(mutate(r, valid[index % len(valid)]))
            if index % 4 == 0:
                session.put(keys.status_key("s1", "fuzz"), mutate(r, good_status))
            if index % 16 == 0:
                for reply in session.get(
                    "microforce/*/control/*", payload=mutate(r, good_control), timeout=2.0
                ):
                    _ = reply.ok  # an answer or a refusal, either is fine
        flush(session)
        for name, proc in procs.items():
            assert proc.popen.poll() is None, f"{name} stopped:\n{proc.stderr()[-2000:]}"
        # Valid frames afterwards (seq far above the fuzzed ones: a fresh start) still go in.
        base = 10_000_000
        for seq in range(base, base + 20):
            adc.put(adc_frame(seq, t0 + 3600 * 10**9 - base * 250 * PERIOD_NS))
        flush(session)
        for process in ("record", "estimate"):
            wait_until(
                lambda process=process: (watch.last_seq(process, "adc", "s1") or 0) >= base + 19,
                60, f"{process} to take the valid frames after the fuzzing",
            )  # fmt: skip
        watch.close()
        adc.undeclare()
    result = launcher.run("status", "--json", *net)
    assert result.returncode == 0, result.stderr
    for name, proc in procs.items():
        assert proc.popen.poll() is None, f"{name} stopped:\n{proc.stderr()[-2000:]}"
        assert proc.stop(timeout_secs=60) == 0, f"{name}:\n{proc.stderr()[-2000:]}"
