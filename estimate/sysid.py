"""System identification of the cantilever: ARX and ARMAX fits of a discrete transfer function.

A pure core (arrays in, a `Fit` out; no Zenoh, no files) plus `read_session`, which turns a
recording into the arrays. The model structure is Ljung's, in powers of q⁻¹::

    A(q) y(k) = B(q) u(k) + A(1)·d + C(q) e(k)
    A = 1 + a1 q⁻¹ + … + a_na q⁻ⁿᵃ,  B = q⁻ⁿᵏ (b1 + b2 q⁻¹ + … + b_nb q⁻ⁿᵇ⁺¹),  C = 1 + c1 q⁻¹ + …

y is the measured deflection (m), u the actuator voltage (V), d a constant output offset (m)
and e white. The paper's G (numerator degree 3 over degree 4, a zero at z = 0) is na = 4,
nb = 3, nk = 1, the default. ARX is C = 1 (one least-squares solve; biased when the noise is
on the output, as a gauge's is). ARMAX with nc = na contains the output-error case
(C = A) exactly; it is fitted by the prediction-error method: a Hannan–Rissanen start (a long
ARX for the innovations, then least squares on y, u and innovation lags), then Gauss–Newton
on the one-step prediction errors::

    e(θ) = (A y − B u − A(1) d) / C
    ψ = −∂e/∂θ:  ∂e/∂a_i = (y(k−i) − d)/C,  ∂e/∂b_j = −u(k−nk−j+1)/C,  ∂e/∂c_i = −e(k−i)/C
    θ ← θ + μ (ψᵀψ)⁻¹ ψᵀ e      (μ halved until the loss falls and C stays stable)
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError, RecordingError
from microforce.bus.frame import FLAG_CLIPPED
from microforce.bus.keys import parse_key, stream_key
from microforce.bus.model import Matrix, Model, Resonance, canonical_state_space, dominant_resonance
from microforce.estimate import filters

if TYPE_CHECKING:
    from microforce.record.arrays import StreamArrays

FloatArray = npt.NDArray[np.float64]
METHODS = ("armax", "arx")


@dataclass(frozen=True)
class Orders:
    """Polynomial orders: na poles, nb numerator coefficients, nk samples of delay, nc noise."""

    na: int = 4
    nb: int = 3
    nk: int = 1
    nc: int = 4

    def __post_init__(self) -> None:
        if not 1 <= self.na <= 20:
            raise ConfigError(f"na must be 1..20, got {self.na}")
        if not 1 <= self.nb <= 20:
            raise ConfigError(f"nb must be 1..20, got {self.nb}")
        if not 1 <= self.nk <= 20:
            raise ConfigError(
                f"nk must be 1..20 (a sampled cantilever has no feedthrough), got {self.nk}"
            )
        if not 0 <= self.nc <= 20:
            raise ConfigError(f"nc must be 0..20, got {self.nc}")

    @property
    def n_parameters(self) -> int:
        return self.na + self.nb + self.nc + 1  # + the offset d


@dataclass(frozen=True)
class Whiteness:
    """Autocorrelation test of a sequence: is it white?

    ρ_k for k = 1..lags against the bound ±z_{1−α/2}/√N, and the Ljung–Box statistic
    Q = N (N + 2) Σ ρ_k² / (N − k), χ² with `lags` degrees of freedom under whiteness.
    """

    lags: int
    autocorrelation: tuple[float, ...]
    bound: float
    max_abs_autocorrelation: float
    fraction_outside: float
    ljung_box_q: float
    ljung_box_p: float

    def white(self, alpha: float) -> bool:
        return self.ljung_box_p >= alpha

    def to_dict(self, alpha: float) -> dict[str, object]:
        return {
            "lags": self.lags,
            "bound": self.bound,
            "max_abs_autocorrelation": self.max_abs_autocorrelation,
            "fraction_outside_bound": self.fraction_outside,
            "ljung_box_q": self.ljung_box_q,
            "ljung_box_p": self.ljung_box_p,
            "white": self.white(alpha),
        }


def autocorrelation(x: FloatArray, lags: int) -> FloatArray:
    """Normalised autocorrelation ρ_0..ρ_lags of x (mean removed), by FFT."""
    x = np.asarray(x, dtype=np.float64) - np.mean(x)
    n = x.size
    size = 1 << (2 * n - 1).bit_length()
    spectrum = np.fft.rfft(x, size)
    acov = np.fft.irfft(spectrum * np.conj(spectrum), size)[: lags + 1]
    if acov[0] <= 0:
        raise ConfigError("cannot test the whiteness of a constant sequence")
    return np.asarray(acov / acov[0], dtype=np.float64)


def whiteness_test(x: FloatArray, *, lags: int = 25, alpha: float = 0.01) -> Whiteness:
    """Autocorrelation bounds and Ljung–Box test of x."""
    from scipy import special

    n = int(np.size(x))
    if n <= 2 * lags:
        raise ConfigError(f"whiteness test needs more than {2 * lags} samples, got {n}")
    rho = autocorrelation(x, lags)[1:]
    bound = float(special.ndtri(1 - alpha / 2) / math.sqrt(n))
    k = np.arange(1, lags + 1)
    q = float(n * (n + 2) * np.sum(rho**2 / (n - k)))
    return Whiteness(
        lags=lags,
        autocorrelation=tuple(float(r) for r in rho),
        bound=bound,
        max_abs_autocorrelation=float(np.max(np.abs(rho))),
        fraction_outside=float(np.mean(np.abs(rho) > bound)),
        ljung_box_q=q,
        ljung_box_p=float(special.chdtrc(lags, q)),
    )


@dataclass(frozen=True, eq=False)
class Fit:
    """An identified discrete model y = (B/A) u + d + (C/A) e, and how well it fits."""

    method: str
    orders: Orders
    period_s: float
    a: FloatArray  # [1, a1, ..., a_na]
    b: FloatArray  # [0]*nk + [b1, ..., b_nb]: coefficients of q⁰, q⁻¹, ...
    c: FloatArray  # [1, c1, ..., c_nc]
    offset: float  # d, in the output's unit
    residuals: FloatArray  # one-step prediction errors e(k)
    simulated: FloatArray  # ŷ = (B/A) u + d, the noise-free simulation
    fit_percent: float  # 100 (1 − ‖y − ŷ‖ / ‖y − mean y‖)
    iterations: int
    converged: bool
    n_samples: int

    # --- the transfer function ---------------------------------------------------------
    def transfer_function(self) -> tuple[FloatArray, FloatArray]:
        """(numerator, denominator) of G(z) in descending powers of z, same length."""
        degree = max(self.a.size, self.b.size) - 1
        num = np.concatenate([self.b, np.zeros(degree + 1 - self.b.size)])
        den = np.concatenate([self.a, np.zeros(degree + 1 - self.a.size)])
        return num, den

    def state_space(self) -> tuple[Matrix, Matrix, Matrix]:
        """Controllable canonical (A, B, C) of G, the form of a model file."""
        num, den = self.transfer_function()
        return canonical_state_space(num, den)

    def poles(self) -> npt.NDArray[np.complex128]:
        return np.asarray(np.roots(self.a), dtype=np.complex128)

    def zeros(self) -> npt.NDArray[np.complex128]:
        num, _ = self.transfer_function()
        nonzero = np.flatnonzero(num)
        if nonzero.size == 0:
            return np.zeros(0, dtype=np.complex128)
        return np.asarray(np.roots(num[nonzero[0] :]), dtype=np.complex128)

    @property
    def static_gain(self) -> float:
        """G(1) = B(1)/A(1), in output units per input unit."""
        return float(np.sum(self.b) / np.sum(self.a))

    @property
    def stable(self) -> bool:
        return bool(np.all(np.abs(self.poles()) < 1))

    def resonance(self) -> Resonance | None:
        """The least damped complex pole pair, or None if every pole is real."""
        poles = self.poles()
        if not np.any(poles.imag > 1e-12):
            return None
        return dominant_resonance(poles, self.period_s)

    @property
    def residual_var(self) -> float:
        return float(np.var(self.residuals))

    def whiteness(self, *, lags: int = 25, alpha: float = 0.01) -> Whiteness:
        return whiteness_test(self.residuals[self.skip :], lags=lags, alpha=alpha)

    @property
    def skip(self) -> int:
        """Samples at the start whose residuals carry the zero initial conditions."""
        return max(self.a.size, self.b.size, self.c.size)


# --- fitting ------------------------------------------------------------------------------
QR_BLOCK_ROWS = 1024
"""Rows per block of `least_squares`'s QR (a block's QR stays in cache)."""


def least_squares(M: FloatArray) -> FloatArray:
    """The x minimising ‖M[:, :p] x − M[:, p]‖ (p = M's columns − 1) for a tall M: what
    ``np.linalg.lstsq`` gives on the columns scaled to unit RMS (its minimum-norm solution,
    with its singular-value cutoff), from M's R factor.

    R comes from a QR a block of rows at a time (TSQR: the blocks' R factors stacked and
    factored again), so the fit never forms Q nor an SVD of the tall matrix: about a tenth
    of lstsq's time on 250 000 rows. Q being orthonormal, ‖A x − b‖² = ‖R₁ x − r‖² + a
    constant, the columns' norms are those of R's columns, and R has A's singular values:
    the small lstsq on R is the tall one's.
    """

    def r_factor(a: FloatArray) -> FloatArray:
        return np.asarray(np.linalg.qr(a, mode="r"), dtype=np.float64)

    rows, columns = M.shape
    p = columns - 1
    R = np.vstack([r_factor(M[i : i + QR_BLOCK_ROWS]) for i in range(0, rows, QR_BLOCK_ROWS)])
    if R.shape[0] > columns:
        R = r_factor(R)
    # Columns differ by orders of magnitude (metres against volts): scale them.
    scale = np.maximum(np.linalg.norm(R[:, :p], axis=0) / math.sqrt(rows), 1e-300)
    cutoff = np.finfo(np.float64).eps * max(rows, p)
    theta, *_ = np.linalg.lstsq(R[:p, :p] / scale, R[:p, p], rcond=cutoff)
    return np.asarray(theta / scale, dtype=np.float64)


def _lag_into(out: FloatArray, x: FloatArray, lag: int, start: int) -> None:
    """out[k - start] = x(k − lag) for k = start..N−1, zero where k − lag < 0."""
    n = x.size
    first = max(start, lag)
    out[: first - start] = 0.0
    out[first - start :] = x[first - lag : n - lag]


def _check_data(u: FloatArray, y: FloatArray, orders: Orders) -> tuple[FloatArray, FloatArray]:
    u = np.asarray(u, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if u.ndim != 1 or u.shape != y.shape:
        raise ConfigError(f"input and output must be 1-D of equal length: {u.shape}, {y.shape}")
    minimum = 20 * orders.n_parameters + 200
    if u.size < minimum:
        raise ConfigError(f"identification needs at least {minimum} samples, got {u.size}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ConfigError("identification data has non-finite samples")
    if np.ptp(u) == 0:
        raise ConfigError("the input never moves: record a voltage step or a PRBS")
    return u, y


def _regress(
    u: FloatArray, y: FloatArray, orders: Orders, e: FloatArray | None, start: int
) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """Least squares of y on −y lags, u lags, e lags and a constant, from sample `start`."""
    na, nb, nk = orders.na, orders.nb, orders.nk
    nc = 0 if e is None else orders.nc
    p = na + nb + nc + 1
    # [regressors | target], column-major: each column is written once, contiguously.
    M = np.empty((y.size - start, p + 1), order="F")
    for i in range(na):
        _lag_into(M[:, i], y, i + 1, start)
        np.negative(M[:, i], out=M[:, i])
    for j in range(nb):
        _lag_into(M[:, na + j], u, nk + j, start)
    for i in range(nc):
        assert e is not None
        _lag_into(M[:, na + nb + i], e, i + 1, start)
    M[:, p - 1] = 1.0
    M[:, p] = y[start:]
    theta = least_squares(M)
    a = np.concatenate([[1.0], theta[:na]])
    b = np.concatenate([np.zeros(nk), theta[na : na + nb]])
    c = np.concatenate([[1.0], theta[na + nb : na + nb + nc]])
    # the constant is A(1) d
    offset = float(theta[-1] / np.sum(a))
    return a, b, c, offset


def _stabilise(c: FloatArray) -> FloatArray:
    """Reflect roots of C outside the unit circle inside (same spectrum, invertible)."""
    if c.size <= 1:
        return c
    roots = np.roots(c)
    outside = np.abs(roots) >= 1
    if not np.any(outside):
        return c
    roots[outside] = 0.999 / np.conj(roots[outside])  # 0.999: a root on the circle moves in
    return np.asarray(np.real(np.poly(roots)), dtype=np.float64)


def _residuals(  # noqa: PLR0917 - the textbook's polynomials, in the textbook's order
    u: FloatArray, y: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray, d: float
) -> FloatArray:
    # e = (A y − B u − A(1) d) / C  ==  (A (y − d) − B u) / C
    w = filters.lfilter(a, [1.0], y - d) - filters.lfilter(b, [1.0], u)
    return np.asarray(filters.lfilter([1.0], c, w), dtype=np.float64)


def fit_percent(y: FloatArray, simulated: FloatArray) -> float:
    """Simulation fit: 100 (1 − ‖y − ŷ‖ / ‖y − mean y‖)."""
    spread = float(np.linalg.norm(y - np.mean(y)))
    if spread == 0:
        return 0.0
    return float(100 * (1 - np.linalg.norm(y - simulated) / spread))


def _finish(  # noqa: PLR0917 - private: assembles a Fit from one fitting routine
    method: str,
    orders: Orders,
    period_s: float,
    u: FloatArray,
    y: FloatArray,
    parts: tuple[FloatArray, FloatArray, FloatArray, float],
    iterations: int,
    converged: bool,
) -> Fit:
    a, b, c, d = parts
    simulated = np.asarray(filters.lfilter(b, a, u), dtype=np.float64) + d
    return Fit(
        method=method,
        orders=orders,
        period_s=period_s,
        a=a,
        b=b,
        c=c,
        offset=d,
        residuals=_residuals(u, y, a, b, c, d),
        simulated=simulated,
        fit_percent=fit_percent(y, simulated),
        iterations=iterations,
        converged=converged,
        n_samples=int(y.size),
    )


def fit_arx(u: FloatArray, y: FloatArray, orders: Orders, *, period_s: float) -> Fit:
    """ARX: A y = B u + A(1) d + e, by one least-squares solve (orders.nc is ignored)."""
    u, y = _check_data(u, y, orders)
    orders = Orders(orders.na, orders.nb, orders.nk, 0)
    start = max(orders.na, orders.nb + orders.nk - 1)
    a, b, _c, d = _regress(u, y, orders, None, start)
    return _finish("arx", orders, period_s, u, y, (a, b, np.ones(1), d), 1, True)


def fit_armax(
    u: FloatArray,
    y: FloatArray,
    orders: Orders,
    *,
    period_s: float,
    max_iterations: int = 50,
    tolerance: float = 1e-9,
) -> Fit:
    """ARMAX by the prediction-error method (Hannan–Rissanen start, then Gauss–Newton)."""
    u, y = _check_data(u, y, orders)
    na, nb, nk, nc = orders.na, orders.nb, orders.nk, orders.nc
    if nc == 0:
        return fit_arx(u, y, orders, period_s=period_s)
    # 1. Innovations from a long ARX model.
    long = Orders(min(3 * (na + nb), 20), min(3 * (na + nb), 20), nk, 0)
    start = long.na + long.nb + nk
    a0, b0, _c0, d0 = _regress(u, y, long, None, start)
    innovations = _residuals(u, y, a0, b0, np.ones(1), d0)
    innovations[:start] = 0.0
    # 2. Least squares on y, u and innovation lags.
    a, b, c, d = _regress(u, y, orders, innovations, start + max(na, nb + nk, nc))
    c = _stabilise(c)
    e = _residuals(u, y, a, b, c, d)
    loss = float(e @ e)
    n = y.size
    p = orders.n_parameters
    base = np.empty((4, n))
    M = np.empty((n, p + 1), order="F")  # [ψ | e], reused by every iteration
    converged = False
    iteration = 0
    for iteration in range(1, max_iterations + 1):  # noqa: B007 - reported after the loop
        # ψ = −∂e/∂θ, every regressor filtered by 1/C (one filter call for the four)
        base[0] = y - d
        base[1] = u
        base[2] = e
        base[3] = 1.0
        yf, uf, ef, onef = filters.lfilter([1.0], c, base)
        for i in range(na):
            _lag_into(M[:, i], yf, i + 1, 0)
            np.negative(M[:, i], out=M[:, i])
        for j in range(nb):
            _lag_into(M[:, na + j], uf, nk + j, 0)
        for i in range(nc):
            _lag_into(M[:, na + nb + i], ef, i + 1, 0)
        np.multiply(onef, np.sum(a), out=M[:, p - 1])
        M[:, p] = e
        step = least_squares(M)
        theta = np.concatenate([a[1:], b[nk:], c[1:], [d]])
        mu = 1.0
        accepted = False
        while mu > 1e-6:
            trial = theta + mu * step
            a1 = np.concatenate([[1.0], trial[:na]])
            b1 = np.concatenate([np.zeros(nk), trial[na : na + nb]])
            c1 = np.concatenate([[1.0], trial[na + nb : na + nb + nc]])
            d1 = float(trial[-1])
            if np.max(np.abs(np.roots(c1))) < 1:
                e1 = _residuals(u, y, a1, b1, c1, d1)
                loss1 = float(e1 @ e1)
                if loss1 <= loss:
                    accepted = True
                    break
            mu /= 2
        if not accepted:
            converged = True  # no descent direction left: a (local) minimum
            break
        improvement = (loss - loss1) / loss if loss > 0 else 0.0
        a, b, c, d, e, loss = a1, b1, c1, d1, e1, loss1
        if improvement < tolerance:
            converged = True
            break
    return _finish("armax", orders, period_s, u, y, (a, b, c, d), iteration, converged)


def identify(
    u: FloatArray,
    y: FloatArray,
    orders: Orders,
    *,
    period_s: float,
    method: str = "armax",
    max_iterations: int = 50,
) -> Fit:
    """Fit G from input u and output y with `method` ('armax' or 'arx')."""
    if method not in METHODS:
        raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "arx":
        return fit_arx(u, y, orders, period_s=period_s)
    return fit_armax(u, y, orders, period_s=period_s, max_iterations=max_iterations)


def prefilter_lowpass(u: FloatArray, pole: float) -> FloatArray:
    """u through the gauge chain's first-order low-pass (1 − a) q⁻¹ / (1 − a q⁻¹).

    Used when the chain's low-pass is known: since G and the low-pass commute, fitting y on
    the filtered input identifies the cantilever's G alone.
    """
    return np.asarray(filters.lfilter([0.0, 1.0 - pole], [1.0, -pole], u), dtype=np.float64)


def modal_realisation(A: Matrix, B: Matrix, C: Matrix) -> tuple[Matrix, Matrix, Matrix]:
    """The same system in real modal form (one 2×2 block per complex pair), each state
    scaled so that its entry of B is ±1 (or left as is where B is 0).

    The controllable canonical form of a 4th-order G with poles near z = 1 is badly
    conditioned (its states are successive samples of one slow signal); the modal form is
    not, which keeps a Kalman filter's Riccati recursion accurate. A defective A (repeated
    poles) keeps its own coordinates.
    """
    n = A.shape[0]
    w, V = np.linalg.eig(A)
    columns: list[FloatArray] = []
    used: set[int] = set()
    for i in np.argsort(-np.abs(w), kind="stable"):
        if int(i) in used:
            continue
        used.add(int(i))
        if abs(w[i].imag) > 1e-12:
            j = min((k for k in range(n) if k not in used), key=lambda k: abs(w[k] - np.conj(w[i])))
            used.add(int(j))
            vector = V[:, i] if w[i].imag > 0 else V[:, j]
            columns += [vector.real, vector.imag]
        else:
            columns.append(V[:, i].real)
    T_inv = np.array(columns).T
    if np.linalg.cond(T_inv) > 1e8:
        return A, B, C
    T = np.linalg.inv(T_inv)
    Am, Bm, Cm = T @ A @ T_inv, T @ B, C @ T_inv
    scale = np.where(np.abs(Bm[:, 0]) > 0, np.abs(Bm[:, 0]), 1.0)
    Am = Am * scale[np.newaxis, :] / scale[:, np.newaxis]  # S⁻¹ A S with S = diag(scale)
    Bm = Bm / scale[:, np.newaxis]
    Cm = Cm * scale[np.newaxis, :]
    # Entries that are zero in exact arithmetic come out ~1e-17: make them exactly zero.
    Am[np.abs(Am) < 1e-12 * np.max(np.abs(Am))] = 0.0
    return Am, Bm, Cm


def to_model(fit: Fit, base: Model, *, lowpass_hz: float, description: str) -> Model:
    """A model file's Model: `base` with the identified cantilever (and period, offset).

    The fit's output is in metres and its input in volts, so C is already in metres per
    state (it includes k2); k1, k2, volts_per_m, the noise and the force tuning come from
    `base`. The state space is written in real modal form (`modal_realisation`); the
    transfer function itself goes into the file's [extra] table, for people to read.
    """
    A, B, C = modal_realisation(*fit.state_space())
    num, den = fit.transfer_function()
    extra = {
        "identified_numerator_m_per_v": [float(x) for x in num],
        "identified_denominator": [float(x) for x in den],
        "identified_fit_percent": fit.fit_percent,
        "identified_method": fit.method,
        "identified_orders": [fit.orders.na, fit.orders.nb, fit.orders.nk, fit.orders.nc],
    }
    return base.with_values(
        A=A,
        B=B,
        C=C,
        period_s=fit.period_s,
        lowpass_hz=lowpass_hz,
        offset_v=fit.offset * base.volts_per_m,
        name=f"{base.name}+identified",
        description=description,
        source="<identified>",
        extra=extra,
    )


# --- recordings to arrays ---------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SessionArrays:
    """One sensor's adc (and truth, when simulated) streams of a recording, contiguous."""

    sensor: str
    period_s: float
    t0_ns: int
    v_in_v: FloatArray
    v_out_v: FloatArray
    truth_deflection_m: FloatArray | None
    truth_force_n: FloatArray | None
    clipped_frames: int

    @property
    def n_samples(self) -> int:
        return int(self.v_in_v.size)

    def window(self, start_s: float, duration_s: float | None) -> SessionArrays:
        """The samples from start_s (seconds from the first sample) for duration_s."""
        first = round(start_s / self.period_s)
        last = self.n_samples if duration_s is None else first + round(duration_s / self.period_s)
        if not 0 <= first < last <= self.n_samples:
            raise ConfigError(
                f"window {start_s:g} s + {duration_s if duration_s is not None else 'rest'} "
                f"is outside the recording's {self.n_samples * self.period_s:g} s"
            )

        def cut(x: FloatArray | None) -> FloatArray | None:
            return None if x is None else x[first:last]

        return SessionArrays(
            sensor=self.sensor,
            period_s=self.period_s,
            t0_ns=self.t0_ns + round(first * self.period_s * 1e9),
            v_in_v=self.v_in_v[first:last],
            v_out_v=self.v_out_v[first:last],
            truth_deflection_m=cut(self.truth_deflection_m),
            truth_force_n=cut(self.truth_force_n),
            clipped_frames=self.clipped_frames,
        )


