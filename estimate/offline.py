"""Offline estimation of whole recordings: the estimator's pipeline, and the RTS smoother.

`estimate_arrays` is the pure entry point (numpy in, numpy out) other tools call; the
`microforce estimate --input/--output` command applies the same estimator frame by frame to
every sensor of a recording (estimate/recording.py).

The smoother is the Rauch-Tung-Striebel fixed-interval smoother of the primary filter (the
random-walk force filter, or the deflection filter), written for a plant with a known input
(filterpy's ``rts_smoother`` omits B·u and is wrong here)::

    X⁻(k+1) = A X(k) + B u(k)              P⁻(k+1) = A P(k) Aᵀ + Q
    J(k)    = P(k) Aᵀ P⁻(k+1)⁻¹
    Xs(k)   = X(k) + J(k) (Xs(k+1) - X⁻(k+1))
    Ps(k)   = P(k) + J(k) (Ps(k+1) - P⁻(k+1)) J(k)ᵀ

Once the filter has converged J is constant, so the backward pass is itself a linear
time-invariant recursion and runs vectorised (`BlockLti`, in reverse time); only the
filter's start-up stretch is smoothed sample by sample.
"""

from __future__ import annotations

import weakref

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError
from microforce.bus.model import Model
from microforce.estimate.blocklti import BlockLti
from microforce.estimate.design import Design, design
from microforce.estimate.pipeline import DEFAULT_FORCE_MODEL, Pipeline, Settings
from microforce.estimate.runner import KalmanRunner

FloatArray = npt.NDArray[np.float64]
SMOOTHER_COV_TOL = 1e-12
CHUNK_SAMPLES = 250
"""`estimate_arrays` feeds the pipeline this many samples at a time (a 10 ms frame)."""


def estimate_arrays(
    model: Model,
    v_in_v: npt.ArrayLike,
    v_out_v: npt.ArrayLike,
    *,
    mode: str = "force",
    smoother: bool = False,
    random_walk_n2_per_sample: float | None = None,
    force_model: str | None = None,
    lag_samples: int = 0,
) -> dict[str, FloatArray]:
    """Estimate deflection and force from one contiguous stretch of adc samples.

    `v_in_v` (actuator voltage, V) and `v_out_v` (gauge-chain output, V) are equal-length
    1-D arrays of consecutive samples at the model's period, with no gap (split a recording
    at its gaps and call this once per piece). The filter starts from the plant's
    equilibrium under the first input, as the live estimator does after a reset.

    `mode` is ``"force"`` (the tip force is estimated with `force_model`: None = the
    estimator's default, ``"switch"``; ``"random-walk"`` is a random-walk state of
    intensity `random_walk_n2_per_sample`, N²/sample, None = the model's ``[force]`` value)
    or ``"deflection"`` (the paper's filter: known input V, no force state). `lag_samples`
    is the fixed lag (0: causal). With `smoother=True` the estimates are the fixed-interval
    (RTS) smoother of the random-walk (or deflection) filter instead: non-causal, far better
    offline.

    Returns, one value per sample (float64 arrays):

    - ``deflection_m``: δ̂, the estimated tip deflection (m), and ``sigma_m`` its standard
      deviation from the filter's (or smoother's) covariance;
    - ``force_n``: F̂ minus the model's ``offset_n`` (N), and ``sigma_n``; NaN in deflection
      mode, which has no force state (the paper quotes its force error as (δ̂ - δ)/k1);
    - ``measured_m``: the measurement (v_out_v - offset_v)/volts_per_m (m), unfiltered;
    - ``innovation_m``: z(k) - H X⁻(k), the one-step prediction error (m) of the filter the
      model check watches.

    Raises ConfigError for arrays of different lengths, empty, or not finite.
    """
    u = np.ascontiguousarray(v_in_v, dtype=np.float64)
    v_out = np.ascontiguousarray(v_out_v, dtype=np.float64)
    if u.ndim != 1 or v_out.ndim != 1 or u.shape != v_out.shape:
        raise ConfigError(
            f"v_in_v and v_out_v must be 1-D arrays of one length, got {u.shape} and {v_out.shape}"
        )
    if u.size == 0:
        raise ConfigError("no samples to estimate")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v_out))):
        raise ConfigError("v_in_v and v_out_v must be finite (NaN or inf found)")
    if random_walk_n2_per_sample is not None and not (random_walk_n2_per_sample > 0):
        raise ConfigError(
            f"the force random-walk intensity must be positive, got {random_walk_n2_per_sample!r}"
        )
    if smoother:
        return _smoothed(model, u, v_out, mode, random_walk_n2_per_sample)
    settings = Settings(
        mode=mode,
        force_model=force_model or DEFAULT_FORCE_MODEL,
        lag_samples=lag_samples,
        random_walk_n2_per_sample=random_walk_n2_per_sample,
    )
    pipeline = Pipeline(model, settings)
    z = pipeline.primary_design.measurement_m(v_out)
    values: list[FloatArray] = []
    sigmas: list[FloatArray] = []
    innovations: list[FloatArray] = []
    for start in range(0, u.size, CHUNK_SAMPLES):
        part = slice(start, start + CHUNK_SAMPLES)
        released = pipeline.push(u[part], z[part])
        values.append(released.values)
        sigmas.append(released.sigmas)
        innovations.append(pipeline.last_innovations)
    released = pipeline.drain()
    values.append(released.values)
    sigmas.append(released.sigmas)
    V, S = np.concatenate(values), np.concatenate(sigmas)
    result = {
        "deflection_m": np.ascontiguousarray(V[:, 0]),
        "sigma_m": np.ascontiguousarray(S[:, 0]),
        "measured_m": z,
        "innovation_m": np.concatenate(innovations),
    }
    if V.shape[1] > 1:
        result["force_n"] = np.ascontiguousarray(V[:, 1] - model.offset_n)
        result["sigma_n"] = np.ascontiguousarray(S[:, 1])
    else:
        result["force_n"] = np.full(u.size, np.nan)
        result["sigma_n"] = np.full(u.size, np.nan)
    return result


