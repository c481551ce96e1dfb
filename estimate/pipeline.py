"""One sensor's estimator on sample arrays: force models, fixed lag, steps, model check, gaps.

A pure core (numpy in, numpy out; no frames, no Zenoh): `Pipeline.push(u, z)` takes the next
contiguous samples and releases the estimates of those whose look-ahead is complete;
`drain()` releases the rest (a stream's end), `bridge(G, ...)` carries the state across G
missing samples, `reset()` restarts. `estimate.core` maps frames onto it, and the offline
re-estimation runs the same pipeline over a recording, so live and offline agree exactly.

The filters (docs/estimator.md, "Force models"):

- a *primary* filter runs from every (re)start: the deflection filter, or in force mode the
  random-walk filter (q = ``--random-walk-n2-per-sample``), time-varying until its gain has
  converged, then steady-state;
- then the force model's *members* take over from its state, each a steady-state filter:

  - ``random-walk``: the primary itself;
  - ``smooth``: an integrated random walk (`SMOOTH_ORDER`, `SMOOTH_Q`);
  - ``piecewise``: the step-detecting reference filter (estimate/steps.py), and the primary
    as its fallback;
  - ``switch``: the step-detecting reference filter, a slow (`SLOW_Q`), a faster (`MID_Q`)
    and a fast (`FAST_ORDER`, `FAST_Q`) integrated random walk.

With several members the published estimate is their mixture, weighted by how well each
predicted the measurements over the last `WEIGHT_WINDOW` samples (each member's innovations,
the step filter's net of its corrections as known then), softened by `WEIGHT_TEMPERATURE` and
re-evaluated every `WEIGHT_EVERY` samples: the mean Σ wᵢ x̂ᵢ, the variance
Σ wᵢ (σᵢ² + (x̂ᵢ - x̂)²). The step filter's weight is forced to 0 (the *fallback*, counted and
logged) during a voltage transient (`GUARD_STEP_V`, for `GUARD_HOLD_S`: a model error there
would look like force steps) and an alarm cluster (`CLUSTER_STEPS` steps within
`CLUSTER_S`, until `QUIET_S` without an alarm: the force is not piecewise constant); after
one it is restarted from the best other member (a reseed; the steps found during it are
fitted but not published: shadow steps, estimate/steps.py).

Every member is smoothed with the same fixed lag (estimate/lag.py). The model check
(estimate/modelcheck.py) watches the innovations of the member that best describes the
data: the filter itself with one member; with several, at each sample the one with the
largest weight when the sample was predicted, the step filter included during a fallback
(its innovations net of the steps it found, shadow ones too). The multi-member per-sample
work runs in compiled kernels (estimate/steps_kernels.py).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ConfigError
from microforce.bus.model import Model
from microforce.estimate import kernels
from microforce.estimate.design import Design, ForceSpec, check_mode, design, transfer_state
from microforce.estimate.lag import LagLine, lag_gains
from microforce.estimate.modelcheck import ModelCheck
from microforce.estimate.runner import FilterOutput, KalmanRunner
from microforce.estimate.steps import REFERENCE_Q_N2, StepDetector, StepOutput
from microforce.estimate.steps_kernels import (
    guard_mask,
    member_weights,
    mix,
    published_innovations,
    release_mix,
    run_members,
    switch_frame,
)

log = logging.getLogger("microforce")
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

FORCE_MODELS = ("switch", "piecewise", "random-walk", "smooth")
DEFAULT_FORCE_MODEL = "switch"
SLOW_Q = 1e-17
"""Slow integrated random walk (order 2, N²/sample³): ramps and slow drifts."""
MID_Q = 1e-16
"""A faster integrated random walk (order 2): small steps before they are detected."""
FAST_ORDER = 4
FAST_Q = 1e-20
"""Fast: a thrice-integrated random walk (N²/sample⁷): oscillating forces."""
SMOOTH_ORDER = 4
SMOOTH_Q = 1e-20
"""The ``smooth`` model alone: the fast member."""
WEIGHT_WINDOW = 1000
WEIGHT_TEMPERATURE = 0.25
WEIGHT_EVERY = 25
GUARD_STEP_V = 0.05
"""An input change larger than this from one sample to the next is a voltage transient."""
GUARD_HOLD_S = 0.1
CLUSTER_STEPS = 3
CLUSTER_S = 0.06
QUIET_S = 0.04
MAX_BRIDGE_S = 0.5
"""Gaps up to this long are bridged (state predicted through them); longer ones reset."""


@dataclass(frozen=True)
class Settings:
    """How one sensor is estimated (validated; built from the command line or the API)."""

    mode: str = "force"
    force_model: str = DEFAULT_FORCE_MODEL
    lag_samples: int = 0
    random_walk_n2_per_sample: float | None = None
    block: int = 50

    def __post_init__(self) -> None:
        check_mode(self.mode)
        if self.force_model not in FORCE_MODELS:
            raise ConfigError(
                f"force model must be one of {', '.join(FORCE_MODELS)}, got {self.force_model!r}"
            )
        if not 0 <= self.lag_samples <= 25_000:
            raise ConfigError(f"the lag must be 0..25000 samples, got {self.lag_samples}")
        q = self.random_walk_n2_per_sample
        if q is not None and not (math.isfinite(q) and q > 0):
            raise ConfigError(f"the force random-walk intensity must be positive, got {q!r}")
        if not 1 <= self.block <= 4096:
            raise ConfigError("the sub-block length must be 1..4096 samples")


@dataclass
class Released:
    """Estimates released by one call: samples start .. start + count - 1 (absolute)."""

    start: int
    values: FloatArray  # (count, q): deflection (m), [force (N, before the offset)]
    sigmas: FloatArray  # (count, q)
    steps: list[int] = field(default_factory=list)  # onsets of steps confirmed in this call

    @property
    def count(self) -> int:
        return int(self.values.shape[0])

    @staticmethod
    def empty(start: int, q: int) -> Released:
        return Released(start, np.zeros((0, q)), np.zeros((0, q)))

    def extend(self, other: Released) -> Released:
        if other.count == 0 and not other.steps:
            return self
        if self.count == 0:
            return Released(other.start, other.values, other.sigmas, self.steps + other.steps)
        assert other.start == self.start + self.count, (self.start, self.count, other.start)
        return Released(
            self.start,
            np.concatenate([self.values, other.values]),
            np.concatenate([self.sigmas, other.sigmas]),
            self.steps + other.steps,
        )


class Member:
    """One steady-state filter of the force model: runner, lag line, detector, history."""

    def __init__(self, name: str, d: Design, lag: int, block: int, *, steps: bool) -> None:
        self.name = name
        self.design = d
        self.runner = KalmanRunner(d, block=block)
        self.line = LagLine(lag_gains(d, d.rows, lag))
        self.detector = StepDetector(d, lag) if steps else None
        self.S = d.innovation_var_m2


class _MemberStack:
    """The members' steady-state filters stacked for `steps_kernels.run_members` (each
    padded to the largest state, using its own ns[m] states)."""

    def __init__(self, members: list[Member], *, modal: bool = True) -> None:
        lti = [m.runner.engine.lti for m in members]
        self.ns = np.array([t.n for t in lti], dtype=np.int64)
        n, p = int(self.ns.max()), lti[0].q
        M = len(members)
        self.A = np.zeros((M, n, n))
        self.G = np.zeros((M, n, 2))
        self.C = np.zeros((M, p, n))
        self.D = np.zeros((M, p, 2))
        for i, t in enumerate(lti):
            self.A[i, : t.n, : t.n] = t.Abar
            self.G[i, : t.n] = t.Gbar
            self.C[i, :, : t.n] = t.Cbar
            self.D[i] = t.Dbar
        # Each member's modal form where it has one (`steps_kernels.run_members`).
        modals = [m.runner.engine.modal for m in members] if modal else []
        self.modal = np.concatenate([np.zeros(0)] + [f.ravel() for f in modals])
        sizes = [f.size for f in modals] if modal else [0] * M
        self.modal_at = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.At = np.ascontiguousarray(self.A.transpose(0, 2, 1))
        self.Ct = np.ascontiguousarray(self.C.transpose(0, 2, 1))
        self.q = p - 1
        self.sigmas = [m.runner.engine.steady_sigmas for m in members]
        self._tiles: dict[int, list[FloatArray]] = {}
        self.X = np.zeros((M, n))
        self._views: list[FloatArray | None] = [None] * M

    def prepare(self, runners: list[KalmanRunner]) -> FloatArray:
        """X with every runner's prior in its row: each runner's prior is a view of its row,
        which the kernels update in place (a runner given another state since, by
        start_converged or its own pass, is copied in again)."""
        X = self.X
        for i, r in enumerate(runners):
            if r.x_prior is not self._views[i]:
                assert r.x_prior is not None
                X[i, : self.ns[i]] = r.x_prior
                r.x_prior = self._views[i] = X[i, : self.ns[i]]
        return X

    def run(
        self, runners: list[KalmanRunner], u: FloatArray, z: FloatArray
    ) -> tuple[list[FilterOutput], FloatArray]:
        M, N = len(runners), int(u.size)
        X = self.prepare(runners)
        V = np.empty((M, N, self.q))
        NU = np.empty((M, N))
        run_members(self.At, self.G, self.Ct, self.D, self.ns, self.modal, self.modal_at, X, z, u,
                    V, NU)  # fmt: skip
        for r in runners:
            r.k += N
        return self.outputs(runners, V, NU), NU

    def outputs(
        self, runners: list[KalmanRunner], V: FloatArray, NU: FloatArray
    ) -> list[FilterOutput]:
        """The members' outputs of a block (V (M, N, q), NU (M, N))."""
        N = NU.shape[1]
        tiles = self._tiles.get(N)
        if tiles is None:
            tiles = [np.tile(s, (N, 1)) for s in self.sigmas]
            for t in tiles:
                t.flags.writeable = False
            if len(self._tiles) < 16:
                self._tiles[N] = tiles
        return [FilterOutput(V[i], tiles[i], NU[i], 0) for i in range(len(runners))]