def _adc_sensors(path: Path, sensor: str | None) -> str:
    """The sensor to read: `sensor`, or the recording's only one with an adc stream."""
    from microforce.record.reader import read_info

    sensors = set()
    for key in read_info(path).encodings:
        try:
            info = parse_key(key)
        except ConfigError:
            continue
        if info.kind == "adc" and not info.prefix and (sensor is None or info.sensor == sensor):
            sensors.add(info.sensor)
    if not sensors:
        which = f"sensor {sensor!r}" if sensor else "any sensor"
        raise RecordingError(f"{path}: no adc stream of {which} in this recording")
    if len(sensors) > 1:
        raise ConfigError(
            f"{path}: the recording holds sensors {', '.join(sorted(sensors))}; "
            "pick one with --sensor"
        )
    return sensors.pop()


def add_window_arguments(
    parser: argparse.ArgumentParser, *, default_secs: float, max_secs: float
) -> None:
    """`--start` and `--duration`: the analysis window of a recording (the offline tools'
    memory is bounded by it, not by the recording's length)."""
    parser.add_argument("--start", type=float, default=0.0, metavar="SECS", help="window start")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="SECS",
        help=f"window length (default {default_secs:g} s or the rest, at most "
        f"{max_secs:g} s): memory is bounded by the window, not the recording",
    )


