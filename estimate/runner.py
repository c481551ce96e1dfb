"""Running one Kalman filter over a stream: time-varying after a (re)start, then steady-state.

The gain sequence of a linear time-invariant filter does not depend on the data, so from a
given prior it is computed once (`Schedule`: the design's start-up one from P0, or one from
the covariance a bridged gap left) and applied a block at a time (a prefix scan of the
per-sample affine maps, `KalmanRunner._time_varying`); once it has converged
(`Design.switch_tol`) the filter is the steady-state one, a fixed linear recursion run a
whole frame at a time in one compiled call (`Engine.run`, estimate/kernels.py). The tables
both phases use depend only on the design (or the schedule) and the output rows: they are built
once and kept in weak caches keyed by the design, shared by every sensor (frozen designs
hold no mutable state).

A gap of G missing samples is bridged by `KalmanRunner.bridge`: the state and covariance are
predicted through it in closed form (the input held at its last value, its recent variance
added to the process noise), then the filter runs time-varying from that covariance.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from microforce.estimate import kernels
from microforce.estimate.blocklti import BlockLti
from microforce.estimate.design import Design, Schedule, gain_schedule, row_sigmas

FloatArray = npt.NDArray[np.float64]


@dataclass(slots=True)
class FilterOutput:
    """One block of estimates: posterior outputs (N, q) with their σ, and the innovations.

    Samples from ``steady_start`` on ran the steady-state filter (innovation variance
    `Design.innovation_var_m2`); those before it the time-varying one.
    """

    values: FloatArray  # (N, q): deflection (m), [force (N, before offset)]
    sigmas: FloatArray  # (N, q)
    innovation_m: FloatArray  # (N,): z(k) - H X⁻(k)
    steady_start: int = 0


@dataclass(frozen=True, eq=False)
class Engine:
    """The steady-state filter of a design for some output rows, and their σ."""

    lti: BlockLti
    steady_sigmas: FloatArray
    packed: FloatArray  # [[Ā, Ḡ], [C̄, D̄]]: the recursion in one array (kernels.steady_frame)
    modal: FloatArray  # the same in Ā's modal coordinates (`modal_form`), or empty

    def run(self, x: FloatArray, z: FloatArray, u: FloatArray) -> tuple[FloatArray, ...]:
        """(posterior rows (N, q), innovations (N,), the prior after) from the prior x: one
        compiled call (estimate/kernels.py)."""
        c = np.ascontiguousarray  # the kernel is compiled for contiguous arrays only
        return kernels.steady_run(self.packed, c(x), c(z), c(u))


_ENGINES: weakref.WeakKeyDictionary[Design, dict[tuple[bytes, int], Engine]] = (
    weakref.WeakKeyDictionary()
)
_TV_STEPS: weakref.WeakKeyDictionary[Schedule, dict[bytes, FloatArray]] = (
    weakref.WeakKeyDictionary()
)


def engine_for(d: Design, rows: FloatArray, block: int) -> Engine:
    """The steady-state engine of `d` for these output rows (built once per design)."""
    per_design = _ENGINES.setdefault(d, {})
    key = (rows.tobytes(), block)
    found = per_design.get(key)
    if found is None:
        I_KH = np.eye(d.n) - np.outer(d.K, d.H[0])
        # Outputs: posterior rows, then the innovation z - H X⁻.
        Cbar = np.vstack([rows @ I_KH, -d.H])
        Dbar = np.zeros((rows.shape[0] + 1, 2))
        Dbar[:-1, 0] = rows @ d.K
        Dbar[-1, 0] = 1.0
        Abar = d.A @ I_KH
        Gbar = np.column_stack([d.A @ d.K, d.B[:, 0]])
        found = Engine(
            BlockLti(Abar, Gbar, Cbar, Dbar, block=block),
            row_sigmas(rows, d.P_post),
            np.ascontiguousarray(np.block([[Abar, Gbar], [Cbar, Dbar]])),
            modal_form(Abar, Gbar, Cbar, Dbar),
        )
        per_design[key] = found
    return found


MODAL_COND = 1e3
"""The largest condition number of the modal basis for which the steady path runs in modal
coordinates (its rounding error grows with it; above, the dense recursion)."""


def modal_form(A: FloatArray, G: FloatArray, C: FloatArray, D: FloatArray) -> FloatArray:
    """The recursion x ← A x + G w, y = C x + D w in A's real modal coordinates ξ = T⁻¹ x,
    where A is block diagonal with 1×1 and 2×2 (complex pair) blocks: each state's step
    reads at most one other (2 products where the dense step has n). Packed for
    `kernels.steady_frame` (rows: d, o, partner, g_z, g_u; [C T, D]; T; T⁻¹); empty (0, n+2)
    when A has a repeated eigenvalue or the basis is ill-conditioned (then the dense one)."""
    n, q1 = A.shape[0], C.shape[0]
    none = np.zeros((0, n + 2))
    w, V = np.linalg.eig(A)
    cols: list[FloatArray] = []
    blocks: list[int] = []
    used = np.zeros(n, dtype=bool)
    for k in np.argsort(-np.abs(w), kind="stable"):
        if used[k]:
            continue
        if abs(w[k].imag) <= 1e-12 * max(1.0, abs(w[k])):
            cols.append(V[:, k].real)
            blocks.append(1)
            used[k] = True
            continue
        rest = [j for j in range(n) if not used[j] and j != k]
        if not rest:
            return none
        j = min(rest, key=lambda j: abs(w[j] - np.conj(w[k])))
        v = V[:, k] if w[k].imag > 0 else V[:, j]
        cols += [v.real, v.imag]
        blocks.append(2)
        used[[k, j]] = True
    T = np.column_stack(cols)
    if not np.all(np.isfinite(T)) or np.linalg.cond(T) > MODAL_COND:
        return none
    T_inv = np.linalg.inv(T)
    Lam = T_inv @ A @ T
    packed = np.zeros((5 + q1 + 2 * n, n + 2))
    i = 0
    for size in blocks:
        packed[0, i] = Lam[i, i]
        packed[2, i] = i
        if size == 2:
            packed[1, i], packed[2, i] = Lam[i, i + 1], i + 1
            packed[0, i + 1], packed[1, i + 1], packed[2, i + 1] = (
                Lam[i + 1, i + 1],
                Lam[i + 1, i],
                i,
            )
        i += size
    off = Lam.copy()
    for r in range(n):
        off[r, r] = 0.0
        off[r, int(packed[2, r])] = 0.0
    if np.max(np.abs(off)) > 1e-12 * max(1.0, float(np.max(np.abs(Lam)))):
        return none  # not block diagonal after all (a defective A)
    packed[3:5, :n] = (T_inv @ G).T
    packed[5 : 5 + q1] = np.hstack([C @ T, D])
    packed[5 + q1 : 5 + q1 + n, :n] = T
    packed[5 + q1 + n :, :n] = T_inv
    return np.ascontiguousarray(packed)


def tv_steps(d: Design, schedule: Schedule, rows: FloatArray) -> FloatArray:
    """M(k) for every sample of a schedule, (M, q + 1 + n, n + 2): applied to [x⁻; z; u]
    it gives [out; y; next x⁻] (built once per schedule and rows)."""
    per_schedule = _TV_STEPS.setdefault(schedule, {})
    key = rows.tobytes()
    found = per_schedule.get(key)
    if found is None:
        n, q = d.n, rows.shape[0]
        K = schedule.K  # (M, n)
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
        found = per_schedule[key] = steps
    return found


def propagate(
    d: Design, x: FloatArray, P: FloatArray, *, u: float, Q: FloatArray, samples: int
) -> tuple[FloatArray, FloatArray]:
    """x⁻ and P⁻ after `samples` predictions without an update (x ← A x + B u, P ← A P Aᵀ + Q),
    in O(log samples) matrix products (binary powers)."""
    n = d.n
    # (Φ, s, W) of m steps: x_m = Φ x + s, P_m = Φ P Φᵀ + W.
    step = (d.A.copy(), d.B[:, 0] * u, Q.copy())
    total = (np.eye(n), np.zeros(n), np.zeros((n, n)))
    m = samples
    while m:
        if m & 1:
            Phi2, s2, W2 = step
            Phi1, s1, W1 = total
            total = (Phi2 @ Phi1, Phi2 @ s1 + s2, Phi2 @ W1 @ Phi2.T + W2)
        m >>= 1
        if m:
            Phi, s, W = step
            step = (Phi @ Phi, Phi @ s + s, Phi @ W @ Phi.T + W)
    Phi, s, W = total
    P_out = Phi @ P @ Phi.T + W
    return Phi @ x + s, 0.5 * (P_out + P_out.T)


class KalmanRunner:
    """The state of one filter over a stream: time-varying from (re)start, then steady-state.

    ``process(u, z)`` consumes any number of samples and returns their estimates; blocks may
    straddle the switch. The state carried between calls is the prior X⁻ (after predict).
    """

    def __init__(self, d: Design, *, rows: FloatArray | None = None, block: int = 50) -> None:
        self.design = d
        self.rows = d.rows if rows is None else np.asarray(rows, dtype=np.float64)
        self._block = block
        self._engine = engine_for(d, self.rows, block)
        self._q = self.rows.shape[0]
        self._schedule: Schedule | None = None  # None: the design's start-up schedule
        self.k = 0  # samples since the last (re)start
        self.x_prior: FloatArray | None = None
        self._steady_blocks: dict[int, FloatArray] = {}
        self._bridge_prior = d.P0
        self._steady = False

    @property
    def engine(self) -> Engine:
        """The steady-state engine (shared by every runner of this design and rows)."""
        return self._engine

    @property
    def schedule(self) -> Schedule:
        return self.design.schedule if self._schedule is None else self._schedule

    @property
    def converged(self) -> bool:
        if self.x_prior is None:
            return False
        if not self._steady and self.k >= len(self.schedule.K):
            self._steady = True  # from now on without looking the schedule up
        return self._steady

    def reset(self) -> None:
        """Forget the state: the next sample restarts the filter from the prior P0."""
        self.k = 0
        self.x_prior = None
        self._schedule = None
        self._steady = False

    def start_converged(self, x_prior: FloatArray) -> None:
        """Carry on from `x_prior` in steady state (a design swapped in, a member started)."""
        self.x_prior = np.array(x_prior, dtype=np.float64)
        self._schedule = None
        self._steady = True

    def prior_covariance(self) -> FloatArray:
        """P⁻ for the next sample."""
        d = self.design
        if self.x_prior is None:
            return d.P0
        if self.converged:
            return d.P_prior
        if self.k == 0:
            return d.P0 if self._schedule is None else self._bridge_prior
        P = self.schedule.P_post[self.k - 1]
        return np.asarray(d.A @ P @ d.A.T + d.Q, dtype=np.float64)

    def bridge(self, samples: int, *, u_hold: float, input_var_v2: float) -> FloatArray:
        """Predict through `samples` missing samples (input held at `u_hold`, its variance
        `input_var_v2` added to the generator's), then restart time-varying from the
        covariance that leaves. Returns that covariance."""
        d = self.design
        assert self.x_prior is not None
        P = self.prior_covariance()
        B = d.B
        Q = d.Q + B @ B.T * max(0.0, input_var_v2)
        x, P_gap = propagate(d, self.x_prior, P, u=u_hold, Q=Q, samples=samples)
        self.x_prior = x
        self._bridge_prior = P_gap
        self._schedule = gain_schedule(d, P_gap)
        self._steady = False
        self.k = 0
        return P_gap

    def _steady_block(self, N: int) -> FloatArray:
        """The steady-state σ of every output for N samples: one shared read-only array."""
        found = self._steady_blocks.get(N)
        if found is None:
            found = np.tile(self._engine.steady_sigmas, (N, 1))
            found.flags.writeable = False
            if len(self._steady_blocks) < 16:
                self._steady_blocks[N] = found
        return found

    def process(self, u: FloatArray, z: FloatArray) -> FilterOutput:
        N = u.shape[0]
        q = self._q
        if self.x_prior is not None and self.converged:
            # Converged: the whole block in one compiled call.
            rows, nu, self.x_prior = self._engine.run(self.x_prior, z, u)
            self.k += N
            return FilterOutput(rows, self._steady_block(N), nu, 0)
        d = self.design
        if self.x_prior is None:
            self.x_prior = d.initial_state(float(u[0]))
        M = len(self.schedule.K)
        if self.k >= M:
            self._steady = True
            return self.process(u, z)
        values = np.empty((N, q))
        sigmas = np.empty((N, q))
        innovation = np.empty(N)
        i = min(N, M - self.k)
        self.x_prior = self._time_varying(u[:i], z[:i], values, sigmas, innovation)
        if i < N:
            rows, nu, self.x_prior = self._engine.run(self.x_prior, z[i:], u[i:])
            values[i:] = rows
            innovation[i:] = nu
            sigmas[i:] = self._engine.steady_sigmas
            self.k += N - i
        return FilterOutput(values, sigmas, innovation, i)

    def _time_varying(
        self,
        u: FloatArray,
        z: FloatArray,
        values: FloatArray,
        sigmas: FloatArray,
        innovation: FloatArray,
    ) -> FloatArray:
        """filterpy's update/predict with the precomputed gains, for a whole block at once.

        Per sample k, with K = K(k) (all data-independent, so precomputed per schedule):
            y = z - H x⁻;  x = x⁻ + K y;  out = rows x;  x⁻ = A x + B u
        folded into one matrix M(k) applied to [x⁻; z; u], giving [out; y; next x⁻]. The
        state recursion x⁻(k+1) = F(k) x⁻(k) + G(k) w(k) (F, G blocks of M(k)) is an affine
        map per sample; their compositions from the block's start are a prefix scan
        (Hillis–Steele: log2(N) batched products), so no per-sample Python runs; then every
        output is M(k) applied at once.
        """
        schedule = self.schedule
        steps = tv_steps(self.design, schedule, self.rows)
        n, q = self.design.n, self._q
        assert self.x_prior is not None
        k0 = self.k
        count = u.shape[0]
        M = steps[k0 : k0 + count]  # (N, q + 1 + n, n + 2)
        w = np.stack([z, u], axis=1)  # (N, 2)
        F = M[:, q + 1 :, :n]
        P = F.copy()  # P[i] ∘ c[i]: the map from x⁻(0) to x⁻(i + 1)
        c = np.einsum("kij,kj->ki", M[:, q + 1 :, n:], w)
        d = 1
        while d < count:
            c[d:] += np.einsum("kij,kj->ki", P[d:], c[:-d])
            P[d:] = P[d:] @ P[:-d]
            d *= 2
        x = np.empty((count + 1, n))
        x[0] = self.x_prior
        x[1:] = np.einsum("kij,j->ki", P, self.x_prior) + c
        r = np.einsum("kij,kj->ki", M[:, : q + 1, :n], x[:-1])
        r += np.einsum("kij,kj->ki", M[:, : q + 1, n:], w)
        values[:count] = r[:, :q]
        innovation[:count] = r[:, q]
        sigmas[:count] = row_sigmas(self.rows, schedule.P_post[k0 : k0 + count])
        self.k += count
        return x[count].copy()
