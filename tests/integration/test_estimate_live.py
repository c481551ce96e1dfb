"""The live estimator, through a real router: many sensors, every kind of bad frame rejected
and counted while good frames keep flowing, the model served, control queries answered."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import zenoh

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus import keys
from microforce.bus.control import ask
from microforce.bus.errors import CommandRefusedError
from microforce.bus.frame import FLAG_CLIPPED, Frame, decode_frame, encode_frame
from microforce.bus.messages import ControlReply, ControlRequest, Status
from microforce.bus.model import model_from_json
from microforce.bus.session import ZenohOptions, open_session
from microforce.bus.watch import StatusWatch
from tests.conftest import Launcher, Router, wait_until

pytestmark = pytest.mark.integration


def with_nan(frame: Frame) -> Frame:
    v = frame.channels["v_out_v"].copy()
    v[7] = np.nan
    return replace(frame, channels={"v_in_v": frame.channels["v_in_v"], "v_out_v": v})


def get_json(session: zenoh.Session, key: str) -> list[dict[str, Any]]:
    return [
        json.loads(reply.ok.payload.to_bytes())
        for reply in session.get(key, timeout=10.0)
        if reply.ok is not None
    ]


def command(session: zenoh.Session, sensor: str, name: str, **args: Any) -> ControlReply:
    [reply] = ask(
        session,
        sensor=sensor,
        process="estimate",
        request=ControlRequest(name, args),
        timeout_secs=10.0,
    )
    return reply


def test_two_sensors_bad_frames_rejected_counted_good_ones_flow_and_queries_answer(
    launcher: Launcher, router: Router
) -> None:
    proc = launcher.start("estimate", "--sensor", "*", "--connect", router.endpoint)
    options = ZenohOptions(mode="client", connect=(router.endpoint,))
    with open_session(options) as session:
        wait_until(
            lambda: get_json(session, keys.model_key("s1")) or proc.popen.poll() is not None,
            30,
            "the estimator's model queryable",
        )
        assert proc.popen.poll() is None, proc.stderr()
        subs = {
            (s, name): session.declare_subscriber(
                keys.stream_key(s, name), zenoh.handlers.FifoChannel(1024)
            )
            for s in ("s1", "s2")
            for name in ("deflection", "force")
        }
        watch = StatusWatch(session, keys.status_key("*", "estimate"))
        pubs = {s: keys.declare_stream_publisher(session, s, keys.ADC) for s in ("s1", "s2")}
        wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 10, "match")
        good: dict[str, list[int]] = {"s1": [], "s2": []}
        fronts = {}
        for index, sensor in enumerate(("s1", "s2")):
            front = fronts[sensor] = FrontEnd(
                FrontEndConfig(sensor=sensor, seed=index, voltage=parse_profile("step:5@0.05"))
            )
            adc = [front.next_frames()[0] for _ in range(30)]
            for original in adc:
                frame, seq = original, original.seq
                if sensor == "s2" and seq == 12:
                    continue  # lost on the way: a gap
                if seq == 5:
                    pubs[sensor].put(b"MFRM garbage")  # malformed
                    pubs[sensor].put(b"")  # empty (not the estimator's own wake-up)
                if seq == 8:
                    frame = with_nan(frame)
                elif seq == 10:
                    frame = replace(frame, flags=FLAG_CLIPPED)
                elif seq == 15:
                    frame = replace(frame, period_ns=20_000)
                elif seq == 18:
                    frame = replace(frame, channels={"v_in_v": frame.channels["v_in_v"]})
                else:
                    good[sensor].append(seq)
                pubs[sensor].put(encode_frame(frame))

        received: dict[tuple[str, str], list[Frame]] = {key: [] for key in subs}

        def drained() -> bool:
            for key, sub in subs.items():
                sample = sub.try_recv()
                while sample is not None:
                    received[key].append(decode_frame(sample.payload.to_bytes()))
                    sample = sub.try_recv()
            return all(
                [f.seq for f in received[(s, n)]] == good[s]
                for s in ("s1", "s2")
                for n in ("deflection", "force")
            )

        wait_until(drained, 30, "every good frame's deflection and force")
        for (sensor, _name), frames in received.items():
            assert all(f.sensor == sensor and f.period_ns == 40_000 for f in frames)

        # The model in use, and the control protocol.
        [model_json] = get_json(session, keys.model_key("s2"))
        assert model_from_json(json.dumps(model_json)).name == "haddab2009"

        # A tare waits for the next samples: ask, then feed frames until it answers (the
        # query and the frames travel on different channels, so their order is not fixed).
        def fed(name: str, samples: int) -> ControlReply:
            """Send a command that waits for samples, feeding frames until it answers."""
            request = ControlRequest(name, {"samples": samples})
            pending = session.get(
                keys.control_key("s1", "estimate"), payload=request.to_json(), timeout=10.0
            )
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                pubs["s1"].put(encode_frame(fronts["s1"].next_frames()[0]))
                try:
                    reply = pending.try_recv()
                except zenoh.ZError:  # closed: the query ended without a reply
                    break
                if reply is not None:
                    assert reply.ok is not None, reply.err.payload.to_string()
                    return ControlReply.from_json(reply.ok.payload.to_bytes())
                time.sleep(0.01)  # one 10 ms frame's worth between feeds
            raise AssertionError(f"no reply to {name}")

        reply = fed("tare", 600)
        assert reply.ok and reply.result["samples"] == 600, reply
        assert np.isfinite(reply.result["offset_n"])
        tared_offset_n = reply.result["offset_n"]
        reply = fed("characterize", 1000)
        assert reply.ok, reply
        r_new = reply.result["measurement_noise_var_m2"]
        assert 0.5 * 9.02e-14 < r_new < 2 * 9.02e-14
        [served] = get_json(session, keys.model_key("s1"))
        assert served["noise"]["measurement_var_m2"] == r_new  # the model in use
        assert served["force"]["offset_n"] == tared_offset_n
        with pytest.raises(CommandRefusedError, match="tare, characterize or reset"):
            command(session, "s1", "x")
        assert command(session, "s2", "reset").ok

        def final_status() -> dict[str, Status] | None:
            last = {"s1": fronts["s1"].seq - 1, "s2": 29}
            found = {s: watch.latest("estimate", s) for s in last}
            ok = all(
                (m := found[s]) is not None and m.streams["adc"].last_seq == last[s] for s in last
            )
            # info is refreshed twice a second: wait for the one after the last frame
            s2 = found["s2"]
            ok = ok and s2 is not None and s2.info.get("bridged_gaps", 0) >= 5
            return {s: m for s, m in found.items() if m is not None} if ok else None

        final = wait_until(final_status, 10, "status with the last seq")
    for sensor in ("s1", "s2"):
        adc = final[sensor].streams["adc"]
        assert adc.rejected_reasons == {
            "malformed": 2,
            "non_finite": 1,
            "clipped": 1,
            "period": 1,
            "channels": 1,
        }, adc
        assert adc.rejected == 6
        # the frames fed to the tare and the characterisation (30 frames per sensor before)
        extra = fronts["s1"].seq - 30 if sensor == "s1" else 0
        assert final[sensor].streams["force"].frames == len(good[sensor]) + extra
    assert final["s2"].streams["adc"].gaps >= 1
    # The lost frame and the four rejected ones are short gaps: bridged, never a restart.
    info = final["s2"].info
    assert info["bridged_gaps"] == 5 and info["resets"] == 0
    # Status per sensor carries the model check and the force steps.
    assert set(info["model_check"]) >= {"nis_ratio", "white", "ok"}
    assert isinstance(info["force_steps"], int)
    assert proc.stop() == 0, proc.stderr()
