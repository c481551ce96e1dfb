"""The Kalman estimator: exact against filterpy, optimal against Riccati, and the paper's
figures reproduced then beaten (pure, no Zenoh)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from filterpy.kalman import KalmanFilter
from numpy.testing import assert_allclose
from scipy import signal

from microforce.acquire.profiles import Profile
from microforce.bus.model import paper_model
from microforce.estimate.blocklti import BlockLti
from microforce.estimate.design import Design, design
from microforce.estimate.figures import simulate
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.runner import KalmanRunner

pytestmark = pytest.mark.unit
FloatArray = npt.NDArray[np.float64]
TS = 4e-5


def filterpy_loop(d: Design, u: FloatArray, z: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The textbook reference: filterpy's KalmanFilter, update(z) then predict(u), per sample.
    Returns the outputs (N, q) and the gains (N, n)."""
    kf = KalmanFilter(dim_x=d.n, dim_z=1, dim_u=1)
    kf.F, kf.B, kf.H, kf.Q = d.A, d.B, d.H, d.Q
    kf.R = np.array([[d.R]])
    kf.P = d.P0.copy()
    kf.x = d.initial_state(float(u[0])).reshape(-1, 1)
    out = np.empty((u.size, d.rows.shape[0]))
    gains = np.empty((u.size, d.n))
    for k in range(u.size):
        kf.update(np.array([[z[k]]]))
        out[k] = (d.rows @ kf.x)[:, 0]
        gains[k] = kf.K[:, 0]
        kf.predict(u=np.array([[u[k]]]))
    return out, gains


def run_in_frames(d: Design, u: FloatArray, z: FloatArray, frame: int) -> FloatArray:
    runner = KalmanRunner(d)
    parts = [runner.process(u[i : i + frame], z[i : i + frame]) for i in range(0, u.size, frame)]
    return np.concatenate([p.values for p in parts])


def test_bare_paper_model_gives_model_md_steady_state_gain_and_error_variance() -> None:
    d = design(paper_model().with_values(lowpass_hz=0.0), "deflection")
    assert_allclose(d.gain_in_plant_coordinates(), [27.446, 28.449, 28.564, 27.789], rtol=2e-4)
    assert_allclose(d.riccati_deflection_var_m2(), 9.72e-21, rtol=1e-3)


@pytest.mark.parametrize("mode", ["deflection", "force"])
def test_frame_path_equals_a_filterpy_loop_to_1e_12_through_the_switch(mode: str) -> None:
    d = design(paper_model(), mode)
    M = len(d.schedule.K)
    n = M + 3000
    sim = simulate(n * TS + 0.1, voltage="step:15@0.01", force="step:5e-4@0.3")
    u, z = sim["v_in_v"][:n], d.measurement_m(sim["v_out_v"][:n])
    reference, gains = filterpy_loop(d, u, z)
    # The precomputed schedule is filterpy's gain sequence; past it, the steady-state gain.
    assert_allclose(d.schedule.K, gains[:M], rtol=1e-12, atol=1e-12 * np.abs(gains).max())
    assert_allclose(gains[-1], d.K, rtol=1e-11)
    for frame in (250, 97):  # frames that straddle the switch at odd places
        ours = run_in_frames(d, u, z, frame)
        for c in range(ours.shape[1]):
            # Relative to the signal's scale (the force swings while the prior is wide).
            scale = np.abs(reference[:, c]).max()
            assert_allclose(ours[:, c], reference[:, c], rtol=0, atol=1e-12 * scale)
            converged = np.abs(reference[M:, c]).max()
            assert_allclose(ours[M:, c], reference[M:, c], rtol=0, atol=1e-12 * converged)
            # No seam: the step across the switch is the reference's step, to 1e-12.
            jump = np.diff(ours[M - 2 : M + 2, c])
            assert_allclose(jump, np.diff(reference[M - 2 : M + 2, c]), atol=1e-12 * scale)


