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

from microforce.estimate import kernels
from microforce.estimate.design import Design, row_sigmas

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LagGains:
    """The fixed-lag taps of one design's output rows, and the σ for each look-ahead."""

    lag: int
    taps: FloatArray  # (L, q): taps[i-1, r] multiplies ν(k+i) for row r
    sigmas: FloatArray  # (L + 1, q): σ of each row with j = 0..L samples of look-ahead
    state_taps: FloatArray  # (L, n): W_i itself (for the covariance of corrections)
    taps_t: FloatArray  # (q, L): taps transposed, each row's contiguous (the compiled FIR)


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
            taps_t=np.ascontiguousarray((W @ rows.T).T),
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
        # The compiled steady path's buffers (`steady_buffers`): while `_buffered` is not
        # None the held samples are their first `_buffered` rows, not `_rows` etc.
        self._buffered: int | None = None
        self._buf_rows = np.zeros((0, q))
        self._buf_nu = np.zeros(0)

    @property
    def held(self) -> int:
        if self._buffered is not None:
            return self._buffered
        return int(self._innovations.size)

    def steady_buffers(self, n: int) -> tuple[FloatArray, FloatArray, int] | None:
        """Buffers (rows (cap, q), innovations (cap,)) with the held samples at their start
        and room for n more, and how many are held: for the compiled steady path
        (`kernels.steady_frame`), which writes the new samples after them, releases some and
        moves the rest to the start (`kept` says how many). None unless every held sample
        ran the steady-state filter."""
        h = self._buffered
        if h is None:
            held = self.steady_held()
            if held is None:
                return None
            h = int(held[1].size)
            self._grow(h + n, held)
            self._buffered = h
        elif self._buf_nu.size < h + n:
            self._grow(h + n, (self._buf_rows[:h], self._buf_nu[:h]))
        return self._buf_rows, self._buf_nu, h

    def _grow(self, need: int, held: tuple[FloatArray, FloatArray]) -> None:
        rows, nu = held
        h = nu.size
        if self._buf_nu.size < need:
            cap = max(2 * need, 1024)
            buf_rows = np.empty((cap, self._buf_rows.shape[1]))
            buf_nu = np.empty(cap)
            buf_rows[:h] = rows
            buf_nu[:h] = nu
            self._buf_rows, self._buf_nu = buf_rows, buf_nu
        else:
            self._buf_rows[:h] = rows
            self._buf_nu[:h] = nu

    def steady(self) -> bool:
        """Whether every held sample ran the steady-state filter."""
        if self._buffered is None and not self._all_steady:
            self._all_steady = bool(self._steady.all())
        return self._buffered is not None or self._all_steady

    def kept(self, held: int) -> None:
        """The compiled steady path left `held` samples at the buffers' start."""
        self._buffered = held

    def push(
        self,
        rows: FloatArray,
        sigmas: FloatArray,
        innovations: FloatArray,
        steady: npt.NDArray[np.bool_],
        limit: int | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Add N samples (posterior rows, their σ, innovations, whether each ran the
        steady-state filter); return (values, sigmas) of the oldest held ones whose L
        following samples are now in (at most `limit` of them: the caller releases whole
        frames). Samples of the time-varying phase (not `steady`) are released unsmoothed,
        with their own σ."""
        L = self.gains.lag
        self._sync()
        all_rows = np.concatenate([self._rows, rows])
        all_sig = np.concatenate([self._sigmas, sigmas])
        all_nu = np.concatenate([self._innovations, innovations])
        all_steady = np.concatenate([self._steady, steady])
        count = max(0, all_nu.size - L)
        if limit is not None:
            count = max(0, min(count, limit))
        values, sig = self._release(all_rows, all_sig, all_nu, all_steady, count, full=True)
        self._rows = all_rows[count:].copy()
        self._sigmas = all_sig[count:].copy()
        self._innovations = all_nu[count:].copy()
        self._steady = all_steady[count:].copy()
        self._all_steady = bool(self._steady.all())
        return values, sig

    def push_steady(
        self, rows: FloatArray, innovations: FloatArray, limit: int | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """`push` for steady-state samples only: the fast path (one compiled call, the σ a
        shared read-only array)."""
        L = self.gains.lag
        n = innovations.size
        self._sync()
        if L == 0 and self.held == 0 and limit is None:
            return rows, self._sigma_tile(n, 0)
        held = self.steady_held()
        if held is None or self.held + n <= L:
            return self.push(
                rows, self._sigma_tile(n, 0), innovations, np.ones(n, dtype=bool), limit
            )
        count = self.held + n - L
        if limit is not None:
            count = max(0, min(count, limit))
        c = np.ascontiguousarray  # the kernel is compiled for contiguous arrays only
        values, all_rows, all_nu = kernels.lag_release(
            self.gains.taps_t, *held, c(rows), c(innovations), count
        )
        self.keep_steady(all_rows[count:], all_nu[count:])
        return values.T, self._sigma_tile(count, L)

    def steady_held(self) -> tuple[FloatArray, FloatArray] | None:
        """The held posterior rows and innovations (contiguous) if every held sample ran the
        steady-state filter, else None: a compiled filter-and-lag carries on from them."""
        self._sync()
        if not self._all_steady:
            self._all_steady = bool(self._steady.all())
            if not self._all_steady:
                return None
        rows, nu = self._rows, self._innovations
        if not (rows.flags.c_contiguous and nu.flags.c_contiguous):
            rows, nu = self._rows, self._innovations = (
                np.ascontiguousarray(rows),
                np.ascontiguousarray(nu),
            )
        return rows, nu

    def keep_steady(self, rows: FloatArray, innovations: FloatArray) -> None:
        """Hold these samples next, all of the steady-state filter (their σ and steady flags
        are implied until `push` or `drain` needs them: `_sync`)."""
        self._rows = rows
        self._innovations = innovations
        self._all_steady = True

    def _sync(self) -> None:
        """The held samples as arrays of their own (out of the steady path's buffers), and
        their σ and steady flags as long as they are (`keep_steady` leaves them implied)."""
        h = self._buffered
        if h is not None:
            self._rows = self._buf_rows[:h].copy()
            self._innovations = self._buf_nu[:h].copy()
            self._buffered = None
            self._all_steady = True
        if self._all_steady and self._steady.shape[0] != self.held:
            self._sigmas = np.array(self._sigma_tile(self.held, 0))
            self._steady = np.ones(self.held, dtype=bool)

    def _sigma_tile(self, n: int, lag: int) -> FloatArray:
        """The steady σ of every row for n samples with `lag` samples of look-ahead (a shared
        read-only array, column-major: each row's σ a contiguous column)."""
        key = (n, lag)
        found = self._tiles.get(key)
        if found is None:
            found = np.asfortranarray(np.tile(self.gains.sigmas[lag], (n, 1)))
            found.flags.writeable = False
            if len(self._tiles) < 16:
                self._tiles[key] = found
        return found

    def drain(self) -> tuple[FloatArray, FloatArray]:
        """Release every held sample with the look-ahead there is (a stream's end, a gap)."""
        self._sync()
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
