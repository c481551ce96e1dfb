"""The force models, the fixed lag, the step detector, the model check, gap bridging and the
design swap, each checked against an independent computation or the best-tuned alternative
(small, seeded versions of `microforce bench accuracy`'s claims, with margin)."""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import Profile, parse_profile
from microforce.bus.model import Model, paper_model
from microforce.estimate.design import design, transfer_state
from microforce.estimate.lag import LagLine, lag_gains
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.pipeline import Pipeline, Settings
from microforce.estimate.runner import KalmanRunner, propagate

pytestmark = pytest.mark.unit
FloatArray = npt.NDArray[np.float64]
TS = 4e-5
FS = 1 / TS


def simulate(
    seconds: float,
    *,
    force: str | Profile = "zero",
    voltage: str = "zero",
    seed: int,
    **plant: float,
) -> dict[str, FloatArray]:
    front = FrontEnd(
        FrontEndConfig(
            force=parse_profile(force) if isinstance(force, str) else force,
            voltage=parse_profile(voltage),
            seed=seed,
            **plant,  # type: ignore[arg-type]
        )
    )
    pairs = front.next_block(round(seconds / 0.01))
    return {
        "v_in_v": np.concatenate([a.channels["v_in_v"] for a, _ in pairs]),
        "v_out_v": np.concatenate([a.channels["v_out_v"] for a, _ in pairs]),
        "deflection_m": np.concatenate([t.channels["deflection_m"] for _, t in pairs]),
        "force_n": np.concatenate([t.channels["force_n"] for _, t in pairs]),
    }


def butterworth_best(raw: FloatArray, truth: FloatArray, window: slice, max_advance: int) -> float:
    best = np.inf
    for fc in np.geomspace(20, 3000, 30):
        b, a = signal.butter(2, fc, fs=FS)
        y = signal.lfilter(b, a, raw)
        for adv in range(0, max_advance + 1, 5):
            e = y[window.start + adv : window.stop + adv] - truth[window]
            best = min(best, float(np.sqrt(np.mean(e**2))))
    return best


def rms(x: FloatArray, truth: FloatArray, window: slice) -> float:
    return float(np.sqrt(np.mean((x[window] - truth[window]) ** 2)))


def test_the_fixed_lag_estimate_is_the_smoother_of_the_data_up_to_the_lag() -> None:
    """x(k|k+L) from the FIR on the innovations equals a Rauch-Tung-Striebel pass over the
    steady-state filter's own posteriors up to k+L (an independent formula)."""
    model = paper_model()
    d = design(model, "force")
    sim = simulate(0.2, force="step:5e-4@0.1", seed=2)
    z = d.measurement_m(sim["v_out_v"])
    runner = KalmanRunner(d, rows=np.eye(d.n))
    runner.start_converged(d.initial_state(0.0))
    out = runner.process(sim["v_in_v"], z)
    X = out.values  # posterior states
    L = 50
    line = LagLine(lag_gains(d, d.rows, L))
    rows = X @ d.rows.T
    smoothed, sigmas = line.push(rows, np.zeros_like(rows), out.innovation_m, np.ones(z.size, bool))
    # RTS with the steady-state J over [k, k+L]: Xs(k+L) = X(k+L), then backwards.
    J = np.linalg.solve(d.P_prior.T, d.A @ d.P_post.T).T
    for k in (2400, 2495, 2510, 3000, 4000, 4900):
        xs = X[k + L].copy()
        for j in range(k + L - 1, k - 1, -1):
            prior_next = d.A @ X[j] + d.B[:, 0] * sim["v_in_v"][j]
            xs = X[j] + J @ (xs - prior_next)
        assert_allclose(smoothed[k], d.rows @ xs, rtol=1e-9, atol=1e-9 * np.abs(d.rows @ xs).max())
    # Its σ is that smoother's: below the filter's, and the lag's own figure.
    assert np.all(sigmas[0] < d.steady_sigmas())


def test_with_2ms_of_lag_a_step_is_estimated_far_better_than_an_advanced_butterworth() -> None:
    """The bench's claim on a 1 mN step (on average over its seeds, ≤ half the Butterworth
    advanced by up to 2 ms, tuned) on one held-in seed, with margin for a seed's luck with
    the onset: ≤ 0.7 of it. Causally, below the tuned causal one."""
    model = paper_model()
    onset_s = 0.4013
    sim = simulate(0.5, force=f"step:1e-3@{onset_s}", seed=31)
    window = slice(round(onset_s * FS), round((onset_s + 0.05) * FS))
    truth = sim["force_n"]
    g1 = model.static_gain_m_per_v / model.k2_m_per_v
    raw = sim["v_out_v"] / model.volts_per_m / (model.k1_m_per_n * g1)
    lagged = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"], lag_samples=50)
    causal = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"])
    assert rms(lagged["force_n"], truth, window) <= 0.7 * butterworth_best(raw, truth, window, 50)
    assert rms(causal["force_n"], truth, window) < 0.95 * butterworth_best(raw, truth, window, 0)


