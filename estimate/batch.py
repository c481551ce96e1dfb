"""Frames that arrived together, filtered in one pass.

An estimator that falls behind (a load spike, short frames) finds several adc frames of a
sensor waiting at once. Filtering them one by one costs the per-call overhead of the filter
each time (at 0.2 ms frames, most of a frame's cost); `runs` cuts what arrived into runs of
consecutive frames (each following the one before, `Continuity.follows`), `merged` makes one
frame of a run's samples, and `split` cuts the derived frames of that one pass back into one
per adc frame, each with that frame's seq and times. The result is the same as frame by
frame (the filter is the same recursion over the same samples); only the overhead is shared.
A frame that does not follow (a gap, a reset) starts a run of its own, so a restart happens
where it would have.
"""

from __future__ import annotations

import numpy as np

from microforce.bus.frame import Frame, trusted_frame
from microforce.bus.intake import Accepted

MAX_RUN_SAMPLES = 2500
"""The longest run filtered in one pass (0.1 s at 25 kHz)."""
CHANNELS = ("v_in_v", "v_out_v")


def runs(frames: list[Accepted], *, max_samples: int = MAX_RUN_SAMPLES) -> list[list[Accepted]]:
    """`frames` (of one sensor, in order) cut into runs of frames that each follow the one
    before with the same sample period, of at most `max_samples` samples (a longer frame is
    a run of its own)."""
    out: list[list[Accepted]] = []
    samples = 0
    for one in frames:
        run = out[-1] if out else None
        if (
            run is not None
            and one.continuity.follows
            and one.frame.period_ns == run[-1].frame.period_ns
            and samples + one.frame.n_samples <= max_samples
        ):
            run.append(one)
            samples += one.frame.n_samples
        else:
            out.append([one])
            samples = one.frame.n_samples
    return out


def merged(run: list[Accepted]) -> Accepted:
    """One accepted frame holding the samples of `run` (its first frame's seq, t0 and
    continuity); `run` itself when it holds one frame."""
    if len(run) == 1:
        return run[0]
    first = run[0].frame
    channels = {
        name: np.concatenate([one.frame.channels[name] for one in run]) for name in CHANNELS
    }
    frame = trusted_frame(
        sensor=first.sensor,
        seq=first.seq,
        t0_ns=first.t0_ns,
        period_ns=first.period_ns,
        channels=channels,
        n_samples=sum(one.frame.n_samples for one in run),
        flags=first.flags,
    )
    return Accepted(frame, run[0].continuity)


def split(derived: Frame, run: list[Accepted]) -> list[Frame]:
    """The derived frame of a merged `run` cut back into one per adc frame of the run, each
    carrying that adc frame's seq and times."""
    if len(run) == 1:
        return [derived]
    out = []
    start = 0
    for one in run:
        adc = one.frame
        end = start + adc.n_samples
        out.append(
            trusted_frame(
                sensor=adc.sensor,
                seq=adc.seq,
                t0_ns=adc.t0_ns,
                period_ns=adc.period_ns,
                channels={name: values[start:end] for name, values in derived.channels.items()},
                n_samples=adc.n_samples,
                flags=derived.flags,
            )
        )
        start = end
    return out
