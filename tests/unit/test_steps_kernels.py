"""The `switch` force model's one-call frame (`steps_kernels.switch_frame`,
`Pipeline._switch_frame`) gives what its general path gives: the same estimates, σ and steps,
sample by sample; the members' modal recursion is their dense one to rounding."""

from __future__ import annotations

import numpy as np
import pytest

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.model import paper_model
from microforce.estimate.pipeline import Pipeline, Released, Settings

pytestmark = pytest.mark.unit

MODEL = paper_model()


def samples(voltage: str, force: str, seed: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    config = FrontEndConfig(voltage=parse_profile(voltage), force=parse_profile(force),
                            seed=seed, frame_samples=250)  # fmt: skip
    adc = [a for a, _ in FrontEnd(config, start_ns=10**18).next_block(frames)]
    return (np.concatenate([a.channels["v_in_v"] for a in adc]),
            np.concatenate([a.channels["v_out_v"] for a in adc]))  # fmt: skip


def run(
    u: np.ndarray, v_out: np.ndarray, sizes: list[int], *, one_call: bool
) -> tuple[list[Released], Pipeline]:
    """The samples pushed in pieces of `sizes` (cycled), a gap bridged a third of the way, a
    reset two thirds, the rest drained."""
    p = Pipeline(MODEL, Settings())
    p.frame_kernel = one_call
    z = p.primary_design.measurement_m(v_out)
    out: list[Released] = []
    start, i = 0, 0
    gap, reset = u.size // 3, 2 * u.size // 3
    while start < u.size:
        n = sizes[i % len(sizes)]
        i += 1
        if start <= gap < start + n:
            out.append(p.bridge(300, u_hold=float(u[start]), input_var_v2=1e-6))
        if start <= reset < start + n:
            out.append(p.reset())
        out.append(p.push(u[start : start + n], z[start : start + n]))
        start += n
    out.append(p.drain())
    return out, p


SCENARIOS = [
    # voltage, force, seed, the least share of 250-sample frames taken in one call: the
    # bench's recording (a transient guard all along: shadow steps), one voltage step and
    # force steps every 0.1 s (published steps, frozen corrections), force steps in clusters
    # (the fallback: the general path), a smooth force (alarms most of the time).
    ("prbs:10", "step:1e-3@0.1", 11, 0.8),
    ("step:15@0.05", "square:1e-3:5", 3, 0.6),
    ("step:15@0.05", "square:5e-4:5", 4, 0.6),
    ("step:15@0.05", "square:1e-3:10", 5, 0.05),
    ("step:15@0.05", "square:1e-3:40", 5, 0.0),
    ("sine:2:3", "sine:1e-3:7", 6, 0.03),
]


@pytest.mark.parametrize(("voltage", "force", "seed", "share"), SCENARIOS)
@pytest.mark.parametrize("sizes", [[250], [250, 17, 1500, 96]])
def test_the_one_call_frame_gives_the_general_paths_estimates(
    voltage: str, force: str, seed: int, share: float, sizes: list[int]
) -> None:
    u, v_out = samples(voltage, force, seed, 900)
    got, fast = run(u, v_out, sizes, one_call=True)
    want, general = run(u, v_out, sizes, one_call=False)
    if sizes == [250]:
        assert fast.one_call_frames >= share * len(got)
    assert general.one_call_frames == 0
    assert [(r.start, r.count, r.steps) for r in got] == [(r.start, r.count, r.steps) for r in want]
    for a, b in zip(got, want, strict=True):
        # The same kernels in the same order: the same numbers, not only to rounding.
        np.testing.assert_array_equal(a.values, b.values)
        np.testing.assert_array_equal(a.sigmas, b.sigmas)
    assert fast.force_steps == general.force_steps
    assert fast.info() == general.info()
    assert (fast.fallback_samples, fast.fallback_episodes) == (
        general.fallback_samples,
        general.fallback_episodes,
    )
    assert fast.check.status() == general.check.status()
    np.testing.assert_array_equal(fast.last_innovations, general.last_innovations)


def test_the_members_modal_recursion_is_the_dense_one_to_rounding() -> None:
    """`run_members` in each member's modal coordinates gives its dense recursion's outputs."""
    from microforce.estimate.pipeline import _MemberStack
    from microforce.estimate.steps_kernels import run_members

    p = Pipeline(MODEL, Settings())
    modal, dense = _MemberStack(p.members), _MemberStack(p.members, modal=False)
    assert np.all(np.diff(modal.modal_at) > 0)  # every member of the paper's sensor has one
    assert dense.modal.size == 0
    rng = np.random.default_rng(1)
    N = 700
    u, z = rng.normal(size=N), rng.normal(size=N) * 1e-7
    x0 = rng.normal(size=modal.X.shape) * 1e-7
    outputs = []
    for stack in (modal, dense):
        X = x0.copy()
        V, NU = np.empty((len(p.members), N, p.q)), np.empty((len(p.members), N))
        run_members(stack.At, stack.G, stack.Ct, stack.D, stack.ns, stack.modal, stack.modal_at,
                    X, z, u, V, NU)  # fmt: skip
        outputs.append((X, V, NU))
    for got, want in zip(*outputs, strict=True):
        scale = float(np.max(np.abs(want)))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-11 * scale)


@pytest.mark.parametrize(
    ("voltage", "force", "seed"),
    [("prbs:10", "step:1e-3@0.1", 11), ("step:15@0.05", "square:1e-3:5", 3)],
)
def test_the_cores_frame_path_gives_the_general_paths_frames(
    voltage: str, force: str, seed: int
) -> None:
    """The estimator core frame by frame (`_process_members` once the filters run) against
    runs of one frame through the general path, across a bridged gap, with steps flagged."""
    from microforce.estimate.core import new_estimator

    config = FrontEndConfig(voltage=parse_profile(voltage), force=parse_profile(force),
                            seed=seed, frame_samples=250)  # fmt: skip
    frames = [a for a, _ in FrontEnd(config, start_ns=10**18).next_block(400)]
    frames = [f for f in frames if f.seq not in (200, 201)]
    fast = new_estimator("s1", MODEL, "force")
    general = new_estimator("s1", MODEL, "force")
    got, want = [], []
    frame_path = 0
    for frame in frames:
        frame_path += fast._frame_path()
        got += fast.process_frame(frame).estimates  # type: ignore[union-attr]
        accepted = general.own_intake.accept_frame(frame)
        assert accepted is not None
        want += general.process_run([accepted]).estimates
    got += fast.flush().estimates
    want += general.flush().estimates
    assert frame_path > 300  # the core's frame path did run (after the start-up and the gap)
    assert [e.deflection.seq for e in got] == [f.seq for f in frames]
    assert [e.deflection.seq for e in want] == [f.seq for f in frames]
    for a, b in zip(got, want, strict=True):
        assert a.force is not None and b.force is not None
        assert a.force.flags == b.force.flags
        for x, y in ((a.deflection, b.deflection), (a.force, b.force)):
            assert x.channels.keys() == y.channels.keys()
            for name in x.channels:
                np.testing.assert_array_equal(x.channels[name], y.channels[name])