def test_an_oscillating_force_is_followed_better_than_by_a_causal_butterworth() -> None:
    model = paper_model()
    sim = simulate(0.5, force="sine:5e-4:50", seed=32)
    window = slice(round(0.3 * FS), round(0.5 * FS))
    g1 = model.static_gain_m_per_v / model.k2_m_per_v
    raw = sim["v_out_v"] / model.volts_per_m / (model.k1_m_per_n * g1)
    est = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"])
    best = butterworth_best(raw, sim["force_n"], window, 0)
    assert rms(est["force_n"], sim["force_n"], window) < 0.9 * best


def test_piecewise_static_noise_detection_delay_and_no_false_steps() -> None:
    """A constant force: static noise ≤ 4 µN (measured ~2); a 1 mN step detected within 1 ms
    (~0.6); 4 s of F = 0 with 15 V steps and noise: no false step (the voltage transients
    fall back to the random-walk filter, counted)."""
    model = paper_model()
    settings = Settings(force_model="piecewise")
    sim = simulate(2.0, force="step:5e-4@0", seed=33)
    est = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"], force_model="piecewise")
    assert np.std(est["force_n"][round(0.5 * FS) :]) <= 4e-6
    onset = round(0.3013 * FS)
    sim = simulate(0.4, force="step:1e-3@0.3013", seed=34)
    p = Pipeline(model, settings)
    z = sim["v_out_v"] / model.volts_per_m
    for i in range(0, z.size, 250):
        p.push(sim["v_in_v"][i : i + 250], z[i : i + 250])
    assert p.detector is not None and p.force_steps == 1
    [(found, detected)] = list(p.detector.found)
    assert abs(found - onset) <= 3 and detected - onset <= round(1e-3 * FS)
    sim = simulate(4.0, voltage="square:7.5:2", seed=35)
    p = Pipeline(model, settings)
    z = sim["v_out_v"] / model.volts_per_m
    for i in range(0, z.size, 250):
        p.push(sim["v_in_v"][i : i + 250], z[i : i + 250])
    assert p.force_steps == 0
    assert p.fallback_episodes >= 7  # every 15 V step (two a second) is a fallback


def run_pipeline(model: Model, sim: dict[str, FloatArray], **settings: object) -> Pipeline:
    p = Pipeline(model, Settings(**settings))  # type: ignore[arg-type]
    z = sim["v_out_v"] / model.volts_per_m
    for i in range(0, z.size, 250):
        p.push(sim["v_in_v"][i : i + 250], z[i : i + 250])
    return p


@pytest.mark.parametrize("mode", ["force", "deflection"])
def test_the_model_check_passes_on_the_matched_plant_and_fails_within_a_second_otherwise(
    mode: str, caplog: pytest.LogCaptureFixture
) -> None:
    model = paper_model()
    matched = run_pipeline(model, simulate(1.5, voltage="prbs:5", seed=36), mode=mode)
    assert matched.check.run_result()["ok"] is True
    caplog.set_level(logging.WARNING, logger="microforce")
    for plant in ({"resonance_factor": 1.02}, {"damping_factor": 1.5}, {"gain_factor": 1.05}):
        sim = simulate(1.0, voltage="prbs:5", seed=37, **plant)
        p = run_pipeline(model, sim, mode=mode)
        assert p.check.failing and p.check.episodes == 1, plant
    warnings = [r for r in caplog.records if "model check failed" in r.getMessage()]
    assert len(warnings) == 3  # once per episode


@pytest.mark.parametrize("mode", ["force", "deflection"])
def test_while_the_check_fails_the_published_sigma_covers_the_error(mode: str) -> None:
    model = paper_model()
    sim = simulate(1.2, voltage="prbs:5", seed=38, resonance_factor=1.02, gain_factor=1.05)
    est = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"], mode=mode)
    late = slice(round(0.8 * FS), None)  # failing by then (within 1 s)
    column, sigma, truth = (
        ("force_n", "sigma_n", "force_n")
        if mode == "force"
        else ("deflection_m", "sigma_m", "deflection_m")
    )
    error = est[column][late] - sim[truth][late]
    ratio = np.sqrt(np.mean(error**2) / np.mean(est[sigma][late] ** 2))
    assert ratio <= 2.0, ratio
    plain = design(model, mode).steady_sigmas()[-1 if mode == "force" else 0]
    assert np.sqrt(np.mean(error**2)) > 10 * plain  # the model's own σ would not


