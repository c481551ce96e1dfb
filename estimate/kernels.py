"""Compiled per-sample recursions: the steady-state filter and its fixed lag, one call a frame.

The steady-state Kalman filter is a fixed linear recursion (estimate/runner.py), its fixed-lag
smoother an FIR on the innovations (estimate/lag.py). As numpy over whole blocks each takes a
dozen calls per frame, and at 250 samples a frame those calls, not the arithmetic, are the
cost; here each is one compiled call (numba). The recursion is packed in one array,
M = [[Ā, Ḡ], [C̄, D̄]] ((n + q + 1, n + 2)): per sample, with w = [z, u],

    y = C̄ x + D̄ w   (the q posterior rows, then the innovation z - H x)
    x ← Ā x + Ḡ w   (x the prior)

- `steady_run`: the recursion over a block (any caller of `KalmanRunner.process`);
- `lag_release`: the fixed lag over held and new samples (`LagLine.push_steady`);
- `steady_frame`: the measurement, the recursion and the lag over one frame, in place in
  buffers the caller keeps (the estimator's steady path, `Pipeline.push_steady`);
- `lag_products`, `ljung_box`: the model check's sums of squares and lagged products of a
  block, and its verdict's statistics (estimate/modelcheck.py).

The FIR's sums may be reordered (vectorised); results equal the numpy formulation to
rounding (tests/unit/test_kernels.py). Kernels take positional arguments only (numba's
dispatch) and contiguous float64 arrays: the callers make sure of it, since another layout
would compile another specialisation on the spot. They are compiled once per machine and
cached beside this file: `make setup` imports this module once, so that every later
import only loads them.
"""
# ruff: noqa: PLR0917

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit, types

FloatArray = npt.NDArray[np.float64]

# Explicit signatures: compiled (or loaded from the cache) at import, for inputs writable or
# not (a frame decoded from a payload is a read-only view of it), contiguous only; any
# other argument is a TypeError, never a compilation on the spot in a live process.
_IN1 = types.Array(types.float64, 1, "C", readonly=True)
_IN2 = types.Array(types.float64, 2, "C", readonly=True)
_OUT1 = types.float64[::1]
_OUT2 = types.float64[:, ::1]
_INT = types.int64
_F8 = types.float64

_FAST = {"reassoc", "contract"}
"""Sums may be reordered and fused (vectorised): rounding differs; no finite-math assumption."""


@njit(cache=True, nogil=True, fastmath=_FAST)
def _fir(
    taps_t: FloatArray, rows: FloatArray, nu: FloatArray, release: int, values: FloatArray
) -> None:  # pragma: no cover - compiled
    """values[r, m] = rows[m, r] + Σ_{i=1..L} taps_t[r, i-1] ν(m + i), m < release."""
    q, lag = taps_t.shape
    if q == 2:  # force mode: both rows in one pass over the innovations
        t0 = taps_t[0]
        t1 = taps_t[1]
        for m in range(release):
            s0 = rows[m, 0]
            s1 = rows[m, 1]
            for i in range(lag):
                v = nu[m + 1 + i]
                s0 += t0[i] * v
                s1 += t1[i] * v
            values[0, m] = s0
            values[1, m] = s1
        return
    for r in range(q):
        t = taps_t[r]
        for m in range(release):
            s = rows[m, r]
            for i in range(lag):
                s += t[i] * nu[m + 1 + i]
            values[r, m] = s


@njit(cache=True, nogil=True, inline="always")
def _outputs(
    M: FloatArray,
    first: int,
    q: int,
    x: FloatArray,
    zk: float,
    uk: float,
    rows: FloatArray,
    nu: FloatArray,
    k: int,
) -> None:  # pragma: no cover - compiled
    """One sample's outputs from rows first .. first + q of M ([C, D]): its q posterior rows
    into rows[k], its innovation into nu[k]."""
    n = M.shape[1] - 2
    for r in range(q + 1):
        row = first + r
        s = M[row, n] * zk + M[row, n + 1] * uk
        for j in range(n):
            s += M[row, j] * x[j]
        if r < q:
            rows[k, r] = s
        else:
            nu[k] = s


@njit(cache=True, nogil=True)
def _recursion(
    M: FloatArray,
    x: FloatArray,
    z: FloatArray,
    u: FloatArray,
    rows: FloatArray,
    nu: FloatArray,
    at: int,
) -> None:  # pragma: no cover - compiled
    """The recursion over z, u from the prior x (updated in place): sample k's posterior
    rows into rows[at + k], its innovation into nu[at + k]."""
    n = M.shape[1] - 2
    q = M.shape[0] - n - 1
    nxt = np.empty(n)
    for k in range(z.shape[0]):
        zk = z[k]
        uk = u[k]
        _outputs(M, n, q, x, zk, uk, rows, nu, at + k)
        for i in range(n):
            s = M[i, n] * zk + M[i, n + 1] * uk
            for j in range(n):
                s += M[i, j] * x[j]
            nxt[i] = s
        for i in range(n):
            x[i] = nxt[i]


