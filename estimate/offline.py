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

J(k) and P⁻(k+1) do not depend on the data: over the filter's start-up stretch they are
computed once per design (cached), after it they are the steady ones. Both backward passes
run as compiled per-sample loops (estimate/smoother.py).
"""

from __future__ import annotations

import weakref

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError
from microforce.bus.model import Model
from microforce.estimate import smoother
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
        found = _SMOOTHER_GAINS[d] = (
            np.ascontiguousarray(np.swapaxes(gains_t, 1, 2)),
            np.ascontiguousarray(priors),
        )
    return found


def smooth(d: Design, X: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """RTS-smooth the posterior states X (N, n) of the filter of `d` driven by u.

    Returns the smoothed states (N, n) and the standard deviation of each output row of the
    design (N, q) from the smoothed covariance. Both backward passes are compiled loops
    (estimate/smoother.py): the states' per sample, the covariance's until it has
    converged (then held back to the filter's start-up stretch, which it runs per sample).
    """

    def c(a: npt.ArrayLike) -> FloatArray:
        return np.ascontiguousarray(a, dtype=np.float64)

    N, _n = X.shape
    A, B = c(d.A), c(d.B[:, 0])
    J = c(np.linalg.solve(d.P_prior.T, A @ d.P_post.T).T)  # steady P Aᵀ (P⁻)⁻¹
    gains, priors = _startup_gains(d)
    Xs = np.empty_like(X)
    Xs[-1] = X[-1]
    smoother.backward_states(c(X), c(u), A, B, J, gains, Xs)
    sig = np.empty((N, d.rows.shape[0]))
    smoother.backward_sigmas(c(d.rows), c(d.P_post), c(d.P_prior), J, c(d.schedule.P_post),
                             gains, priors, SMOOTHER_COV_TOL, sig)  # fmt: skip
    return Xs, sig
