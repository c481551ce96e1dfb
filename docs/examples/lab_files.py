"""Write three TDMS files shaped like a lab's DAQ recordings, to rehearse the real-sensor
workflow of docs/real-sensor.md without a sensor.

The samples come from microforce's simulated front end with a cantilever that is *not* the
paper's (static gain x0.9, resonance x1.1, damping x2), so identify has something to find:

    python docs/examples/lab_files.py OUTDIR

writes OUTDIR/quiet.tdms (2 s, no input), OUTDIR/prbs.tdms (2 s of a 10 V PRBS) and
OUTDIR/step.tdms (1 s, a 15 V step at 50 ms), each with group "DAQ", channels "piezo"
(the actuator voltage, V) and "bridge" (the gauge amplifier's output, V), wf_increment
40 µs, in segments of 0.1 s as a DAQ writes them.
"""

import argparse
from pathlib import Path

import numpy as np
from nptdms import ChannelObject, TdmsWriter

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile

LAB_PLANT = {"gain_factor": 0.9, "resonance_factor": 1.1, "damping_factor": 2.0}
SESSIONS = {
    "quiet": ("zero", 2.0, 1),
    "prbs": ("prbs:10", 2.0, 2),
    "step": ("step:15@0.05", 1.0, 3),
}


def write(path: Path, voltage: str, seconds: float, seed: int) -> None:
    front = FrontEnd(FrontEndConfig(voltage=parse_profile(voltage), seed=seed, **LAB_PLANT))
    frames = round(seconds / 0.01)
    with TdmsWriter(path) as writer:
        for _ in range(frames // 10):
            block = front.next_block(10)
            piezo = np.concatenate([adc.channels["v_in_v"] for adc, _truth in block])
            bridge = np.concatenate([adc.channels["v_out_v"] for adc, _truth in block])
            props = {"wf_increment": 4e-5, "unit_string": "V"}
            writer.write_segment(
                [
                    ChannelObject("DAQ", "piezo", piezo, properties=props),
                    ChannelObject("DAQ", "bridge", bridge, properties=props),
                ]
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("outdir", type=Path)
    args = parser.parse_args()
    args.outdir.mkdir(parents=True, exist_ok=True)
    for name, (voltage, seconds, seed) in SESSIONS.items():
        write(args.outdir / f"{name}.tdms", voltage, seconds, seed)
        print(args.outdir / f"{name}.tdms")


if __name__ == "__main__":
    main()