def _member_specs(settings: Settings, model: Model) -> list[tuple[str, ForceSpec | None, bool]]:
    """(name, force model, detects steps) of each member; None: the primary itself."""
    if settings.mode == "deflection" or settings.force_model == "random-walk":
        return [("primary", None, False)]
    reference = ForceSpec(1, REFERENCE_Q_N2)
    if settings.force_model == "smooth":
        return [("smooth", ForceSpec(SMOOTH_ORDER, SMOOTH_Q), False)]
    if settings.force_model == "piecewise":
        return [("steps", reference, True), ("primary", None, False)]
    return [
        ("steps", reference, True),
        ("slow", ForceSpec(2, SLOW_Q), False),
        ("mid", ForceSpec(2, MID_Q), False),
        ("fast", ForceSpec(FAST_ORDER, FAST_Q), False),
    ]


class Pipeline:
    """The estimator of one sensor over contiguous sample arrays (see the module docstring)."""

    def __init__(self, model: Model, settings: Settings | None = None, *, label: str = "") -> None:
        self.settings = settings or Settings()
        self.label = label
        self.model = model
        self.lag = self.settings.lag_samples
        self.rate_hz = model.rate_hz
        self.check = ModelCheck(rate_hz=self.rate_hz)
        self.fallback_episodes = 0
        self.fallback_samples = 0
        self.resets = 0
        self.bridged_gaps = 0
        self.bridged_samples = 0
        self._build(model)
        self.index = 0  # absolute index of the next input sample
        self.out_index = 0  # absolute index of the next sample to release
        self._guard_until = -1
        self._cluster_until = -1
        self._recent_steps: list[int] = []
        self._last_alarm = -(10**12)
        self._last_u: float | None = None
        self._weights: FloatArray = np.full(len(self.members), 1.0 / len(self.members))
        self._check_weights = self._weights.copy()
        self._last_steps: StepOutput | tuple[int, int, float, float] | None = None
        """The last block's detector records (a tuple: its last sample's, `_switch_frame`)."""
        self._fallback = False
        self._reseed_due = False
        self._steady_consts: tuple[object, float, float, tuple[float, ...]] | None = None
        self.frame_kernel = True
        self.one_call_frames = 0
        """Frames `_switch_frame` took."""
        """Whether a `switch` frame with no alarm runs in one call (`_switch_frame`); off:
        every frame takes the general path (which the tests compare it with)."""

    # --- construction --------------------------------------------------------------------
    def _build(self, model: Model) -> None:
        s = self.settings
        self.primary_design = design(
            model, s.mode, random_walk_n2_per_sample=s.random_walk_n2_per_sample
        )
        primary = Member("primary", self.primary_design, self.lag, s.block, steps=False)
        self.primary = primary
        self.members: list[Member] = []
        for name, spec, steps in _member_specs(s, model):
            if spec is None:
                self.members.append(primary)
            else:
                d = design(model, s.mode, force=spec)
                self.members.append(Member(name, d, self.lag, s.block, steps=steps))
        self.shared = self.members == [primary]
        self._stack = _MemberStack(self.members) if len(self.members) > 1 else None
        self._runners = [m.runner for m in self.members]
        # Each member's last WEIGHT_WINDOW innovations (the first _history_len[i] of row i).
        self._history = np.zeros((len(self.members), WEIGHT_WINDOW))
        self._history_len = np.zeros(len(self.members), dtype=np.int64)
        self._S = np.array([m.S for m in self.members])
        self._lag0_sigmas = np.array([m.line.gains.sigmas[0] for m in self.members])
        self._frame_consts: dict[int, tuple[FloatArray, ...]] = {}
        self._guard_hold = round(GUARD_HOLD_S * model.rate_hz)
        self.started = False
        self.q = self.primary_design.rows.shape[0]
        # Per metre of unexplained deflection: metres of deflection, newtons of static force.
        g1 = model.static_gain_m_per_v / model.k2_m_per_v
        self._row_scale = np.array([1.0, 1.0 / (model.k1_m_per_n * g1)])[: self.q]
        names = [m.name for m in self.members]
        self.check_member = (
            self.members[names.index("fast")]
            if "fast" in names
            else (self.members[names.index("smooth")] if "smooth" in names else primary)
        )
        self.detector_member = next((m for m in self.members if m.detector is not None), None)
        self._i_dm = -1 if self.detector_member is None else names.index(self.detector_member.name)
        self._i_cm = (
            names.index(self.check_member.name) if self.check_member in self.members else -1
        )
        self.last_check_innovations = np.zeros(0)
        """The steady-state innovations the model check saw in the last push (characterize)."""
        self.check_design = self.check_member.design
        self.last_innovations = np.zeros(0)
        """The model check's filter's innovations for every sample of the last push."""

    @property
    def detector(self) -> StepDetector | None:
        return None if self.detector_member is None else self.detector_member.detector

    @property
    def force_steps(self) -> int:
        det = self.detector
        return 0 if det is None else det.steps

    @property
    def converged(self) -> bool:
        return self.started or self.primary.runner.converged

    @property
    def held(self) -> int:
        return self.index - self.out_index

    # --- the data path -------------------------------------------------------------------
    def push(self, u: FloatArray, z: FloatArray, release_to: int | None = None) -> Released:
        """Filter the next len(u) samples; release every estimate now complete (with one
        filter, only those before the absolute index `release_to`, if given: the caller
        publishes whole frames, and a release that ends on a frame's end costs it no copy)."""
        n = int(u.size)
        released = Released.empty(self.out_index, self.q)
        if n == 0:
            return released
        if not self.started:
            out = self.primary.runner.process(u, z)
            released = released.extend(self._release_primary(out, n))
            if self.primary.runner.converged:
                released = released.extend(self._hand_over())
            self._last_u = float(u[-1])
            return released
        if self._reseed_due:
            self._reseed()
        if len(self.members) == 1:
            return released.extend(self._push_single(u, z, release_to))
        return released.extend(self._push_members(u, z))

    def _release_primary(self, out: FilterOutput, n: int) -> Released:
        steady = np.zeros(n, dtype=bool)
        steady[out.steady_start :] = True
        self.check_update(self.primary, out, steady)
        values, sigmas = self.primary.line.push(out.values, out.sigmas, out.innovation_m, steady)
        start = self.out_index
        self.index += n
        self.out_index += values.shape[0]
        return Released(start, values, self._inflate(sigmas))

    def check_update(
        self, member: Member, out: FilterOutput, steady: BoolArray, stream: FloatArray | None = None
    ) -> None:
        """Feed the model check (the check member's innovations, or `stream`: normalised
        innovations the caller composed) and keep the innovations for `characterize`."""
        if member is not self.check_member and not (member is self.primary and not self.started):
            return
        self.last_check_innovations = out.innovation_m[steady]
        self.last_innovations = out.innovation_m
        self.check_design = member.design
        normalised = out.innovation_m[steady] / math.sqrt(member.S) if stream is None else stream
        self._check_changed(self.check.update(normalised))

    def _check_changed(self, change: str | None) -> None:
        if change == "failed" and self.check.result is not None:
            r = self.check.result
            log.warning(
                "%s: model check failed: normalised innovation ratio %.3g, %s; σ widened by "
                "the unexplained innovation variance until it passes (the model no longer "
                "describes the sensor: identify it again, or run with --adapt)",
                self.label or "sensor",
                r.nis_ratio,
                "white" if r.white else f"coloured (Ljung-Box Q {r.ljung_box_q:.0f})",
            )
        elif change == "recovered":
            log.info("%s: model check passes again", self.label or "sensor")

    def _inflate(self, sigmas: FloatArray) -> FloatArray:
        """σ with the model check's excess innovation variance added (see modelcheck)."""
        excess = self.check.excess()
        if excess == 0.0 or sigmas.size == 0:
            return sigmas
        extra = excess * self.check_design.innovation_var_m2 * self._row_scale**2
        inflated: FloatArray = np.sqrt(sigmas**2 + extra[None, :])
        return inflated

    def _hand_over(self) -> Released:
        """The primary has converged: the members take over from its state."""
        self.started = True
        if self.shared:
            return Released.empty(self.out_index, self.q)
        drained = self._drain_line(self.primary)
        x = self.primary.runner.x_prior
        assert x is not None
        sigma_f = float(self.primary_design.steady_sigmas()[-1])
        for m in self.members:
            if m is self.primary:
                continue
            m.runner.start_converged(transfer_state(self.primary_design, m.design, x))
            if m.detector is not None:
                m.detector.restart(self.index)
                m.detector.reseed(self.index, sigma_f**2)
        self._history_len[:] = 0
        self.check.restart()
        self._weights = np.full(len(self.members), 1.0 / len(self.members))
        self._check_weights = self._weights.copy()
        return drained

    def _drain_line(self, member: Member) -> Released:
        values, sigmas = member.line.drain()
        start = self.out_index
        self.out_index += values.shape[0]
        return Released(start, values, self._inflate(sigmas))

    def _guard(self, u: FloatArray) -> BoolArray:
        """Samples inside a voltage transient's hold time (see `GUARD_STEP_V`)."""
        previous = self._last_u if self._last_u is not None else float(u[0])
        mask = np.empty(u.size, dtype=bool)
        self._guard_until = guard_mask(
            u, previous, self.index, GUARD_STEP_V, round(GUARD_HOLD_S * self.rate_hz),
            self._guard_until, mask,
        )  # fmt: skip
        self._last_u = float(u[-1])
        return mask

    def _push_single(self, u: FloatArray, z: FloatArray, release_to: int | None = None) -> Released:
        """One filter (random-walk, smooth, deflection): no guards, no weights, no mixture."""
        limit = None if release_to is None else release_to - self.out_index
        return self.release_single(self.members[0].runner.process(u, z), u, limit=limit)

    def releases_whole(self) -> bool:
        """Whether `push` releases exactly the samples it is given: several filters running
        (started), no lag, nothing held."""
        return self.started and len(self.members) > 1 and self.lag == 0 and self.held == 0

    def steady_ready(self) -> bool:
        """Whether `push_steady` takes the next samples: one filter, steady-state, its lag
        line holding steady-state samples only."""
        if not self.started or len(self.members) != 1:
            return False
        m = self.members[0]
        return m.runner.x_prior is not None and m.runner.converged and m.line.steady()

    def push_steady(
        self, v_out_v: FloatArray, u: FloatArray, release: int
    ) -> tuple[FloatArray, tuple[float, ...]]:
        """`push` when `steady_ready`, from the raw output voltage, releasing the next
        `release` samples (at most the held and new ones but the lag): the measurement, the
        filter and the lag in one compiled call (`kernels.steady_frame`), the model check.
        Returns the values (q, release), each output's row contiguous, and each output's σ,
        the same for every sample released."""
        m = self.members[0]
        runner, line = m.runner, m.line
        consts = self._steady_consts
        if consts is None or consts[0] is not line.gains:
            g = line.gains
            consts = self._steady_consts = (
                g,
                1.0 / self.model.volts_per_m,
                1.0 / math.sqrt(m.S),
                tuple(g.sigmas[g.lag].tolist()),
            )
        _gains, m_per_v, check_scale, steady_sigmas = consts
        n = int(u.size)
        buffers = line.steady_buffers(n)
        assert buffers is not None and runner.x_prior is not None
        rows, nu, held = buffers
        x = runner.x_prior
        if not (x.flags.c_contiguous and x.flags.writeable):
            x = runner.x_prior = np.array(x)
        values = np.empty((self.q, release))
        innovations = np.empty(n)
        line.kept(
            kernels.steady_frame(
                runner.engine.packed,
                runner.engine.modal,
                line.gains.taps_t,
                x,
                rows,
                nu,
                held,
                v_out_v,
                u,
                self.model.offset_v,
                m_per_v,
                release,
                values,
                innovations,
            )
        )
        runner.k += n
        self.last_check_innovations = self.last_innovations = innovations
        self.check_design = m.design
        change = self.check.update(innovations, check_scale)
        if change is not None:
            self._check_changed(change)
        self._last_u = float(u[-1])
        self.index += n
        self.out_index += release
        if self.check.excess():
            inflated = self._inflate(np.array(steady_sigmas)[None, :])
            return values, tuple(inflated[0].tolist())
        return values, steady_sigmas

    def release_single(
        self,
        out: FilterOutput,
        u: FloatArray,
        lagged: tuple[FloatArray, FloatArray] | None = None,
        *,
        limit: int | None = None,
    ) -> Released:
        """The rest of `_push_single` once its one filter has run over the samples: the model
        check, the lag (`lagged`: already applied), the release."""
        m = self.members[0]
        n = int(u.size)
        self.last_check_innovations = self.last_innovations = out.innovation_m
        self.check_design = m.design
        self._check_changed(self.check.update(out.innovation_m, 1.0 / math.sqrt(m.S)))
        if lagged is None:
            lagged = m.line.push_steady(out.values, out.innovation_m, limit)
        values, sigmas = lagged
        self._last_u = float(u[-1])
        self.index += n
        start = self.out_index
        self.out_index += values.shape[0]
        return Released(start, values, self._inflate(sigmas))

    def _push_members(self, u: FloatArray, z: FloatArray) -> Released:
        if len(self.members) == 1:
            return self._push_single(u, z)
        n = int(u.size)
        k0 = self.index
        if self._frame_ready(n):
            done, outs, NU = self._switch_frame(np.ascontiguousarray(u), z)
            if done is not None:
                return done
        else:
            outs, NU = self._run_members(u, z)
        steady = np.ones(n, dtype=bool)
        guard = self._guard(u)
        cluster = self._cluster_mask(n)
        steps_out: StepOutput | None = None
        dm = self.detector_member
        if dm is not None and dm.detector is not None:
            steps_out = dm.detector.process(NU[self._i_dm], quiet=guard | cluster)
            cluster = self._cluster_events(steps_out, n, cluster)
            self._last_steps = steps_out
        fallback = guard | cluster
        # The members' weights after each sample (evaluated whether or not any estimate is
        # released now: the weights and their innovation windows follow every sample).
        before = self._check_weights
        per_sample, check_weights = self._block_weights(NU, steps_out, fallback, n)
        # The model check watches the innovations of the member that best describes the
        # data: at each sample, the one with the largest weight when it was predicted,
        # the step filter not excluded during a fallback (its innovations net of the steps
        # it found, shadow ones included: a force step is no model error). A single
        # filter's own innovations otherwise.
        stream = None
        if steps_out is not None and dm is not None:
            stream = np.empty(n)
            published_innovations(
                NU, self._S, self._i_dm, steps_out.net, before, check_weights, stream
            )  # fmt: skip
        self.check_update(self.check_member, outs[self._i_cm], steady, stream)
        # Release the samples whose look-ahead is complete, member by member.
        parts = []
        for m, out in zip(self.members, outs, strict=True):
            if out.steady_start == 0:  # every member is steady-state once started
                parts.append(m.line.push_steady(out.values, out.innovation_m))
            else:
                parts.append(m.line.push(out.values, out.sigmas, out.innovation_m, steady))
        count = parts[0][0].shape[0]
        if steps_out is not None and dm is not None and dm.detector is not None:
            values, sigmas = self._release(
                parts, per_sample, detector=dm.detector, steps_out=steps_out, k0=k0
            )
        else:
            at = np.clip(self.out_index + np.arange(count) + self.lag - k0, 0, n - 1)
            values, sigmas = self._mix(parts, per_sample[at] if count else None)
        self._track_fallback(fallback, n)
        self.index += n
        start = self.out_index
        self.out_index += count
        confirmed = [c.onset for c in steps_out.confirmed] if steps_out is not None else []
        return Released(start, values, self._inflate(sigmas), confirmed)

    def _frame_ready(self, n: int) -> bool:
        """Whether `_switch_frame` takes the next n samples: the `switch` model with its
        members steady-state, no lag, no alarm pending or cluster, at most one segment."""
        det = self.detector
        return (
            self.frame_kernel
            and self._stack is not None
            and self.out_index == self.index
            and det is not None
            and self.settings.force_model == "switch"
            and self.lag == 0
            and self._cluster_until < self.index
            and det.frame_ready(n)
            and all(r.converged for r in self._runners)
        )

    def _switch_frame(
        self, u: FloatArray, z: FloatArray
    ) -> tuple[Released | None, list[FilterOutput], FloatArray]:
        """`_push_members` in one compiled call (`steps_kernels.switch_frame`) when no alarm
        is raised in the frame; else (None, the members' outputs, their innovations) for
        the general path to carry on from."""
        stack, det = self._stack, self.detector
        assert stack is not None and det is not None
        n, M, q = int(u.size), len(self.members), self.q
        runners = self._runners
        X = stack.prepare(runners)
        V = np.empty((M, n, q))
        NU = np.empty((M, n))
        consts = self._frame_consts.get(n)
        if consts is None:
            # No alarm pending: no candidate onsets (their loops have nothing to do).
            consts = (
                np.ascontiguousarray(np.broadcast_to(self._lag0_sigmas[:, None, :], (M, n, q))),
                np.zeros((n, 0), dtype=np.int64),
                np.zeros((n, 0)),
                np.full(n, -1, dtype=np.int64),
                np.zeros(n),
            )
            if len(self._frame_consts) < 16:
                self._frame_consts[n] = consts
        Sg, pend_candidates, pend_wb, pend_onset, var_pend = consts
        weights, check_weights = np.empty(M), np.empty(M)
        mean, sigma, stream = np.empty((n, q)), np.empty((n, q)), np.empty(n)
        out_i, out_f = np.empty(6, dtype=np.int64), np.empty(3)
        previous_u = self._last_u if self._last_u is not None else float(u[0])
        sig = det.sig
        args: tuple[Any, ...] = (
            stack.At, stack.G, stack.Ct, stack.D, stack.ns, stack.modal, stack.modal_at, X,
            np.ascontiguousarray(z), u, V, NU,
            previous_u, self.index, GUARD_STEP_V, self._guard_hold, self._guard_until,
            *det.frame_args(),
            self._history, self._history_len, self._S, WEIGHT_EVERY, WEIGHT_WINDOW,
            WEIGHT_TEMPERATURE, self._weights, self._check_weights, self._i_dm, weights,
            check_weights, sig.smooth, sig.lag, Sg, pend_candidates, pend_wb, pend_onset,
            var_pend, mean, sigma, stream, out_i, out_f,
        )  # fmt: skip
        done = switch_frame(*args)
        for r in runners:
            r.k += n
        if not done:
            return None, stack.outputs(runners, V, NU), NU
        live_onset = det.frame_done(n, out_i, out_f)
        self.one_call_frames += 1
        self._last_steps = (self.index + n - 1, live_onset, float(out_f[1]), float(out_f[2]))
        self._guard_until = int(out_i[0])
        self._last_u = float(u[-1])
        self._weights, self._check_weights = weights, check_weights
        cm = self._i_cm
        self.last_check_innovations = self.last_innovations = NU[cm]
        self.check_design = self.check_member.design
        self._check_changed(self.check.update(stream))
        self._count_fallback(int(out_i[4]), bool(out_i[5]))
        start = self.index
        self.index += n
        self.out_index += n
        return Released(start, mean, self._inflate(sigma)), [], NU

    def _release(
        self,
        parts: list[tuple[FloatArray, FloatArray]],
        weights: FloatArray,
        *,
        detector: StepDetector,
        steps_out: StepOutput,
        k0: int,
    ) -> tuple[FloatArray, FloatArray]:
        """The estimates released now: the step filter's plus its corrections (each as
        known after the sample it is made after, with the whole lag), then the mixture
        with the weights after that sample (`steps_kernels.release_mix`)."""
        count = parts[0][0].shape[0]
        mean, sigma = np.empty((count, self.q)), np.empty((count, self.q))
        if count == 0:
            return mean, sigma
        sig = detector.sig
        onsets, b, bv, frozen_at, until = detector.frozen_arrays()
        release_mix(
            np.stack([p[0] for p in parts]), np.stack([p[1] for p in parts]), weights,
            self._i_dm, self.out_index, self.lag, k0, steps_out.start, sig.smooth, sig.lag,
            onsets, b, bv, frozen_at, until, steps_out.live_onset, steps_out.b_live,
            steps_out.var_live, steps_out.pend_candidates, steps_out.pend_wb,
            steps_out.pend_onset, steps_out.var_pend, mean, sigma,
        )  # fmt: skip
        return mean, sigma

    def _run_members(self, u: FloatArray, z: FloatArray) -> tuple[list[FilterOutput], FloatArray]:
        """Every member's filter over the samples, and their innovations (M, n): in one
        compiled pass when all are steady-state (after the hand-over they are), else each
        runner on its own."""
        stack = self._stack
        runners = [m.runner for m in self.members]
        if stack is None or not all(r.x_prior is not None and r.converged for r in runners):
            outs = [r.process(u, z) for r in runners]
            return outs, np.stack([out.innovation_m for out in outs])
        return stack.run(runners, np.ascontiguousarray(u), np.ascontiguousarray(z))

    def _mix(
        self, parts: list[tuple[FloatArray, FloatArray]], weights: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        if len(parts) == 1 or weights is None:
            return parts[0]
        V = np.stack([p[0] for p in parts])  # (M, count, q)
        Sg = np.stack([p[1] for p in parts])
        mean = np.empty(V.shape[1:])
        sigma = np.empty(V.shape[1:])
        mix(V, Sg, np.ascontiguousarray(weights), mean, sigma)
        return mean, sigma

    # --- weights ------------------------------------------------------------------------
    def _block_weights(
        self,
        NU: FloatArray,
        steps_out: StepOutput | None,
        fallback: BoolArray,
        n: int,
    ) -> tuple[FloatArray, FloatArray]:
        """The members' weights after each sample of the block (NU: their innovations,
        (M, n)), (n, M), and the same
        without the fallback's exclusion of the step filter (which member is the best
        model of the data: the one the model check watches)."""
        M = len(self.members)
        if M == 1:
            return np.ones((n, 1)), np.ones((n, 1))
        if self.settings.force_model == "piecewise":
            # The step filter, or the random-walk one while it falls back: no mixture.
            hard = np.zeros((n, M))
            hard[:, 0] = ~fallback
            hard[:, 1] = fallback
            self._weights = self._check_weights = hard[-1].copy()
            return hard, hard
        # Evaluated after every WEIGHT_EVERY-th sample (absolute: the same whatever the
        # frames), so a recording re-estimated in other pieces gives the same weights.
        first = (-(self.index + 1)) % WEIGHT_EVERY
        evals = np.arange(first, n, WEIGHT_EVERY)
        if evals.size == 0:
            return np.tile(self._weights, (n, 1)), np.tile(self._check_weights, (n, 1))
        dm = self.detector_member
        assert dm is not None and dm.detector is not None and steps_out is not None
        d = dm.detector
        onsets, b, _, frozen_at, until = d.frozen_arrays()
        per_sample, check = np.empty((n, M)), np.empty((n, M))
        last, check_last = np.empty(M), np.empty(M)
        member_weights(
            self._history, self._history_len, NU, self._S, evals, WEIGHT_WINDOW,
            WEIGHT_TEMPERATURE, self._weights, self.members.index(dm),
            np.ascontiguousarray(fallback[evals]), self.index, d.sig.rho, onsets, b,
            frozen_at, until, steps_out.live_onset, steps_out.b_live, steps_out.pend_candidates,
            steps_out.pend_wb, per_sample, last, self._check_weights, check, check_last,
        )  # fmt: skip
        self._weights, self._check_weights = last, check_last
        return per_sample, check

    # --- guards -------------------------------------------------------------------------
    def _cluster_mask(self, n: int) -> BoolArray:
        if self._cluster_until < self.index:
            return np.zeros(n, dtype=bool)
        ks = self.index + np.arange(n)
        return np.asarray(ks <= self._cluster_until, dtype=bool)

    def _cluster_events(self, out: StepOutput, n: int, mask: BoolArray) -> BoolArray:
        """Update the cluster state with this block's alarms and confirmations."""
        if not out.alarms and not out.confirmed:
            return mask
        cluster_len = round(CLUSTER_S * self.rate_hz)
        quiet = round(QUIET_S * self.rate_hz)
        ks = self.index + np.arange(n)
        mask = mask.copy()
        for alarm in out.alarms:
            self._last_alarm = alarm
            if self._cluster_until >= alarm:  # an alarm inside a cluster extends it
                self._cluster_until = alarm + quiet
                mask |= (ks >= alarm) & (ks <= self._cluster_until)
        for c in out.confirmed:
            self._recent_steps = [s for s in self._recent_steps if c.created - s < cluster_len]
            self._recent_steps.append(c.created)
            if len(self._recent_steps) >= CLUSTER_STEPS:
                self._cluster_until = max(self._cluster_until, c.created + quiet)
                mask |= (ks >= c.created) & (ks <= self._cluster_until)
        return mask

    def _track_fallback(self, fallback: BoolArray, n: int) -> None:
        self._count_fallback(int(np.count_nonzero(fallback)), bool(fallback[-1]))

    def _count_fallback(self, samples: int, active: bool) -> None:
        """A block had `samples` in the fallback, its last one if `active`."""
        if self.detector_member is None:
            return
        self.fallback_samples += samples
        if samples and not self._fallback:
            self._fallback = True
            self.fallback_episodes += 1
            log.info(
                "%s: force steps not detected for now (%s): the estimate falls back to the "
                "%s filter",
                self.label or "sensor",
                "voltage transient" if self._guard_until >= self.index else "alarm cluster",
                "random-walk" if self.settings.force_model == "piecewise" else "smooth",
            )
        if self._fallback and not active:
            self._fallback = False
            self._reseed_due = True

    def _reseed(self) -> None:
        """After a fallback: restart the step filter from the best other member's state."""
        self._reseed_due = False
        dm = self.detector_member
        if dm is None or dm.detector is None:
            return
        others = [i for i, m in enumerate(self.members) if m is not dm]
        best = max(others, key=lambda i: self._weights[i])
        source = self.members[best]
        x = source.runner.x_prior
        assert x is not None
        dm.runner.start_converged(transfer_state(source.design, dm.design, x))
        sigma_f = float(source.design.steady_sigmas()[-1])
        # The state it restarts from carries every force step so far: the corrections of
        # the steps found before end here (kept on, they would count those steps twice).
        dm.detector.end_corrections(self.index)
        dm.detector.reseed(self.index, sigma_f**2)
        self._history_len[self.members.index(dm)] = 0

    # --- gaps, resets, swaps ---------------------------------------------------------------
    def drain(self) -> Released:
        """Release every held estimate with the look-ahead there is (a stream's end)."""
        if not self.started or self.shared:
            return self._drain_line(self.primary) if not self.started else self._drain_shared()
        parts = [m.line.drain() for m in self.members]
        count = parts[0][0].shape[0]
        if count == 0:
            return Released.empty(self.out_index, self.q)
        m_abs = self.out_index + np.arange(count)
        dm = self.detector_member
        if dm is not None and dm.detector is not None and self._last_steps is not None:
            i_dm = self.members.index(dm)
            last = self._last_steps
            if isinstance(last, tuple):
                last = StepOutput.last_sample(*last)
            at = np.full(count, last.residual.size - 1)
            corr, corr_var = dm.detector.correction_terms(m_abs, at, last, full=False)
            # The drained samples are released at their posterior (no lag) plus corrections:
            # the step filter's smoothed signature does not apply to a shorter look-ahead.
            values, sigmas = parts[i_dm]
            parts[i_dm] = (values + corr, np.sqrt(sigmas**2 + corr_var))
        weights = np.tile(self._weights, (count, 1))
        values, sigmas = self._mix(parts, weights)
        start = self.out_index
        self.out_index += count
        return Released(start, values, self._inflate(sigmas))

    def _drain_shared(self) -> Released:
        return self._drain_line(self.primary)

    def bridge(self, missing: int, *, u_hold: float, input_var_v2: float) -> Released:
        """Carry the state across `missing` lost samples (or reset if it is too long)."""
        released = self.drain()
        if missing > round(MAX_BRIDGE_S * self.rate_hz) or self.primary.runner.x_prior is None:
            return released.extend(self._restart(missing))
        if self.started and not self.shared:
            best = int(np.argmax(self._weights))
            source = self.members[best]
            x = source.runner.x_prior
            assert x is not None
            self.primary.runner.start_converged(
                transfer_state(source.design, self.primary_design, x)
            )
        self.primary.runner.bridge(missing, u_hold=u_hold, input_var_v2=input_var_v2)
        self.started = False
        self.bridged_gaps += 1
        self.bridged_samples += missing
        self._skip(missing)
        return released

    def reset(self, missing: int = 0) -> Released:
        """Release what is held, then restart from the prior (the `reset` command, a long
        gap, a rejected frame's samples when `missing` > 0)."""
        return self.drain().extend(self._restart(missing))

    def _restart(self, missing: int) -> Released:
        if self.primary.runner.x_prior is not None:
            self.resets += 1
        self.primary.runner.reset()
        self.started = False
        self._skip(missing)
        return Released.empty(self.out_index, self.q)

    def _skip(self, missing: int) -> None:
        self.index += missing
        self.out_index = self.index
        self._last_u = None
        self._guard_until = -1
        self._cluster_until = -1
        self._recent_steps = []
        self._fallback = False
        self._reseed_due = False
        self.check.restart()
        self._history_len[:] = 0
        for m in self.members:
            if m.detector is not None:
                m.detector.restart(self.index)

    def swap(self, model: Model) -> Released:
        """Use `model` from the next sample on, the state carried over (characterize, --adapt).

        What is held is released first (with the look-ahead there is: the new design's lag
        taps do not apply to the old one's innovations); each filter's state is then
        transferred into the new design's coordinates (`design.transfer_state`), so the
        estimates carry on from where they were."""
        released = self.drain()
        old_members = self.members
        old_primary = self.primary
        started = self.started
        self.model = model
        self._build(model)
        self.started = started
        for new_m, old_m in zip(self.members, old_members, strict=True):
            x = old_m.runner.x_prior
            if x is None:
                continue
            x_new = transfer_state(old_m.design, new_m.design, x)
            if old_m.runner.converged:
                new_m.runner.start_converged(x_new)
            else:
                new_m.runner.x_prior = x_new
                new_m.runner.k = old_m.runner.k
        if not self.shared:
            x = old_primary.runner.x_prior
            if x is not None:
                x_new = transfer_state(old_primary.design, self.primary_design, x)
                if old_primary.runner.converged:
                    self.primary.runner.start_converged(x_new)
                else:
                    self.primary.runner.x_prior = x_new
                    self.primary.runner.k = old_primary.runner.k
        for m in self.members:
            if m.detector is not None:
                m.detector.restart(self.index)
                m.detector.reseed(self.index, float(m.design.steady_sigmas()[-1]) ** 2 * 4)
        self.check.restart()
        return released

    # --- facts ----------------------------------------------------------------------------
    def info(self) -> dict[str, object]:
        """What status reports about this estimator."""
        facts: dict[str, object] = {
            "force_model": self.settings.force_model if self.settings.mode == "force" else None,
            "lag_samples": self.lag,
            "model_check": self.check.status(),
            "force_steps": self.force_steps,
            "resets": self.resets,
            "bridged_gaps": self.bridged_gaps,
            "bridged_samples": self.bridged_samples,
        }
        if len(self.members) > 1:
            facts["fallback"] = self._fallback
            facts["fallback_episodes"] = self.fallback_episodes
            facts["weights"] = {
                m.name: round(float(w), 4) for m, w in zip(self.members, self._weights, strict=True)
            }
        return facts
