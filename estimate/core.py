"""The estimator's pure core: adc frames in, deflection and force frames out, per sensor.

No Zenoh here: a sensor's adc frames go through an intake (`SensorEstimator.intake(stats)`,
a `bus.intake.Intake`: the one set of checks and the one continuity rule every consumer uses;
a frame it cannot filter is rejected there under its reason), then `SensorEstimator.process`
feeds each accepted frame's samples to the sensor's `Pipeline` (estimate/pipeline.py) and
returns a `Batch`:
the derived frames of every adc frame whose estimates are now complete (with a fixed lag of
L samples, an adc frame's derived frames come out once the L samples after its last one have
arrived: with frames of N samples, after ⌈L/N⌉ more frames), or the reason it was rejected.
The live shell (estimate/cli.py) and the offline re-estimation (estimate/recording.py) both
use it, so they agree exactly. `process_frame(frame)` does both steps with an intake of the
estimator's own (tests, the offline re-estimation, the benches).

Continuity (docs/estimator.md): by seq, with t0 jitter below half a frame tolerated
(`bus.intake.Continuity`). A gap (frames lost, or rejected: ``channels``, ``clipped``,
``period``, ``non_finite``, ``time``) of up to `pipeline.MAX_BRIDGE_S` is *bridged*: what is
held is released with the look-ahead there is, then the state is predicted through the
missing samples (the input held at its last value, its recent variance added to the process
noise) and the filter carries on, time-varying from the covariance that left, so its σ
shows the gap. A longer gap, a seq going back (the publisher restarted) or a clock step
restarts the filter from the prior.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from microforce.bus import keys
from microforce.bus.frame import FLAG_FORCE_STEP, Frame
from microforce.bus.intake import Accepted, Continuity, Intake, Link
from microforce.bus.model import Model
from microforce.bus.status import StreamStats
from microforce.estimate.adapt import Adapter, AdaptSettings
from microforce.estimate.design import Design, innovation_terms
from microforce.estimate.pipeline import Pipeline, Released, Settings

FloatArray = npt.NDArray[np.float64]
PERIOD_TOL_NS = 0.5
ADC_CHANNELS = ("v_in_v", "v_out_v")


@dataclass(frozen=True)
class Rejection:
    """Why a frame was not filtered: a reason key (counted in status) and a one-line detail."""

    reason: str
    detail: str


@dataclass(frozen=True)
class Estimates:
    """The derived frames of one adc frame (force is None in deflection mode)."""

    deflection: Frame
    force: Frame | None


@dataclass(frozen=True)
class Batch:
    """What one accepted adc frame released: the derived frames now complete (oldest
    first, possibly none with a lag), and how the frame followed the previous one."""

    estimates: tuple[Estimates, ...]
    reset: bool  # the filter was (re)started at this frame
    bridged_samples: int = 0  # a gap of this many samples was bridged just before it


@dataclass
class Accumulator:
    """Collects a statistic over the next `samples` samples (tare, characterize)."""

    command: str
    samples: int
    total: float = 0.0
    total_sq: float = 0.0
    count: int = 0
    token: object = None  # what the shell needs to reply (the pending query)

    def add(self, values: FloatArray) -> None:
        take = values[: self.samples - self.count]
        self.total += float(np.sum(take))
        self.total_sq += float(np.dot(take, take))
        self.count += int(take.size)

    @property
    def done(self) -> bool:
        return self.count >= self.samples


@dataclass
class Prepared:
    """A run of frames checked and queued, its samples ready for the pipeline's push."""

    frames: list[Frame]
    link: Link
    estimates: list[Estimates]  # released before the push (a reset, a bridge)
    reset: bool
    bridged: int
    u: FloatArray
    z: FloatArray
    release_to: int  # release only before this sample: whole frames (`Pipeline.push`)


@dataclass
class _Queued:
    frame: Frame
    start: int  # the pipeline's index of its first sample


