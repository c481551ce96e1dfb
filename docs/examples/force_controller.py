"""A controller on the direct topology: force frames straight from the estimator, handled on
the thread that receives them, with each frame's latency split into its hops.

    python docs/examples/force_controller.py --connect tcp/ESTIMATOR:7448 --count 1000

It is a Zenoh peer linked to the estimator's listener (`microforce up --topology direct`
prints it; deploy/deployment-direct.toml puts it on port 7448 of the compute host), so a
force frame reaches it one link after the estimator put it (docs/latency.md). Each frame
drives a toy proportional command (replace `command` with your controller) and prints one
line: seq, the mean force, the command, and how long after the frame's last sample it
arrived, hop by hop (the frame's timing stamps, `microforce.bus.stamps`).
"""

import argparse
import time

from microforce import decode_frame
from microforce.bus import keys
from microforce.bus.node import Node
from microforce.bus.session import add_zenoh_arguments, zenoh_options_from_args
from microforce.bus.stamps import Hops, read_stamps

GAIN_V_PER_N = 500.0  # the toy controller's proportional gain
SETPOINT_N = 1e-3


def command(force_n: float) -> float:
    """The actuator voltage for this force (a proportional law around the setpoint)."""
    return GAIN_V_PER_N * (SETPOINT_N - force_n)


def ms(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e6:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sensor", default="s1")
    parser.add_argument("--count", type=int, default=100, help="frames to handle, then stop")
    parser.add_argument("--timeout-secs", type=float, default=30.0, help="give up after this")
    add_zenoh_arguments(parser, default_mode="peer")
    args = parser.parse_args()
    # microforce's process kit: the inbox's blocking receive hands each frame to this
    # (the main) thread as it arrives, no poll; Ctrl-C and the timeout end it cleanly.
    with Node("controller", zenoh_options_from_args(args)) as node:
        inbox = node.inbox(keys.stream_key(args.sensor, keys.FORCE))
        node.every(args.timeout_secs, lambda: node.stopper.request("--timeout-secs"))
        node.running()
        print("seq force_mN command_V beyond_frame_ms pacing to_estimator estimator to_us")
        for handled, sample in enumerate(inbox, start=1):
            received_ns = time.time_ns()
            frame = decode_frame(sample.payload.to_bytes())
            force = frame.channels["force_n"]
            volts = command(float(force.mean()))
            attachment = sample.attachment
            hops = Hops.of(
                read_stamps(None if attachment is None else attachment.to_bytes()),
                frame_end_ns=frame.t0_ns + frame.duration_ns,
                received_ns=received_ns,
            )
            print(
                f"{frame.seq} {1e3 * force.mean():+.4f} {volts:+.3f} {ms(hops.total)} "
                f"{ms(hops.pacing)} {ms(hops.to_estimator)} {ms(hops.estimator)} "
                f"{ms(hops.to_consumer)}",
                flush=True,
            )
            if handled >= args.count:
                node.stopper.request("--count reached")


if __name__ == "__main__":
    main()