@njit(cache=True, nogil=True, fastmath=_FAST)
def _modal_recursion(
    modal: FloatArray,
    x: FloatArray,
    z: FloatArray,
    u: FloatArray,
    rows: FloatArray,
    nu: FloatArray,
    at: int,
) -> None:  # pragma: no cover - compiled
    """`_recursion` in the modal coordinates of Ā (`modal_form`): Ā's real Jordan blocks are
    1×1 or 2×2, so each state's step reads itself and at most one partner (2 products
    where the dense step has n); x is converted in and out."""
    n = modal.shape[1] - 2
    q = modal.shape[0] - 2 * n - 6
    # Rows (`runner.modal_form`): d, o, partner, g_z, g_u (the step of each state, in the
    # first n columns); [C̄ T, D̄] (q + 1 rows); T, then T⁻¹ (n rows each, n columns).
    d = modal[0]
    o = modal[1]
    g_z = modal[3]
    g_u = modal[4]
    out_at = 5
    t_at = out_at + q + 1
    xi = np.empty(n)
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += modal[t_at + n + i, j] * x[j]  # T⁻¹ x
        xi[i] = s
    partner = np.empty(n, dtype=np.int64)
    for i in range(n):
        partner[i] = int(modal[2, i])
    nxt = np.empty(n)
    for k in range(z.shape[0]):
        zk = z[k]
        uk = u[k]
        _outputs(modal, out_at, q, xi, zk, uk, rows, nu, at + k)
        for i in range(n):
            nxt[i] = d[i] * xi[i] + o[i] * xi[partner[i]] + g_z[i] * zk + g_u[i] * uk
        for i in range(n):
            xi[i] = nxt[i]
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += modal[t_at + i, j] * xi[j]  # T ξ
        x[i] = s


