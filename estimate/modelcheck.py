"""The model check: does a filter's own innovation sequence look like its model says?

Under its model a steady-state Kalman filter's innovations ν are white with variance
S = H P⁻ Hᵀ + R. On a sliding window of the last `WINDOW_S` seconds of steady-state samples
the check computes

- ``nis_ratio`` = mean(ν²) / S, the normalised innovation squared against its expected 1;
- the autocorrelation ρ_l of ν/√S at lags 1..`LAGS` and Ljung–Box's Q = N(N+2) Σ ρ_l²/(N-l),
  χ² with LAGS degrees of freedom if ν is white;

and says ``white`` when Q is below its 1 - `ALPHA` quantile or no |ρ_l| exceeds
`MATERIAL_RHO` (a departure too small to matter is not one: the random-walk filter's own
innovations on a constant force, which its model does not describe exactly, have |ρ_1| up to
~0.067), and ``ok`` when white and |nis_ratio - 1| ≤ `NIS_TOL`. A failing window starts an
*episode*, which ends only after `RECOVER_S` of passing windows. The sums are kept per block
(one compiled call, `kernels.lag_products`), so the check costs a few numpy calls per frame.

During an episode, the σ the estimator publishes is no longer its error bar: the excess
innovation variance measured, (nis_ratio - 1) S, is what the model fails to predict, and a
filter that trusts its model leaves that much error in its estimate. So the published σ
becomes √(σ² + e S c²), e the largest excess of the episode's windows, c = 1 for the
deflection (m per m) and 1/(k1 G(1)) for the force (the static force per metre of
deflection), until the episode ends (`Pipeline` applies it). A warning is logged once per episode
(`ModelCheck.update` returns the transition).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from microforce.estimate import kernels

FloatArray = npt.NDArray[np.float64]
WINDOW_S = 0.2
LAGS = 10
ALPHA = 1e-6
NIS_TOL = 0.15
MATERIAL_RHO = 0.08
JUDGE_EVERY_S = 0.1
"""The window is judged at most every 100 ms of samples (its sums are kept every block)."""
RECOVER_S = 1.0
"""An episode ends after this long of windows that pass (a model error shows most in
transients, while the bias it leaves lasts)."""
MIN_SAMPLES = 1000
Q_LIMIT = 46.863046846784385
"""χ²(LAGS)'s upper-ALPHA point, ``scipy.special.chdtri(LAGS, ALPHA)`` (a test holds them
equal): importing scipy.special was ~45 ms of every estimating command's start-up."""


@dataclass(frozen=True)
class CheckResult:
    """The check over one window (or a whole run)."""

    nis_ratio: float
    white: bool
    ok: bool
    ljung_box_q: float
    max_abs_autocorrelation: float
    samples: int

    def to_dict(self) -> dict[str, object]:
        return {
            "nis_ratio": round(self.nis_ratio, 4),
            "white": self.white,
            "ok": self.ok,
            "ljung_box_q": round(self.ljung_box_q, 2),
            "max_abs_autocorrelation": round(self.max_abs_autocorrelation, 4),
            "samples": self.samples,
        }

    @property
    def excess(self) -> float:
        """The innovation variance beyond the model's, in units of S (0 while it passes)."""
        return 0.0 if self.ok else max(self.nis_ratio - 1.0, 0.0)


def judge(sum_sq: float, sums_lag: FloatArray, count: int) -> CheckResult:
    """The verdict from Σν²/S, Σ ν(k)ν(k-l)/S (l = 1..LAGS) over `count` samples."""
    nis = sum_sq / count
    q, max_rho = kernels.ljung_box(sum_sq, sums_lag, count)
    white = q <= Q_LIMIT or max_rho <= MATERIAL_RHO
    ok = white and abs(nis - 1.0) <= NIS_TOL
    return CheckResult(nis, white, ok, q, max_rho, count)


