"""The RTS smoother's backward pass as compiled per-sample loops (numba).

`estimate.offline.smooth` runs the Rauch-Tung-Striebel recursion of the primary filter
backwards over a stretch of posterior states (its formulas are in estimate/offline.py)::

    Xs(k) = X(k) + J(k) (Xs(k+1) - A X(k) - B u(k))
    Ps(k) = P(k) + J(k) (Ps(k+1) - P⁻(k+1)) J(k)ᵀ

J(k) is the start-up stretch's own gain for k < M (the filter's time-varying start), the
steady gain J after. As numpy the states' pass needed a block recursion of a dozen calls per
50 samples, and the covariance's one Python iteration per sample; here each is one call.
`backward_states` is the recursion as written (no reformulation), so it equals a per-sample
reference to rounding; `backward_sigmas` stops iterating the covariance once it has
converged (a relative change below `tol`) and holds it from there back to the start-up
stretch, which it then runs sample by sample.

Kernels take positional arguments and contiguous float64 arrays (another layout would
compile another specialisation); they are compiled once per machine and cached beside this
file (`warm_up` compiles them ahead).
"""
# ruff: noqa: PLR0917

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]


@njit(cache=True, nogil=True)
def backward_states(
    X: FloatArray,
    u: FloatArray,
    A: FloatArray,
    B: FloatArray,
    J: FloatArray,
    gains: FloatArray,
    Xs: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Xs[k] for k = N-2 .. 0 from Xs[N-1] (set by the caller): gains[k] for k < len(gains),
    J after."""
    N, n = X.shape
    M = gains.shape[0]
    diff = np.empty(n)
    for k in range(N - 2, -1, -1):
        for i in range(n):
            s = B[i] * u[k]
            for j in range(n):
                s += A[i, j] * X[k, j]
            diff[i] = Xs[k + 1, i] - s  # Xs(k+1) - X⁻(k+1)
        G = gains[k] if k < M else J
        for i in range(n):
            s = X[k, i]
            for j in range(n):
                s += G[i, j] * diff[j]
            Xs[k, i] = s


@njit(cache=True, nogil=True)
def _sigmas_into(rows: FloatArray, P: FloatArray, out: FloatArray) -> None:  # pragma: no cover
    q, n = rows.shape
    for o in range(q):
        v = 0.0
        for i in range(n):
            r = 0.0
            for j in range(n):
                r += P[i, j] * rows[o, j]
            v += rows[o, i] * r
        out[o] = np.sqrt(max(v, 0.0))


@njit(cache=True, nogil=True)
def _step(
    P: FloatArray, G: FloatArray, Ps: FloatArray, prior: FloatArray
) -> FloatArray:  # pragma: no cover - compiled
    """P + G (Ps - prior) Gᵀ."""
    return P + G @ (Ps - prior) @ G.T


@njit(cache=True, nogil=True)
def backward_sigmas(
    rows: FloatArray,
    P_post: FloatArray,
    P_prior: FloatArray,
    J: FloatArray,
    startup_post: FloatArray,
    gains: FloatArray,
    priors: FloatArray,
    tol: float,
    sig: FloatArray,
) -> None:  # pragma: no cover - compiled
    """sig[k] (N, q): the σ of each output row from the smoothed covariance, k = N-1 .. 0.

    Ps(N-1) is the filter's posterior there (`startup_post[N-1]` inside the start-up
    stretch, else `P_post`); steady samples use J, P_post, P_prior; start-up ones
    gains[k], startup_post[k], priors[k] (M = len(gains) of them)."""
    N = sig.shape[0]
    M = gains.shape[0]
    Ps = startup_post[N - 1].copy() if N - 1 < M else P_post.copy()
    _sigmas_into(rows, Ps, sig[N - 1])
    k = N - 2
    converged = False
    while k >= M:
        if converged:
            sig[k] = sig[k + 1]
        else:
            nxt = _step(P_post, J, Ps, P_prior)
            converged = np.linalg.norm(nxt - Ps) <= tol * np.linalg.norm(nxt)
            Ps = nxt
            _sigmas_into(rows, Ps, sig[k])
        k -= 1
    while k >= 0:
        Ps = _step(startup_post[k], gains[k], Ps, priors[k])
        _sigmas_into(rows, Ps, sig[k])
        k -= 1


def warm_up() -> None:
    """Compile both kernels (or load them from the cache) for the types the smoother uses."""
    n, N, M = 2, 6, 2
    eye = np.eye(n)
    stack = np.stack([eye] * M)
    X, Xs = np.zeros((N, n)), np.zeros((N, n))
    backward_states(X, np.zeros(N), eye, np.zeros(n), 0.5 * eye, stack * 0.5, Xs)
    backward_sigmas(np.ones((1, n)), eye, eye, 0.5 * eye, stack, stack * 0.5, stack, 1e-12,
                    np.zeros((N, 1)))  # fmt: skip


if __name__ == "__main__":
    warm_up()
