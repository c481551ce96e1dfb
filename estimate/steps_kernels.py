"""Compiled kernels of the multi-member force models (`piecewise`, `switch`): numba, no Python
per sample.

Each kernel is the per-sample recursion that estimate/steps.py and estimate/pipeline.py
describe, written as loops over one frame (typed float64/int64 arrays, `@njit(cache=True)`,
compiled once per machine and kept in numba's cache):

- `run_members`: the members' steady-state filters, x⁻(k+1) = Ā x⁻(k) + Ḡ w(k),
  y(k) = C̄ x⁻(k) + D̄ w(k), w = (z, u), all members in one call;
- `step_residuals`: the step filter's innovations net of its corrections (frozen ones, and the
  live one, whose amplitude b̂ is refitted after every sample);
- `coarse_scan`: the GLR statistics of the coarse candidate onsets, C(k, j) += ρ(k - j) r(k)/S,
  T = C²/I(k - j), up to the first alarm;
- `correction_terms`: the corrections' contribution to each released estimate;
- `residual_sums` and `window_sums`: the innovations' squares over the weight window;
- `mix`: the mixture of the members' estimates.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@njit(cache=True)
def run_members(
    At: FloatArray,
    G: FloatArray,
    Ct: FloatArray,
    D: FloatArray,
    ns: IntArray,
    X: FloatArray,
    z: FloatArray,
    u: FloatArray,
    V: FloatArray,
    NU: FloatArray,
) -> None:
    """M steady-state filters over the same samples, transposed: At[m, j, i] = Āᵢⱼ (n × n),
    G (M, n, 2), Ct[m, j, r] = C̄ᵣⱼ (q + 1 outputs), D (M, q + 1, 2); member m uses its first
    ns[m] states. X (M, n) the priors (updated to those after the last sample); out: V (M, N,
    q) the output rows, NU (M, N) the innovations (the last output).

    The products run column by column (x⁻' += Āᵢⱼ xⱼ for every i): independent sums, not
    one dependent chain per row."""
    M = X.shape[0]
    q = V.shape[2]
    N = z.size
    nmax = X.shape[1]
    x = np.empty(nmax)
    nxt = np.empty(nmax)
    out = np.empty(q + 1)
    for m in range(M):
        n = ns[m]
        for j in range(n):
            x[j] = X[m, j]
        for k in range(N):
            zk = z[k]
            uk = u[k]
            for r in range(q + 1):
                out[r] = D[m, r, 0] * zk + D[m, r, 1] * uk
            for i in range(n):
                nxt[i] = G[m, i, 0] * zk + G[m, i, 1] * uk
            for j in range(n):
                xj = x[j]
                for r in range(q + 1):
                    out[r] += Ct[m, j, r] * xj
                for i in range(n):
                    nxt[i] += At[m, j, i] * xj
            for r in range(q):
                V[m, k, r] = out[r]
            NU[m, k] = out[q]
            for i in range(n):
                x[i] = nxt[i]
        for j in range(n):
            X[m, j] = x[j]


@njit(cache=True)
def step_residuals(
    nu: FloatArray,
    k0: int,
    rho: FloatArray,
    info_table: FloatArray,
    S: float,
    frozen_onsets: IntArray,
    frozen_b: FloatArray,
    live_onset: int,
    live_C: float,
    live_prior_info: float,
    live_detected: bool,
    b_prev: float,
    shrink_k: float,
    residual: FloatArray,
    C_live: FloatArray,
    b_live: FloatArray,
    var_live: FloatArray,
) -> None:
    """r = ν - Σ_frozen ρ(k - j) b - ρ(k - j_live) b̂_live(k - 1), and the live correction's
    C, b̂ (shrunk if detected) and variance after each sample (live_onset < 0: none)."""
    n = nu.size
    L = rho.size
    s = 0.0
    b_before = b_prev
    for i in range(n):
        k = k0 + i
        v = nu[i]
        for c in range(frozen_onsets.size):
            a = k - frozen_onsets[c]
            if a >= 0 and a < L:
                v -= rho[a] * frozen_b[c]
        if live_onset >= 0:
            a = k - live_onset
            rl = rho[a] if (a >= 0 and a < L) else 0.0
            s += rl * v
            Cl = live_C + s / S
            ac = min(max(a, 0), L - 1)
            info = max(info_table[ac] + live_prior_info, 1e-300)
            if live_detected:
                b = Cl * Cl * Cl / (info * (Cl * Cl + shrink_k * info))
            else:
                b = Cl / info
            residual[i] = v - rl * b_before
            C_live[i] = Cl
            b_live[i] = b
            var_live[i] = 1.0 / info
            b_before = b
        else:
            residual[i] = v


@njit(cache=True)
def coarse_scan(
    residual: FloatArray,
    count: int,
    k0: int,
    first_onset: int,
    stride: int,
    carried: FloatArray,
    rho_over_S: FloatArray,
    inv_info: FloatArray,
    min_age: int,
    max_age: int,
    min_onset: int,
    threshold: float,
    quiet: npt.NDArray[np.bool_],
    look: bool,
    C_end: FloatArray,
) -> tuple[int, int, int]:
    """C(k, j) = carried(j) + Σ ρ(i - j)/S r(i) over the samples k0 .. of `residual` (at most
    `count`) for the coarse onsets j = first_onset + stride r (r < carried.size), and
    T = C² / I(k - j) (`inv_info` = 1/I; onsets aged min_age .. max_age - 1 and from
    min_onset on; else 0).

    `look`: stop at the first sample (not `quiet`) where max_j T > threshold. Returns (the
    samples processed, that sample's index or -1, the onset of its largest T or -1); C_end
    holds each onset's C after the last sample processed."""
    rows = carried.size
    L = rho_over_S.size
    sums = np.zeros(rows)
    # Row r's onset is first_onset + stride r, its age at sample k base - stride r
    # (base = k - first_onset): the rows that gather ρ (0 ≤ age < L) and those tested
    # (min_age ≤ age < max_age, onset ≥ min_onset) are contiguous ranges.
    lo_onset = max(0, -(-(min_onset - first_onset) // stride))
    for i in range(count):
        base = k0 + i - first_onset
        x = residual[i]
        lo = 0 if base < L else (base - L) // stride + 1
        hi = min(rows, base // stride + 1) if base >= 0 else 0
        for r in range(lo, hi):
            sums[r] += rho_over_S[base - stride * r] * x
        if not look:
            continue
        lo = max(lo_onset, (base - max_age) // stride + 1)
        hi = min(rows, (base - min_age) // stride + 1) if base >= min_age else 0
        best = 0.0
        for r in range(lo, hi):
            c = sums[r] + carried[r]
            best = max(best, c * c * inv_info[base - stride * r])
        if best > threshold and not quiet[i]:
            for r in range(lo, hi):
                c = sums[r] + carried[r]
                if c * c * inv_info[base - stride * r] == best:
                    for q in range(rows):
                        C_end[q] = sums[q] + carried[q]
                    return i + 1, i, first_onset + stride * r
    for r in range(rows):
        C_end[r] = sums[r] + carried[r]
    return count, -1, -1
