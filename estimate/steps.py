"""Force steps: a Willsky–Jones generalized-likelihood-ratio detector on a slow reference filter.

The piecewise-constant force model runs a steady-state filter whose force barely moves (a
random walk of intensity `REFERENCE_Q_N2`: its static noise is near the least-squares bound)
and watches its innovations for steps. A force step of size b at sample j adds a known
signature to everything that filter computes (its gain is constant, so the signature depends
only on the age k - j)::

    innovation  ν(k) = ν₀(k) + b ρ(k-j)            ρ(a) = H Fᵃ g,  F = A (I - K H)
    posterior   x(k|k) = x - e₀(k) - b φ(k-j)       φ(a) = (I - K H) Fᵃ g
    smoothed    x(k|k+L) = ...     - b φ_L(k-j)     φ_L(d) = φ(d) - Σᵢ Wᵢ ρ(d+i),  d ≥ -L

(g: a unit step of the force state, in the filter's coordinates; Wᵢ the fixed-lag taps). For
each candidate onset j in the last `WINDOW` samples the detector keeps
C(k, j) = Σ_{i=j..k} ρ(i-j) ν(i) / S, with I(a) = Σ_{i≤a} ρ(i)² / S:

    b̂(k, j) = C / I (least squares, exact given j),   T(k, j) = C² / I  (χ²₁ if no step)

An alarm is raised when max_j T > `TRACK_THRESHOLD`; it is a step once T crosses `THRESHOLD`;
the onset is then refined (the argmax over
±`REFINE` samples, as more samples come in) for `CONFIRM` samples (at least the lag), after
which the step is confirmed and kept as a *correction*: the estimate from then on is the
reference filter's plus φ(k - ĵ) b̂(k), with b̂ refined by every further sample. That is the
reference filter restarted from the refined onset with the force's prior opened, in closed
form (the signatures are the restart's effect), so no per-sample Python runs. An older
correction is frozen (its b̂ kept) when a newer one is confirmed; a correction is dropped
once its signatures have died out (`SIGNATURE_TOL`). A *reseed* is a correction at a
chosen sample with a prior on b (after the filter was started from another filter's state,
which carries the steps found before: their corrections end there, `end_corrections`).
Where steps are not published (`process`'s `quiet`: a fallback) an alarm is a *shadow* one:
followed, confirmed and fitted like any other, not counted or listed.

The per-sample recursions are compiled kernels (estimate/steps_kernels.py), called per
block; an alarm or a confirmation inside a block splits it there, never into single
samples.
"""

from __future__ import annotations

import weakref
from collections import deque
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from microforce.estimate import steps_kernels as kernels
from microforce.estimate.design import Design
from microforce.estimate.lag import lag_gains
from microforce.estimate.steps_kernels import coarse_scan, step_residuals

FloatArray = npt.NDArray[np.float64]
ArrayOrFloat = TypeVar("ArrayOrFloat", float, FloatArray)
BoolArray = npt.NDArray[np.bool_]

REFERENCE_Q_N2 = 1e-15
"""The reference filter's force random walk (N²/sample): slow, so static noise ≈ 2 µN."""
WINDOW = 500
"""Candidate onsets: the last WINDOW samples (20 ms at 25 kHz)."""
STRIDE = 4
"""Alarms are looked for on onsets every STRIDE samples (the cost is ∝ WINDOW / STRIDE per
sample); the onset is then refined sample by sample."""
THRESHOLD = 34.0
"""A step is detected when T crosses THRESHOLD (χ²₁). At 30, F = 0 under 15 V steps twice a
second gave 2 false steps in 300 s (each restart after a voltage transient is a new chance);
at 34, none in 300 s (`microforce bench accuracy --only piecewise`)."""
TRACK_THRESHOLD = 16.0
"""An alarm (a candidate followed and refined) starts when max T > TRACK_THRESHOLD; it
becomes a step if T then crosses THRESHOLD, and is dropped if T falls below
REVOKE_THRESHOLD or MAX_PENDING samples pass first."""
REVOKE_THRESHOLD = 8.0
MAX_PENDING = 250
PUBLISH_MID = 24.0
PUBLISH_WIDTH = 2.0
"""While followed, the candidate's b̂ is published × 1/(1 + exp(-(T - PUBLISH_MID) /
PUBLISH_WIDTH)): its probability of being a step, roughly (T = 16: 0.02, 30: 0.95)."""
CONFIRM = 50
"""Samples after an alarm during which the onset is refined (at least the lag)."""
REFINE = 10
"""The onset is refined within ±REFINE samples of the alarm's."""
MIN_AGE = 6
"""Onsets younger than this are not tested: the force reaches the measurement after 2 samples
and a b̂ from fewer samples is too wild (a chance alarm there would publish it)."""
REFINE_MIN_AGE = 12
"""The onset published while an alarm is refined is at least this old: an alarm can come
from a younger onset, but a b̂ fitted on so few samples is too wild to publish."""
SHRINK = 10.0
"""b̂ of a detected step is published as b̂ T/(T + SHRINK): a step found by crossing a
threshold is, near it, one whose noise pushed it up (its raw b̂ is biased away from 0); the
factor fades as evidence grows (T = 30: ×0.75, T = 1000: ×0.99)."""
SIGNATURE_TOL = 1e-3
"""A correction is dropped once its signatures are below this fraction of their peak."""
MAX_CORRECTIONS = 8
MAX_SEGMENT = 1024
"""Longer frames are taken this many samples at a time (the per-segment arrays, a pending
alarm's (2 REFINE + 1, n) sums among them, stay bounded)."""


