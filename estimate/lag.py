"""Fixed-lag smoothing of a steady-state Kalman filter: an FIR on its innovations.

With the steady-state filter (gain K, posterior covariance P, F = A (I - K H), innovation
variance S), the estimate of sample k from the samples up to k + L is::

    X(k|k+L) = X(k|k) + Σ_{i=1..L} W_i ν(k+i),   W_i = P Aᵀ (Fᵀ)^(i-1) Hᵀ / S
    P(k|k+L) = P - Σ_{i=1..L} W_i S W_iᵀ

so each output row r gets the L taps r W_i applied to the next L innovations: a few numpy
calls per frame (`LagLine.push`). The estimate of sample k can only be published once sample
k + L has arrived: `LagLine` holds the last L samples back. Where fewer than L samples follow
(the end of a stream, before a gap), the estimate uses those there are, with the σ of that
shorter look-ahead (`LagGains.sigmas[j]` for j samples).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from microforce.estimate.design import Design, row_sigmas

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LagGains:
    """The fixed-lag taps of one design's output rows, and the σ for each look-ahead."""

    lag: int
    taps: FloatArray  # (L, q): taps[i-1, r] multiplies ν(k+i) for row r
    sigmas: FloatArray  # (L + 1, q): σ of each row with j = 0..L samples of look-ahead
    state_taps: FloatArray  # (L, n): W_i itself (for the covariance of corrections)


_GAINS: weakref.WeakKeyDictionary[Design, dict[tuple[bytes, int], LagGains]] = (
    weakref.WeakKeyDictionary()
)


def lag_gains(d: Design, rows: FloatArray, lag: int) -> LagGains:
    """The taps of `d`'s steady state for `rows` and a lag of `lag` samples (cached)."""
    per_design = _GAINS.setdefault(d, {})
    key = (rows.tobytes(), lag)
    found = per_design.get(key)
    if found is None:
        n = d.n
        S = d.innovation_var_m2
        F = d.A @ (np.eye(n) - np.outer(d.K, d.H[0]))
        W = np.empty((lag, n))
        g = d.H[0].copy()  # (Fᵀ)^(i-1) Hᵀ, as a row
        PA = d.P_post @ d.A.T
        for i in range(lag):
            W[i] = PA @ g / S
            g = g @ F
        P = [d.P_post]
        for i in range(lag):
            P.append(P[-1] - np.outer(W[i], W[i]) * S)
        found = LagGains(
            lag=lag,
            taps=np.ascontiguousarray(W @ rows.T),
            sigmas=row_sigmas(rows, np.array(P)),
            state_taps=W,
        )
        per_design[key] = found
    return found


def fir(innovations: FloatArray, taps: FloatArray, count: int) -> FloatArray:
    """Σ_{i=1..L} taps[i-1] ν(m+i) for m = 0..count-1, every row: (count, q).

    `innovations` holds ν(0 .. count-1+L) (shorter at a stream's end: missing ones are 0).
    """
    L, q = taps.shape
    out = np.empty((count, q))
    if L == 0:
        out[:] = 0.0
        return out
    nu = innovations[1 : count + L]
    if nu.size < count + L - 1:
        nu = np.concatenate([nu, np.zeros(count + L - 1 - nu.size)])
    for r in range(q):
        out[:, r] = np.correlate(nu, taps[:, r], mode="valid")
    return out


