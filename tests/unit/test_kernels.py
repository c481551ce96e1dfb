"""The compiled kernels (estimate/kernels.py) compute what the numpy formulation computes, to
rounding, and the estimator's steady path gives the frames its general path gives."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.model import paper_model
from microforce.estimate import kernels
from microforce.estimate.core import Estimates, new_estimator
from microforce.estimate.design import MAX_SCHEDULE, Design, design, gain_schedule, joseph_update
from microforce.estimate.lag import fir, lag_gains
from microforce.estimate.runner import engine_for

pytestmark = pytest.mark.unit


def close(actual: np.ndarray, expected: np.ndarray) -> None:
    """Equal to rounding at the signal's scale."""
    scale = float(np.max(np.abs(expected), initial=0.0))
    assert_allclose(actual, expected, rtol=1e-12, atol=1e-12 * scale)


@pytest.mark.parametrize("coordinates", ["modal", "dense"])
@pytest.mark.parametrize("mode", ["force", "deflection"])
@pytest.mark.parametrize("lag", [0, 1, 50, 700])
def test_steady_frame_is_the_block_recursion_then_the_fir(
    coordinates: str, mode: str, lag: int
) -> None:
    d = design(paper_model(), mode)
    engine = engine_for(d, d.rows, 50)
    assert engine.modal.shape[0] > 0  # the paper's sensor has distinct, well-spread modes
    modal = engine.modal if coordinates == "modal" else np.zeros((0, d.n + 2))
    g = lag_gains(d, d.rows, lag)
    rng = np.random.default_rng(lag)
    q = d.rows.shape[0]
    held, count = lag + 30, 250
    held_rows, held_nu = rng.normal(size=(held, q)), rng.normal(size=held) * 1e-7
    v_out, u = rng.normal(size=count), rng.normal(size=count)
    x0 = rng.normal(size=d.n) * 1e-7
    m = d.model
    z = d.measurement_m(v_out)
    # The numpy formulation: the block recursion, then the FIR over held + new.
    Y, x_end = engine.lti.run(x0, (z, u))
    all_rows = np.concatenate([held_rows, Y[:, :q]])
    all_nu = np.concatenate([held_nu, Y[:, q]])
    release = held + count - lag
    expected = all_rows[:release] + fir(all_nu, g.taps, release)

    rows_buf, nu_buf = np.empty((held + count + 5, q)), np.empty(held + count + 5)
    rows_buf[:held], nu_buf[:held] = held_rows, held_nu
    x = x0.copy()
    values, innovations = np.empty((q, release)), np.empty(count)
    rest = kernels.steady_frame(engine.packed, modal, g.taps_t, x, rows_buf, nu_buf, held,
                                v_out, u, m.offset_v, 1.0 / m.volts_per_m, release, values,
                                innovations)  # fmt: skip
    close(values.T, expected)
    close(x, x_end)
    close(innovations, Y[:, q])
    assert rest == lag
    close(rows_buf[:rest], all_rows[release:])
    close(nu_buf[:rest], all_nu[release:])

    rows, nu, x_run = kernels.steady_run(engine.packed, x0, z, u)
    close(rows, Y[:, :q])
    close(nu, Y[:, q])
    close(x_run, x_end)
    smoothed, _rows, seq_nu = kernels.lag_release(g.taps_t, held_rows, held_nu, rows, nu,
                                                     release)  # fmt: skip
    close(smoothed.T, expected)
    close(seq_nu, all_nu)


def frames_of(seed: int, n: int, *, samples: int = 250) -> list:  # type: ignore[type-arg]
    config = FrontEndConfig(voltage=parse_profile("step:15@0.05"),
                            force=parse_profile("step:1e-3@0.2"), seed=seed,
                            frame_samples=samples)  # fmt: skip
    return [adc for adc, _ in FrontEnd(config, start_ns=10**18).next_block(n)]


def channels(estimates: list[Estimates]) -> dict[str, np.ndarray]:
    out: dict[str, list[np.ndarray]] = {}
    for e in estimates:
        for frame in (e.deflection, e.force):
            if frame is not None:
                for name, values in frame.channels.items():
                    out.setdefault(name, []).append(values)
    return {name: np.concatenate(parts) for name, parts in out.items()}


@pytest.mark.parametrize(
    ("mode", "force_model", "lag"),
    [("force", "random-walk", 50), ("force", "random-walk", 0), ("force", "smooth", 300),
     ("deflection", None, 50)],
)  # fmt: skip
def test_the_steady_path_gives_the_general_paths_frames(
    mode: str, force_model: str | None, lag: int
) -> None:
    """Frame by frame (the steady path once converged) against runs of one frame (always the
    general path), across a start-up, a bridged gap and the end of the stream."""
    frames = [f for f in frames_of(3, 120) if f.seq not in (60, 61)]
    fast = new_estimator("s1", paper_model(), mode, force_model=force_model, lag_samples=lag)
    general = new_estimator("s1", paper_model(), mode, force_model=force_model, lag_samples=lag)
    got: list[Estimates] = []
    want: list[Estimates] = []
    steady_frames = 0
    for frame in frames:
        steady_frames += fast.steady_path()
        got += fast.process_frame(frame).estimates  # type: ignore[union-attr]
        accepted = general.own_intake.accept_frame(frame)
        assert accepted is not None
        want += general.process_run([accepted]).estimates
    got += fast.flush().estimates
    want += general.flush().estimates
    assert steady_frames >= 30  # the steady path did run (after the start-up and the gap)
    assert [e.deflection.seq for e in got] == [e.deflection.seq for e in want]
    assert [e.deflection.seq for e in got] == [f.seq for f in frames]
    a, b = channels(got), channels(want)
    assert a.keys() == b.keys()
    for name in a:
        close(a[name], b[name])