_NO_PENDING = np.zeros(2 * REFINE + 1)
_NO_PENDING.flags.writeable = False


@dataclass(frozen=True, eq=False)
class Signatures:
    """The data-independent responses of one design (and lag) to a unit force step."""

    rho: FloatArray  # (A,): innovation signature ρ(a) (m per N)
    info: FloatArray  # (A,): I(a) = Σ_{i≤a} ρ(i)² / S
    post: FloatArray  # (A, q): φ(a) on the output rows (posterior)
    smooth: FloatArray  # (A + L, q): φ_L(d) for d = -L..A-1, index d + L
    lag: int
    S: float

    @property
    def length(self) -> int:
        return int(self.rho.size)


_SIGNATURES: weakref.WeakKeyDictionary[Design, dict[int, Signatures]] = weakref.WeakKeyDictionary()


def signatures(d: Design, lag: int) -> Signatures:
    """ρ, I, φ and φ_L of `d` (force mode) for a lag of `lag` samples (cached)."""
    per_design = _SIGNATURES.setdefault(d, {})
    found = per_design.get(lag)
    if found is not None:
        return found
    assert d.C_force is not None
    n = d.n
    I_KH = np.eye(n) - np.outer(d.K, d.H[0])
    F = d.A @ I_KH
    unit = np.zeros(n)
    unit[d.n_plant] = 1.0
    g = d.T @ unit
    rows = d.rows
    # Iterate until the signatures have died out (the reference filter has absorbed it).
    chunk = 4096
    rho_parts: list[FloatArray] = []
    post_parts: list[FloatArray] = []
    x = g.copy()
    peak = 0.0
    for _ in range(64):
        block = np.empty((chunk, n))
        kernels.iterate(F, x, block)
        rho_parts.append(block @ d.H[0])
        post_parts.append(block @ (rows @ I_KH).T)
        peak = max(peak, float(np.max(np.abs(post_parts[-1][:, 1]))))
        if np.max(np.abs(post_parts[-1][-256:, 1])) < SIGNATURE_TOL * peak:
            break
    rho = np.concatenate(rho_parts)
    post = np.concatenate(post_parts)
    last = int(np.nonzero(np.abs(post[:, 1]) >= SIGNATURE_TOL * peak)[0][-1]) + 1
    rho, post = rho[:last], post[:last]
    S = d.innovation_var_m2
    info = np.cumsum(rho**2) / S
    smooth = np.zeros((last + lag, rows.shape[0]))
    smooth[lag:] = post
    if lag:
        taps = lag_gains(d, rows, lag).taps  # (L, q)
        padded = np.concatenate([np.zeros(lag), rho, np.zeros(lag)])
        for r in range(rows.shape[0]):
            # Σ_{i=1..L} taps[i-1] ρ(d+i), d = -L..A-1 → padded index d + L + i
            smooth[:, r] -= np.correlate(padded[1:], taps[:, r], mode="valid")[: last + lag]
    found = Signatures(rho=rho, info=info, post=post, smooth=smooth, lag=lag, S=S)
    per_design[lag] = found
    return found