class LagLine:
    """Holds the last L samples of one filter's posterior rows and innovations, and releases
    the smoothed estimate of each sample once the L samples after it are in."""

    def __init__(self, gains: LagGains) -> None:
        self.gains = gains
        q = gains.taps.shape[1]
        self._rows = np.zeros((0, q))
        self._sigmas = np.zeros((0, q))
        self._innovations = np.zeros(0)
        self._steady = np.zeros(0, dtype=bool)
        self._tiles: dict[tuple[int, int], FloatArray] = {}
        self._all_steady = False  # every held sample steady-state (the fast path's test)

    @property
    def held(self) -> int:
        return int(self._innovations.size)

    def push(
        self,
        rows: FloatArray,
        sigmas: FloatArray,
        innovations: FloatArray,
        steady: npt.NDArray[np.bool_],
    ) -> tuple[FloatArray, FloatArray]:
        """Add N samples (posterior rows, their σ, innovations, whether each ran the
        steady-state filter); return (values, sigmas) of the oldest held ones whose L
        following samples are now in. Samples of the time-varying phase (not `steady`) are
        released unsmoothed, with their own σ."""
        L = self.gains.lag
        all_rows = np.concatenate([self._rows, rows])
        all_sig = np.concatenate([self._sigmas, sigmas])
        all_nu = np.concatenate([self._innovations, innovations])
        all_steady = np.concatenate([self._steady, steady])
        count = max(0, all_nu.size - L)
        values, sig = self._release(all_rows, all_sig, all_nu, all_steady, count, full=True)
        self._rows = all_rows[count:].copy()
        self._sigmas = all_sig[count:].copy()
        self._innovations = all_nu[count:].copy()
        self._steady = all_steady[count:].copy()
        self._all_steady = bool(self._steady.all())
        return values, sig

    def push_steady(
        self, rows: FloatArray, innovations: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """`push` for steady-state samples only: the fast path (a few numpy calls, the σ a
        shared read-only array)."""
        L = self.gains.lag
        n = innovations.size
        if L == 0 and self.held == 0:
            return rows, self._sigma_tile(n, 0)
        if not self._all_steady:
            self._all_steady = bool(self._steady.all())
        if not self._all_steady or self.held + n <= L:
            return self.push(rows, self._sigma_tile(n, 0), innovations, np.ones(n, dtype=bool))
        all_nu = np.concatenate([self._innovations, innovations])
        count = all_nu.size - L
        all_rows = np.concatenate([self._rows, rows])
        values = all_rows[:count] + fir(all_nu, self.gains.taps, count)
        self._rows = all_rows[count:]
        self._innovations = all_nu[count:]
        if self._sigmas.shape[0] != L:
            self._sigmas = np.asarray(self._sigma_tile(L, 0))
            self._steady = np.ones(L, dtype=bool)
        return values, self._sigma_tile(count, L)

    def _sigma_tile(self, n: int, lag: int) -> FloatArray:
        """The steady σ of every row for n samples with `lag` samples of look-ahead (a shared
        read-only array)."""
        key = (n, lag)
        found = self._tiles.get(key)
        if found is None:
            found = np.tile(self.gains.sigmas[lag], (n, 1))
            found.flags.writeable = False
            if len(self._tiles) < 16:
                self._tiles[key] = found
        return found

    def drain(self) -> tuple[FloatArray, FloatArray]:
        """Release every held sample with the look-ahead there is (a stream's end, a gap)."""
        count = self.held
        values, sigmas = self._release(
            self._rows, self._sigmas, self._innovations, self._steady, count, full=False
        )
        q = self.gains.taps.shape[1]
        self._rows = np.zeros((0, q))
        self._sigmas = np.zeros((0, q))
        self._innovations = np.zeros(0)
        self._steady = np.zeros(0, dtype=bool)
        self._all_steady = False
        return values, sigmas

    def _release(
        self,
        rows: FloatArray,
        row_sigmas_: FloatArray,
        nu: FloatArray,
        steady: npt.NDArray[np.bool_],
        count: int,
        *,
        full: bool,
    ) -> tuple[FloatArray, FloatArray]:
        g = self.gains
        L = g.lag
        q = g.taps.shape[1]
        if count == 0:
            return np.zeros((0, q)), np.zeros((0, q))
        # A sample is smoothed only if it and everything after it is steady-state.
        smooth = steady[:count].copy()
        if L:
            smooth &= steady[np.minimum(np.arange(count) + L, steady.size - 1)]
        values = rows[:count].copy()
        if L and np.any(smooth):
            nu_use = np.where(steady, nu, 0.0)
            values[smooth] += fir(nu_use, g.taps, count)[smooth]
        sigmas = row_sigmas_[:count].copy()
        if full:
            sigmas[smooth] = g.sigmas[L]
        else:
            ahead = np.minimum(nu.size - 1 - np.arange(count), L)
            sigmas[smooth] = g.sigmas[ahead[smooth]]
        return values, sigmas
