"""A control loop with no estimator hop: adc frames in, force estimated in this process.

    python docs/examples/inprocess_estimator.py --connect tcp/ROUTER:7447 --count 1000

It subscribes to a sensor's adc frames (through the router, or linked to acquire as a peer)
and runs `microforce.estimate.Estimator`, the very code of `microforce estimate`, on the
thread that receives them: each frame's force is ready the moment its filter pass returns,
with no frame to send to an estimator and back (docs/latency.md). Each line: seq, the mean
force (N), and how long after the frame's last sample that force was ready, split into the
adc frame's way here and the filter pass (the adc frame's timing stamps,
`microforce.bus.stamps`). Options of the estimator as `microforce estimate`'s.
"""

import argparse
import time

from microforce.bus import keys
from microforce.bus.node import Node
from microforce.bus.session import add_zenoh_arguments, zenoh_options_from_args
from microforce.bus.stamps import source_put_ns
from microforce.estimate import Estimator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sensor", default="s1")
    parser.add_argument("--count", type=int, default=100, help="frames to handle, then stop")
    parser.add_argument("--timeout-secs", type=float, default=30.0, help="give up after this")
    parser.add_argument("--force-model", default=None, help="as microforce estimate's")
    parser.add_argument("--lag-ms", type=float, default=0.0, help="as microforce estimate's")
    add_zenoh_arguments(parser)
    args = parser.parse_args()
    estimator = Estimator(force_model=args.force_model, lag_ms=args.lag_ms)
    options = zenoh_options_from_args(args)
    with Node("inprocess", options, sensors=[args.sensor]) as node, estimator:
        inbox = node.inbox(keys.stream_key(args.sensor, keys.ADC))
        node.every(args.timeout_secs, lambda: node.stopper.request("--timeout-secs"))
        node.running()
        print("seq force_n ready_beyond_frame_ms adc_way_ms filter_ms")
        handled = 0
        for sample in inbox:
            received_ns = time.time_ns()
            attachment = sample.attachment
            put_ns = source_put_ns(None if attachment is None else attachment.to_bytes())
            for estimates in estimator.feed(sample.payload.to_bytes(), sensor=args.sensor):
                ready_ns = time.time_ns()
                force = estimates.force
                assert force is not None  # force mode
                end_ns = force.t0_ns + force.duration_ns
                way = f"{(received_ns - put_ns) / 1e6:.3f}" if put_ns else "-"
                print(
                    f"{force.seq} {force.channels['force_n'].mean():.12e} "
                    f"{(ready_ns - end_ns) / 1e6:.3f} {way} {(ready_ns - received_ns) / 1e6:.3f}",
                    flush=True,
                )
                handled += 1
            if handled >= args.count:
                node.stopper.request("--count reached")


if __name__ == "__main__":
    main()