@pytest.mark.parametrize("length", [1, 7, 49, 50, 51, 250, 1000, 3201, 3250 * 2 + 17])
def test_block_recursion_equals_the_sample_recursion(length: int) -> None:
    rng = np.random.default_rng(3)
    d = design(paper_model(), "force")
    I_KH = np.eye(d.n) - np.outer(d.K, d.H[0])
    Abar, Gbar = d.A @ I_KH, np.column_stack([d.A @ d.K, d.B[:, 0]])
    Cbar, Dbar = d.rows @ I_KH, np.column_stack([d.rows @ d.K, np.zeros(2)])
    engine = BlockLti(Abar, Gbar, Cbar, Dbar, block=50)
    p0 = rng.standard_normal(d.n)
    W = rng.standard_normal((length, 2)) * [1e-6, 1.0]
    Y, p_end = engine.run(p0, (W[:, 0].copy(), W[:, 1].copy()))
    p = p0.copy()
    expected = np.empty_like(Y)
    for k in range(length):
        expected[k] = Cbar @ p + Dbar @ W[k]
        p = Abar @ p + Gbar @ W[k]
    assert_allclose(Y, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
    assert_allclose(p_end, p, rtol=1e-12, atol=1e-12 * np.abs(p).max())


def random_walk_force(seconds: float, q_n2: float, seed: int) -> Profile:
    steps = np.random.default_rng(seed).standard_normal(round(seconds / TS) + 1) * np.sqrt(q_n2)
    walk = np.concatenate([[0.0], np.cumsum(steps)])

    def force(t_s: FloatArray) -> FloatArray:
        return np.asarray(walk[np.rint(t_s / TS).astype(np.int64)], dtype=np.float64)

    return Profile("random-walk", force)


@pytest.mark.parametrize("mode", ["deflection", "force"])
def test_matched_simulation_error_variance_is_within_10_percent_of_riccati(mode: str) -> None:
    # The deflection error is narrowband (the 714 Hz mode, τ ≈ 24 ms): tens of seconds.
    seconds = 40.0
    model = paper_model()
    d = design(model, mode)
    force = (
        random_walk_force(seconds, model.random_walk_n2_per_sample, 9)
        if mode == "force"
        else "zero"
    )
    sim = simulate(seconds, force=force, seed=5)
    est = estimate_arrays(
        model, sim["v_in_v"], sim["v_out_v"], mode=mode, force_model="random-walk"
    )
    settled = slice(len(d.schedule.K) + 25_000, None)
    err_m = est["deflection_m"][settled] - sim["deflection_m"][settled]
    ratio_m = np.mean(err_m**2) / d.riccati_deflection_var_m2()
    assert 0.9 < ratio_m < 1.1, ratio_m
    assert_allclose(est["sigma_m"][settled], np.sqrt(d.riccati_deflection_var_m2()))
    if mode == "force":
        err_n = est["force_n"][settled] - sim["force_n"][settled]
        ratio_n = np.mean(err_n**2) / d.riccati_force_var_n2()  # type: ignore[operator]
        assert 0.9 < ratio_n < 1.1, ratio_n


def test_paper_scenario_noise_40x_down_force_error_50_un_and_the_ringing_kept() -> None:
    model = paper_model()
    sim = simulate(0.4, voltage="step:15@0.05", seed=2)
    est = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"], mode="deflection")
    truth, t = sim["deflection_m"], np.arange(sim["deflection_m"].size) * TS
    static = t > 0.3  # the ringing (τ ≈ 24 ms) has died out
    raw_noise = np.std(est["measured_m"][static] - truth[static])
    kalman_noise = np.std(est["deflection_m"][static] - truth[static])
    assert raw_noise / kalman_noise >= 40, raw_noise / kalman_noise
    # Worst case once the start-up prior has been forgotten (20 ms, well before the step):
    # the paper's filter had been running before its step too.
    running = t >= 0.02
    error_m = est["deflection_m"][running] - truth[running]
    worst_force_error_n = np.max(np.abs(error_m)) / model.k1_m_per_n
    assert worst_force_error_n <= 50e-6, worst_force_error_n
    # The step response keeps its ringing: first peak and frequency within 2 % of the truth.
    after = t > 0.05
    for series in (truth, est["deflection_m"]):
        assert series[after].max() > 1.4 * 1.3703e-5  # ≈ 50 % overshoot
    assert_allclose(est["deflection_m"][after].max(), truth[after].max(), rtol=0.02)
    assert_allclose(ringing_hz(est["deflection_m"], after), ringing_hz(truth, after), rtol=0.02)
    assert_allclose(ringing_hz(truth, after), 713.8, rtol=0.02)


def ringing_hz(x: FloatArray, mask: npt.NDArray[np.bool_]) -> float:
    peaks, _ = signal.find_peaks(x[mask], prominence=1e-7)
    assert len(peaks) >= 10
    return float(1.0 / (np.mean(np.diff(peaks[:10])) * TS))


def butterworth_errors(
    raw_force_n: FloatArray, truth_n: FloatArray, cutoff_hz: float, static: slice, after: slice
) -> tuple[float, float]:
    b, a = signal.butter(2, cutoff_hz, fs=1 / TS)
    filtered = signal.lfilter(b, a, raw_force_n)
    err = filtered - truth_n
    return float(np.std(err[static])), float(np.sqrt(np.mean(err[after] ** 2)))


def test_random_walk_force_beats_every_butterworth_and_the_smoother_beats_both() -> None:
    model = paper_model()
    step_s = 0.5
    sim = simulate(0.7, force=f"step:1e-3@{step_s}", seed=4)
    static = slice(round(0.1 / TS), round(step_s / TS))
    after = slice(round(step_s / TS), round((step_s + 0.05) / TS))
    truth = sim["force_n"]
    results = {}
    for smoother in (False, True):
        est = estimate_arrays(
            model, sim["v_in_v"], sim["v_out_v"], smoother=smoother, force_model="random-walk"
        )
        err = est["force_n"] - truth
        results[smoother] = (float(np.std(err[static])), float(np.sqrt(np.mean(err[after] ** 2))))
    kalman_static, kalman_rms = results[False]
    smooth_static, smooth_rms = results[True]
    raw = est["measured_m"] / model.k1_m_per_n  # the raw force δ/k1
    cutoffs = np.geomspace(30, 5000, 60)
    lowpass = np.array([butterworth_errors(raw, truth, fc, static, after) for fc in cutoffs])
    beats_both = (lowpass[:, 0] <= kalman_static) & (lowpass[:, 1] <= kalman_rms)
    assert not beats_both.any(), cutoffs[beats_both]
    # At the cut-off where the low-pass is as quiet as the filter, it is slower.
    assert np.all(np.diff(lowpass[:, 0]) > 0)  # the static noise grows with the cut-off
    assert lowpass[0, 0] < kalman_static < lowpass[-1, 0]
    fc_same = float(np.interp(kalman_static, lowpass[:, 0], cutoffs))
    _, rms_same = butterworth_errors(raw, truth, fc_same, static, after)
    assert rms_same > kalman_rms, (fc_same, rms_same, kalman_rms)
    # Offline the smoother is clearly better than both.
    best_lowpass_rms = lowpass[:, 1].min()
    assert smooth_rms < 0.6 * min(kalman_rms, best_lowpass_rms), (smooth_rms, kalman_rms)
    assert smooth_static < kalman_static


def rts_reference(d: Design, u: FloatArray, z: FloatArray) -> FloatArray:
    """RTS with B·u over filterpy's stored posteriors and priors, per sample."""
    kf = KalmanFilter(dim_x=d.n, dim_z=1, dim_u=1)
    kf.F, kf.B, kf.H, kf.Q = d.A, d.B, d.H, d.Q
    kf.R = np.array([[d.R]])
    kf.P = d.P0.copy()
    kf.x = d.initial_state(float(u[0])).reshape(-1, 1)
    xs, Ps, x_priors, P_priors = [], [], [], []
    for k in range(u.size):
        kf.update(np.array([[z[k]]]))
        xs.append(kf.x[:, 0].copy())
        Ps.append(kf.P.copy())
        kf.predict(u=np.array([[u[k]]]))
        x_priors.append(kf.x[:, 0].copy())
        P_priors.append(kf.P.copy())
    smoothed = np.array(xs)
    for k in range(u.size - 2, -1, -1):
        J = Ps[k] @ d.A.T @ np.linalg.inv(P_priors[k])
        smoothed[k] = xs[k] + J @ (smoothed[k + 1] - x_priors[k])
    return smoothed @ d.rows.T


@pytest.mark.parametrize("mode", ["force", "deflection"])
def test_smoother_equals_a_per_sample_rts_with_the_input(mode: str) -> None:
    model = paper_model()
    d = design(model, mode)
    n = len(d.schedule.K) + 2000
    sim = simulate(n * TS + 0.1, voltage="step:15@0.01", force="step:5e-4@0.02", seed=6)
    u, v = sim["v_in_v"][:n], sim["v_out_v"][:n]
    reference = rts_reference(d, u, d.measurement_m(v))
    est = estimate_arrays(model, u, v, mode=mode, smoother=True)
    scale = np.abs(reference[:, 0]).max()
    # While the prior is still wide, J ≈ A⁻¹ and the backward pass runs through the
    # -0.05 pole (x20 per sample): rounding is amplified there in any implementation.
    early = slice(0, 1000)
    assert_allclose(est["deflection_m"][early], reference[early, 0], atol=1e-4 * scale)
    later = slice(1000, None)
    assert_allclose(est["deflection_m"][later], reference[later, 0], atol=1e-9 * scale)
    if mode == "force":
        assert_allclose(est["force_n"][early], reference[early, 1], atol=1e-9)  # 1 nN
        assert_allclose(est["force_n"][later], reference[later, 1], atol=1e-12)


def test_estimate_arrays_returns_one_value_per_sample_and_validates() -> None:
    sim = simulate(0.1)
    out = estimate_arrays(paper_model(), sim["v_in_v"], sim["v_out_v"], mode="deflection")
    for name in ("deflection_m", "sigma_m", "force_n", "sigma_n", "measured_m"):
        assert out[name].shape == sim["v_in_v"].shape
    assert np.isnan(out["force_n"]).all()
    with pytest.raises(ValueError, match="one length"):
        estimate_arrays(paper_model(), sim["v_in_v"], sim["v_out_v"][:-1])
    bad = sim["v_out_v"].copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        estimate_arrays(paper_model(), sim["v_in_v"], bad)
    with pytest.raises(ValueError, match="positive"):
        estimate_arrays(paper_model(), sim["v_in_v"], sim["v_out_v"], random_walk_n2_per_sample=0)


@pytest.mark.parametrize("q_n2", [3e-14, 1e-14, 5e-15, 1e-16])
def test_a_small_random_walk_intensity_builds_and_switches_without_a_seam(q_n2: float) -> None:
    """Slow designs used to fail at random (the switch criterion sat at the rounding floor);
    now their steady state comes from the Riccati doubling, and a schedule longer than
    MAX_SCHEDULE switches there, with the gain within its stated error."""
    d = design(paper_model(), "force", random_walk_n2_per_sample=q_n2)
    schedule = d.schedule
    assert len(schedule.K) <= 50_000
    # q = 1e-16 would need ~10⁶ samples to converge from P0: it switches at 2 s, 3 % away.
    assert schedule.switch_error < (0.05 if q_n2 < 1e-15 else 1e-6)
    # One more step of the recursion from the steady state moves K by rounding only.
    assert d.gain_floor < 1e-13
    # Across the switch the output has no seam: the step there is like its neighbours'.
    M = len(schedule.K)
    n = M + 500
    sim = simulate(n * TS + 0.1, seed=3)
    u, z = sim["v_in_v"][:n], d.measurement_m(sim["v_out_v"][:n])
    out = run_in_frames(d, u, z, 250)
    steps = np.abs(np.diff(out[M - 50 : M + 50, 0]))
    assert steps[49] < 5 * np.median(steps) + 1e-12
