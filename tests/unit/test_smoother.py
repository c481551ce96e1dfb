"""The compiled RTS backward passes (estimate/smoother.py) against the recursion in numpy."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from microforce.bus.model import paper_model
from microforce.estimate.design import design
from microforce.estimate.offline import _startup_gains, smooth
from microforce.estimate.runner import KalmanRunner

pytestmark = pytest.mark.unit


def reference(d, X, u):  # type: ignore[no-untyped-def]
    """Xs and the rows' σ, sample by sample, with the covariance never held constant."""
    gains, priors = _startup_gains(d)
    M = len(gains)
    J = np.linalg.solve(d.P_prior.T, d.A @ d.P_post.T).T
    N = len(X)
    Xs, sig = X.copy(), np.empty((N, d.rows.shape[0]))
    P_s = d.schedule.P_post[N - 1] if N - 1 < M else d.P_post
    sig[-1] = d.sigmas(P_s)
    for k in range(N - 2, -1, -1):
        G, P_k, prior = (gains[k], d.schedule.P_post[k], priors[k]) if k < M else (
            J, d.P_post, d.P_prior)  # fmt: skip
        Xs[k] = X[k] + G @ (Xs[k + 1] - d.A @ X[k] - d.B[:, 0] * u[k])
        P_s = P_k + G @ (P_s - prior) @ G.T
        sig[k] = d.sigmas(P_s)
    return Xs, sig


@pytest.mark.parametrize(
    ("mode", "extra"), [("force", 3000), ("deflection", 3000), ("force", -300)]
)
def test_the_compiled_passes_are_the_recursion(mode: str, extra: int) -> None:
    """Past the filter's start-up (and a stretch shorter than it): the states to rounding,
    the σ within the covariance's convergence tolerance."""
    d = design(paper_model(), mode)
    n = len(d.schedule.K) + extra
    rng = np.random.default_rng(5)
    u = np.where(np.arange(n) > n // 3, 15.0, 0.0)
    z = d.measurement_m(rng.standard_normal(n) * 1e-3 + 0.1)
    X = KalmanRunner(d, rows=np.eye(d.n)).process(u, z).values
    Xs, sig = smooth(d, X, u)
    expected, expected_sig = reference(d, X, u)
    scale = np.abs(expected).max(axis=0)
    for i in range(d.n):  # each state against its own scale
        assert_allclose(Xs[n // 2 :, i], expected[n // 2 :, i], rtol=0, atol=1e-9 * scale[i])
    assert_allclose(sig, expected_sig, rtol=1e-6)