class ModelCheck:
    """The sliding-window check of one innovation stream (see the module docstring)."""

    def __init__(self, *, rate_hz: float) -> None:
        self.window_samples = max(MIN_SAMPLES, round(WINDOW_S * rate_hz))
        self._blocks: deque[tuple[int, float, FloatArray]] = deque()
        self._count = 0
        self._sum_sq = 0.0
        self._sums = np.zeros(LAGS)
        self._tail = np.zeros(0)  # the last LAGS normalised innovations (for lags across blocks)
        self.result: CheckResult | None = None
        self.failing = False
        self.episodes = 0
        self.recover_samples = round(RECOVER_S * rate_hz)
        self.judge_every = max(1, round(JUDGE_EVERY_S * rate_hz))
        self._pending = np.empty(2 * self.judge_every)  # innovations not folded in yet
        self._pending_n = 0
        self._passing_for = 0  # samples of passing windows in the current episode
        self._peak_excess = 0.0
        # The whole run (offline report): every steady-state sample seen.
        self._run_count = 0
        self._run_sq = 0.0
        self._run_sums = np.zeros(LAGS)
        self.windows = 0
        self.windows_failed = 0

    def restart(self) -> None:
        """Forget the window (after a reset or a swapped design); keep the run totals."""
        self._blocks.clear()
        self._pending_n = 0
        self._count, self._sum_sq = 0, 0.0
        self._sums = np.zeros(LAGS)
        self._tail = np.zeros(0)

    def update(self, normalised: FloatArray, scale: float = 1.0) -> str | None:
        """Add steady-state innovations × `scale` (so that each is divided by its standard
        deviation under the model, √S); return "failed" or "recovered" when the verdict
        changes, else None.

        They are gathered until `judge_every` samples have come (one multiply into a buffer
        per call), then folded into the window's sums and judged."""
        n = normalised.size
        if n == 0:
            return None
        if self._pending_n + n > self._pending.size:
            self._pending = np.concatenate([self._pending[: self._pending_n], normalised * scale])
            self._pending_n = self._pending.size
        else:
            np.multiply(normalised, scale, out=self._pending[self._pending_n : self._pending_n + n])
            self._pending_n += n
        if self._pending_n < self.judge_every:
            return None
        e = self._pending[: self._pending_n].copy()
        self._pending = np.empty(2 * self.judge_every)
        self._pending_n = 0
        return self._fold(e)

    def _fold(self, e: FloatArray) -> str | None:
        products = kernels.lag_products(self._tail, e, LAGS)  # one compiled call
        sq, sums = float(products[0]), products[1:]
        if e.size >= LAGS:
            self._tail = e[-LAGS:].copy()
        else:
            self._tail = np.concatenate([self._tail, e])[-LAGS:]
        self._blocks.append((e.size, sq, sums))
        self._count += e.size
        self._sum_sq += sq
        self._sums += sums
        self._run_count += e.size
        self._run_sq += sq
        self._run_sums += sums
        while self._blocks and self._count - self._blocks[0][0] >= self.window_samples:
            n, s_sq, lag_sums = self._blocks.popleft()
            self._count -= n
            self._sum_sq -= s_sq
            self._sums -= lag_sums
        if self._count < self.window_samples:
            return None
        judged = e.size
        self.result = judge(self._sum_sq, self._sums, self._count)
        self.windows += 1
        if not self.result.ok:
            self.windows_failed += 1
            self._passing_for = 0
            self._peak_excess = max(self._peak_excess, self.result.excess)
            if not self.failing:
                self.failing = True
                self.episodes += 1
                return "failed"
            return None
        if self.failing:
            self._passing_for += judged
            if self._passing_for >= self.recover_samples:
                self.failing = False
                self._peak_excess = 0.0
                return "recovered"
        return None

    def excess(self) -> float:
        """The largest (nis_ratio - 1)⁺ of the episode while there is one, else 0 (see the
        module docstring)."""
        return self._peak_excess if self.failing else 0.0

    def status(self) -> dict[str, object]:
        """``model_check`` for status: the last window's verdict (ok until a window is full)."""
        if self.result is None:
            return {"nis_ratio": None, "white": True, "ok": True, "samples": self._count}
        return self.result.to_dict() | {"episodes": self.episodes}

    def run_result(self) -> dict[str, object]:
        """The check for the whole run (offline): the totals, and how many windows failed.

        ``ok`` for a run means no window failed; ``nis_ratio`` and ``white`` are the whole
        run's (its Ljung-Box over every sample)."""
        if self._run_count < MIN_SAMPLES:
            return {"nis_ratio": None, "white": True, "ok": True, "samples": self._run_count}
        whole = judge(self._run_sq, self._run_sums, self._run_count)
        return {
            "nis_ratio": round(whole.nis_ratio, 4),
            "white": whole.white,
            "ok": self.windows_failed == 0 and whole.ok,
            "ljung_box_q": round(whole.ljung_box_q, 2),
            "max_abs_autocorrelation": round(whole.max_abs_autocorrelation, 4),
            "samples": self._run_count,
            "windows": self.windows,
            "windows_failed": self.windows_failed,
            "episodes": self.episodes,
        }