@dataclass
class SensorEstimator:
    """The estimator of one sensor: its intake, pipeline, pending frames, offset, commands."""

    sensor: str
    model_in: Model
    settings: Settings = field(default_factory=Settings)
    adapt: AdaptSettings | None = None
    adapt_in_line: bool = False  # offline: fits run where they are due (reproducible)
    frames: int = 0
    pipeline: Pipeline = field(init=False)
    own_intake: Intake = field(init=False)
    offset_n: float = field(init=False)
    _restart: bool = field(default=False, init=False)
    _queue: deque[_Queued] = field(default_factory=deque, init=False)
    _chunks: deque[tuple[int, FloatArray, FloatArray]] = field(default_factory=deque, init=False)
    _chunks_end: int = field(default=0, init=False)  # the sample after the last chunk's
    _buffer_start: int = field(default=0, init=False)
    _step_onsets: list[int] = field(default_factory=list, init=False)
    _pending: list[Accumulator] = field(default_factory=list, init=False)
    _sigma_tiles: dict[tuple[int, tuple[float, ...]], FloatArray] = field(
        default_factory=dict, init=False
    )
    _last_u: FloatArray | None = field(default=None, init=False)
    adapter: Adapter | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        keys.check_sensor(self.sensor)
        self.pipeline = Pipeline(self.model_in, self.settings, label=self.sensor)
        self.own_intake = self.intake(StreamStats("adc", "in", sensor=self.sensor))
        self.offset_n = self.model_in.offset_n
        if self.adapt is not None:
            self.adapter = Adapter(self.adapt, rate_hz=self.model_in.rate_hz, label=self.sensor)

    @property
    def design(self) -> Design:
        """The primary filter's design (its model, R, mode)."""
        return self.pipeline.primary_design

    @property
    def mode(self) -> str:
        return self.design.mode

    @property
    def resets(self) -> int:
        return self.pipeline.resets

    @property
    def converged(self) -> bool:
        return self.pipeline.converged

    def model(self) -> Model:
        """The model in use: the pipeline's, with the current force offset and R."""
        return self.pipeline.model.with_values(offset_n=self.offset_n)

    # --- the data path ---------------------------------------------------------------------
    def intake(self, stats: StreamStats) -> Intake:
        """An intake of this sensor's adc stream counting into `stats`: the frames this
        estimator can filter (both channels, the model's period, not clipped, finite);
        every other is rejected and counted under its reason (`bus.intake.REASONS`)."""
        return Intake(
            stats,
            sensor=self.sensor,
            require=ADC_CHANNELS,
            period_ns=self.model_in.period_s * 1e9,
            period_tol_ns=PERIOD_TOL_NS,
            reject_clipped=True,
            require_finite=True,
        )

    def process(self, accepted: Accepted) -> Batch:
        """Filter one frame an intake accepted, as it follows the last one."""
        if accepted.continuity.link is Link.NEXT and self.steady_path():
            return self._process_steady(accepted.frame)
        if accepted.continuity.link is Link.NEXT and self._frame_path():
            return self._process_members(accepted.frame)
        return self.process_run([accepted])

    def _frame_path(self) -> bool:
        """Whether the next frame that follows is released whole by the pipeline's push
        (several filters, no lag: `_process_members`), nothing held or pending here."""
        return self._settled() and not self._queue and self.pipeline.releases_whole()

    def _settled(self) -> bool:
        """No restart, command, adaptation, held chunk or step onset pending here: what both
        one-call paths (`steady_path`, `_frame_path`) need before their own conditions."""
        return (
            not self._restart
            and not self._pending
            and self.adapter is None
            and not self._chunks
            and not self._step_onsets
        )

    def _process_members(self, frame: Frame) -> Batch:
        """`process_run` of one frame that the pipeline releases whole (`_frame_path`): its
        derived frames straight from the push, no queue."""
        p = self.pipeline
        start = p.index
        self.frames += 1
        u = np.ascontiguousarray(frame.channels["v_in_v"], dtype=np.float64)
        released = p.push(u, self.design.measurement_m(frame.channels["v_out_v"]))
        self._last_u = u
        if released.start != start or released.count != frame.n_samples:
            self._queue.append(_Queued(frame, start))  # not whole after all: as process_run
            return Batch(self._collect(released), False)
        self._step_onsets += released.steps
        self._buffer_start = start + frame.n_samples
        return Batch((self._estimates(_Queued(frame, start), released.values, released.sigmas),),
                     False)  # fmt: skip

    def process_frames(self, run: list[Accepted]) -> Batch:
        """`process_run`, on the steady path frame by frame where it applies (the live
        shell's entry: a sensor's frames that arrived together)."""
        if run and run[0].continuity.link is Link.NEXT and self.steady_path():
            if len(run) == 1:
                return self._process_steady(run[0].frame)
            return self._process_steady_run([one.frame for one in run])
        return self.process_run(run)

    def steady_path(self) -> bool:
        """Whether the next frame that follows takes the steady path (`_process_steady`): one
        steady-state filter, every estimate released so far in whole frames, no command,
        restart or adaptation pending."""
        p = self.pipeline
        return (
            self._settled()
            and (not self._queue or self._queue[0].start == p.out_index)
            and p.steady_ready()
        )

    def _process_steady(self, frame: Frame) -> Batch:
        """`process_run` of one frame on the steady path: the filter, its lag and the model
        check in one compiled call (`Pipeline.push_steady`), released in whole frames, each
        derived frame's channels views of the result."""
        c = np.ascontiguousarray  # the kernel is compiled for contiguous float64 arrays
        return self._push_steady(
            (frame,),
            c(frame.channels["v_in_v"], dtype=np.float64),
            c(frame.channels["v_out_v"], dtype=np.float64),
        )

    def _process_steady_run(self, frames: list[Frame]) -> Batch:
        """`_process_steady` of frames that follow each other, in one compiled call: the same
        estimates as frame by frame (the recursion and the lag run sample by sample either
        way), at one call's cost, so that an estimator that fell behind (1 ms or shorter
        frames queued up) catches up instead of paying its per-frame cost on each."""
        u = np.concatenate([f.channels["v_in_v"] for f in frames])
        z = np.concatenate([f.channels["v_out_v"] for f in frames])
        return self._push_steady(frames, u, z)

    def _push_steady(self, frames: Sequence[Frame], u: FloatArray, v_out_v: FloatArray) -> Batch:
        p = self.pipeline
        first = p.out_index
        at = p.index
        queue = self._queue
        for frame in frames:
            queue.append(_Queued(frame, at))
            at += frame.n_samples
        self.frames += len(frames)
        release_to = self._release_to(at)
        values, sigmas = p.push_steady(v_out_v, u, release_to - first)
        last = frames[-1]
        self._last_u = u if len(frames) == 1 else u[u.size - last.n_samples :]
        out = []
        while queue and queue[0].start + queue[0].frame.n_samples <= release_to:
            head = queue.popleft()
            a = head.start - first
            out.append(
                self._steady_estimates(head.frame, values[:, a : a + head.frame.n_samples], sigmas)
            )
        self._buffer_start = release_to
        return Batch(tuple(out), False)

    def _release_to(self, end: int) -> int:
        """The end of the last queued frame whose estimates are complete once the samples
        before `end` are in (each needs the lag's samples after it), or where the release
        stands if none."""
        p = self.pipeline
        limit = end - p.lag
        release_to = p.out_index
        for queued in self._queue:
            frame_end = queued.start + queued.frame.n_samples
            if frame_end > limit:
                break
            release_to = frame_end
        return max(release_to, p.out_index)

    def _steady_estimates(
        self, frame: Frame, values: FloatArray, sigmas: tuple[float, ...]
    ) -> Estimates:
        """The derived frames of `frame` from its estimates (q, n) and each output's σ."""
        n = frame.n_samples
        key = (n, sigmas)
        tiles = self._sigma_tiles.get(key)
        if tiles is None:
            tiles = np.repeat(np.array(sigmas)[:, None], n, axis=1)
            tiles.flags.writeable = False  # shared by every frame of this length and σ
            if len(self._sigma_tiles) >= 16:
                self._sigma_tiles.clear()
            self._sigma_tiles[key] = tiles
        deflection = derived_frame(frame, {"deflection_m": values[0], "sigma_m": tiles[0]})
        if values.shape[0] == 1:
            return Estimates(deflection, None)
        force = values[1] - self.offset_n if self.offset_n else values[1]
        return Estimates(deflection, derived_frame(frame, {"force_n": force, "sigma_n": tiles[1]}))

    def process_run(self, run: list[Accepted]) -> Batch:
        """Filter frames an intake accepted that arrived together, each following the one
        before (`Continuity.follows`; the first as it follows the last one filtered), in one
        pass of the pipeline: the same estimates as frame by frame, each adc frame's derived
        frames its own, at one call's overhead instead of one per frame."""
        if not run:
            return Batch((), False)
        prepared = self.prepare_run(run)
        return self.finish(
            prepared, self.pipeline.push(prepared.u, prepared.z, prepared.release_to)
        )

    def prepare_run(self, run: list[Accepted]) -> Prepared:
        """`process_run` up to the pipeline's push, then `finish`."""
        assert all(one.continuity.follows for one in run[1:]), "a run of frames that follow"
        continuity = run[0].continuity
        if self._restart:
            self._restart = False
            continuity = Continuity(Link.FIRST)
        return self._prepare([one.frame for one in run], continuity)

    def process_frame(self, frame: Frame) -> Batch | Rejection:
        """Check (with the estimator's own intake) and filter one adc frame; a rejected frame
        is counted there and its samples are missing before the next."""
        accepted = self.own_intake.accept_frame(frame)
        if accepted is None:
            reason, detail = self.own_intake.rejection or ("malformed", "rejected")
            return Rejection(reason, detail)
        return self.process(accepted)

    def accept(self, payload: bytes | bytearray | memoryview) -> Batch | None:
        """Decode, check and filter one adc payload with the estimator's own intake; None if
        rejected (counted, logged)."""
        accepted = self.own_intake.accept(payload)
        return None if accepted is None else self.process(accepted)

    def _prepare(self, frames: list[Frame], continuity: Continuity) -> Prepared:
        p = self.pipeline
        resets_before = p.resets
        link = continuity.link
        estimates: list[Estimates] = []
        bridged = 0
        if link is not Link.NEXT:
            if link is Link.GAP and self._last_u is not None:
                last = self._last_u
                drained = p.bridge(
                    continuity.missing_samples,
                    u_hold=float(last[-1]),
                    input_var_v2=float(np.var(last)) if last.size > 1 else 0.0,
                )
                if p.resets == resets_before:
                    bridged = continuity.missing_samples
            else:
                drained = p.reset()
            self._feed_commands(drained)
            estimates += self._collect(drained)
            # Everything held has been released; the next estimates start after the gap.
            self._queue.clear()
            self._chunks.clear()
            self._buffer_start = p.out_index
        reset = link not in (Link.NEXT, Link.GAP) or p.resets > resets_before
        self.frames += len(frames)
        inputs = [np.ascontiguousarray(f.channels["v_in_v"], dtype=np.float64) for f in frames]
        start = p.index
        for frame in frames:
            self._queue.append(_Queued(frame, start))
            start += frame.n_samples
        if len(frames) == 1:
            u, z = inputs[0], self.design.measurement_m(frames[0].channels["v_out_v"])
        else:
            u = np.concatenate(inputs)
            z = self.design.measurement_m(np.concatenate([f.channels["v_out_v"] for f in frames]))
        return Prepared(
            frames, link, estimates, reset, bridged, u, z, self._release_to(p.index + u.size)
        )

    def finish(self, prepared: Prepared, released: Released) -> Batch:
        """What the pipeline released for a prepared run: the derived frames now complete."""
        frames, link, estimates = prepared.frames, prepared.link, prepared.estimates
        self._last_u = np.ascontiguousarray(frames[-1].channels["v_in_v"], dtype=np.float64)
        self._feed_commands(released)
        estimates += self._collect(released)
        if self.adapter is not None:
            if link is not Link.NEXT:
                self.adapter.clear()
            for frame in frames:
                swapped = self.adapter.feed_and_poll(self, frame, wait=self.adapt_in_line)
                if swapped is not None:
                    estimates += swapped.estimates
        return Batch(tuple(estimates), prepared.reset, prepared.bridged)

    def close(self) -> None:
        """Stop the adaptation worker, if any (the estimator is stopping)."""
        if self.adapter is not None:
            self.adapter.close()

    def flush(self) -> Batch:
        """Release every held estimate (the stream ended, or the process stops)."""
        released = self.pipeline.drain()
        self._feed_commands(released)
        return Batch(self._collect(released), False)

    def _collect(self, released: Released) -> tuple[Estimates, ...]:
        """Keep released estimates; build the derived frames of every queued adc frame now
        covered. The released pieces are kept as they came (no copy while a frame is made of
        one piece, as without a lag)."""
        if released.count:
            if not self._chunks:
                self._buffer_start = released.start
            else:
                assert released.start == self._chunks_end, (released.start, self._chunks_end)
            self._chunks.append((released.start, released.values, released.sigmas))
            self._chunks_end = released.start + released.count
        self._step_onsets += released.steps
        out: list[Estimates] = []
        while self._queue:
            head = self._queue[0]
            n = head.frame.n_samples
            if head.start < self._buffer_start:  # lost in a reset before it was released
                self._queue.popleft()
                continue
            if not self._chunks or head.start + n > self._chunks_end:
                break  # not all in yet
            piece = self._take(head.start, n)
            if piece is None:
                break
            self._queue.popleft()
            out.append(self._estimates(head, *piece))
        # Drop the pieces every remaining frame is past.
        keep_from = self._queue[0].start if self._queue else None
        while self._chunks:
            start, values, _sig = self._chunks[0]
            if keep_from is not None and start + values.shape[0] > keep_from:
                break
            self._chunks.popleft()
            self._buffer_start = start + values.shape[0]
        return tuple(out)

    def _take(self, start: int, n: int) -> tuple[FloatArray, FloatArray] | None:
        """The estimates of samples start .. start+n-1 from the kept pieces, or None if they
        are not all in yet."""
        values: list[FloatArray] = []
        sigmas: list[FloatArray] = []
        need = n
        at = start
        for c_start, c_values, c_sigmas in self._chunks:
            c_end = c_start + c_values.shape[0]
            if c_end <= at:
                continue
            lo = at - c_start
            hi = min(c_values.shape[0], lo + need)
            values.append(c_values[lo:hi])
            sigmas.append(c_sigmas[lo:hi])
            need -= hi - lo
            at += hi - lo
            if need == 0:
                break
        if need:
            return None
        if len(values) == 1:
            return values[0], sigmas[0]
        return np.concatenate(values), np.concatenate(sigmas)

    def _estimates(self, queued: _Queued, values: FloatArray, sigmas: FloatArray) -> Estimates:
        frame = queued.frame
        deflection = derived_frame(
            frame,
            {
                "deflection_m": np.ascontiguousarray(values[:, 0]),
                "sigma_m": np.ascontiguousarray(sigmas[:, 0]),
            },
        )
        force = None
        if self.pipeline.q > 1:
            raw = values[:, 1]
            tared = raw - self.offset_n if self.offset_n else raw.copy()
            end = queued.start + frame.n_samples
            flags = 0
            if self._step_onsets and min(self._step_onsets) < end:
                flags = FLAG_FORCE_STEP
                self._step_onsets = [s for s in self._step_onsets if s >= end]
            force = derived_frame(
                frame,
                {"force_n": tared, "sigma_n": np.ascontiguousarray(sigmas[:, 1])},
                flags=flags,
            )
        return Estimates(deflection, force)

    # --- commands --------------------------------------------------------------------------
    def _feed_commands(self, released: Released) -> None:
        if not self._pending:
            return
        innovations = self.pipeline.last_check_innovations
        for acc in self._pending:
            if acc.command == "tare" and self.pipeline.q > 1 and released.count:
                acc.add(released.values[:, 1])
            elif acc.command == "characterize" and innovations.size:
                acc.add(innovations**2)

    def start(self, command: str, samples: int, token: object = None) -> Accumulator:
        """Begin a tare or characterize over the next `samples` samples."""
        acc = Accumulator(command, samples, token=token)
        self._pending.append(acc)
        return acc

    @property
    def has_pending(self) -> bool:
        return bool(self._pending)

    def finished(self) -> list[tuple[Accumulator, dict[str, object]]]:
        """Complete every finished command; return each with its reply."""
        done = [acc for acc in self._pending if acc.done]
        self._pending = [acc for acc in self._pending if not acc.done]
        return [(acc, self._complete(acc)) for acc in done]

    def _complete(self, acc: Accumulator) -> dict[str, object]:
        if acc.command == "tare":
            self.offset_n = acc.total / acc.count
            return {"ok": True, "offset_n": self.offset_n, "samples": acc.count}
        # characterize: E[ν²] = α R + β for the filter the innovations came from (see
        # design.innovation_terms: unbiased in force mode too, the force held constant).
        d = self.pipeline.check_design
        innovation_var = acc.total / acc.count
        alpha, beta = innovation_terms(d)
        r_new = (innovation_var - beta) / alpha
        if not (math.isfinite(r_new) and r_new > 0):
            return {"ok": False, "error": f"innovation variance {innovation_var:g} m² too small"}
        previous = self.pipeline.model.measurement_var_m2
        self.apply_model(self.pipeline.model.with_values(measurement_var_m2=r_new))
        return {
            "ok": True,
            "measurement_noise_var_m2": r_new,
            "previous_measurement_noise_var_m2": previous,
            "innovation_var_m2": innovation_var,
            "samples": acc.count,
        }

    def apply_model(self, model: Model) -> Batch:
        """Swap in another model without a reset: each filter's state is carried over into
        the new design's coordinates (`Pipeline.swap`)."""
        released = self.pipeline.swap(model)
        return Batch(self._collect(released), False)

    def reset(self) -> None:
        """The `reset` command: restart the filter at the next frame (the stream's counters
        go on: a frame lost after this is still a gap)."""
        self._restart = True

    def cancel_pending(self) -> list[Accumulator]:
        pending, self._pending = self._pending, []
        return pending

    def info(self) -> dict[str, object]:
        d = self.design
        p = self.pipeline
        steady = d.steady_sigmas()
        return {
            "mode": d.mode,
            "model": p.model.name,
            "converged": p.converged,
            "offset_n": self.offset_n,
            "measurement_noise_var_m2": d.R,
            "random_walk_n2_per_sample": d.force.q if d.force is not None else None,
            "steady_sigma_m": float(steady[0]),
            "steady_sigma_n": float(steady[1]) if d.C_force is not None else None,
            "startup_samples": len(d.schedule.K),
            **p.info(),
            **(self.adapter.info() if self.adapter is not None else {}),
        }