def check_window(start_s: float, duration_s: float | None, *, max_secs: float) -> None:
    """Refuse a window `add_window_arguments` parsed that is not one (ConfigError)."""
    if not (math.isfinite(start_s) and start_s >= 0):
        raise ConfigError("--start must be a non-negative number of seconds")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError("--duration must be a positive number of seconds")
    if duration_s is not None and duration_s > max_secs:
        raise ConfigError(
            f"--duration {duration_s:g}: at most {max_secs:g} s (memory grows with the "
            "window); pick the window with --start"
        )


class _Window:
    """The samples of one stream that fall in [start_ns, end_ns) of acquisition time, and
    the frames they come from (for the continuity check), gathered chunk by chunk."""

    def __init__(self, key: str) -> None:
        self.key = key
        self.channels: dict[str, list[FloatArray]] = {}
        self.frames: list[npt.NDArray[np.int64]] = []  # rows: seq, t0, n, period, flags
        self.first_ns: int | None = None
        self.samples = 0
        self.earlier = False  # whether the stream has samples before the window
        self.done = False  # whether the stream has samples after the window
        self.start_ns = 0
        self.end_ns: int | None = None

    def add(self, chunk: StreamArrays, start_ns: int, end_ns: int | None) -> None:
        self.start_ns, self.end_ns = start_ns, end_ns
        t = chunk.t_ns
        keep = t >= start_ns if end_ns is None else (t >= start_ns) & (t < end_ns)
        self.earlier = self.earlier or bool(t.size and t[0] < start_ns)
        if end_ns is not None and t.size and t[-1] >= end_ns:
            self.done = True
        if not keep.any():
            return
        index = np.flatnonzero(keep)
        first, last = int(index[0]), int(index[-1]) + 1
        self.samples += last - first
        if self.first_ns is None:
            self.first_ns = int(t[first])
        for name, values in chunk.channels.items():
            self.channels.setdefault(name, []).append(values[first:last])
        ends = np.cumsum(chunk.frame_samples)
        frames = (ends > first) & (ends - chunk.frame_samples < last)
        self.frames.append(
            np.stack(
                [
                    chunk.frame_seq.astype(np.int64),
                    chunk.frame_t0_ns,
                    chunk.frame_samples,
                    chunk.frame_period_ns,
                    chunk.frame_flags.astype(np.int64),
                ]
            )[:, frames]
        )

    def arrays(self, path: Path) -> tuple[int, dict[str, FloatArray], int]:
        """(period_ns, channels, clipped frames), refusing a window that is not contiguous."""
        if not self.frames:
            raise RecordingError(f"{path}: {self.key} has no samples in the window")
        seq, t0, n, period, flags = np.concatenate(self.frames, axis=1)
        periods = np.unique(period)
        if periods.size != 1:
            raise RecordingError(f"{path}: {self.key} changes its sample period {periods.tolist()}")
        from microforce.record.arrays import frame_breaks

        broken = frame_breaks(seq, t0, n, period)
        if broken.size:
            at = int(broken[0]) - 1
            what = (
                f"frame {seq[at]} then {seq[at + 1]}"
                if seq[at + 1] != seq[at] + 1
                else f"a clock step at frame {seq[at + 1]}"
            )
            raise RecordingError(
                f"{path}: {self.key} has a gap ({what}); identification and "
                "characterisation need contiguous samples (--start/--duration pick a window)"
            )
        # Samples missing at the window's edges (a gap across its start or its end):
        period_ns = int(periods[0])
        assert self.first_ns is not None
        short_start = self.earlier and self.first_ns - self.start_ns >= period_ns
        wanted = None if self.end_ns is None else (self.end_ns - self.start_ns) // period_ns
        if short_start or (self.done and wanted is not None and self.samples < wanted):
            raise RecordingError(
                f"{path}: {self.key} has a gap at the edge of the window ({self.samples} "
                "samples where the recording goes on around it); identification and "
                "characterisation need contiguous samples (--start/--duration pick a window)"
            )
        channels = {name: np.concatenate(parts) for name, parts in self.channels.items()}
        clipped = int(np.count_nonzero(flags & FLAG_CLIPPED))
        return period_ns, channels, clipped


