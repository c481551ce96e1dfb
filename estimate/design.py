"""The Kalman filter designs of microforce: plant, force model, noise, prior, steady state.

The plant is `Model.measured_plant()`: cantilever states x plus the gauge low-pass state y,
measured in metres, driven by the actuator voltage as the known input::

    X(k+1) = A X(k) + B u(k) + B w(k),   u = v_in_v (V),  w ~ N(0, σ²_V)  (generator noise)
    z(k)   = H X(k) + v(k),              z = (v_out_v - offset_v) / volts_per_m (m),
                                         v ~ N(0, σ²_meas)

- ``deflection`` mode (the paper's): exactly that plant; Q = B Bᵀ σ²_V, R = σ²_meas.
- ``force`` mode: the tip force F is estimated too, entering like a voltage (k1/k2) F, with a
  force model (`ForceSpec`) whose states ξ follow ξ(k+1) = Φ ξ(k) + η, F = c ξ:

  - order 1, the ``random-walk``: ξ = F, Φ = 1, η ~ N(0, q) (N² per sample);
  - order m, an integrated random walk: ξ = (F, ΔF, ..., Δ^(m-1) F), each state the running
    sum of the next (a Taylor step, Φ[i, j] = 1/(j-i)!), η ~ N(0, q) on the last one: a force
    whose (m-1)-th difference is a random walk, smoother the larger m::

    [X; ξ](k+1) = [[A, (k1/k2) B c], [0, Φ]] [X; ξ](k) + [B; 0] u(k) + noise,
    Q = blockdiag(B Bᵀ σ²_V, Q_ξ)

Both run as filterpy's `KalmanFilter` does (update with z(k), then predict with u(k)). Each
design holds the steady state (Riccati); its start-up gain schedule (`Design.schedule`, the
time-varying filter from P0) is computed on first use and kept outside the frozen dataclass
(`estimate.runner` and this module keep such derived tables in weak caches keyed by design).
Designs work in modal, power-of-two-scaled coordinates (`_coordinates`).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import linalg

from microforce.bus.errors import ConfigError, ModelError
from microforce.bus.model import Model

FloatArray = npt.NDArray[np.float64]
MODES = ("force", "deflection")
FORCE_KINDS = (
    "random-walk",
    "integrated-random-walk",
    "twice-integrated-random-walk",
    "thrice-integrated-random-walk",
)
MAX_ORDER = len(FORCE_KINDS)
SWITCH_TOL = 1e-12
"""Relative distance ‖K(k) - K∞‖/‖K∞‖ below which the time-varying gain counts as converged
(raised to `FLOOR_FACTOR` × the design's own rounding floor where that is coarser)."""
FLOOR_FACTOR = 10.0
ROUNDING_FLOOR = 1e-15
DOUBLING_STEPS = 64
MAX_SCHEDULE = 50_000
"""The time-varying phase is at most this long (2 s at 25 kHz): a slower design switches to
its steady state there, however close its gain then is (`Schedule.switch_error`)."""
POLISH_STEPS = 8
PRIOR_INPUT_V = 10.0
"""Prior on the state at start-up: the spread a white actuator voltage of this RMS would give."""
PRIOR_FORCE_N = 0.1
"""Prior standard deviation of the tip force at start-up (force mode)."""
PRIOR_FORCE_RATE_N = 1e-5
"""Prior standard deviation of the force rate at start-up (N per sample: 0.25 N/s)."""


@dataclass(frozen=True)
class ForceSpec:
    """A force model: a random walk integrated `order` - 1 times, of intensity q.

    order 1 is the random walk of F (q in N² per sample); order m the random walk of F's
    (m-1)-th difference (q in N² per sample^(2m-1)): ξ = (F, ΔF, Δ²F, ...), each state the
    next one's running sum (a Taylor step, Φ[i, j] = 1/(j-i)!), η on the last state only.
    """

    order: int = 1
    q: float = 1e-10

    def __post_init__(self) -> None:
        if not 1 <= self.order <= MAX_ORDER:
            raise ConfigError(f"the force model's order must be 1..{MAX_ORDER}")
        if not (math.isfinite(self.q) and self.q > 0):
            raise ConfigError(f"the force model's intensity must be positive, got {self.q!r}")

    @property
    def kind(self) -> str:
        return FORCE_KINDS[self.order - 1]

    @property
    def states(self) -> int:
        return self.order

    def matrices(self) -> tuple[FloatArray, FloatArray]:
        """(Φ, Q_ξ) of ξ(k+1) = Φ ξ(k) + η."""
        m = self.order
        phi = np.eye(m)
        for i in range(m):
            for j in range(i + 1, m):
                phi[i, j] = 1.0 / math.factorial(j - i)
        q_xi = np.zeros((m, m))
        q_xi[-1, -1] = self.q
        return phi, q_xi


@dataclass(frozen=True, eq=False)
class Schedule:
    """The time-varying filter's data-independent part, sample by sample from a prior.

    ``K[k]`` is the gain used at sample k, ``P_post[k]`` the covariance after that update,
    for k < len(K); from sample len(K) on the gain is the steady-state one.
    """

    K: FloatArray  # (M, n)
    P_post: FloatArray  # (M, n, n)
    switch_error: float = 0.0  # ‖K(M) - K∞‖ / ‖K∞‖ where it switches


@dataclass(frozen=True, eq=False)
class Design:
    """One filter: the model's plant in a mode, its noise, its prior and its steady state.

    ``rows`` are the outputs read from the posterior state: the deflection (m) and, in force
    mode, the force (N, before the model's offset). Matrices are in the filter's coordinates;
    ``T`` maps the plant's (`Model.measured_plant()`, then ξ) to them. Built by `design()`.
    """

    model: Model
    mode: str
    force: ForceSpec | None  # None in deflection mode
    A: FloatArray
    B: FloatArray
    H: FloatArray  # (1, n)
    Q: FloatArray
    R: float
    P0: FloatArray
    C_defl: FloatArray  # (1, n)
    C_force: FloatArray | None  # (1, n), force mode only
    T: FloatArray  # plant coordinates (measured_plant [+ ξ]) → filter coordinates
    T_inv: FloatArray
    K: FloatArray  # steady-state gain (n,)
    P_prior: FloatArray  # steady-state prior covariance
    P_post: FloatArray  # steady-state posterior covariance
    gain_floor: float  # relative rounding floor of K∞ (its last polishing step)

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_plant(self) -> int:
        """States of the measured plant (cantilever + gauge low-pass), before ξ."""
        return self.n - (0 if self.force is None else self.force.states)

    @property
    def random_walk_n2_per_sample(self) -> float:
        """The force model's intensity (force mode), else the model file's value."""
        return self.force.q if self.force is not None else self.model.random_walk_n2_per_sample

    @property
    def rows(self) -> FloatArray:
        """Output rows on the posterior state: deflection, then force (force mode)."""
        if self.C_force is None:
            return self.C_defl.copy()
        return np.vstack([self.C_defl, self.C_force])

    @property
    def innovation_var_m2(self) -> float:
        """S = H P⁻ Hᵀ + R: the steady-state innovation variance."""
        return float((self.H @ self.P_prior @ self.H.T)[0, 0]) + self.R

    @property
    def schedule(self) -> Schedule:
        """The start-up gain schedule from P0 (computed on first use, then shared)."""
        found = _SCHEDULES.get(self)
        if found is None:
            found = _SCHEDULES[self] = gain_schedule(self, self.P0)
        return found

    @property
    def switch_tol(self) -> float:
        """The convergence criterion of the time-varying gain (see `SWITCH_TOL`)."""
        return max(SWITCH_TOL, FLOOR_FACTOR * self.gain_floor)

    def measurement_m(self, v_out_v: FloatArray) -> FloatArray:
        """z = (v_out_v - offset_v) / volts_per_m: the measured deflection in metres."""
        volts = np.asarray(v_out_v, dtype=np.float64)
        if self.model.offset_v:
            volts = volts - self.model.offset_v
        return volts * (1.0 / self.model.volts_per_m)

    def initial_state(self, u0: float) -> FloatArray:
        """The equilibrium of the plant under a constant input u0 (no force): X0 = (I-A)⁻¹ B u0.

        Starting there rather than at 0 means a filter (re)started on a sensor at rest under a
        constant voltage has no transient to settle.
        """
        X0 = np.zeros(self.n)
        if math.isfinite(u0) and u0 != 0.0:
            n = self.n_plant
            A, B = self.A[:n, :n], self.B[:n, 0]
            X0[:n] = np.linalg.solve(np.eye(n) - A, B * u0)
        return X0

    def sigmas(self, P: FloatArray) -> FloatArray:
        """Standard deviation of each output row for the covariance(s) P (..., n, n)."""
        return row_sigmas(self.rows, P)

    def steady_sigmas(self) -> FloatArray:
        return self.sigmas(self.P_post)

    def riccati_deflection_var_m2(self) -> float:
        """Predicted steady-state variance of the deflection error δ̂ - δ (filtered form)."""
        return float((self.C_defl @ self.P_post @ self.C_defl.T)[0, 0])

    def riccati_force_var_n2(self) -> float | None:
        if self.C_force is None:
            return None
        return float((self.C_force @ self.P_post @ self.C_force.T)[0, 0])

    def gain_in_plant_coordinates(self) -> FloatArray:
        """The steady-state gain in the coordinates of `Model.measured_plant()` (+ ξ)."""
        return np.asarray(self.T_inv @ self.K, dtype=np.float64)

    def to_plant(self, x: FloatArray) -> FloatArray:
        """A state of this filter in the plant's coordinates (measured_plant, then ξ)."""
        return np.asarray(self.T_inv @ x, dtype=np.float64)

    def from_plant(self, x_plant: FloatArray) -> FloatArray:
        return np.asarray(self.T @ x_plant, dtype=np.float64)

    def with_measurement_var(self, measurement_var_m2: float) -> Design:
        """The same design with another R (from `characterize`)."""
        model = self.model.with_values(measurement_var_m2=measurement_var_m2)
        return design(model, self.mode, force=self.force)

    def summary(self) -> dict[str, object]:
        """Facts about this filter, for status and metadata."""
        return {
            "mode": self.mode,
            "states": self.n,
            "force_model": None if self.force is None else self.force.kind,
            "random_walk_n2_per_sample": None if self.force is None else self.force.q,
            "measurement_noise_var_m2": self.R,
            "steady_state_gain": [float(k) for k in self.K],
            "riccati_deflection_sigma_m": math.sqrt(self.riccati_deflection_var_m2()),
            "riccati_force_sigma_n": (
                math.sqrt(v) if (v := self.riccati_force_var_n2()) is not None else None
            ),
            "startup_samples": len(self.schedule.K),
        }


_SCHEDULES: weakref.WeakKeyDictionary[Design, Schedule] = weakref.WeakKeyDictionary()


def row_sigmas(rows: FloatArray, P: FloatArray) -> FloatArray:
    var = np.einsum("oi,...ij,oj->...o", rows, P, rows)
    return np.asarray(np.sqrt(np.maximum(var, 0.0)), dtype=np.float64)


def joseph_update(P: FloatArray, H: FloatArray, R: float) -> tuple[FloatArray, FloatArray]:
    """filterpy's update of the covariance: K = P Hᵀ S⁻¹, P = (I-KH) P (I-KH)ᵀ + K R Kᵀ."""
    n = P.shape[0]
    S = float((H @ P @ H.T)[0, 0]) + R
    K = P @ H.T / S  # (n, 1)
    I_KH = np.eye(n) - K @ H
    P_post = I_KH @ P @ I_KH.T + (K * R) @ K.T
    return K[:, 0].copy(), P_post


def steady_state_prior(
    A: FloatArray, H: FloatArray, Q: FloatArray, R: float
) -> tuple[FloatArray, float]:
    """The fixed point of the Riccati recursion P = A P Aᵀ - A P Hᵀ (H P Hᵀ + R)⁻¹ H P Aᵀ + Q,
    and the relative change of K one more step of the filter's own recursion makes there
    (its rounding floor).

    Solved by the structure-preserving doubling algorithm (each step doubles the horizon of
    the recursion: a slow force model whose filter needs 10⁶ samples to converge takes ~20
    steps), which holds this badly scaled plant's gain to ~1e-16 where scipy's DARE solver
    holds it to ~1e-8 and plain iteration is too slow for small q (a fixed criterion at the
    rounding floor made such designs fail at random: issue 12).
    """
    n = A.shape[0]
    # The dual of the control-form doubling: A_k → Aᵀ, G_0 = Hᵀ R⁻¹ H, H_0 = Q.
    Ak = A.T.copy()
    Gk = H.T @ H / R
    Xk = Q.copy()
    for _ in range(DOUBLING_STEPS):
        W = np.eye(n) + Gk @ Xk
        V = np.linalg.solve(W, Ak)
        G_next = Gk + Ak @ np.linalg.solve(W, Gk) @ Ak.T
        X_next = Xk + Ak.T @ Xk @ V
        Ak = Ak @ V
        done = np.linalg.norm(X_next - Xk) <= 1e-16 * np.linalg.norm(X_next)
        Gk, Xk = 0.5 * (G_next + G_next.T), 0.5 * (X_next + X_next.T)
        if done:
            break
    if not np.all(np.isfinite(Xk)):
        raise ModelError(
            "no steady-state Kalman filter for this model (the Riccati doubling diverged)"
        )
    # A few steps of the filter's own recursion: where it stops moving is its floor.
    P = Xk
    K_prev, _ = joseph_update(P, H, R)
    floor = ROUNDING_FLOOR
    for _ in range(POLISH_STEPS):
        K, P_post = joseph_update(P, H, R)
        P = A @ P_post @ A.T + Q
        floor = max(floor, float(np.linalg.norm(K - K_prev) / np.linalg.norm(K)))
        K_prev = K
    return np.asarray(0.5 * (P + P.T), dtype=np.float64), floor


def gain_schedule(d: Design, P_start: FloatArray) -> Schedule:
    """Gains and covariances of the time-varying filter from the prior P_start until
    K(k) ≈ K∞ (`Design.switch_tol`), or MAX_SCHEDULE samples for a design that slow:
    filterpy's Joseph update and predict, step by step, in one compiled call
    (`kernels.gain_schedule_run`: a deflection design takes ~12 000 steps, each a handful of
    tiny matrix products, and a live estimator bridging a gap builds a schedule too)."""
    from microforce.estimate import kernels  # numba: only where a filter is built

    K_norm = float(np.linalg.norm(d.K))
    c = np.ascontiguousarray
    gains, posts, error = kernels.gain_schedule_run(
        c(d.A, dtype=np.float64),
        c(d.Q, dtype=np.float64),
        c(d.H[0], dtype=np.float64),
        float(d.R),
        c(P_start, dtype=np.float64),
        c(d.K, dtype=np.float64),
        d.switch_tol * K_norm,
        MAX_SCHEDULE,
    )
    return Schedule(K=gains, P_post=posts, switch_error=error / K_norm)


def prior_covariance(A: FloatArray, B: FloatArray, input_var_v2: float) -> FloatArray:
    """Stationary covariance of the plant's state under a white input: dlyap(A, B Bᵀ σ²)."""
    P = linalg.solve_discrete_lyapunov(A, B @ B.T * input_var_v2)
    return np.asarray(0.5 * (P + P.T), dtype=np.float64)


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return mode


def design(
    model: Model,
    mode: str = "force",
    *,
    random_walk_n2_per_sample: float | None = None,
    force: ForceSpec | None = None,
) -> Design:
    """The filter for `model` in `mode` (cached: building one takes up to ~0.1 s).

    In force mode the force model is `force`, else a random walk of intensity
    `random_walk_n2_per_sample` (None: the model file's value).
    """
    check_mode(mode)
    spec: ForceSpec | None = None
    if mode == "force":
        if force is None:
            q_f = (
                model.random_walk_n2_per_sample
                if random_walk_n2_per_sample is None
                else float(random_walk_n2_per_sample)
            )
            spec = ForceSpec(1, q_f)
        else:
            spec = force
    key = (model.to_json(), mode, spec)
    found = _DESIGNS.get(key)
    if found is None:
        if len(_DESIGNS) >= 64:
            _DESIGNS.pop(next(iter(_DESIGNS)))
        found = _DESIGNS[key] = _build(model, mode, spec)
    return found


_DESIGNS: dict[tuple[str, str, ForceSpec | None], Design] = {}


def _build(model: Model, mode: str, spec: ForceSpec | None) -> Design:
    A0, B0, H0, C0 = model.measured_plant()
    n0 = A0.shape[0]
    m = 0 if spec is None else spec.states
    n = n0 + m
    # The plant in its own coordinates (plus the force states), then in better ones.
    A = np.zeros((n, n))
    A[:n0, :n0] = A0
    B = np.zeros((n, 1))
    B[:n0] = B0
    Q = np.zeros((n, n))
    Q[:n0, :n0] = B0 @ B0.T * model.input_var_v2
    H = np.zeros((1, n))
    H[:, :n0] = H0
    C = np.zeros((1, n))
    C[:, :n0] = C0
    C_force = None
    if spec is not None:
        phi, q_xi = spec.matrices()
        c = np.zeros((1, m))
        c[0, 0] = 1.0  # F is the first force state
        A[:n0, n0:] = B0 @ c * model.volts_per_newton  # F enters as the voltage (k1/k2) F
        A[n0:, n0:] = phi
        Q[n0:, n0:] = q_xi
        C_force = np.zeros((1, n))
        C_force[0, n0] = 1.0
    T, T_inv = _coordinates(model, A, H, Q, n_cantilever=model.n_states)
    A_d, B_d, H_d, Q_d = T @ A @ T_inv, T @ B, H @ T_inv, T @ Q @ T.T
    Q_d = 0.5 * (Q_d + Q_d.T)
    # Prior at (re)start: the spread of the plant's states under a white input of
    # PRIOR_INPUT_V RMS, PRIOR_FORCE_N on the force (and PRIOR_FORCE_RATE_N on its rate).
    P0_plant = np.zeros((n, n))
    P0_plant[:n0, :n0] = prior_covariance(A0, B0, PRIOR_INPUT_V**2)
    if spec is not None:
        P0_plant[n0, n0] = PRIOR_FORCE_N**2
        for i in range(1, spec.states):  # each further difference 1000× smaller
            P0_plant[n0 + i, n0 + i] = (PRIOR_FORCE_RATE_N * 1e-3 ** (i - 1)) ** 2
    P0 = T @ P0_plant @ T.T
    R = model.measurement_var_m2
    P_prior, floor = steady_state_prior(A_d, H_d, Q_d, R)
    K, P_post = joseph_update(P_prior, H_d, R)
    return Design(
        model=model,
        mode=mode,
        force=spec,
        A=A_d,
        B=B_d,
        H=H_d,
        Q=Q_d,
        R=R,
        P0=0.5 * (P0 + P0.T),
        C_defl=C @ T_inv,
        C_force=None if C_force is None else C_force @ T_inv,
        T=T,
        T_inv=T_inv,
        K=K,
        P_prior=P_prior,
        P_post=P_post,
        gain_floor=floor,
    )


def _coordinates(
    model: Model, A: FloatArray, H: FloatArray, Q: FloatArray, *, n_cantilever: int
) -> tuple[FloatArray, FloatArray]:
    """T (plant → filter coordinates) and T⁻¹: the cantilever in real modal form, then every
    state scaled by a power of two close to its steady-state standard deviation.

    The Kalman filter is the same in any coordinates; in the controllable canonical form the
    states are successive samples of one slow signal, nearly collinear (cond P ≈ 1e21), and
    the Riccati recursion then only holds the gain to ~1e-11. In these coordinates it holds
    it to ~1e-14, which is what lets the steady-state filter match the time-varying one.
    """
    n = A.shape[0]
    T_inv = np.eye(n)
    w, V = np.linalg.eig(A[:n_cantilever, :n_cantilever])
    columns: list[FloatArray] = []
    used: set[int] = set()
    for i in np.argsort(-np.abs(w), kind="stable"):
        if i in used:
            continue
        used.add(int(i))
        if abs(w[i].imag) > 1e-12:
            j = min(
                (k for k in range(len(w)) if k not in used),
                key=lambda k: abs(w[k] - np.conj(w[i])),
            )
            used.add(int(j))
            vec = V[:, i] if w[i].imag > 0 else V[:, j]
            columns += [vec.real, vec.imag]
        else:
            columns.append(V[:, i].real)
    Vr = np.array(columns).T
    if np.linalg.cond(Vr) < 1e8:  # a defective A keeps its own coordinates
        T_inv[:n_cantilever, :n_cantilever] = Vr
    T = np.linalg.inv(T_inv)
    try:
        P = linalg.solve_discrete_are(
            (T @ A @ T_inv).T, (H @ T_inv).T, T @ Q @ T.T, np.array([[model.measurement_var_m2]])
        )
        scale = np.sqrt(np.abs(np.diag(P)))
    except (ValueError, np.linalg.LinAlgError):
        scale = np.ones(n)
    scale = np.where((scale > 0) & np.isfinite(scale), scale, 1.0)
    D = 2.0 ** np.round(np.log2(scale))  # powers of two: the scaling itself is exact
    return T / D[:, None], T_inv * D[None, :]


def transfer_state(old: Design, new: Design, x_old: FloatArray) -> FloatArray:
    """The state of `old`'s filter expressed for `new`'s (a swap of designs without a glitch).

    Where both designs share the plant (only the noise or the scaling changed, as after a
    `characterize`), this is exact: back to the plant's coordinates, then into the new ones
    (x_new = T_new T_old⁻¹ x_old). Where the plants differ (an adapted model), the states
    mean different things, so the new state is the one whose predicted outputs over the
    next `horizon` samples (deflection, measured deflection and force, input held) match the
    old design's best in least squares: the estimates carry on where they were. Force states
    the old design does not have (a force rate) start at 0.
    """
    x_plant = old.to_plant(x_old)
    same_plant = old.n_plant == new.n_plant and _same_plant(old.model, new.model)
    if same_plant:
        xp = np.zeros(new.n)
        n0 = new.n_plant
        xp[:n0] = x_plant[:n0]
        m_old = old.n - old.n_plant
        m_new = new.n - new.n_plant
        xp[n0 : n0 + min(m_old, m_new)] = x_plant[n0 : n0 + min(m_old, m_new)]
        return new.from_plant(xp)
    return _match_outputs(old, new, x_old)


def _same_plant(a: Model, b: Model) -> bool:
    return (
        a.A.shape == b.A.shape
        and np.array_equal(a.A, b.A)
        and np.array_equal(a.B, b.B)
        and np.array_equal(a.C, b.C)
        and a.lowpass_hz == b.lowpass_hz
        and a.volts_per_newton == b.volts_per_newton
    )


def _output_rows(d: Design) -> FloatArray:
    rows = [d.C_defl, d.H]
    if d.C_force is not None:
        rows.append(d.C_force)
    return np.vstack(rows)


def _match_outputs(old: Design, new: Design, x_old: FloatArray, horizon: int = 400) -> FloatArray:
    """Least-squares state of `new` whose free response matches `old`'s over `horizon`."""

    def observability(d: Design, rows: FloatArray) -> FloatArray:
        blocks = []
        A_k = np.eye(d.n)
        for _ in range(horizon):
            blocks.append(rows @ A_k)
            A_k = d.A @ A_k
        return np.vstack(blocks)

    rows_old, rows_new = _output_rows(old), _output_rows(new)
    q = min(rows_old.shape[0], rows_new.shape[0])
    target = observability(old, rows_old[:q]) @ x_old
    O_new = observability(new, rows_new[:q])
    # Each output in its own unit: weight by its scale so metres and newtons both count.
    scale = np.maximum(np.sqrt(np.mean(target.reshape(horizon, q) ** 2, axis=0)), 1e-30)
    weight = np.tile(1.0 / scale, horizon)
    x_new, *_ = np.linalg.lstsq(O_new * weight[:, None], target * weight, rcond=None)
    return np.asarray(x_new, dtype=np.float64)


def innovation_terms(d: Design) -> tuple[float, float]:
    """(α, β) with E[ν²] = α R_true + β for the steady-state filter of `d` run on a sensor
    whose measurement noise variance is R_true and whose force is constant.

    The prior error follows e⁻(k+1) = F e⁻(k) - A K v(k) + w(k) (F = A (I - K H)), so its
    covariance is P = R_true P_R + P_Q with P_R = F P_R Fᵀ + A K Kᵀ Aᵀ and P_Q = F P_Q Fᵀ +
    Q_w, where Q_w is the generator noise alone (no force random walk: the force is
    constant). Then E[ν²] = H P Hᵀ + R_true. Solving for R_true from the measured mean ν² is
    unbiased whatever the design's own R and force model (`characterize` in force mode).
    """
    n = d.n
    F = d.A @ (np.eye(n) - np.outer(d.K, d.H[0]))
    AK = (d.A @ d.K).reshape(-1, 1)
    Q_w = d.B @ d.B.T * d.model.input_var_v2  # B has no entry on the force states
    P_R = linalg.solve_discrete_lyapunov(F, AK @ AK.T)
    P_Q = linalg.solve_discrete_lyapunov(F, Q_w)
    H = d.H
    alpha = 1.0 + float((H @ P_R @ H.T)[0, 0])
    beta = float((H @ P_Q @ H.T)[0, 0])
    return alpha, beta