def derived_frame(adc: Frame, channels: dict[str, FloatArray], *, flags: int = 0) -> Frame:
    """A derived frame carrying the seq and times of the adc frame it comes from.

    Every field but the channels comes from `adc`, already validated, and the channels are
    the filter's float64 outputs of adc's length under fixed names; so the frame is built
    without running `Frame`'s validation again (a third of the frame path's per-frame cost).
    tests/unit/test_estimator_core.py checks it equals a validated Frame.
    """
    frame = object.__new__(Frame)
    fields = frame.__dict__  # a frozen dataclass's fields, set once here
    fields["sensor"] = adc.sensor
    fields["seq"] = adc.seq
    fields["t0_ns"] = adc.t0_ns
    fields["period_ns"] = adc.period_ns
    fields["channels"] = MappingProxyType(channels)
    fields["flags"] = flags
    fields["n_samples"] = adc.n_samples
    return frame


def new_estimator(
    sensor: str,
    model: Model,
    mode: str,
    *,
    random_walk_n2_per_sample: float | None = None,
    block: int = 50,
    lag_samples: int = 0,
    force_model: str | None = None,
    adapt: AdaptSettings | None = None,
) -> SensorEstimator:
    """A sensor's estimator for `model` in `mode` (designs are shared between sensors)."""
    settings = Settings(
        mode=mode,
        force_model=force_model or Settings.force_model,
        lag_samples=lag_samples,
        random_walk_n2_per_sample=random_walk_n2_per_sample,
        block=block,
    )
    return SensorEstimator(sensor, model, settings, adapt=adapt)
