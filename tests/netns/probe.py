"""Small Zenoh clients the netns tests run inside a namespace (``python -m tests.netns.probe``).

- ``sub KEY --out FILE``: subscribe; print ``ready`` once declared; append one line per
  sample to FILE (``<key> <seq or -> <sender tag or -> <receive time ns>``) until SIGTERM or
  ``--secs``.
- ``put KEY --count N``: publish N frames on KEY (seq ``--first``...), BLOCK and reliable,
  flush, print ``done``.
- ``open``: open a session and report ``open`` (exit 0) or the error (exit 2).
- ``peers --secs S``: open a session (a peer) and wait up to S s for a link to another
  peer; print ``peers N`` (exit 0 if N > 0, else 1).

Network flags are microforce's own (``--connect``, ``--zenoh-config``, ...).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import zenoh

from microforce.bus import keys
from microforce.bus.errors import FrameError
from microforce.bus.frame import Frame, decode_frame, encode_frame
from microforce.bus.process import Deadline, Stopper, run_main
from microforce.bus.session import add_zenoh_arguments, flush, open_session, zenoh_options_from_args


def _sub(args: argparse.Namespace) -> int:
    stopper = Stopper().install()
    with open_session(zenoh_options_from_args(args)) as session, open(args.out, "a") as out:
        sub = session.declare_subscriber(args.key, zenoh.handlers.FifoChannel(65536))
        print("ready", flush=True)
        deadline = Deadline(args.secs)
        while not deadline.expired() and not stopper.requested:
            sample = sub.try_recv()
            if sample is None:
                stopper.sleep(0.002)
                continue
            payload = sample.payload.to_bytes()
            try:
                frame = decode_frame(payload)
                seq, tag = str(frame.seq), str(frame.channels.get("tag", [float("nan")])[0])
            except FrameError:
                seq, tag = "-", "-"
            out.write(f"{sample.key_expr} {seq} {tag} {time.time_ns()}\n")
            out.flush()
        sub.undeclare()
    return 0


def _put(args: argparse.Namespace) -> int:
    with open_session(zenoh_options_from_args(args)) as session:
        info = keys.parse_key(args.key)
        pub = session.declare_publisher(
            args.key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        for i in range(args.count):
            frame = Frame(
                sensor=info.sensor,
                seq=args.first + i,
                t0_ns=time.time_ns(),
                period_ns=40_000,
                channels={"tag": np.full(4, float(args.tag))},
            )
            pub.put(encode_frame(frame))
            time.sleep(args.interval_secs)
        flush(session)
        pub.undeclare()
    print("done", flush=True)
    return 0


def _open(args: argparse.Namespace) -> int:
    with open_session(zenoh_options_from_args(args)) as session:
        print("open", list(session.info.routers_zid()), flush=True)
    return 0


def _peers(args: argparse.Namespace) -> int:
    with open_session(zenoh_options_from_args(args)) as session:
        deadline = Deadline(args.secs)
        linked = list(session.info.peers_zid())
        while not linked and not deadline.expired():
            time.sleep(0.05)
            linked = list(session.info.peers_zid())
        print("peers", len(linked), flush=True)
    return 0 if linked else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="probe")
    commands = parser.add_subparsers(dest="command", required=True)
    sub = commands.add_parser("sub")
    sub.add_argument("key")
    sub.add_argument("--out", required=True)
    sub.add_argument("--secs", type=float, default=120.0)
    put = commands.add_parser("put")
    put.add_argument("key")
    put.add_argument("--count", type=int, default=10)
    put.add_argument("--first", type=int, default=0)
    put.add_argument("--tag", type=int, default=0)
    put.add_argument("--interval-secs", type=float, default=0.001)
    opener = commands.add_parser("open")
    peers = commands.add_parser("peers")
    peers.add_argument("--secs", type=float, default=5.0)
    for p in (sub, put, opener, peers):
        add_zenoh_arguments(p)
    args = parser.parse_args(argv)
    body = {"sub": _sub, "put": _put, "open": _open, "peers": _peers}[args.command]
    return run_main(f"probe {args.command}", lambda: body(args))


if __name__ == "__main__":
    sys.exit(main())
