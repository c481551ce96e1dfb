"""The Kalman filters of microforce: their design, and the two exact ways of running them.

The plant is `Model.measured_plant()`: cantilever states x plus the gauge low-pass state y,
measured in metres, driven by the actuator voltage as the known input::

    X(k+1) = A X(k) + B u(k) + B w(k),   u = v_in_v (V),  w ~ N(0, σ²_V)  (generator noise)
    z(k)   = H X(k) + v(k),              z = (v_out_v - offset_v) / volts_per_m (m),
                                         v ~ N(0, σ²_meas)

- ``deflection`` mode (the paper's): exactly that plant; Q = B Bᵀ σ²_V, R = σ²_meas.
- ``force`` mode: the tip force F is one more state, a random walk of intensity q_F
  (N² per sample, `Model.random_walk_n2_per_sample`) entering like a voltage (k1/k2) F::

    [X; F](k+1) = [[A, (k1/k2) B], [0, 1]] [X; F](k) + [B; 0] u(k) + noise,
    Q = blockdiag(B Bᵀ σ²_V, q_F)

Both run as filterpy's `KalmanFilter` does (update with z(k), then predict with u(k)). The
gain sequence of a linear time-invariant filter does not depend on the data, so it is
computed once per design (`Design.schedule`, filterpy's own Joseph-form covariance recursion)
from P0 until it has converged to the steady state to `SWITCH_TOL`; a filter
(`KalmanRunner`) replays it sample by sample after start-up and after every reset, then
switches to the steady-state filter, a fixed linear recursion run a whole frame at a time
(`BlockLti`). Designs work in modal, power-of-two-scaled coordinates (`_coordinates`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import linalg

from microforce.bus.errors import ConfigError, ModelError
from microforce.bus.model import Model

FloatArray = npt.NDArray[np.float64]
MODES = ("force", "deflection")
SWITCH_TOL = 1e-12
"""Relative distance ‖K(k) - K∞‖/‖K∞‖ below which the time-varying gain counts as converged."""
MAX_SCHEDULE = 200_000
POLISH_STEPS = 20_000
MAX_SUB_BLOCKS = 64
"""Sub-blocks per step of the block recursion (longer inputs are cut into such chunks)."""
PRIOR_INPUT_V = 10.0
"""Prior on the state at start-up: the spread a white actuator voltage of this RMS would give."""
PRIOR_FORCE_N = 0.1
"""Prior standard deviation of the tip force at start-up (force mode)."""


@dataclass(frozen=True, eq=False)
class Schedule:
    """The time-varying filter's data-independent part, sample by sample from P0.

    ``K[k]`` is the gain used at sample k, ``P_post[k]`` the covariance after that update,
    for k < len(K); from sample len(K) on the gain is the steady-state one.
    """

    K: FloatArray  # (M, n)
    P_post: FloatArray  # (M, n, n)


@dataclass(frozen=True, eq=False)
class Design:
    """One filter: the model's plant in a mode, its noise, its prior and its steady state.

    ``rows`` are the outputs read from the posterior state: the deflection (m) and, in force
    mode, the force (N, before the model's offset). Matrices are in the filter's coordinates;
    ``T`` maps the plant's (`Model.measured_plant()`, then F) to them.
    """

    model: Model
    mode: str
    A: FloatArray
    B: FloatArray
    H: FloatArray  # (1, n)
    Q: FloatArray
    R: float
    P0: FloatArray
    C_defl: FloatArray  # (1, n)
    C_force: FloatArray | None  # (1, n), force mode only
    T: FloatArray  # plant coordinates (measured_plant [+ F]) → filter coordinates
    T_inv: FloatArray
    random_walk_n2_per_sample: float
    K: FloatArray = field(init=False)  # steady-state gain (n,)
    P_prior: FloatArray = field(init=False)  # steady-state prior covariance
    P_post: FloatArray = field(init=False)  # steady-state posterior covariance
    schedule: Schedule = field(init=False)
    _engines: dict[tuple[bytes, int], EngineParts] = field(init=False, default_factory=dict)
    _tv_steps: dict[tuple[bytes, int], FloatArray] = field(init=False, default_factory=dict)
    _smoother_gains: list[tuple[FloatArray, FloatArray]] = field(
        init=False, default_factory=list
    )  # (J(k), P⁻(k+1)) over the start-up stretch, built by estimate.offline on first use

    def __post_init__(self) -> None:
        P_prior = steady_state_prior(self.A, self.H, self.Q, self.R)
        K, P_post = joseph_update(P_prior, self.H, self.R)
        object.__setattr__(self, "P_prior", P_prior)
        object.__setattr__(self, "P_post", P_post)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "schedule", gain_schedule(self))

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def rows(self) -> FloatArray:
        """Output rows on the posterior state: deflection, then force (force mode)."""
        if self.C_force is None:
            return self.C_defl.copy()
        return np.vstack([self.C_defl, self.C_force])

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
            n = self.n if self.C_force is None else self.n - 1
            A, B = self.A[:n, :n], self.B[:n, 0]
            X0[:n] = np.linalg.solve(np.eye(n) - A, B * u0)
        return X0

    def sigmas(self, P: FloatArray) -> FloatArray:
        """Standard deviation of each output row for the covariance(s) P (..., n, n)."""
        return _row_sigmas(self.rows, P)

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
        """The steady-state gain in the coordinates of `Model.measured_plant()` (+ F)."""
        return np.asarray(self.T_inv @ self.K, dtype=np.float64)

    def with_measurement_var(self, measurement_var_m2: float) -> Design:
        """The same design with another R (from `characterize`)."""
        model = self.model.with_values(measurement_var_m2=measurement_var_m2)
        return design(model, self.mode, random_walk_n2_per_sample=self.random_walk_n2_per_sample)

    def summary(self) -> dict[str, object]:
        """Facts about this filter, for status and metadata."""
        return {
            "mode": self.mode,
            "states": self.n,
            "random_walk_n2_per_sample": (
                self.random_walk_n2_per_sample if self.C_force is not None else None
            ),
            "measurement_noise_var_m2": self.R,
            "steady_state_gain": [float(k) for k in self.K],
            "riccati_deflection_sigma_m": math.sqrt(self.riccati_deflection_var_m2()),
            "riccati_force_sigma_n": (
                math.sqrt(v) if (v := self.riccati_force_var_n2()) is not None else None
            ),
            "startup_samples": len(self.schedule.K),
        }


def _row_sigmas(rows: FloatArray, P: FloatArray) -> FloatArray:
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


def steady_state_prior(A: FloatArray, H: FloatArray, Q: FloatArray, R: float) -> FloatArray:
    """The fixed point of the Riccati recursion, polished to the recursion's own rounding.

    scipy's DARE solver is only good to ~1e-8 relative on this badly scaled plant, so its
    solution is iterated with the filter's own recursion until it stops moving: the gain the
    time-varying filter converges to is then the steady-state gain, exactly.
    """
    try:
        P = linalg.solve_discrete_are(A.T, H.T, Q, np.array([[R]]))
    except (ValueError, np.linalg.LinAlgError) as error:
        raise ModelError(f"no steady-state Kalman filter for this model: {error}") from error
    P = 0.5 * (P + P.T)
    K_prev = np.zeros(A.shape[0])
    for _ in range(POLISH_STEPS):
        K, P_post = joseph_update(P, H, R)
        P = A @ P_post @ A.T + Q
        change = np.linalg.norm(K - K_prev)
        K_prev = K
        if change <= 1e-15 * np.linalg.norm(K):
            break
    return np.asarray(P, dtype=np.float64)


def gain_schedule(d: Design) -> Schedule:
    """Gains and covariances of the time-varying filter from P0 until K(k) ≈ K∞ (SWITCH_TOL)."""
    P = d.P0.copy()
    K_norm = float(np.linalg.norm(d.K))
    gains: list[FloatArray] = []
    posts: list[FloatArray] = []
    for _ in range(MAX_SCHEDULE):
        K, P_post = joseph_update(P, d.H, d.R)
        if np.linalg.norm(K - d.K) <= SWITCH_TOL * K_norm:
            break
        gains.append(K)
        posts.append(P_post)
        P = d.A @ P_post @ d.A.T + d.Q  # filterpy's predict: P = F P Fᵀ + Q
    else:
        raise ModelError(f"the Kalman gain did not converge within {MAX_SCHEDULE} samples")
    n = d.n
    return Schedule(
        K=np.array(gains).reshape(-1, n),
        P_post=np.array(posts).reshape(-1, n, n),
    )


def prior_covariance(A: FloatArray, B: FloatArray, input_var_v2: float) -> FloatArray:
    """Stationary covariance of the plant's state under a white input: dlyap(A, B Bᵀ σ²)."""
    P = linalg.solve_discrete_lyapunov(A, B @ B.T * input_var_v2)
    return np.asarray(0.5 * (P + P.T), dtype=np.float64)


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return mode


def design(
    model: Model, mode: str = "force", *, random_walk_n2_per_sample: float | None = None
) -> Design:
    """The filter for `model` in `mode` (cached: building one takes up to ~0.5 s)."""
    check_mode(mode)
    q_f = (
        model.random_walk_n2_per_sample
        if random_walk_n2_per_sample is None
        else float(random_walk_n2_per_sample)
    )
    if not (math.isfinite(q_f) and q_f > 0):
        raise ConfigError(f"the force random-walk intensity must be positive, got {q_f!r}")
    key = (model.to_json(), mode, q_f if mode == "force" else 0.0)
    found = _DESIGNS.get(key)
    if found is None:
        if len(_DESIGNS) >= 32:
            _DESIGNS.pop(next(iter(_DESIGNS)))
        found = _DESIGNS[key] = _build(model, mode, q_f)
    return found


_DESIGNS: dict[tuple[str, str, float], Design] = {}


def _build(model: Model, mode: str, q_f: float) -> Design:
    A0, B0, H0, C0 = model.measured_plant()
    n0 = A0.shape[0]
    force = mode == "force"
    n = n0 + 1 if force else n0
    # The plant in its own coordinates (plus the force state), then in better ones.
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
    if force:
        A[:n0, n0:] = B0 * model.volts_per_newton  # F enters as the voltage (k1/k2) F
        A[n0, n0] = 1.0
        Q[n0, n0] = q_f
        C_force = np.zeros((1, n))
        C_force[0, n0] = 1.0
    T, T_inv = _coordinates(model, A, H, Q, n_cantilever=model.n_states)
    A_d, B_d, H_d, Q_d = T @ A @ T_inv, T @ B, H @ T_inv, T @ Q @ T.T
    # Prior at (re)start: the spread of the plant's states under a white input of
    # PRIOR_INPUT_V RMS, and PRIOR_FORCE_N on the force.
    P0 = np.zeros((n, n))
    P0[:n0, :n0] = prior_covariance(A_d[:n0, :n0], B_d[:n0], PRIOR_INPUT_V**2)
    if force:
        P0[n0, n0] = (PRIOR_FORCE_N * T[n0, n0]) ** 2
    return Design(
        model=model,
        mode=mode,
        A=A_d,
        B=B_d,
        H=H_d,
        Q=0.5 * (Q_d + Q_d.T),
        R=model.measurement_var_m2,
        P0=P0,
        C_defl=C @ T_inv,
        C_force=None if C_force is None else C_force @ T_inv,
        T=T,
        T_inv=T_inv,
        random_walk_n2_per_sample=q_f if force else model.random_walk_n2_per_sample,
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


class BlockLti:
    """Runs p(k+1) = Ā p(k) + Ḡ w(k), y(k) = C̄ p(k) + D̄ w(k) over whole blocks, exactly.

    The input is cut into sub-blocks of L samples. Within a sub-block the response is a
    lower block-triangular Toeplitz matrix of Markov parameters (C̄ Ā^(i-j-1) Ḡ, D̄ on the
    diagonal) applied to the inputs, plus the free response of its initial state
    (C̄ Ā^i p0). All the sub-blocks go through one matrix product; their initial states
    follow from one more (the states carried between sub-blocks form a block-triangular
    system of the same kind). No per-sample Python, a dozen numpy calls per block.
    """

    def __init__(
        self,
        Abar: FloatArray,
        Gbar: FloatArray,
        Cbar: FloatArray,
        Dbar: FloatArray,
        *,
        block: int = 50,
    ) -> None:
        self.Abar, self.Gbar, self.Cbar, self.Dbar = Abar, Gbar, Cbar, Dbar
        self.n, self.m = Gbar.shape
        self.q = Cbar.shape[0]
        self.L = int(block)
        L, n, m, q = self.L, self.n, self.m, self.q
        powers = [np.eye(n)]
        for _ in range(L):
            powers.append(Abar @ powers[-1])
        self._powers = np.array(powers)  # Ā^0 .. Ā^L
        # Markov parameters h[d] (q × m): h[0] = D̄, h[d] = C̄ Ā^(d-1) Ḡ.
        h = np.empty((L, q, m))
        h[0] = Dbar
        for d in range(1, L):
            h[d] = Cbar @ powers[d - 1] @ Gbar
        # Inputs are laid out channel-major within a sub-block: column c L + j.
        T = np.zeros((L, q, m, L))
        for d in range(L):
            for j in range(L - d):
                T[j + d, :, :, j] = h[d]
        Tt = T.reshape(L * q, m * L).T  # (m L, L q)
        # End state of a sub-block from its inputs: Σ_j Ā^(L-1-j) Ḡ w_j.
        S = np.stack([powers[L - 1 - j] @ Gbar for j in range(L)], axis=2)  # (n, m, L)
        self._S = S
        self._Tt = np.ascontiguousarray(Tt)
        free = np.concatenate([Cbar @ powers[i] for i in range(L)], axis=0)  # (L q, n)
        self._Ot = np.ascontiguousarray(free.T)
        self._AL = powers[L]
        self._two_level: dict[int, tuple[FloatArray, FloatArray]] = {}

    def _between_blocks(self, nb: int) -> tuple[FloatArray, FloatArray]:
        """(Φ, Ψ'): the start states of sub-blocks 0..nb (nb + 1 of them, the last being the
        end state) = Φ p0 + Ψ' w, w all the inputs of the nb sub-blocks (flattened as laid
        out). Φ = [Ā^(Lb)]; Ψ' = Ψ·blockdiag(S), Ψ lower block-triangular with Ā^(L(b-1-c))
        and S a sub-block's end state from its inputs. Cached per nb."""
        found = self._two_level.get(nb)
        if found is None:
            n, mL = self.n, self.m * self.L
            S = self._S.reshape(n, mL)
            powers = [np.eye(n)]
            for _ in range(nb):
                powers.append(self._AL @ powers[-1])
            Phi = np.concatenate(powers, axis=0)  # ((nb + 1) n, n)
            PsiS = np.zeros(((nb + 1) * n, nb * mL))
            for b in range(1, nb + 1):
                for c in range(b):
                    PsiS[b * n : (b + 1) * n, c * mL : (c + 1) * mL] = powers[b - 1 - c] @ S
            found = (np.ascontiguousarray(Phi), np.ascontiguousarray(PsiS))
            if len(self._two_level) < MAX_SUB_BLOCKS:
                self._two_level[nb] = found
        return found

    def run(self, p0: FloatArray, inputs: tuple[FloatArray, ...]) -> tuple[FloatArray, FloatArray]:
        """Outputs (N, q) and the state after the last sample, for the m input channels (each
        a 1-D array of N samples) from the state p0."""
        count = inputs[0].shape[0]
        chunk = MAX_SUB_BLOCKS * self.L
        if count <= chunk:
            return self._run(p0, inputs, count)
        parts = []
        p = np.asarray(p0, dtype=np.float64)
        for start in range(0, count, chunk):
            part = tuple(x[start : start + chunk] for x in inputs)
            Y, p = self._run(p, part, part[0].shape[0])
            parts.append(Y)
        return np.concatenate(parts), p

    def _run(
        self, p0: FloatArray, inputs: tuple[FloatArray, ...], N: int
    ) -> tuple[FloatArray, FloatArray]:
        L, q, n = self.L, self.q, self.n
        nb = -(-N // L)
        pad = nb * L - N
        if pad:
            inputs = tuple(np.concatenate([x, np.zeros(pad)]) for x in inputs)
        Wb = np.concatenate([x.reshape(nb, L) for x in inputs], axis=1)  # (nb, m L)
        Phi, PsiS = self._between_blocks(nb)
        starts = Phi @ p0 + PsiS @ Wb.reshape(-1)  # ((nb + 1) n,)
        Y = Wb @ self._Tt  # zero-state responses, (nb, L q)
        Y += starts[: nb * n].reshape(nb, n) @ self._Ot
        if pad:
            # The end state after the r real samples of the last sub-block.
            r = L - pad
            last = np.stack([x[(nb - 1) * L : (nb - 1) * L + r] for x in inputs])  # (m, r)
            tail = self._S[:, :, L - r :]  # (n, m, r)
            p_end = self._powers[r] @ starts[(nb - 1) * n : nb * n] + np.einsum(
                "imj,mj->i", tail, last
            )
        else:
            p_end = starts[nb * n :]
        return Y.reshape(nb * L, q)[:N], p_end


@dataclass(slots=True)
class FilterOutput:
    """One block of estimates: posterior outputs (N, q) with their σ, and the innovations."""

    values: FloatArray  # (N, q): deflection (m), [force (N, before offset)]
    sigmas: FloatArray  # (N, q)
    innovation_m: FloatArray  # (N,): z(k) - H X⁻(k)


EngineParts = tuple["BlockLti", FloatArray, FloatArray, dict[int, FloatArray]]


def _engine_for(d: Design, rows: FloatArray, block: int) -> EngineParts:
    """The steady-state engine of `d` for these output rows, and their σ: built once per
    design, shared by every sensor (an engine holds matrices only, no state)."""
    key = (rows.tobytes(), block)
    found = d._engines.get(key)
    if found is None:
        I_KH = np.eye(d.n) - np.outer(d.K, d.H[0])
        # Outputs: posterior rows, then the innovation z - H X⁻.
        Cbar = np.vstack([rows @ I_KH, -d.H])
        Dbar = np.zeros((rows.shape[0] + 1, 2))
        Dbar[:-1, 0] = rows @ d.K
        Dbar[-1, 0] = 1.0
        Abar = d.A @ I_KH
        Gbar = np.column_stack([d.A @ d.K, d.B[:, 0]])
        engine = BlockLti(Abar, Gbar, Cbar, Dbar, block=block)
        sigma_blocks: dict[int, FloatArray] = {}
        found = (
            engine,
            _row_sigmas(rows, d.P_post),
            _row_sigmas(rows, d.schedule.P_post),
            sigma_blocks,
        )
        d._engines[key] = found
    return found


class KalmanRunner:
    """The state of one filter over a stream: time-varying from (re)start, then steady-state.

    ``process(u, z)`` consumes any number of samples and returns their estimates; blocks may
    straddle the switch. The state carried between calls is the prior X⁻ (after predict).
    """

    def __init__(self, d: Design, *, rows: FloatArray | None = None, block: int = 50) -> None:
        self.design = d
        self.rows = d.rows if rows is None else np.asarray(rows, dtype=np.float64)
        parts = _engine_for(d, self.rows, block)
        self._engine, self._steady_sigmas, self._tv_sigmas, self._sigma_blocks = parts
        self._q = self.rows.shape[0]
        self._M = len(d.schedule.K)
        self.k = 0  # samples since the last (re)start
        self.x_prior: FloatArray | None = None

    def _steady_block(self, N: int) -> FloatArray:
        """The steady-state σ of every output for N samples: one shared read-only array."""
        found = self._sigma_blocks.get(N)
        if found is None:
            found = np.tile(self._steady_sigmas, (N, 1))
            found.flags.writeable = False
            if len(self._sigma_blocks) < 16:
                self._sigma_blocks[N] = found
        return found

    @property
    def converged(self) -> bool:
        return self.k >= len(self.design.schedule.K)

    def reset(self) -> None:
        """Forget the state: the next sample restarts the filter from the prior."""
        self.k = 0
        self.x_prior = None

    def process(self, u: FloatArray, z: FloatArray) -> FilterOutput:
        N = u.shape[0]
        q = self._q
        if self.k >= self._M and self.x_prior is not None:
            # Converged: the whole block in one go, no copies.
            Y, self.x_prior = self._engine.run(self.x_prior, (z, u))
            self.k += N
            return FilterOutput(Y[:, :q], self._steady_block(N), Y[:, q])
        d = self.design
        if self.x_prior is None:
            self.x_prior = d.initial_state(float(u[0]))
        M = self._M
        values = np.empty((N, q))
        sigmas = np.empty((N, q))
        innovation = np.empty(N)
        i = min(N, M - self.k)
        self.x_prior = self._time_varying(u[:i], z[:i], values, sigmas, innovation)
        if i < N:
            Y, self.x_prior = self._engine.run(self.x_prior, (z[i:], u[i:]))
            values[i:] = Y[:, :q]
            innovation[i:] = Y[:, q]
            sigmas[i:] = self._steady_sigmas
            self.k += N - i
        return FilterOutput(values, sigmas, innovation)

    def _time_varying(
        self,
        u: FloatArray,
        z: FloatArray,
        values: FloatArray,
        sigmas: FloatArray,
        innovation: FloatArray,
    ) -> FloatArray:
        """filterpy's update/predict, sample by sample, with the precomputed gains.

        Per sample k, with K = K(k) (all data-independent, so precomputed per design):
            y = z - H x⁻;  x = x⁻ + K y;  out = rows x;  x⁻ = A x + B u
        folded into one matrix M(k) applied to [x⁻; z; u], giving [out; y; next x⁻].
        """
        steps = self._tv_steps()
        n, q = self.design.n, self._q
        assert self.x_prior is not None
        v = np.empty(n + 2)
        v[:n] = self.x_prior
        k0 = self.k
        count = u.shape[0]
        for i in range(count):
            v[n] = z[i]
            v[n + 1] = u[i]
            r = steps[k0 + i] @ v
            values[i] = r[:q]
            innovation[i] = r[q]
            v[:n] = r[q + 1 :]
        sigmas[:count] = self._tv_sigmas[k0 : k0 + count]
        self.k += count
        return v[:n].copy()

    def _tv_steps(self) -> FloatArray:
        """M(k) for every start-up sample, (M, q + 1 + n, n + 2), built once per design."""
        cache = self.design._tv_steps
        key = (self.rows.tobytes(), 0)
        found = cache.get(key)
        if found is None:
            d = self.design
            n, rows, q = d.n, self.rows, self._q
            K = d.schedule.K  # (M, n)
            M = K.shape[0]
            H = d.H[0]
            I_KH = np.eye(n)[None] - K[:, :, None] * H[None, None, :]  # (M, n, n)
            steps = np.zeros((M, q + 1 + n, n + 2))
            steps[:, :q, :n] = rows @ I_KH  # out = rows (I - K H) x⁻ + rows K z
            steps[:, :q, n] = K @ rows.T
            steps[:, q, :n] = -H  # y = z - H x⁻
            steps[:, q, n] = 1.0
            steps[:, q + 1 :, :n] = d.A @ I_KH  # x⁻' = A (I - K H) x⁻ + A K z + B u
            steps[:, q + 1 :, n] = K @ d.A.T
            steps[:, q + 1 :, n + 1] = d.B[:, 0]
            found = cache[key] = steps
        return found