def test_a_defective_recursion_has_no_modal_form() -> None:
    """A Jordan block (a repeated eigenvalue, as an integrated random walk has) is not
    diagonalisable: the dense recursion is used."""
    from microforce.estimate.runner import modal_form

    A = np.array([[0.9, 1.0], [0.0, 0.9]])
    G, C, D = np.ones((2, 2)), np.ones((2, 2)), np.zeros((2, 2))
    assert modal_form(A, G, C, D).shape == (0, 4)
    assert modal_form(np.diag([0.9, 0.5]), G, C, D).shape[0] > 0


@pytest.mark.parametrize(("tail", "count"), [(10, 2500), (3, 5), (0, 40), (10, 4)])
def test_lag_products_pair_each_new_sample_with_the_ones_before_it(tail: int, count: int) -> None:
    rng = np.random.default_rng(tail + count)
    before, e = rng.normal(size=tail), rng.normal(size=count)
    ext = np.concatenate([before, e])
    expected = [
        sum(ext[tail + k] * ext[tail + k - lag] for k in range(count) if tail + k - lag >= 0)
        for lag in range(11)
    ]
    close(kernels.lag_products(before, e, 10), np.array(expected))


def _numpy_schedule(d: Design, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The time-varying filter's gains, step by step in numpy (filterpy's update and
    predict), until K is within the design's tolerance of K∞."""
    tol = d.switch_tol * float(np.linalg.norm(d.K))
    gains, posts, error = [], [], 0.0
    for _ in range(MAX_SCHEDULE):
        K, P_post = joseph_update(P, d.H, d.R)
        error = float(np.linalg.norm(K - d.K))
        if error <= tol:
            break
        gains.append(K)
        posts.append(P_post)
        P = d.A @ P_post @ d.A.T + d.Q
    return np.array(gains), np.array(posts), error


@pytest.mark.parametrize(
    ("mode", "force_model"), [("force", "random-walk"), ("force", "smooth"), ("deflection", None)]
)
def test_the_compiled_gain_schedule_is_filterpys_recursion(
    mode: str, force_model: str | None
) -> None:
    """From the prior and from a gap's grown covariance: the same number of steps, the same
    gains and covariances to rounding."""
    model = paper_model()
    est = new_estimator("s1", model, mode, force_model=force_model)
    d = est.design
    for P_start in (d.P0, d.A @ d.P_prior @ d.A.T + 50 * d.Q):
        schedule = gain_schedule(d, P_start)
        gains, posts, error = _numpy_schedule(d, np.array(P_start))
        assert schedule.K.shape == gains.shape and len(gains) > 10
        assert_allclose(schedule.K, gains, rtol=1e-9, atol=1e-12 * np.abs(gains).max())
        assert_allclose(schedule.P_post, posts, rtol=1e-9, atol=1e-12 * np.abs(posts).max())
        assert schedule.switch_error == pytest.approx(error / np.linalg.norm(d.K), rel=1e-6)


@pytest.mark.parametrize(("force_model", "lag"), [("random-walk", 0), ("random-walk", 50)])
def test_frames_that_arrived_together_take_the_steady_path_in_one_call(
    force_model: str, lag: int
) -> None:
    """Runs of 1 ms frames (an estimator that fell behind) in one steady call each give what
    the frames one at a time give, to rounding (the start-up's runs go the general way, whose
    sums group differently)."""
    frames = frames_of(5, 400, samples=25)
    one = new_estimator("s1", paper_model(), "force", force_model=force_model, lag_samples=lag)
    runs = new_estimator("s1", paper_model(), "force", force_model=force_model, lag_samples=lag)
    got: list[Estimates] = []
    want: list[Estimates] = []
    batched = 0
    for start in range(0, len(frames), 7):
        run = []
        for frame in frames[start : start + 7]:
            accepted = one.own_intake.accept_frame(frame)
            assert accepted is not None
            want += one.process_frames([accepted]).estimates
            again = runs.own_intake.accept_frame(frame)
            assert again is not None
            run.append(again)
        batched += runs.steady_path()
        got += runs.process_frames(run).estimates
    assert batched >= 40  # most runs took the one-call steady path
    assert [e.deflection.seq for e in got] == [e.deflection.seq for e in want]
    a, b = channels(got), channels(want)
    assert a.keys() == b.keys()
    for name in a:
        close(a[name], b[name])