@njit(types.Tuple((_OUT2, _OUT1, _OUT1))(_IN2, _IN1, _IN1, _IN1), cache=True, nogil=True)
def steady_run(
    M: FloatArray, x0: FloatArray, z: FloatArray, u: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:  # pragma: no cover - compiled
    """(posterior rows (N, q), innovations (N,), the prior after) from the prior x0."""
    n = M.shape[1] - 2
    q = M.shape[0] - n - 1
    rows = np.empty((z.shape[0], q))
    nu = np.empty(z.shape[0])
    x = x0.copy()
    _recursion(M, x, z, u, rows, nu, 0)
    return rows, nu, x


@njit(types.Tuple((_OUT2, _OUT2, _OUT1))(_IN2, _IN2, _IN1, _IN2, _IN1, _INT), cache=True,
      nogil=True)  # fmt: skip
def lag_release(
    taps_t: FloatArray,
    held_rows: FloatArray,
    held_nu: FloatArray,
    rows: FloatArray,
    nu: FloatArray,
    release: int,
) -> tuple[FloatArray, FloatArray, FloatArray]:  # pragma: no cover - compiled
    """The held samples then the new ones (posterior rows, innovations) as one sequence:
    (its first `release` samples smoothed, (q, release); the sequence's rows; innovations)."""
    h = held_nu.shape[0]
    total = h + nu.shape[0]
    all_rows = np.empty((total, rows.shape[1]))
    all_nu = np.empty(total)
    all_rows[:h] = held_rows
    all_rows[h:] = rows
    all_nu[:h] = held_nu
    all_nu[h:] = nu
    values = np.empty((rows.shape[1], release))
    _fir(taps_t, all_rows, all_nu, release, values)
    return values, all_rows, all_nu


@njit(_INT(_IN2, _IN2, _IN2, _OUT1, _OUT2, _OUT1, _INT, _IN1, _IN1, _F8, _F8, _INT, _OUT2,
           _OUT1), cache=True, nogil=True)  # fmt: skip
def steady_frame(
    M: FloatArray,
    modal: FloatArray,
    taps_t: FloatArray,
    x: FloatArray,
    rows: FloatArray,
    nu: FloatArray,
    held: int,
    v_out: FloatArray,
    v_in: FloatArray,
    offset_v: float,
    m_per_v: float,
    release: int,
    values: FloatArray,
    innovations: FloatArray,
) -> int:  # pragma: no cover - compiled
    """One frame of the steady path, in place (the recursion in `modal` coordinates unless
    that is empty): x the prior (updated); rows (cap, q) and nu
    (cap,) hold the `held` samples not yet released at their start, and the new ones are
    written after them (cap >= held + len(v_in)); z = (v_out - offset_v) m_per_v, u = v_in.
    The first `release` samples are smoothed into values (q, release), the new samples'
    innovations copied to `innovations`; the samples not released are moved to the
    buffers' start and their count returned."""
    count = v_in.shape[0]
    z = np.empty(count)
    for k in range(count):
        z[k] = (v_out[k] - offset_v) * m_per_v
    if modal.shape[0] > 0:
        _modal_recursion(modal, x, z, v_in, rows, nu, held)
    else:
        _recursion(M, x, z, v_in, rows, nu, held)
    innovations[:] = nu[held : held + count]
    _fir(taps_t, rows, nu, release, values)
    total = held + count
    rest: int = total - release
    rows[:rest] = rows[release:total].copy()
    nu[:rest] = nu[release:total].copy()
    return rest


@njit(_OUT1(_IN1, _IN1, _INT), cache=True, nogil=True, fastmath=_FAST)
def lag_products(tail: FloatArray, e: FloatArray, lags: int) -> FloatArray:  # pragma: no cover
    """[Σ e², Σ e(k) e(k-1), ..., Σ e(k) e(k-lags)] over the new samples e, each paired with
    the one `l` before it in tail + e (tail: the samples before e, at most `lags`)."""
    t = tail.shape[0]
    count = e.shape[0]
    out = np.empty(lags + 1)
    for lag in range(lags + 1):
        s = 0.0
        for k in range(min(lag, count)):  # paired with the tail, where it reaches
            if t + k - lag >= 0:
                s += e[k] * tail[t + k - lag]
        for k in range(lag, count):
            s += e[k] * e[k - lag]
        out[lag] = s
    return out


@njit(types.UniTuple(_F8, 2)(_F8, _IN1, _INT), cache=True, nogil=True)
def ljung_box(
    sum_sq: float, sums: FloatArray, count: int
) -> tuple[float, float]:  # pragma: no cover - compiled
    """(Ljung–Box's Q, the largest |ρ_l|) from Σν², Σ ν(k)ν(k-l), l = 1..len(sums)."""
    q = 0.0
    max_rho = 0.0
    for i in range(sums.shape[0]):
        rho = sums[i] / max(sum_sq, 1e-300)
        q += rho * rho / max(count - (i + 1), 1)
        max_rho = max(max_rho, abs(rho))
    return count * (count + 2) * q, max_rho


@njit(
    types.Tuple((_OUT2, types.float64[:, :, ::1], _F8))(_IN2, _IN2, _IN1, _F8, _IN2, _IN1, _F8,
                                                        _INT),
    cache=True,
    nogil=True,
)  # fmt: skip
def gain_schedule_run(
    A: FloatArray,
    Q: FloatArray,
    h: FloatArray,
    R: float,
    P_start: FloatArray,
    K_inf: FloatArray,
    tol: float,
    max_steps: int,
) -> tuple[FloatArray, FloatArray, float]:  # pragma: no cover - compiled
    """`design.gain_schedule`'s recursion (filterpy's Joseph update, then its predict) from
    P_start until ‖K - K∞‖ ≤ tol or `max_steps`: the gains and posterior covariances before
    that, and the last ‖K - K∞‖. `h`: the measurement row."""
    n = A.shape[0]
    gains = np.empty((max_steps, n))
    posts = np.empty((max_steps, n, n))
    P = P_start.copy()
    K = np.empty(n)
    PH = np.empty(n)
    I_KH = np.empty((n, n))
    T = np.empty((n, n))
    P_post = np.empty((n, n))
    count = 0
    error = 0.0
    for _ in range(max_steps):
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += P[i, j] * h[j]
            PH[i] = acc
        S = R
        for i in range(n):
            S += h[i] * PH[i]
        error = 0.0
        for i in range(n):
            K[i] = PH[i] / S
            error += (K[i] - K_inf[i]) ** 2
        error = np.sqrt(error)
        if error <= tol:
            break
        for i in range(n):
            for j in range(n):
                I_KH[i, j] = (1.0 if i == j else 0.0) - K[i] * h[j]
        for i in range(n):  # T = (I - K h) P
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += I_KH[i, m] * P[m, j]
                T[i, j] = acc
        for i in range(n):  # P_post = T (I - K h)ᵀ + K R Kᵀ
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += T[i, m] * I_KH[j, m]
                P_post[i, j] = acc + K[i] * R * K[j]
        gains[count] = K
        posts[count] = P_post
        count += 1
        for i in range(n):  # T = A P_post
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += A[i, m] * P_post[m, j]
                T[i, j] = acc
        for i in range(n):  # P = T Aᵀ + Q
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += T[i, m] * A[j, m]
                P[i, j] = acc + Q[i, j]
    return gains[:count].copy(), posts[:count].copy(), error