def shrink(C: ArrayOrFloat, info: ArrayOrFloat, detected: bool) -> ArrayOrFloat:
    """b̂ = C / I, shrunk by T/(T + SHRINK) for a detected step (see `SHRINK`)."""
    if not detected:
        return C / info
    return C * C * C / (info * (C * C + SHRINK * info))


@dataclass
class Correction:
    """A confirmed step (or a reseed): its onset, the sums for b̂, or b̂ once frozen."""

    onset: int
    created: int  # the sample at which it was confirmed (or reseeded)
    C: float = 0.0  # Σ ρ(i - j) ν'(i) / S over the samples seen
    prior_info: float = 0.0  # 1/σ² of a prior on b (a reseed), 0 for a detected step
    frozen_b: float | None = None
    frozen_var: float = 0.0
    frozen_at: int = -1  # from this sample on, b̂ is frozen_b
    detected: bool = True
    detected_at: int = -1  # the sample at which its statistic crossed THRESHOLD
    shadow: bool = False  # a step of a quiet stretch: fitted, not published
    until: int = 2**62  # it applies to the samples before this one (see `end_corrections`)


@dataclass
class Pending:
    """An alarm being followed: its sample, its onset, the refined onset, and when (if) its
    statistic crossed the threshold."""

    alarm: int
    alarm_onset: int
    onset: int
    candidates: npt.NDArray[np.int64]  # the onsets its posterior spreads over
    detected: int | None = None
    shadow: bool = False  # raised where steps are not published (see `StepDetector.process`)


@dataclass
class StepOutput:
    """Per-sample results of one block (arrays indexed from the block's first sample)."""

    start: int  # absolute index of the block's first sample
    residual: FloatArray  # ν minus the corrections' predictions: what the detector tests
    net: FloatArray  # that minus the pending alarm's prediction too: the model's innovations
    live_onset: npt.NDArray[np.int64]  # onset of the correction live after each sample, -1
    b_live: FloatArray  # its b̂ after that sample
    var_live: FloatArray
    pend_onset: npt.NDArray[np.int64]  # the pending alarm's most likely onset, -1 if none
    pend_candidates: npt.NDArray[np.int64]  # (N, 2 REFINE + 1): its candidate onsets, -1
    pend_wb: FloatArray  # (N, 2 REFINE + 1): each candidate's published share of b̂
    var_pend: FloatArray
    alarms: list[int] = field(default_factory=list)  # absolute samples of alarms
    confirmed: list[Correction] = field(default_factory=list)

    @staticmethod
    def last_sample(k: int, live_onset: int, b_live: float, var_live: float) -> StepOutput:
        """The record of sample k alone, with no alarm pending (what a drain reads of the
        last block when `StepDetector.frame_done` ran it)."""
        R = 2 * REFINE + 1
        return StepOutput(
            start=k,
            residual=np.zeros(1),
            net=np.zeros(1),
            live_onset=np.array([live_onset], dtype=np.int64),
            b_live=np.array([b_live]),
            var_live=np.array([var_live]),
            pend_onset=np.full(1, -1, dtype=np.int64),
            pend_candidates=np.full((1, R), -1, dtype=np.int64),
            pend_wb=np.zeros((1, R)),
            var_pend=np.zeros(1),
        )


