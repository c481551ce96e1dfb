"""Print the force frames of one sensor, decoded from the documented byte layout.

Needs nothing but eclipse-zenoh and the standard library (no microforce install):

    python force_consumer.py --connect tcp/ROUTER:7447 --sensor s1 --count 100

The layout is docs/frame-format.md (microforce.frame.v1).
"""

import argparse
import json
import struct
import time

import zenoh

HEADER = struct.Struct("<4sBBHQqqIHBB")  # magic .. reserved: the 40 fixed bytes


def decode(payload: bytes) -> dict:
    """One frame: sensor, seq, t0_ns, period_ns, flags and its channels (tuples of floats)."""
    magic, version, n_ch, flags, seq, t0_ns, period_ns, n, header_len, sensor_len, _ = (
        HEADER.unpack_from(payload)
    )
    if magic != b"MFRM" or version != 1:
        raise ValueError(f"not a microforce.frame.v1 frame (magic {magic!r}, version {version})")
    if len(payload) != header_len + 8 * n_ch * n:
        raise ValueError(f"frame is {len(payload)} bytes, its header says otherwise")
    pos = HEADER.size
    sensor = payload[pos : pos + sensor_len].decode("ascii")
    pos += sensor_len
    names = []
    for _ in range(n_ch):
        size = payload[pos]
        names.append(payload[pos + 1 : pos + 1 + size].decode("ascii"))
        pos += 1 + size
    channels = {
        name: struct.unpack_from(f"<{n}d", payload, header_len + 8 * n * i)
        for i, name in enumerate(names)
    }
    return {
        "sensor": sensor,
        "seq": seq,
        "t0_ns": t0_ns,
        "period_ns": period_ns,
        "flags": flags,
        "channels": channels,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="router endpoint")
    parser.add_argument("--sensor", default="s1")
    parser.add_argument("--count", type=int, default=100, help="frames to print, then stop")
    parser.add_argument("--timeout-secs", type=float, default=30.0, help="give up after this")
    args = parser.parse_args()

    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([args.connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
    frames, gaps, last_seq = 0, 0, None
    deadline = time.monotonic() + args.timeout_secs
    with zenoh.open(config) as session:
        sub = session.declare_subscriber(f"microforce/{args.sensor}/force")
        while frames < args.count and time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.005)
                continue
            frame = decode(sample.payload.to_bytes())
            if last_seq is not None and frame["seq"] != last_seq + 1:
                gaps += 1  # a jump in seq: frames were lost between publisher and here
            last_seq = frame["seq"]
            force = frame["channels"]["force_n"]
            sigma = frame["channels"]["sigma_n"]
            print(
                f"seq {frame['seq']} t0_ns {frame['t0_ns']} n {len(force)} "
                f"force {1e3 * sum(force) / len(force):+.4f} mN "
                f"sigma {1e3 * sum(sigma) / len(sigma):.4f} mN",
                flush=True,
            )
            frames += 1
        sub.undeclare()
    print(f"{frames} frames, {gaps} gaps")


if __name__ == "__main__":
    main()
