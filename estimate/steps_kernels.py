# ruff: noqa: PLR0917  (numba kernels take their arrays positionally: njit has no keyword-only parameters)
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
- `member_weights` (with `residual_sums`): the members' weights from their innovations over
  the weight window;
- `mix`: the mixture of the members' estimates; `guard_mask`: the voltage-transient guard;
- `switch_frame`: one frame of the `switch` model with no alarm pending or raised, all of the
  above in one call (the frame's Python glue cost more than its arithmetic);
- `iterate`: a signature's responses Fⁱ x (estimate/steps.py, at start-up).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit, types

from microforce.estimate.kernels import _modal_recursion

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@njit(cache=True)
def run_members(
    At: FloatArray,
    G: FloatArray,
    Ct: FloatArray,
    D: FloatArray,
    ns: IntArray,
    modal: FloatArray,
    modal_at: IntArray,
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

    A member whose recursion has a modal form (`runner.modal_form`: its packed rows in
    modal[modal_at[m]:modal_at[m + 1]], none if empty) runs in it (`kernels._modal_recursion`:
    each state reads itself and at most one other, the sums to rounding); the others dense,
    the products column by column (x⁻' += Āᵢⱼ xⱼ for every i): independent sums, not one
    dependent chain per row."""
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
        xs = x[:n]
        if modal_at[m + 1] > modal_at[m]:
            rows = 5 + q + 1 + 2 * n
            packed = modal[modal_at[m] : modal_at[m + 1]].reshape((rows, n + 2))
            _modal_recursion(packed, xs, z, u, V[m], NU[m], 0)
            for j in range(n):
                X[m, j] = xs[j]
            continue
        nx = nxt[:n]
        G0 = G[m, :n, 0]
        G1 = G[m, :n, 1]
        D0 = D[m, :, 0]
        D1 = D[m, :, 1]
        for k in range(N):
            zk = z[k]
            uk = u[k]
            for r in range(q + 1):
                out[r] = D0[r] * zk + D1[r] * uk
            for i in range(n):
                nx[i] = G0[i] * zk + G1[i] * uk
            for j in range(n):
                xj = xs[j]
                c_j = Ct[m, j]
                a_j = At[m, j, :n]
                for r in range(q + 1):
                    out[r] += c_j[r] * xj
                for i in range(n):
                    nx[i] += a_j[i] * xj
            for r in range(q):
                V[m, k, r] = out[r]
            NU[m, k] = out[q]
            for i in range(n):
                xs[i] = nx[i]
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
    frozen_until: IntArray,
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
    C, b̂ (shrunk if detected) and variance after each sample (live_onset < 0: none); a
    frozen correction applies to the samples before its `frozen_until`."""
    n = nu.size
    L = rho.size
    s = 0.0
    b_before = b_prev
    for i in range(n):
        k = k0 + i
        v = nu[i]
        for c in range(frozen_onsets.size):
            a = k - frozen_onsets[c]
            if a >= 0 and a < L and k < frozen_until[c]:
                v -= rho[a] * frozen_b[c]
        if live_onset >= 0:
            a = k - live_onset
            rl = rho[a] if (a >= 0 and a < L) else 0.0
            s += rl * v
            Cl = live_C + s / S
            ac = min(max(a, 0), L - 1)
            info = max(info_table[ac] + live_prior_info, 1e-300)
            b = Cl * Cl * Cl / (info * (Cl * Cl + shrink_k * info)) if live_detected else Cl / info
            residual[i] = v - rl * b_before
            C_live[i] = Cl
            b_live[i] = b
            var_live[i] = 1.0 / info
            b_before = b
        else:
            residual[i] = v


@njit(cache=True)
def iterate(F: FloatArray, x: FloatArray, out: FloatArray) -> None:
    """out[i] = Fⁱ x for i < len(out), then x ← F^len(out) x (in place): a signature's
    responses (`steps.signatures`)."""
    n = x.size
    nxt = np.empty(n)
    for k in range(out.shape[0]):
        for i in range(n):
            out[k, i] = x[i]
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += F[i, j] * x[j]
            nxt[i] = s
        for i in range(n):
            x[i] = nxt[i]


def by_phase(table: FloatArray, stride: int) -> FloatArray:
    """`table` (per age) laid out for `coarse_scan`: out[c, j] = table[c + stride (T - 1 - j)],
    T = ⌈size / stride⌉ (0 past its end), so that the onsets of one scan, whose ages at a sample
    fall `stride` apart, read consecutive entries of one row."""
    T = -(-table.size // stride)
    out = np.zeros((stride, T))
    for c in range(stride):
        column = table[c::stride]
        out[c, T - column.size :] = column[::-1]
    return out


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
    look: bool,
    C_end: FloatArray,
) -> tuple[int, int, int]:
    """C(k, j) = carried(j) + Σ ρ(i - j)/S r(i) over the samples k0 .. of `residual` (at most
    `count`) for the coarse onsets j = first_onset + stride r (r < carried.size), and
    T = C² / I(k - j) (onsets aged min_age .. max_age - 1 and from min_onset on; else 0).
    `rho_over_S` and `inv_info` (1/I, 0 where untested) are laid out `by_phase`.

    `look`: stop at the first sample where max_j T > threshold. Returns (the
    samples processed, that sample's index or -1, the onset of its largest T or -1); C_end
    holds each onset's C after the last sample processed."""
    rows = carried.size
    T = rho_over_S.shape[1]
    L = stride * T
    sums = np.zeros(rows)
    t_row = np.zeros(rows)
    # Row r's onset is first_onset + stride r, its age at sample k base - stride r
    # (base = k - first_onset ≥ 0), entry off + r of phase row base mod stride
    # (off = T - 1 - base // stride). The rows that gather ρ (age < L) and those tested
    # (min_age ≤ age < max_age, onset ≥ min_onset) are contiguous ranges.
    lo_onset = max(0, -(-(min_onset - first_onset) // stride))
    for i in range(count):
        base = k0 + i - first_onset
        x = residual[i]
        c = base % stride
        off = T - 1 - base // stride
        lo = 0 if base < L else (base - L) // stride + 1
        hi = min(rows, base // stride + 1)
        # (Loops over views from 0: numba's indices with an offset are not vectorised.)
        gathered = sums[lo:hi]
        rho_c = rho_over_S[c, off + lo : off + hi]
        for r in range(gathered.size):
            gathered[r] += rho_c[r] * x
        if not look:
            continue
        lo = max(lo_onset, (base - max_age) // stride + 1)
        hi = min(rows, (base - min_age) // stride + 1) if base >= min_age else 0
        if hi <= lo:
            continue
        tested = sums[lo:hi]
        carried_t = carried[lo:hi]
        inv_c = inv_info[c, off + lo : off + hi]
        t = t_row[: hi - lo]
        for r in range(t.size):
            v = tested[r] + carried_t[r]
            t[r] = v * v * inv_c[r]
        # The largest T: four running maxima (no one dependent chain), then theirs.
        b0 = b1 = b2 = b3 = 0.0
        r = 0
        while r + 4 <= t.size:
            b0 = t[r] if t[r] > b0 else b0
            b1 = t[r + 1] if t[r + 1] > b1 else b1
            b2 = t[r + 2] if t[r + 2] > b2 else b2
            b3 = t[r + 3] if t[r + 3] > b3 else b3
            r += 4
        while r < t.size:
            b0 = t[r] if t[r] > b0 else b0
            r += 1
        best = max(b0, b1, b2, b3)
        if best > threshold:
            for r in range(t.size):
                if t[r] == best:
                    for q in range(rows):
                        C_end[q] = sums[q] + carried[q]
                    return i + 1, i, first_onset + stride * (lo + r)
    for r in range(rows):
        C_end[r] = sums[r] + carried[r]
    return count, -1, -1


@njit(cache=True)
def correction_terms(
    m: IntArray,
    at: IntArray,
    start: int,
    table: FloatArray,
    offset: int,
    frozen_onsets: IntArray,
    frozen_b: FloatArray,
    frozen_var: FloatArray,
    frozen_at: IntArray,
    frozen_until: IntArray,
    live_onset: IntArray,
    b_live: FloatArray,
    var_live: FloatArray,
    pend_candidates: IntArray,
    pend_wb: FloatArray,
    pend_onset: IntArray,
    var_pend: FloatArray,
    values: FloatArray,
    var: FloatArray,
) -> None:
    """The corrections' terms φ(m - j + offset) b̂ (values) and φ² var(b̂) (var) for each
    estimate m[s], with what was known after block sample at[s] (absolute start + at[s]):
    the frozen corrections (from their frozen_at on, for estimates before their
    frozen_until), the live one, the pending alarm's
    candidates (each with its share of b̂; the variance at its likeliest onset)."""
    T, q = table.shape
    for s in range(m.size):
        a = at[s]
        for r in range(q):
            values[s, r] = 0.0
            var[s, r] = 0.0
        for c in range(frozen_onsets.size):
            if start + a >= frozen_at[c] and m[s] < frozen_until[c]:
                d = m[s] - frozen_onsets[c] + offset
                if d >= 0 and d < T:
                    for r in range(q):
                        phi = table[d, r]
                        values[s, r] += phi * frozen_b[c]
                        var[s, r] += phi * phi * frozen_var[c]
        j = live_onset[a]
        if j >= 0:
            d = m[s] - j + offset
            if d >= 0 and d < T:
                for r in range(q):
                    phi = table[d, r]
                    values[s, r] += phi * b_live[a]
                    var[s, r] += phi * phi * var_live[a]
        for c in range(pend_candidates.shape[1]):
            j = pend_candidates[a, c]
            if j >= 0:
                d = m[s] - j + offset
                if d >= 0 and d < T:
                    for r in range(q):
                        values[s, r] += table[d, r] * pend_wb[a, c]
        j = pend_onset[a]
        if j >= 0:
            d = m[s] - j + offset
            if d >= 0 and d < T:
                for r in range(q):
                    phi = table[d, r]
                    var[s, r] += phi * phi * var_pend[a]


@njit(cache=True)
def residual_sums(
    history: FloatArray,
    first_abs: int,
    start: int,
    evals: IntArray,
    use: npt.NDArray[np.bool_],
    window: int,
    rho: FloatArray,
    frozen_onsets: IntArray,
    frozen_b: FloatArray,
    frozen_at: IntArray,
    frozen_until: IntArray,
    live_onset: IntArray,
    b_live: FloatArray,
    pend_candidates: IntArray,
    pend_wb: FloatArray,
    sums: FloatArray,
) -> None:
    """Σ r² over the `window` samples up to each evaluation e (block index; `history` holds
    ν from absolute sample first_abs on, the block from start), r = ν minus what the
    corrections known after e predict (ρ(i - j) b̂ each); 0 where not `use`."""
    L = rho.size
    R = pend_candidates.shape[1]
    nf = frozen_onsets.size
    onsets = np.empty(nf + 1 + R, dtype=np.int64)
    ends = np.empty(nf + 1 + R, dtype=np.int64)
    coef = np.empty(nf + 1 + R)
    never = np.int64(2) ** 62
    for e in range(evals.size):
        sums[e] = 0.0
        if not use[e]:
            continue
        ev = evals[e]
        hi = ev + (start - first_abs + 1)
        lo = max(hi - window, 0)
        count = 0
        for c in range(nf):
            if start + ev >= frozen_at[c] and frozen_b[c] != 0.0:
                onsets[count] = frozen_onsets[c]
                ends[count] = frozen_until[c]
                coef[count] = frozen_b[c]
                count += 1
        if live_onset[ev] >= 0 and b_live[ev] != 0.0:
            onsets[count] = live_onset[ev]
            ends[count] = never
            coef[count] = b_live[ev]
            count += 1
        for c in range(R):
            if pend_candidates[ev, c] >= 0 and pend_wb[ev, c] != 0.0:
                onsets[count] = pend_candidates[ev, c]
                ends[count] = never
                coef[count] = pend_wb[ev, c]
                count += 1
        total = 0.0
        for i in range(lo, hi):
            r = history[i]
            k = first_abs + i
            for c in range(count):
                a = k - onsets[c]
                if a >= 0 and a < L and k < ends[c]:
                    r -= coef[c] * rho[a]
            total += r * r
        sums[e] = total


@njit(cache=True)
def mix(V: FloatArray, Sg: FloatArray, W: FloatArray, mean: FloatArray, sigma: FloatArray) -> None:
    """The mixture of M members' estimates: V, Sg (M, count, q) values and σ, W (count, M)
    weights; mean = Σ wᵢ x̂ᵢ, sigma = √(Σ wᵢ (σᵢ² + (x̂ᵢ - mean)²))."""
    M, count, q = V.shape
    for s in range(count):
        for r in range(q):
            mu = 0.0
            for i in range(M):
                mu += W[s, i] * V[i, s, r]
            v = 0.0
            for i in range(M):
                dev = V[i, s, r] - mu
                v += W[s, i] * (Sg[i, s, r] * Sg[i, s, r] + dev * dev)
            mean[s, r] = mu
            sigma[s, r] = np.sqrt(v)


@njit(cache=True)
def member_weights(
    hist: FloatArray,
    hist_len: IntArray,
    NU: FloatArray,
    S: FloatArray,
    evals: IntArray,
    window: int,
    temperature: float,
    previous: FloatArray,
    det: int,
    excluded: npt.NDArray[np.bool_],
    index: int,
    rho: FloatArray,
    frozen_onsets: IntArray,
    frozen_b: FloatArray,
    frozen_at: IntArray,
    frozen_until: IntArray,
    live_onset: IntArray,
    b_live: FloatArray,
    pend_candidates: IntArray,
    pend_wb: FloatArray,
    per_sample: FloatArray,
    last: FloatArray,
    check_previous: FloatArray,
    check_per_sample: FloatArray,
    check_last: FloatArray,
) -> None:
    """The members' weights after each sample of a block of n (`Pipeline._block_weights`).

    hist (M, window) and hist_len: each member's last innovations before the block (updated
    to the last `window` after it); NU (M, n) the block's; S (M,) their variances. At each
    evaluation e (block index) a member's log-likelihood is -½ (Σ ν²/S + count log S) over
    the `window` samples up to e; for member `det` (the step filter, -1: none) ν net of the
    corrections known then (`residual_sums`, when any is; index: the block's first absolute
    sample) and -∞ where `excluded` (a fallback). Tempered by `temperature`, normalised; each sample
    gets the weights of the last evaluation at or before it (`previous` before the first);
    out: per_sample (n, M), last (M,) the last evaluation's; check_per_sample and
    check_last the same without the exclusion (from check_previous): which member is the
    best model of the data, that the model check watches."""
    M, W = hist.shape
    n = NU.shape[1]
    E = evals.size
    LL = np.empty((E, M))
    sums = np.empty(E)
    for m in range(M):
        length = hist_len[m]
        total = length + n
        cat = np.empty(total)
        cat[:length] = hist[m, :length]
        cat[length:] = NU[m]
        if m == det and _corrected(evals, frozen_onsets, live_onset, pend_candidates):
            use = np.ones(E, dtype=np.bool_)
            residual_sums(
                cat, index - length, index, evals, use, window, rho, frozen_onsets, frozen_b,
                frozen_at, frozen_until, live_onset, b_live, pend_candidates, pend_wb, sums,
            )  # fmt: skip
        else:
            cs = np.empty(total + 1)
            cs[0] = 0.0
            acc = 0.0
            for i in range(total):
                acc += cat[i] * cat[i]
                cs[i + 1] = acc
            for e in range(E):
                hi = length + evals[e] + 1
                sums[e] = cs[hi] - cs[max(hi - window, 0)]
        log_S = np.log(S[m])
        for e in range(E):
            hi = length + evals[e] + 1
            count = hi - max(hi - window, 0)
            LL[e, m] = -0.5 * (sums[e] / S[m] + count * log_S)
        keep = min(total, W)
        hist[m, :keep] = cat[total - keep :]
        hist_len[m] = keep
    LLc = LL.copy()
    for e in range(E):
        if det >= 0 and excluded[e]:
            LL[e, det] = -np.inf
    _spread(LL, evals, temperature, previous, per_sample, last)
    _spread(LLc, evals, temperature, check_previous, check_per_sample, check_last)


@njit(cache=True)
def _corrected(
    evals: IntArray, frozen_onsets: IntArray, live_onset: IntArray, pend_candidates: IntArray
) -> bool:
    """Whether any correction is known at any evaluation (else the step filter's residuals
    are its innovations, summed as the other members' are)."""
    if frozen_onsets.size:
        return True
    for e in range(evals.size):
        if live_onset[evals[e]] >= 0:
            return True
        for c in range(pend_candidates.shape[1]):
            if pend_candidates[evals[e], c] >= 0:
                return True
    return False


@njit(cache=True)
def _spread(
    LL: FloatArray,
    evals: IntArray,
    temperature: float,
    previous: FloatArray,
    per_sample: FloatArray,
    last: FloatArray,
) -> None:
    """Weights ∝ exp(temperature LL) at each evaluation, then per sample (the last
    evaluation at or before it, `previous` before the first)."""
    E, M = LL.shape
    n = per_sample.shape[0]
    Wt = np.empty((E, M))
    for e in range(E):
        top = -np.inf
        for m in range(M):
            LL[e, m] *= temperature
            top = max(top, LL[e, m])
        total_w = 0.0
        for m in range(M):
            Wt[e, m] = np.exp(LL[e, m] - top)
            total_w += Wt[e, m]
        for m in range(M):
            Wt[e, m] /= total_w
    e = -1
    for s in range(n):
        while e + 1 < E and evals[e + 1] <= s:
            e += 1
        for m in range(M):
            per_sample[s, m] = previous[m] if e < 0 else Wt[e, m]
    for m in range(M):
        last[m] = Wt[E - 1, m]


@njit(cache=True)
def guard_mask(
    u: FloatArray, previous: float, index: int, step_v: float, hold: int, until: int,
    mask: npt.NDArray[np.bool_],
) -> int:  # fmt: skip
    """Samples inside a voltage transient's hold: an input change of more than step_v from
    one sample to the next holds for `hold` samples after it (`until`: the last sample held
    before this block, absolute). Returns the last held sample after the block."""
    last = previous
    for i in range(u.size):
        if abs(u[i] - last) > step_v:
            until = max(until, index + i + hold)
        last = u[i]
        mask[i] = index + i <= until
    return until


@njit(cache=True)
def published_innovations(
    NU: FloatArray,
    S: FloatArray,
    det: int,
    net: FloatArray,
    before: FloatArray,
    weights: FloatArray,
    out: FloatArray,
) -> None:
    """ν/√S of the member published at each sample: the largest weight when the sample was
    predicted (`before` for the block's first, weights[s - 1] after; the first of equals);
    member `det`'s innovations are taken net of its corrections (`net`). NU (M, n)."""
    M, n = NU.shape
    for s in range(n):
        best = 0
        for m in range(1, M):
            w_m = before[m] if s == 0 else weights[s - 1, m]
            w_b = before[best] if s == 0 else weights[s - 1, best]
            if w_m > w_b:
                best = m
        value = net[s] if best == det else NU[best, s]
        out[s] = value / np.sqrt(S[best])


@njit(cache=True)
def refine_sums(
    onsets: IntArray,
    residual: FloatArray,
    k0: int,
    rho: FloatArray,
    S: float,
    history: FloatArray,
    carried: bool,
    start: FloatArray,
    C: FloatArray,
) -> None:
    """C(k, j) = C(k0 - 1, j) + Σ ρ(i - j)/S r(i) over the samples k0 .. of `residual` for
    the pending alarm's candidate onsets j: from `start` if `carried`, else from the
    residual `history` (its last sample is k0 - 1). C (len(onsets), n)."""
    L = rho.size
    n = residual.size
    first_abs = k0 - history.size
    for r in range(onsets.size):
        j = onsets[r]
        if carried:
            c0 = start[r]
        else:
            acc = 0.0
            for i in range(max(j - first_abs, 0), history.size):
                a = first_abs + i - j
                if a < L:
                    acc += rho[a] * history[i]
            c0 = acc / S
        acc = 0.0
        for i in range(n):
            a = k0 + i - j
            if a >= 0 and a < L:
                acc += rho[a] / S * residual[i]
            C[r, i] = acc + c0


@njit(cache=True)
def pending_segment(
    residual: FloatArray,
    k0: int,
    onsets: IntArray,
    C: FloatArray,
    info_table: FloatArray,
    rho: FloatArray,
    min_age: int,
    min_onset: int,
    threshold: float,
    detected: int,
    alarm: int,
    confirm: int,
    revoke_threshold: float,
    max_pending: int,
    publish_mid: float,
    publish_width: float,
    pend_prev: FloatArray,
    pend_onset: IntArray,
    pend_candidates: IntArray,
    pend_wb: FloatArray,
    var_pend: FloatArray,
    net: FloatArray,
    refine: FloatArray,
    out_i: IntArray,
) -> None:
    """A segment of samples k0 .. k0 + n - 1 (n = len(residual)) while an alarm is pending
    (`StepDetector._segment`): the posterior over its candidate onsets (∝ exp(T/2), those
    aged min_age or more and from min_onset on), C (R, n) their sums. Up to the first sample
    where the alarm is confirmed (`confirm` samples after `alarm`, once detected) or revoked
    (T below revoke_threshold or max_pending samples, not detected): the likeliest onset,
    the candidates, each one's published share of b̂ (pend_wb (n, R)), the variance, the
    residual net of what the alarm predicted from the sample before (`pend_prev` for the
    first). out_i: the samples taken (end), the event (0 none, 1 confirm, 2 revoke), the
    sample where T first crossed `threshold` (`detected`: -1 if not yet), the likeliest
    onset after the last sample taken; refine: each candidate's C there, pend_prev its
    shares."""
    R, n = C.shape
    L = rho.size
    T = np.empty((R, n))
    inv = np.empty((R, n))
    pick = np.empty(n, dtype=np.int64)
    Tp = np.empty(n)
    for i in range(n):
        best = 0
        for c in range(R):
            age = k0 + i - onsets[c]
            info = max(info_table[min(max(age, 0), L - 1)], 1e-300)
            inv[c, i] = info
            if age >= min_age and onsets[c] >= min_onset:
                T[c, i] = C[c, i] * C[c, i] / info
            else:
                T[c, i] = -1.0
            if T[c, i] > T[best, i]:
                best = c
        pick[i] = best
        Tp[i] = T[best, i]
    if detected < 0:
        for i in range(n):
            if Tp[i] >= threshold:
                detected = k0 + i
                break
    end = n
    event = 0
    for i in range(n):
        k = k0 + i
        by = detected >= 0 and k >= detected
        if by and k >= alarm + confirm:
            end, event = i + 1, 1
            break
        if not by and (Tp[i] < revoke_threshold or k >= alarm + max_pending):
            end, event = i + 1, 2
            break
    w = np.empty(R)
    for i in range(end):
        total = 0.0
        for c in range(R):
            usable = k0 + i - onsets[c] >= min_age and onsets[c] >= min_onset
            w[c] = np.exp(0.5 * (T[c, i] - Tp[i])) if usable else 0.0
            total += w[c]
        total = max(total, 1e-300)
        gain = 1.0 / (1.0 + np.exp(-(Tp[i] - publish_mid) / publish_width))
        mean_b = 0.0
        second = 0.0
        for c in range(R):
            wc = w[c] / total
            b = C[c, i] / inv[c, i]
            wb = wc * b * gain
            pend_wb[i, c] = wb
            mean_b += wb
            second += gain * wc * (1.0 / inv[c, i] + b * b)
            pend_candidates[i, c] = onsets[c]
        pend_onset[i] = onsets[pick[i]]
        var_pend[i] = max(second - mean_b * mean_b, 0.0)
        predicted = 0.0
        for c in range(R):
            age = k0 + i - onsets[c]
            if age >= 0 and age < L:
                predicted += rho[age] * (pend_prev[c] if i == 0 else pend_wb[i - 1, c])
        net[i] = residual[i] - predicted
    for c in range(R):
        pend_prev[c] = pend_wb[end - 1, c]
        refine[c] = C[c, end - 1]
    out_i[0] = end
    out_i[1] = event
    out_i[2] = detected
    out_i[3] = onsets[pick[end - 1]]


@njit(cache=True)
def release_mix(
    V: FloatArray,
    Sg: FloatArray,
    W: FloatArray,
    det: int,
    first: int,
    lag: int,
    k0: int,
    start: int,
    table: FloatArray,
    offset: int,
    frozen_onsets: IntArray,
    frozen_b: FloatArray,
    frozen_var: FloatArray,
    frozen_at: IntArray,
    frozen_until: IntArray,
    live_onset: IntArray,
    b_live: FloatArray,
    var_live: FloatArray,
    pend_candidates: IntArray,
    pend_wb: FloatArray,
    pend_onset: IntArray,
    var_pend: FloatArray,
    mean: FloatArray,
    sigma: FloatArray,
) -> None:
    """The released estimates of samples first .. first + count - 1 (absolute; count =
    V.shape[1]) of a block of n that starts at k0: member `det`'s (the step filter's) plus
    its corrections as known after sample m + lag (`correction_terms`, the block's StepOutput
    from `start`), then the mixture with the weights after that sample (W (n, M))."""
    M, count, q = V.shape
    n = W.shape[0]
    m = np.empty(count, dtype=np.int64)
    at = np.empty(count, dtype=np.int64)
    for s in range(count):
        m[s] = first + s
        at[s] = min(max(first + s + lag - k0, 0), n - 1)
    values = np.empty((count, q))
    var = np.empty((count, q))
    correction_terms(
        m, at, start, table, offset, frozen_onsets, frozen_b, frozen_var, frozen_at,
        frozen_until, live_onset, b_live, var_live, pend_candidates, pend_wb, pend_onset,
        var_pend, values, var,
    )  # fmt: skip
    for s in range(count):
        a = at[s]
        for r in range(q):
            mu = 0.0
            for i in range(M):
                x = V[i, s, r] + values[s, r] if i == det else V[i, s, r]
                mu += W[a, i] * x
            v = 0.0
            for i in range(M):
                if i == det:
                    x = V[i, s, r] + values[s, r]
                    s2 = Sg[i, s, r] * Sg[i, s, r] + var[s, r]
                else:
                    x = V[i, s, r]
                    s2 = Sg[i, s, r] * Sg[i, s, r]
                dev = x - mu
                v += W[a, i] * (s2 + dev * dev)
            mean[s, r] = mu
            sigma[s, r] = np.sqrt(v)


_IN1 = types.Array(types.float64, 1, "C", readonly=True)
_F1 = types.float64[::1]
_F2 = types.float64[:, ::1]
_F3 = types.float64[:, :, ::1]
_I1 = types.int64[::1]
_I2 = types.int64[:, ::1]
_I8 = types.int64
_F8 = types.float64


@njit(
    _I8(
        _F3, _F3, _F3, _F3, _I1, _F1, _I1, _F2, _IN1, _IN1, _F3, _F2,  # the members
        _F8, _I8, _F8, _I8, _I8,  # the guard
        _F1, _F1, _F8, _I1, _F1, _F1, _I1, _I1,  # the signatures, the frozen corrections
        _I8, _F8, _F8, types.boolean, _F8, _F8,  # the live correction
        _F1, _I8, _F2, _F2, _I8, _I8, _I8, _F8, _I8, _I8, _F1, _F1, _F1,  # the scan
        _F2, _I1, _F1, _I8, _I8, _F8, _F1, _F1, _I8, _F1, _F1,  # the weights
        _F2, _I8, _F3, _I2, _F2, _I1, _F1,  # the release
        _F2, _F2, _F1, _I1, _F1,  # out
    ),
    cache=True,
    nogil=True,
)  # fmt: skip
def switch_frame(
    At: FloatArray,
    G: FloatArray,
    Ct: FloatArray,
    D: FloatArray,
    ns: IntArray,
    modal: FloatArray,
    modal_at: IntArray,
    X: FloatArray,
    z: FloatArray,
    u: FloatArray,
    V: FloatArray,
    NU: FloatArray,
    last_u: float,
    index: int,
    step_v: float,
    hold: int,
    guard_until: int,
    rho: FloatArray,
    info_table: FloatArray,
    S: float,
    frozen_onsets: IntArray,
    frozen_b: FloatArray,
    frozen_var: FloatArray,
    frozen_at: IntArray,
    frozen_until: IntArray,
    live_onset: int,
    live_C: float,
    live_prior_info: float,
    live_detected: bool,
    b_prev: float,
    shrink_k: float,
    carry: FloatArray,
    carry_first: int,
    rho_over_S: FloatArray,
    inv_info: FloatArray,
    min_age: int,
    max_age: int,
    min_onset: int,
    threshold: float,
    window: int,
    stride: int,
    history: FloatArray,
    history_out: FloatArray,
    carry_out: FloatArray,
    w_hist: FloatArray,
    w_hist_len: IntArray,
    S_members: FloatArray,
    weight_every: int,
    weight_window: int,
    temperature: float,
    weights: FloatArray,
    check_weights: FloatArray,
    det: int,
    weights_out: FloatArray,
    check_out: FloatArray,
    table: FloatArray,
    offset: int,
    Sg: FloatArray,
    pend_candidates: IntArray,
    pend_wb: FloatArray,
    pend_onset: IntArray,
    var_pend: FloatArray,
    mean: FloatArray,
    sigma: FloatArray,
    stream: FloatArray,
    out_i: IntArray,
    out_f: FloatArray,
) -> int:  # pragma: no cover - compiled
    """One frame of the `switch` force model with no alarm pending, in one call: what
    `Pipeline._push_members` does with the kernels above (in their order, so the numbers are
    the same), for a frame of at most one segment, no lag and no alarm cluster.

    The members run first (X updated; V, NU written). Then the step filter's residuals and
    the coarse scan (`StepDetector._segment`) from the carried sums `carry` (onsets from
    `carry_first` on, every `stride`) and the residual `history`: if the scan raises an
    alarm, returns 0 with nothing else changed (the caller takes the frame's members' outputs
    on the general path). Else the guard, the weights (`member_weights`: w_hist, w_hist_len
    updated; weights_out, check_out the last evaluation's, or the previous ones if the frame
    has none), the model check's stream (`published_innovations`), the release of every
    sample (`release_mix`: mean, sigma (N, q)); the carried sums from out_i[1] on
    (carry_out[:out_i[2]]), the history (history_out[:out_i[3]]), out_i[0] the guard's last
    held sample, out_i[4] the samples in the fallback and out_i[5] whether the last is;
    out_f: the live correction's C, b̂ and var(b̂) after the last sample. Returns 1."""
    M = X.shape[0]
    N = z.size
    run_members(At, G, Ct, D, ns, modal, modal_at, X, z, u, V, NU)
    nu = NU[det]
    residual = np.empty(N)
    C_live = np.empty(N)
    b_live = np.empty(N)
    var_live = np.empty(N)
    step_residuals(
        nu, index, rho, info_table, S, frozen_onsets, frozen_b, frozen_until, live_onset,
        live_C, live_prior_info, live_detected, b_prev, shrink_k, residual, C_live, b_live,
        var_live,
    )  # fmt: skip
    # The coarse onsets in the window (StepDetector._segment, _carried).
    phase = (-(index - window)) % stride
    first_onset = index - window + phase
    rows = -(-(window - phase + N) // stride)
    carried = np.zeros(rows)
    if carry.size:
        shift = (first_onset - carry_first) // stride
        src = max(shift, 0)
        dst = max(-shift, 0)
        take = min(carry.size - src, rows - dst)
        for i in range(max(take, 0)):
            carried[dst + i] = carry[src + i]
    C_end = np.empty(rows)
    _end, hit, _onset = coarse_scan(
        residual, N, index, first_onset, stride, carried, rho_over_S, inv_info, min_age,
        max_age, min_onset, threshold, True, C_end,
    )  # fmt: skip
    if hit >= 0:
        return 0
    # The guard (Pipeline._guard) and the fallback (no cluster: the caller made sure).
    fallback = np.empty(N, dtype=np.bool_)
    out_i[0] = guard_mask(u, last_u, index, step_v, hold, guard_until, fallback)
    count = 0
    for i in range(N):
        count += fallback[i]
    out_i[4] = count
    out_i[5] = fallback[N - 1]
    # The detector's per-sample records (a StepOutput with no alarm pending).
    live_arr = np.full(N, live_onset)
    if live_onset < 0:
        b_live[:] = 0.0
        var_live[:] = 0.0
    # The weights (Pipeline._block_weights), evaluated after every weight_every-th sample.
    first = (-(index + 1)) % weight_every
    E = 0 if first >= N else (N - 1 - first) // weight_every + 1
    per_sample = np.empty((N, M))
    check = np.empty((N, M))
    if E == 0:
        for s in range(N):
            for m in range(M):
                per_sample[s, m] = weights[m]
                check[s, m] = check_weights[m]
        weights_out[:] = weights
        check_out[:] = check_weights
    else:
        evals = np.empty(E, dtype=np.int64)
        excluded = np.empty(E, dtype=np.bool_)
        for e in range(E):
            evals[e] = first + weight_every * e
            excluded[e] = fallback[evals[e]]
        member_weights(
            w_hist, w_hist_len, NU, S_members, evals, weight_window, temperature, weights, det,
            excluded, index, rho, frozen_onsets, frozen_b, frozen_at, frozen_until, live_arr,
            b_live, pend_candidates, pend_wb, per_sample, weights_out, check_weights, check,
            check_out,
        )  # fmt: skip
    published_innovations(NU, S_members, det, residual, check_weights, check, stream)
    release_mix(
        V, Sg, per_sample, det, index, 0, index, index, table, offset, frozen_onsets, frozen_b,
        frozen_var, frozen_at, frozen_until, live_arr, b_live, var_live, pend_candidates,
        pend_wb, pend_onset, var_pend, mean, sigma,
    )  # fmt: skip
    # What the detector carries to the next frame (StepDetector._segment).
    kept = min(rows, max(0, -(-(index + N - window - first_onset) // stride)))
    out_i[1] = first_onset + stride * kept
    out_i[2] = rows - kept
    for r in range(kept, rows):
        carry_out[r - kept] = C_end[r]
    keep = min(history.size + N, history_out.size)
    from_history = max(keep - N, 0)
    for i in range(from_history):
        history_out[i] = history[history.size - from_history + i]
    for i in range(keep - from_history):
        history_out[from_history + i] = residual[N - (keep - from_history) + i]
    out_i[3] = keep
    out_f[0] = C_live[N - 1]
    out_f[1] = b_live[N - 1]
    out_f[2] = var_live[N - 1]
    return 1