def test_propagating_through_a_gap_equals_predicting_sample_by_sample() -> None:
    d = design(paper_model(), "force")
    rng = np.random.default_rng(4)
    x = rng.standard_normal(d.n) * 1e-3
    Q = d.Q + d.B @ d.B.T * 0.01
    x_fast, P_fast = propagate(d, x, d.P_prior, u=2.0, Q=Q, samples=777)
    xs, Ps = x.copy(), d.P_prior.copy()
    for _ in range(777):
        xs = d.A @ xs + d.B[:, 0] * 2.0
        Ps = d.A @ Ps @ d.A.T + Q
    assert_allclose(x_fast, xs, rtol=1e-10, atol=1e-12 * np.abs(xs).max())
    assert_allclose(P_fast, Ps, rtol=1e-9, atol=1e-12 * np.abs(Ps).max())


def test_a_bridged_gap_is_back_within_three_sigma_at_once() -> None:
    model = paper_model()
    sim = simulate(1.0, force="step:5e-4@0", seed=39)
    p = Pipeline(model, Settings())
    z = sim["v_out_v"] / model.volts_per_m
    after: list[FloatArray] = []
    sigmas: list[FloatArray] = []
    for seq in range(100):
        part = slice(seq * 250, (seq + 1) * 250)
        if 40 <= seq < 50:
            continue
        if seq == 50:
            p.bridge(2500, u_hold=float(sim["v_in_v"][40 * 250 - 1]), input_var_v2=8e-9)
        released = p.push(sim["v_in_v"][part], z[part])
        if seq >= 50:
            after.append(released.values[:, 1])
            sigmas.append(released.sigmas[:, 1])
    F, S = np.concatenate(after), np.concatenate(sigmas)
    first_5ms = slice(0, round(0.005 * FS))
    error = np.abs(F - sim["force_n"][50 * 250 : 50 * 250 + F.size])
    assert p.resets == 0 and p.bridged_gaps == 1
    assert np.all(error[first_5ms] <= 3 * S[first_5ms])
    assert S[0] > 2 * S[-1]  # the σ shows the gap, then shrinks back


def test_a_design_swap_carries_the_state_over() -> None:
    """Only R changed (characterize): the state is the same point in the plant's
    coordinates, whatever the new scaling. The plant changed (adapt): the outputs carry on."""
    model = paper_model()
    old = design(model, "force")
    new = design(model.with_values(measurement_var_m2=4 * model.measurement_var_m2), "force")
    assert not np.allclose(old.T, new.T)  # the power-of-two scaling moved
    sim = simulate(0.3, voltage="step:15@0.1", force="step:5e-4@0.05", seed=40)
    runner = KalmanRunner(old)
    runner.process(sim["v_in_v"], old.measurement_m(sim["v_out_v"]))
    x = runner.x_prior
    assert x is not None
    assert_allclose(new.to_plant(transfer_state(old, new, x)), old.to_plant(x), rtol=1e-12)
    adapted = design(model.with_mismatch(resonance_factor=1.01, gain_factor=1.02), "force")
    x_new = transfer_state(old, adapted, x)
    for rows_old, rows_new in ((old.C_defl, adapted.C_defl), (old.C_force, adapted.C_force)):
        assert rows_old is not None and rows_new is not None
        assert_allclose(rows_new @ x_new, rows_old @ x, rtol=0.01)


def test_a_frame_of_a_second_goes_through_the_step_detector_in_bounded_pieces() -> None:
    """One 25 000-sample push (a 1 s frame): the detector works through it in 1024-sample
    segments (its per-segment arrays stay bounded whatever the frame), and still finds the
    step."""
    model = paper_model()
    sim = simulate(1.2, force="step:1e-3@0.7", seed=41)
    p = Pipeline(model, Settings(force_model="piecewise"))
    z = sim["v_out_v"] / model.volts_per_m
    p.push(sim["v_in_v"][:5000], z[:5000])  # past the start-up
    released = p.push(sim["v_in_v"][5000:], z[5000:])
    assert released.count == z.size - 5000
    assert p.force_steps == 1
    assert p.detector is not None and p.detector.longest_segment == 1024
