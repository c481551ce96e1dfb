"""`microforce foxglove`, driven by a WebSocket client speaking Foxglove's protocol: it
advertises each stream with its protobuf schema, and the binary messages of a subscription,
decoded with that schema alone (Google's protobuf), are the live force frames' samples."""

from __future__ import annotations

import base64
import json
import struct
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from microforce.bus import keys
from microforce.bus.frame import Frame, decode_frame
from microforce.bus.session import ZenohOptions, open_session
from tests.conftest import Launcher, Router, free_port, port_open, wait_until

pytestmark = pytest.mark.e2e
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def message_class(channel: dict[str, Any]) -> Any:
    """The protobuf class of an advertised channel, from its schema alone."""
    assert channel["schemaEncoding"] == "protobuf"
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def test_the_bridge_serves_the_live_force_samples_to_a_foxglove_client(
    launcher: Launcher, router: Router
) -> None:
    port = free_port()
    net = ("--connect", router.endpoint)
    bridge = launcher.start("foxglove", "--port", str(port), "--max-rate-hz", "0", *net)
    launcher.start("estimate", "--sensor", "s1", *net)
    wait_until(lambda: port_open(port) or bridge.popen.poll() is not None, 30, "the bridge")
    assert bridge.popen.poll() is None, bridge.stderr()
    frames: dict[int, Frame] = {}
    options = ZenohOptions(mode="client", connect=(router.endpoint,))
    with (
        open_session(options) as session,
        session.declare_subscriber(
            keys.stream_key("s1", keys.FORCE), zenoh.handlers.FifoChannel(4096)
        ) as sub,
    ):
        launcher.start("acquire", "--duration", "20", "--force", "step:1e-3@0.1", *net)
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            channels: dict[str, dict[str, Any]] = {}
            deadline = time.monotonic() + 30
            while "microforce/s1/force" not in channels and time.monotonic() < deadline:
                message = ws.recv(timeout=30)
                if isinstance(message, str):
                    body = json.loads(message)
                    if body.get("op") == "advertise":
                        channels.update({c["topic"]: c for c in body["channels"]})
            force = channels["microforce/s1/force"]
            assert force["encoding"] == "protobuf"
            assert force["schemaName"] == "microforce.foxglove.ForceSample"
            decode = message_class(force)
            subscribe = json.dumps(
                {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": force["id"]}]}
            )
            ws.send(subscribe)
            samples: list[Any] = []
            stamps: list[int] = []
            while len(samples) < 5000 and time.monotonic() < deadline + 30:
                message = ws.recv(timeout=30)
                if isinstance(message, str) and "Unknown channel ID" in message:
                    # foxglove-sdk 0.30 can send an advertisement a moment before it takes
                    # subscriptions to that channel: a client asks again, as Foxglove does.
                    time.sleep(0.2)
                    ws.send(subscribe)
                if isinstance(message, bytes) and message[0] == 0x01:
                    sub_id, stamp = struct.unpack_from("<IQ", message, 1)
                    assert sub_id == 7
                    samples.append(decode.FromString(message[13:]))
                    stamps.append(stamp)
        wait_until(
            lambda: (
                [frames.setdefault(f.seq, f) for f in map(decode_frame, _drain(sub))]
                or {m.frame_seq for m in samples} <= frames.keys()
            ),
            30,
            "the force frames the samples came from",
        )
    assert bridge.stop() == 0, bridge.stderr()
    assert len(samples) >= 5000
    for sample, stamp in zip(samples, stamps, strict=True):
        frame = frames[sample.frame_seq]
        index = (sample.t_ns - frame.t0_ns) // frame.period_ns
        assert sample.t_ns == frame.t0_ns + index * frame.period_ns
        assert stamp == sample.t_ns  # the message's time is the sample's acquisition time
        assert sample.force_n == frame.channels["force_n"][index]
        assert sample.sigma_n == frame.channels["sigma_n"][index]
    assert np.ptp([s.force_n for s in samples]) > 0


def _drain(sub: Any) -> list[bytes]:
    out = []
    while (sample := sub.try_recv()) is not None:
        out.append(sample.payload.to_bytes())
    return out


def test_a_busy_port_is_one_line_naming_the_flag(launcher: Launcher, router: Router) -> None:
    port = free_port()
    first = launcher.start("foxglove", "--port", str(port), "--connect", router.endpoint)
    wait_until(lambda: port_open(port) or first.popen.poll() is not None, 30, "the first bridge")
    result = launcher.run("foxglove", "--port", str(port), "--connect", router.endpoint)
    assert result.returncode == 1
    [line] = result.stderr.strip().splitlines()
    assert "in use" in line and "--port" in line, line
