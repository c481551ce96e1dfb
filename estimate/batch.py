"""Many sensors' frames in one vectorised pass: the frames of sensors that arrived together.

Sensors whose pipelines run one steady-state filter (the random-walk or smooth force model,
or deflection mode) of the same design, with the same lag and as many new samples, are
filtered together: their states and sub-blocks become the rows of the block recursion's
products (`BlockLti.run_stacked`), so S sensors cost the filter's dozen numpy calls once, not
S times, and each product is big enough to run at the BLAS's speed; the lag's FIRs likewise
(`lag.push_steady_stacked`). The model check and the release then run per sensor on views of
the result. Every other sensor (starting up, after a gap, a step-detecting model, `--adapt`)
is filtered on its own, as before. The estimates are each sensor's own pass's, to rounding
(the products sum in another order): tests/unit/test_batch.py.

The products of a stack are large enough for OpenBLAS to split them over threads, which on a
busy machine costs far more than it saves (measured on the 2-core development machine: a
stacked pass of 16 sensors 8-50× slower with two BLAS threads than with one); a process that
filters many sensors calls `microforce.bus.process.one_blas_thread()` once (`microforce
estimate` does).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from microforce.bus.intake import Accepted
from microforce.estimate.core import Batch, Prepared, SensorEstimator
from microforce.estimate.lag import push_steady_stacked
from microforce.estimate.pipeline import Pipeline, Released
from microforce.estimate.runner import process_stacked

FloatArray = npt.NDArray[np.float64]
STACK_LIMIT = 32
"""Sensors per stacked pass: the products' cost per sensor levels off by 8-32 sensors and
rises past it (measured on the development machine with one BLAS thread, 8 to 100)."""


def push_stacked(
    pipelines: Sequence[Pipeline], us: Sequence[FloatArray], zs: Sequence[FloatArray]
) -> list[Released]:
    """`Pipeline.push` of pipelines with one `stack_key`, in one stacked pass."""
    runners = [p.members[0].runner for p in pipelines]
    outs = process_stacked(runners, us, zs)
    lines = [p.members[0].line for p in pipelines]
    lagged: list[tuple[FloatArray, FloatArray] | None] = [None] * len(lines)
    if all(line.stackable() for line in lines):
        lagged = list(
            push_steady_stacked(lines, [o.values for o in outs], [o.innovation_m for o in outs])
        )
    return [
        p.release_single(out, u, lag)
        for p, out, u, lag in zip(pipelines, outs, us, lagged, strict=True)
    ]


def filter_together(work: Sequence[tuple[SensorEstimator, list[Accepted]]]) -> list[Batch]:
    """`SensorEstimator.process_run` of each (estimator, run) pair, those that can share a
    stacked pass (`Pipeline.stack_key`) filtered together: a Batch per pair, in order."""
    prepared: list[Prepared] = []
    groups: dict[object, list[int]] = {}
    alone: list[int] = []
    for i, (est, run) in enumerate(work):
        prep = est.prepare_run(run)
        prepared.append(prep)
        key = None if est.adapter is not None else est.pipeline.stack_key(int(prep.u.size))
        if key is None:
            alone.append(i)
        else:
            groups.setdefault(key, []).append(i)
    released: dict[int, Released] = {}
    for members in groups.values():
        if len(members) == 1:
            alone += members
            continue
        for first in range(0, len(members), STACK_LIMIT):
            chunk = members[first : first + STACK_LIMIT]
            outs = push_stacked(
                [work[i][0].pipeline for i in chunk],
                [prepared[i].u for i in chunk],
                [prepared[i].z for i in chunk],
            )
            released.update(zip(chunk, outs, strict=True))
    for i in alone:
        released[i] = work[i][0].pipeline.push(prepared[i].u, prepared[i].z, prepared[i].release_to)
    return [
        est.finish(prep, released[i])
        for i, ((est, _run), prep) in enumerate(zip(work, prepared, strict=True))
    ]
