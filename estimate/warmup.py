"""Compile the estimator's kernels ahead: `python -m microforce.estimate.warmup` (`make setup`).

numba compiles a kernel on its first call for the argument types of that call and caches the
result beside its source; a live process that met a kernel uncompiled would stall for
seconds on its first frame. This runs the estimator the way the live process and the offline
tools do (every force model, with and without a lag, adc payloads decoded to read-only
arrays, a gap bridged, the offline smoother) on a short simulated stream, so every kernel is
compiled, for the types those paths use, before any process needs it.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.frame import encode_frame
from microforce.bus.model import paper_model
from microforce.estimate import kernels  # noqa: F401  (explicit signatures: compiled on import)
from microforce.estimate.estimator import Estimator
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.pipeline import FORCE_MODELS

FRAMES = 60


def run() -> float:
    """Run every path once; returns the seconds it took."""
    start = time.monotonic()
    logging.disable(logging.CRITICAL)  # the gap and the restart are on purpose
    config = FrontEndConfig(voltage=parse_profile("prbs:10"), force=parse_profile("step:1e-3@0.2"),
                            seed=1, frame_samples=250)  # fmt: skip
    frames = [adc for adc, _ in FrontEnd(config).next_block(FRAMES)]
    payloads = [encode_frame(frame) for frame in frames]
    for mode, force_model in [("deflection", None)] + [("force", m) for m in FORCE_MODELS]:
        for lag_ms in (0.0, 2.0):
            estimator = Estimator(mode=mode, force_model=force_model, lag_ms=lag_ms)
            for i, payload in enumerate(payloads):
                if i not in (40, 41):  # a gap, bridged
                    estimator.feed(payload)
            estimator.feed_many(payloads[:3])  # a restart (seq back), then a run of three
            estimator.flush()
    u = np.concatenate([f.channels["v_in_v"] for f in frames])
    v = np.concatenate([f.channels["v_out_v"] for f in frames])
    model = paper_model()
    for mode in ("force", "deflection"):
        estimate_arrays(model, u, v, mode=mode, smoother=True)
    return time.monotonic() - start


if __name__ == "__main__":
    print(f"microforce: estimator kernels compiled and cached in {run():.1f} s")