def _smoothed(
    model: Model, u: FloatArray, v_out: FloatArray, mode: str, q: float | None
) -> dict[str, FloatArray]:
    """The RTS-smoothed estimates of the random-walk (or deflection) filter."""
    d = design(model, mode, random_walk_n2_per_sample=q)
    z = d.measurement_m(v_out)
    runner = KalmanRunner(d, rows=np.eye(d.n))
    forward = runner.process(u, z)
    states, sig = smooth(d, forward.values, u)
    outputs = states @ d.rows.T
    result = {
        "deflection_m": np.ascontiguousarray(outputs[:, 0]),
        "sigma_m": np.ascontiguousarray(sig[:, 0]),
        "measured_m": z,
        "innovation_m": forward.innovation_m,
    }
    if d.C_force is not None:
        result["force_n"] = np.ascontiguousarray(outputs[:, 1] - model.offset_n)
        result["sigma_n"] = np.ascontiguousarray(sig[:, 1])
    else:
        result["force_n"] = np.full(u.size, np.nan)
        result["sigma_n"] = np.full(u.size, np.nan)
    return result


_SMOOTHER_GAINS: weakref.WeakKeyDictionary[Design, tuple[FloatArray, FloatArray]] = (
    weakref.WeakKeyDictionary()
)


def _startup_gains(d: Design) -> tuple[FloatArray, FloatArray]:
    """J(k) and P⁻(k+1) over the filter's start-up stretch (they do not depend on the data,
    so they are computed once per design and kept in a weak cache keyed by it)."""
    found = _SMOOTHER_GAINS.get(d)
    if found is None:
        P = d.schedule.P_post
        priors = d.A @ P @ d.A.T + d.Q  # P⁻(k+1) = A P(k) Aᵀ + Q, (M, n, n)
        # J = P Aᵀ (P⁻)⁻¹  ⇔  P⁻ᵀ Jᵀ = (P Aᵀ)ᵀ = A Pᵀ
        gains_t = np.linalg.solve(np.swapaxes(priors, 1, 2), d.A @ np.swapaxes(P, 1, 2))
        found = _SMOOTHER_GAINS[d] = (np.swapaxes(gains_t, 1, 2), priors)
    return found


def smooth(d: Design, X: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """RTS-smooth the posterior states X (N, n) of the filter of `d` driven by u.

    Returns the smoothed states (N, n) and the standard deviation of each output row of the
    design (N, q) from the smoothed covariance.
    """
    N, n = X.shape
    A, B = d.A, d.B[:, 0]
    M = min(N, len(d.schedule.K))
    rows = d.rows

    def post(k: int) -> FloatArray:
        return d.schedule.P_post[k] if k < M else d.P_post

    Xs = np.empty_like(X)
    sig = np.empty((N, rows.shape[0]))
    Xs[-1] = X[-1]
    P_s = post(N - 1)  # smoothed covariance at the sample after the one being smoothed
    sig[-1] = d.sigmas(P_s)
    k = N - 2
    if k >= M:
        # Steady stretch M..N-2: J constant, Xs(k) = J Xs(k+1) + (I - J A) X(k) - J B u(k).
        J = np.asarray(
            np.linalg.solve(d.P_prior.T, A @ d.P_post.T).T, dtype=np.float64
        )  # P Aᵀ (P⁻)⁻¹
        D = X[M : N - 1] @ (np.eye(n) - J @ A).T - np.outer(u[M : N - 1], J @ B)
        engine = BlockLti(J, np.eye(n), J, np.eye(n), block=50)
        reversed_inputs = tuple(np.ascontiguousarray(D[::-1, i]) for i in range(n))
        Y, _ = engine.run(Xs[-1], reversed_inputs)
        Xs[M : N - 1] = Y[::-1]
        # Covariance: the same recursion until it has converged, then constant.
        while k >= M:
            P_next = d.P_post + J @ (P_s - d.P_prior) @ J.T
            converged = np.linalg.norm(P_next - P_s) <= SMOOTHER_COV_TOL * np.linalg.norm(P_next)
            P_s = P_next
            sig[k] = d.sigmas(P_s)
            k -= 1
            if converged:
                sig[M : k + 1] = sig[k + 1]
                k = M - 1
    # Start-up stretch: time-varying gains (data-independent, cached), sample by sample.
    gains, priors = _startup_gains(d)
    for k in range(min(N - 2, M - 1), -1, -1):
        P_k = post(k)
        J, P_prior_next = gains[k], priors[k]
        x_prior_next = A @ X[k] + B * u[k]
        Xs[k] = X[k] + J @ (Xs[k + 1] - x_prior_next)
        P_s = P_k + J @ (P_s - P_prior_next) @ J.T
        sig[k] = d.sigmas(P_s)
    return Xs, sig