def read_session(
    path: str | Path,
    sensor: str | None = None,
    *,
    start_s: float = 0.0,
    duration_s: float | None = None,
) -> SessionArrays:
    """The adc and truth samples of one sensor (default: the only one) from `start_s`
    seconds after its first adc sample, for `duration_s` (None: to the end), as arrays.

    The recording is read chunk by chunk (`record.iter_chunks`): only the window is held in
    memory. The window must be contiguous by the intake's continuity rule (seq and time);
    frames are taken in recorded order (a seq going back is a break, not re-sorted).
    """
    from microforce.record.arrays import iter_chunks

    path = Path(path)
    chosen = _adc_sensors(path, sensor)
    adc_key, truth_key = stream_key(chosen, "adc"), stream_key(chosen, "truth")
    windows = {adc_key: _Window(adc_key), truth_key: _Window(truth_key)}
    start_ns: int | None = None
    end_ns: int | None = None
    for chunk in iter_chunks(path, keys=[adc_key, truth_key]):
        if start_ns is None:
            if chunk.key != adc_key:
                continue  # truth before the first adc frame: not in any window
            start_ns = int(chunk.frame_t0_ns[0]) + round(start_s * 1e9)
            if duration_s is not None:
                end_ns = start_ns + round(duration_s * 1e9)
        windows[chunk.key].add(chunk, start_ns, end_ns)
        if all(w.done for w in windows.values()):
            break
    adc = windows[adc_key]
    if adc.first_ns is None:
        raise ConfigError(
            f"window {start_s:g} s + {duration_s if duration_s is not None else 'rest'} "
            f"is outside the recording's adc stream of sensor {chosen}"
        )
    period_ns, channels, clipped = adc.arrays(path)
    for name in ("v_in_v", "v_out_v"):
        if name not in channels:
            raise RecordingError(f"{path}: the adc stream has no {name} channel")
    truth_d: FloatArray | None = None
    truth_f: FloatArray | None = None
    truth = windows[truth_key]
    if truth.first_ns == adc.first_ns:
        _p, truth_channels, _c = truth.arrays(path)
        if truth_channels.get("deflection_m", np.zeros(0)).size == channels["v_in_v"].size:
            truth_d, truth_f = truth_channels["deflection_m"], truth_channels.get("force_n")
    return SessionArrays(
        sensor=chosen,
        period_s=period_ns * 1e-9,
        t0_ns=adc.first_ns,
        v_in_v=channels["v_in_v"],
        v_out_v=channels["v_out_v"],
        truth_deflection_m=truth_d,
        truth_force_n=truth_f,
        clipped_frames=clipped,
    )