class StepDetector:
    """The GLR step detector and its corrections, for one reference filter and lag."""

    def __init__(self, d: Design, lag: int, *, threshold: float = THRESHOLD) -> None:
        self.sig = signatures(d, lag)
        self.lag = lag
        self.threshold = threshold
        self.confirm = max(CONFIRM, lag)
        self.k = 0  # absolute index of the next sample
        self.min_onset = 0
        # C(k-1, j) of the coarse onsets still in reach: j = _carry_first + STRIDE i (the
        # coarse onsets are the multiples of STRIDE, so a segment's are a slice of them).
        self._carry = np.zeros(0)
        self._carry_first = 0
        self._refine: FloatArray | None = None  # C(k-1, j) of the pending alarm's candidates
        self._history = np.zeros(0)  # the last WINDOW + REFINE residuals, up to sample k-1
        self._pend_prev = np.zeros(2 * REFINE + 1)  # the pending candidates' shares, last sample
        self.corrections: list[Correction] = []
        self._frozen_key: list[tuple[int, int, float | None, int]] = []
        none = np.zeros(0, dtype=np.int64)
        self._frozen_cache = (none, np.zeros(0), np.zeros(0), none, none)
        self.pending: Pending | None = None
        self.steps = 0
        self.revoked = 0
        self.found: deque[tuple[int, int]] = deque(maxlen=64)
        """(onset, detected_at) of the latest confirmed steps."""
        # ρ/S and 1/I per age (1/I only where a candidate is tested), as the scan reads them.
        ages = np.arange(self.sig.length)
        tested = (ages >= MIN_AGE) & (ages < min(WINDOW, self.sig.length))
        inv_info = np.where(tested, 1.0 / np.maximum(self.sig.info, 1e-300), 0.0)
        self._rho_over_S = kernels.by_phase(self.sig.rho / self.sig.S, STRIDE)
        self._inv_info = kernels.by_phase(inv_info, STRIDE)
        self._max_age = min(WINDOW, self.sig.length)
        self.segments = 0
        self.longest_segment = 0
        """Segments processed, and the longest (at most `MAX_SEGMENT` samples)."""
        # `frame_args`' output buffers (the history, the carried sums), two pairs used in
        # turn: a frame reads the arrays the one before wrote.
        rows = -(-(WINDOW + MAX_SEGMENT) // STRIDE) + 1
        self._frame_buffers = [(np.empty(WINDOW + REFINE), np.empty(rows)) for _ in range(2)]
        self._frame_turn = 0
        self._frame_live: Correction | None = None

    # --- corrections -------------------------------------------------------------------
    def live(self) -> Correction | None:
        for c in reversed(self.corrections):
            if c.frozen_b is None:
                return c
        return None

    def b_hat(self, c: Correction, k: int) -> tuple[float, float]:
        """b̂ and its variance for correction c with the samples up to k (absolute)."""
        if c.frozen_b is not None:
            return c.frozen_b, c.frozen_var
        age = min(k - c.onset, self.sig.length - 1)
        info = (float(self.sig.info[age]) if age >= 0 else 0.0) + c.prior_info
        if info <= 0:
            return 0.0, float("inf")
        return shrink(c.C, info, c.detected), 1.0 / info

    def _freeze_live(self, at: int) -> None:
        for c in self.corrections:
            if c.frozen_b is None:
                c.frozen_b, c.frozen_var = self.b_hat(c, at - 1)
                c.frozen_at = at

    def reseed(self, onset: int, prior_var_n2: float) -> None:
        """Start a correction at `onset` (the next sample) with a prior N(0, prior_var) on b:
        the reference filter was (re)started there from another estimate that good."""
        self._freeze_live(onset)
        self.corrections.append(
            Correction(
                onset=onset,
                created=onset,
                prior_info=1.0 / max(prior_var_n2, 1e-30),
                detected=False,
            )
        )
        self.pending = None
        self._carry = np.zeros(0)
        self._refine = None
        self.min_onset = onset + 1

    def end_corrections(self, at: int) -> None:
        """The reference filter restarts at sample `at` from another filter's state, which
        carries every step so far: the corrections apply to the samples before `at` only
        (estimates still held for the lag among them)."""
        self._freeze_live(at)
        for c in self.corrections:
            c.until = min(c.until, at)

    def restart(self, at: int) -> None:
        """Forget everything (a reset, a gap, a swapped design): the next sample is `at`."""
        self.k = at
        self.min_onset = at
        self._carry = np.zeros(0)
        self._refine = None
        self._history = np.zeros(0)
        self.corrections = []
        self.pending = None

    def _trim(self) -> None:
        A = self.sig.length
        self.corrections = [c for c in self.corrections if self.k - c.onset < A]
        while len(self.corrections) > MAX_CORRECTIONS:
            self.corrections.pop(0)

    # --- the block path ----------------------------------------------------------------
    def _refine_sums(self, onsets: npt.NDArray[np.int64], residual: FloatArray) -> FloatArray:
        """C(k, j) for onsets j (absolute) against the samples k0 .. k0+n-1 of `residual`,
        starting from the carried sums (or, at a new alarm, from the residual history):
        (len(onsets), n)."""
        C = np.empty((onsets.size, residual.size))
        carried = self._refine
        kernels.refine_sums(
            onsets, np.ascontiguousarray(residual), self.k, self.sig.rho, self.sig.S,
            self._history, carried is not None,
            carried if carried is not None else np.zeros(onsets.size), C,
        )  # fmt: skip
        return C

    def _carried(self, first_onset: int, count: int) -> FloatArray:
        """The carried sums of the `count` coarse onsets from `first_onset` on (0 for one
        not carried)."""
        carried = np.zeros(count)
        if self._carry.size:
            shift = (first_onset - self._carry_first) // STRIDE
            src = self._carry[max(shift, 0) :]
            dst = max(-shift, 0)
            take = min(src.size, count - dst)
            if take > 0:
                carried[dst : dst + take] = src[:take]
        return carried

    def process(self, nu: FloatArray, *, quiet: BoolArray | None = None) -> StepOutput:
        """Run the detector over the innovations ν of the next len(ν) samples.

        `quiet` marks samples where no step is published (a voltage transient, a fallback):
        an alarm raised there is a *shadow* one, followed and confirmed like any other (its
        correction fitted, so that the residuals stay those of the best model of the data,
        which the model check watches) but not counted, listed or kept in `found`; an alarm
        raised before such a stretch is confirmed and published as usual.
        """
        self._trim()
        N = nu.size
        out = StepOutput(
            start=self.k,
            residual=np.empty(N),
            net=np.empty(N),
            live_onset=np.full(N, -1, dtype=np.int64),
            b_live=np.zeros(N),
            var_live=np.zeros(N),
            pend_onset=np.full(N, -1, dtype=np.int64),
            pend_candidates=np.full((N, 2 * REFINE + 1), -1, dtype=np.int64),
            pend_wb=np.zeros((N, 2 * REFINE + 1)),
            var_pend=np.zeros(N),
        )
        start = 0
        while start < N:
            start = self._segment(nu, start, quiet, out)
        return out

    def _segment(
        self, nu_block: FloatArray, start: int, quiet: BoolArray | None, out: StepOutput
    ) -> int:
        """Process samples from `start` until the block's end or the next event (an alarm, a
        confirmation); return where to continue."""
        sig = self.sig
        k0 = self.k
        nu = np.ascontiguousarray(nu_block[start : start + MAX_SEGMENT])  # bounded pieces
        n = nu.size
        self.segments += 1
        self.longest_segment = max(self.longest_segment, n)
        # The residual r = ν minus the frozen corrections minus the live one's b̂ as known
        # after the sample before; the live one's b̂ is fitted on ν minus the frozen ones.
        frozen_onsets, frozen_b, _, _, frozen_until = self.frozen_arrays()
        live = self.live()
        residual = np.empty(n)
        C_live = np.empty(n)
        b_live = np.empty(n)
        var_live = np.empty(n)
        step_residuals(
            nu,
            k0,
            sig.rho,
            sig.info,
            sig.S,
            frozen_onsets,
            frozen_b,
            frozen_until,
            -1 if live is None else live.onset,
            0.0 if live is None else live.C,
            0.0 if live is None else live.prior_info,
            live is not None and live.detected,
            0.0 if live is None else self.b_hat(live, k0 - 1)[0],
            SHRINK,
            residual,
            C_live,
            b_live,
            var_live,
        )
        # Candidate statistics for the coarse onsets in the window, on the residuals.
        phase = (-(k0 - WINDOW)) % STRIDE
        first_onset = k0 - WINDOW + phase
        rows = -(-(WINDOW - phase + n) // STRIDE)  # coarse onsets up to k0 + n - 1
        carried = self._carried(first_onset, rows)
        C_end = np.empty(rows)
        end = n
        event: tuple[str, int, int] | None = None
        shadow = False
        p = self.pending
        if p is None:
            end, hit, onset = coarse_scan(
                residual, n, k0, first_onset, STRIDE, carried, self._rho_over_S,
                self._inv_info, MIN_AGE, self._max_age, self.min_onset, TRACK_THRESHOLD,
                True, C_end,
            )  # fmt: skip
            if hit >= 0:
                event = ("alarm", hit, onset)
                shadow = quiet is not None and bool(quiet[start + hit])
        else:
            # The pending alarm's onset, sample by sample: a posterior over the onsets within
            # ±REFINE of the alarm's that are old enough by then (∝ exp(T/2)); its most
            # likely one decides detection and confirmation, the estimate uses them all (an
            # onset one sample off costs ~28 µN over 50 ms; the mixture hedges).
            onsets_r = p.candidates
            C_r = self._refine_sums(onsets_r, residual)
            span = slice(start, start + n)
            pend_prev = self._pend_prev.copy()
            refine = np.empty(onsets_r.size)
            result = np.empty(4, dtype=np.int64)
            kernels.pending_segment(
                residual, k0, onsets_r, C_r, sig.info, sig.rho, REFINE_MIN_AGE, self.min_onset,
                self.threshold, -1 if p.detected is None else p.detected, p.alarm, self.confirm,
                REVOKE_THRESHOLD, MAX_PENDING, PUBLISH_MID, PUBLISH_WIDTH, pend_prev,
                out.pend_onset[span], out.pend_candidates[span], out.pend_wb[span],
                out.var_pend[span], out.net[span], refine, result,
            )  # fmt: skip
            end, outcome = int(result[0]), int(result[1])
            if outcome:
                event = ("confirm" if outcome == 1 else "revoke", end - 1, -1)
            if result[2] >= 0:
                p.detected = int(result[2])
            self._pend_prev = pend_prev
            p.onset = int(result[3])
            self._refine = refine
            coarse_scan(
                residual, end, k0, first_onset, STRIDE, carried, self._rho_over_S,
                self._inv_info, MIN_AGE, self._max_age, self.min_onset, TRACK_THRESHOLD,
                False, C_end,
            )  # fmt: skip
        # Per-sample records up to `end`.
        span = slice(start, start + end)
        out.residual[span] = residual[:end]
        if p is None:
            out.net[span] = residual[:end]
            self._pend_prev = np.zeros(2 * REFINE + 1)
        if live is not None:
            out.live_onset[span] = live.onset
            out.b_live[span] = b_live[:end]
            out.var_live[span] = var_live[:end]
        # Carry the sums (and the residuals) to the sample after the segment: the onsets
        # still inside the window.
        kept = min(rows, max(0, -(-(k0 + end - WINDOW - first_onset) // STRIDE)))
        self._carry = C_end[kept:].copy()
        self._carry_first = first_onset + STRIDE * kept
        self._history = np.concatenate([self._history, residual[:end]])[-(WINDOW + REFINE) :]
        if live is not None:
            live.C = float(C_live[end - 1])
        self.k = k0 + end
        if event is not None:
            kind, i, onset = event
            if kind == "alarm":
                candidates = np.arange(onset - REFINE, onset + REFINE + 1)
                self.pending = Pending(
                    alarm=k0 + i,
                    alarm_onset=onset,
                    onset=onset,
                    candidates=candidates,
                    shadow=shadow,
                )
                self._refine = None
                self._pend_prev = np.zeros(2 * REFINE + 1)
                if not shadow:
                    out.alarms.append(k0 + i)
            elif kind == "confirm":
                correction = self._confirm()
                if not correction.shadow:
                    out.confirmed.append(correction)
            else:
                assert p is not None
                self.pending = None  # not a step after all: nothing is kept
                self._refine = None
                self.revoked += not p.shadow
        return start + end

    # --- one frame in one call (steps_kernels.switch_frame) ----------------------------------
    def frame_ready(self, n: int) -> bool:
        """Whether `switch_frame` can run the next n samples: no alarm pending, one segment."""
        return self.pending is None and n <= MAX_SEGMENT

    def frame_args(self) -> tuple[Any, ...]:
        """The detector's arguments of `steps_kernels.switch_frame` for the next frame (its
        signatures, corrections, carried sums and history; the output buffers)."""
        self._trim()
        sig = self.sig
        live = self._frame_live = self.live()
        if live is None:
            live_args: tuple[Any, ...] = (-1, 0.0, 0.0, False, 0.0)
        else:
            b_prev = self.b_hat(live, self.k - 1)[0]
            live_args = (live.onset, live.C, live.prior_info, live.detected, b_prev)
        self._frame_turn ^= 1
        history_out, carry_out = self._frame_buffers[self._frame_turn]
        return (
            sig.rho, sig.info, sig.S, *self.frozen_arrays(), *live_args, SHRINK, self._carry,
            self._carry_first, self._rho_over_S, self._inv_info, MIN_AGE, self._max_age,
            self.min_onset, TRACK_THRESHOLD, WINDOW, STRIDE, self._history, history_out,
            carry_out,
        )  # fmt: skip

    def frame_done(self, n: int, out_i: npt.NDArray[np.int64], out_f: FloatArray) -> int:
        """`switch_frame` ran the n samples (no alarm): carry its sums and history on.
        Returns the live correction's onset (-1: none)."""
        self.segments += 1
        self.longest_segment = max(self.longest_segment, n)
        history_out, carry_out = self._frame_buffers[self._frame_turn]
        self._carry_first = int(out_i[1])
        self._carry = carry_out[: out_i[2]]
        self._history = history_out[: out_i[3]]
        self._pend_prev = _NO_PENDING
        self.k += n
        if self._frame_live is None:
            return -1
        self._frame_live.C = float(out_f[0])
        return self._frame_live.onset

    def _confirm(self) -> Correction:
        """The pending alarm becomes the live correction (from the next sample on); the
        previous live one is frozen; the candidate sums start again after its onset."""
        assert self.pending is not None
        onset = self.pending.onset
        detected_at = self.pending.detected if self.pending.detected is not None else self.k
        refine = self._refine
        C_on = 0.0 if refine is None else float(refine[onset - self.pending.candidates[0]])
        shadow = self.pending.shadow
        self._freeze_live(self.k)
        correction = Correction(
            onset=onset, created=self.k, C=C_on, detected_at=detected_at, shadow=shadow
        )
        if not shadow:
            self.found.append((onset, detected_at))
            self.steps += 1
        self.corrections.append(correction)
        self.pending = None
        self._carry = np.zeros(0)
        self._refine = None
        self.min_onset = onset + 1
        return correction

    def correction_terms(
        self, m: npt.NDArray[np.int64], at: npt.NDArray[np.int64], out: StepOutput, *, full: bool
    ) -> tuple[FloatArray, FloatArray]:
        """The corrections' contribution to the estimates of samples m (absolute), each with
        what was known after sample `at` (index into `out`, the block that covered it):
        (len(m), q) values and variances. `full`: the estimates are smoothed with the whole
        lag (φ_L); else they are the posterior (φ, at a drain)."""
        sig = self.sig
        q = sig.post.shape[1]
        values = np.empty((m.size, q))
        var = np.empty((m.size, q))
        if m.size == 0:
            return values, var
        table, offset = (sig.smooth, sig.lag) if full else (sig.post, 0)
        onsets, b, bv, frozen_at, until = self.frozen_arrays()
        kernels.correction_terms(
            np.ascontiguousarray(m, dtype=np.int64),
            np.ascontiguousarray(at, dtype=np.int64),
            out.start, table, offset, onsets, b, bv, frozen_at, until,
            out.live_onset, out.b_live, out.var_live,
            out.pend_candidates, out.pend_wb, out.pend_onset, out.var_pend,
            values, var,
        )  # fmt: skip
        return values, var

    def frozen_arrays(
        self,
    ) -> tuple[
        npt.NDArray[np.int64], FloatArray, FloatArray, npt.NDArray[np.int64], npt.NDArray[np.int64]
    ]:
        """The frozen corrections as arrays: onsets, b̂, var(b̂), the sample they froze at,
        the sample they apply until
        (rebuilt only when they change)."""
        if not self.corrections and not self._frozen_key:
            return self._frozen_cache  # none, as cached
        frozen = [c for c in self.corrections if c.frozen_b is not None]
        key = [(c.onset, c.frozen_at, c.frozen_b, c.until) for c in frozen]
        if key != self._frozen_key:
            self._frozen_key = key
            self._frozen_cache = (
                np.array([c.onset for c in frozen], dtype=np.int64),
                np.array([c.frozen_b for c in frozen], dtype=np.float64),
                np.array([c.frozen_var for c in frozen], dtype=np.float64),
                np.array([c.frozen_at for c in frozen], dtype=np.int64),
                np.array([c.until for c in frozen], dtype=np.int64),
            )
        return self._frozen_cache

    def residual_sums(
        self,
        history: FloatArray,
        first_abs: int,
        evals: npt.NDArray[np.int64],
        use: BoolArray,
        *,
        window: int,
        out: StepOutput,
    ) -> FloatArray:
        """Σ r² over the `window` samples up to each evaluation e (an index into `out`'s
        block), r = ν minus what the corrections known after e predict there
        (ρ(i - j) b̂ each); `history` holds ν from absolute sample `first_abs` on; 0 where
        not `use`."""
        sums = np.empty(evals.size)
        onsets, b, _, frozen_at, until = self.frozen_arrays()
        kernels.residual_sums(
            np.ascontiguousarray(history), first_abs, out.start,
            np.ascontiguousarray(evals, dtype=np.int64), np.ascontiguousarray(use), window,
            self.sig.rho, onsets, b, frozen_at, until, out.live_onset, out.b_live,
            out.pend_candidates, out.pend_wb, sums,
        )  # fmt: skip
        return sums
