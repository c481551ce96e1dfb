"""`microforce bench accuracy`: the estimator's accuracy against the best-tuned alternatives.

Prints one JSON object (figures in µN unless named otherwise; every figure is a mean over
the seeds, with per-seed values where a comparison is made). Seeds 101.. and scenario
parameters drawn from them are held out: the unit tests and docs/estimator.md's other
examples use other ones. Sections (``--only NAME``, repeatable):

- ``scenarios``: four unknown tip forces, V = 0, the paper's noise and model: a 1 mN step
  and a 100 µN step (onset at 0.35..0.40 s, RMS over the 50 ms after it), a 50 Hz 0.5 mN
  sine (random phase; RMS over 0.35..0.55 s) and a 5 mN/s ramp (from 0.35..0.40 s; RMS
  over the 0.2 s after its start). For each: the estimator with its defaults at
  ``--lag-ms 0`` and ``2``; the random-walk model alike (the old default); a causal
  2nd-order Butterworth of the raw force z/(k1 G(1)) with its cut-off scanned per scenario
  and seed (`CUTOFFS_HZ`), and the same whose output may be advanced by up to 2 ms (cut-off
  and advance both tuned); the offline RTS smoother; and, for the steps, the least-squares
  estimate with 2 ms of look-ahead that knows the model, the force before the step *and the
  onset* (the step filter's correction from the true onset: what detecting the step and
  its onset costs is the difference).
- ``lags``: the estimator's RMS error on the same scenarios at ``--lag-ms`` 0, 1, 2, 5 and
  10 (the look-ahead each buys; 3 seeds from 111, held out of the other sections too).
- ``piecewise``: ``--force-model piecewise`` on a constant force (static noise std, and
  the least-squares bound 245 µN/√N for the same N), the detection delay of the 1 mN steps
  above, and false steps on F = 0 over ``--false-seconds`` (default 100 s) with V = 0,
  with 15 V steps (a 7.5 V square wave at 2 Hz; three such runs) and with a 5 V PRBS.
- ``model_check``: ok on matched data (5 seeds: F = 0; a 1 mN step; a 15 V step; a PRBS;
  a 1 mN step under a 10 V PRBS, as in ``bench offline``'s recording; a 50 Hz sine),
  per force model and in deflection mode; on plants with resonance × 1.02, damping × 1.5
  and gain × 1.05 under a PRBS (and a 15 V step): when the check first fails, and the ratio
  RMS(error) / RMS(published σ) over the failing stretch.
- ``adapt``: a plant with resonance × 1.02 and gain × 1.05 under a PRBS, 15 s, deflection
  mode: the worst |δ̂ - δ|/k1 over the last 5 s with and without ``--adapt``.
- ``gaps``: ``--clock-jitter-ns 20000`` against the ideal clock (resets, largest difference of
  the estimates), and a 10-frame gap in a constant force: the largest |error|/σ in the 5 ms
  after it.

``--quick`` uses 3 seeds and 20 s for the false-step runs.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import signal

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import Profile, parse_profile
from microforce.bus.cli import parser_for
from microforce.bus.model import Model, paper_model
from microforce.estimate.core import Batch, new_estimator
from microforce.estimate.design import ForceSpec, design
from microforce.estimate.figures import simulate
from microforce.estimate.lag import LagLine, lag_gains
from microforce.estimate.offline import estimate_arrays
from microforce.estimate.runner import KalmanRunner
from microforce.estimate.steps import REFERENCE_Q_N2, signatures

FloatArray = npt.NDArray[np.float64]
SECTIONS = ("scenarios", "lags", "piecewise", "model_check", "adapt", "gaps")
LAGS_MS = (0.0, 1.0, 2.0, 5.0, 10.0)
KINDS = ("step_1mN", "step_100uN", "sine_50Hz", "ramp_5mN_per_s")
CUTOFFS_HZ = np.geomspace(20, 3000, 40)
LAG_MS = 2.0
SECONDS = 0.7
log = logging.getLogger("microforce")


def _simulate(
    model: Model,
    seconds: float,
    *,
    force: Profile | str = "zero",
    voltage: Profile | str = "zero",
    seed: int,
    **plant: Any,
) -> dict[str, FloatArray]:
    return simulate(
        seconds, model=model, force=force, voltage=voltage, seed=seed, frame_samples=250, **plant
    )


def scenario(kind: str, seed: int) -> tuple[Profile, tuple[float, float]]:
    """The force profile and the RMS window (s) of one scenario, its parameters from `seed`."""
    rng = np.random.default_rng(1000 + seed)
    t0 = 0.35 + float(rng.uniform(0.0, 0.05))
    if kind == "step_1mN":
        return Profile(kind, lambda t: np.where(t >= t0, 1e-3, 0.0)), (t0, t0 + 0.05)
    if kind == "step_100uN":
        return Profile(kind, lambda t: np.where(t >= t0, 1e-4, 0.0)), (t0, t0 + 0.05)
    if kind == "sine_50Hz":
        phase = float(rng.uniform(0, 2 * math.pi))
        return Profile(kind, lambda t: 5e-4 * np.sin(2 * np.pi * 50 * t + phase)), (0.35, 0.55)
    assert kind == "ramp_5mN_per_s"
    return Profile(kind, lambda t: np.where(t >= t0, 5e-3 * (t - t0), 0.0)), (t0, t0 + 0.2)


def _rms(estimate: FloatArray, truth: FloatArray, window: slice) -> float:
    return float(np.sqrt(np.mean((estimate[window] - truth[window]) ** 2)))


def butterworth_best(
    raw: FloatArray, truth: FloatArray, window: slice, *, max_advance: int, fs: float
) -> dict[str, float]:
    """The lowest RMS error of a 2nd-order Butterworth over CUTOFFS_HZ, its output advanced
    by 0..max_advance samples (output at k + a used as the estimate at k)."""
    best = {"rms_n": math.inf, "cutoff_hz": 0.0, "advance_samples": 0}
    for fc in CUTOFFS_HZ:
        b, a = signal.butter(2, fc, fs=fs)
        y = np.asarray(signal.lfilter(b, a, raw), dtype=np.float64)
        for advance in range(max_advance + 1):
            shifted = y[advance + window.start : advance + window.stop]
            rms = float(np.sqrt(np.mean((shifted - truth[window]) ** 2)))
            if rms < best["rms_n"]:
                best = {"rms_n": rms, "cutoff_hz": float(fc), "advance_samples": advance}
    return best


def oracle_step(model: Model, u: FloatArray, z: FloatArray, onset: int, lag: int) -> FloatArray:
    """The force estimate that knows the model, the force before the step (0) and the onset,
    and fits the step's amplitude by least squares from the samples up to k + lag: the step
    filter's reference with its correction from the true onset. NaN before onset - 2000."""
    d = design(model, "force", force=ForceSpec(1, REFERENCE_Q_N2))
    sig = signatures(d, lag)
    primary = design(model, "force")
    s0 = onset - 2000
    warm = KalmanRunner(primary)
    warm.process(u[:s0], z[:s0])  # a converged filter's cantilever state
    assert warm.x_prior is not None
    x = primary.to_plant(warm.x_prior)
    x[primary.n_plant] = 0.0  # the force before the step: known
    reference = KalmanRunner(d)
    reference.start_converged(d.from_plant(x))
    out = reference.process(u[s0:], z[s0:])
    line = LagLine(lag_gains(d, d.rows, lag))
    n = u.size - s0
    values, _ = line.push(out.values, out.sigmas, out.innovation_m, np.ones(n, dtype=bool))
    tail, _ = line.drain()
    F = np.concatenate([values[:, 1], tail[:, 1]])
    ages = np.arange(n) - (onset - s0)
    inside = (ages >= 0) & (ages < sig.length)
    rho = np.where(inside, sig.rho[np.clip(ages, 0, sig.length - 1)], 0.0)
    C = np.cumsum(rho * out.innovation_m) / sig.S
    info = sig.info[np.clip(ages, 0, sig.length - 1)]
    b = np.where(ages >= 0, C / np.maximum(info, 1e-300), 0.0)
    at = np.minimum(np.arange(n) + lag, n - 1)
    index = ages + lag  # φ_L(d) sits at d + lag
    ok = (index >= 0) & (index < sig.smooth.shape[0])
    F = F + np.where(ok, sig.smooth[np.clip(index, 0, sig.smooth.shape[0] - 1), 1], 0.0) * b[at]
    full = np.full(u.size, np.nan)
    full[s0:] = F
    return full


def section_scenarios(seeds: list[int]) -> dict[str, Any]:
    model = paper_model()
    fs = model.rate_hz
    g1 = model.static_gain_m_per_v / model.k2_m_per_v
    lag = round(LAG_MS * 1e-3 * fs)
    out: dict[str, Any] = {}
    for kind in KINDS:
        rows: list[dict[str, float]] = []
        for seed in seeds:
            profile, (a, b) = scenario(kind, seed)
            sim = _simulate(model, SECONDS, force=profile, seed=seed)
            window = slice(round(a * fs), round(b * fs))
            truth = sim["force_n"]
            row: dict[str, float] = {}
            for name, force_model in (("estimator", None), ("random_walk", "random-walk")):
                for L, tag in ((0, "lag0"), (lag, "lag2ms")):
                    est = estimate_arrays(
                        model, sim["v_in_v"], sim["v_out_v"], force_model=force_model, lag_samples=L
                    )
                    row[f"{name}_{tag}"] = _rms(est["force_n"], truth, window)
            smooth = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"], smoother=True)
            row["smoother_offline"] = _rms(smooth["force_n"], truth, window)
            raw = smooth["measured_m"] / (model.k1_m_per_n * g1)
            causal = butterworth_best(raw, truth, window, max_advance=0, fs=fs)
            advanced = butterworth_best(raw, truth, window, max_advance=lag, fs=fs)
            row["butterworth_causal"] = causal["rms_n"]
            row["butterworth_causal_cutoff_hz"] = causal["cutoff_hz"]
            row["butterworth_advanced"] = advanced["rms_n"]
            row["butterworth_advanced_cutoff_hz"] = advanced["cutoff_hz"]
            row["butterworth_advanced_ms"] = advanced["advance_samples"] / fs * 1e3
            if kind.startswith("step"):
                # With 2 ms of look-ahead only: causally, b̂ from the first samples after a
                # known onset is as wild as its 1/I says (that is what detection avoids).
                onset = int(np.argmax(truth != 0))
                oracle = oracle_step(model, sim["v_in_v"], smooth["measured_m"], onset, lag)
                row["known_onset_ls_lag2ms"] = _rms(oracle, truth, window)
            rows.append(row)
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        report: dict[str, Any] = {
            k: (round(v * 1e6, 2) if not k.endswith(("_hz", "_ms")) else round(v, 2))
            for k, v in mean.items()
        }
        report["per_seed_uN"] = {
            k: [round(r[k] * 1e6, 1) for r in rows]
            for k in (
                "estimator_lag0",
                "butterworth_causal",
                "estimator_lag2ms",
                "butterworth_advanced",
            )
        }
        report["lag0_below_causal_butterworth"] = bool(
            mean["estimator_lag0"] < mean["butterworth_causal"]
        )
        report["lag2ms_below_advanced_butterworth"] = bool(
            mean["estimator_lag2ms"] < mean["butterworth_advanced"]
        )
        report["seeds_lag0_below"] = sum(
            r["estimator_lag0"] < r["butterworth_causal"] for r in rows
        )
        report["seeds_lag2ms_below"] = sum(
            r["estimator_lag2ms"] < r["butterworth_advanced"] for r in rows
        )
        if kind == "step_1mN":
            report["lag2ms_at_most_half_advanced_butterworth"] = bool(
                mean["estimator_lag2ms"] <= 0.5 * mean["butterworth_advanced"]
            )
        out[kind] = report
    return out


def section_lags(seeds: list[int]) -> dict[str, Any]:
    model = paper_model()
    fs = model.rate_hz
    out: dict[str, Any] = {}
    for kind in KINDS:
        row: dict[str, list[float]] = {f"{lag:g}ms": [] for lag in LAGS_MS}
        for seed in seeds:
            profile, (a, b) = scenario(kind, seed)
            sim = _simulate(model, SECONDS, force=profile, seed=seed)
            window = slice(round(a * fs), round(b * fs))
            for lag in LAGS_MS:
                est = estimate_arrays(
                    model, sim["v_in_v"], sim["v_out_v"], lag_samples=round(lag * 1e-3 * fs)
                )
                row[f"{lag:g}ms"].append(_rms(est["force_n"], sim["force_n"], window))
        out[kind] = {k: round(float(np.mean(v)) * 1e6, 2) for k, v in row.items()}
    out["seeds"] = seeds
    return out


def _frames(sim: dict[str, FloatArray], model: Model) -> list[Any]:
    """The simulation's samples as 250-sample adc frames of sensor b1."""
    from microforce.bus.frame import Frame

    return [
        Frame(
            sensor="b1",
            seq=seq,
            t0_ns=1_700_000_000_000_000_000 + seq * 250 * model.period_ns,
            period_ns=model.period_ns,
            channels={
                "v_in_v": sim["v_in_v"][seq * 250 : (seq + 1) * 250],
                "v_out_v": sim["v_out_v"][seq * 250 : (seq + 1) * 250],
            },
        )
        for seq in range(sim["v_in_v"].size // 250)
    ]


def _run_core(
    sim: dict[str, FloatArray],
    model: Model,
    *,
    drop: Callable[[int], bool] | None = None,
    watch: Callable[[Any, Batch], None] | None = None,
    **kw: Any,
) -> tuple[Any, dict[int, tuple[FloatArray, FloatArray]]]:
    """Feed a simulation frame by frame to a core; per seq (values, sigmas) of the force
    (deflection in deflection mode). `watch(estimator, batch)` sees every batch."""
    mode = kw.pop("mode", "force")
    est = new_estimator("b1", model, mode, **kw)
    got: dict[int, tuple[FloatArray, FloatArray]] = {}

    def keep(batch: Batch) -> None:
        for e in batch.estimates:
            if e.force is not None:
                got[e.force.seq] = (e.force.channels["force_n"], e.force.channels["sigma_n"])
            else:
                f = e.deflection
                got[f.seq] = (f.channels["deflection_m"], f.channels["sigma_m"])

    for frame in _frames(sim, model):
        if drop is not None and drop(frame.seq):
            continue
        result = est.process_frame(frame)
        assert isinstance(result, Batch)
        keep(result)
        if watch is not None:
            watch(est, result)
    keep(est.flush())
    return est, got


def section_piecewise(seeds: list[int], false_seconds: float) -> dict[str, Any]:
    model = paper_model()
    fs = model.rate_hz
    out: dict[str, Any] = {}
    # Static noise on a constant force (0.5 mN from the start), after 1 s.
    stds = []
    window_stds = []
    short = round(0.4 * fs)
    for seed in seeds[:3]:
        sim = _simulate(model, 4.0, force="step:5e-4@0", seed=seed)
        est = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"], force_model="piecewise")
        err = est["force_n"][round(1.0 * fs) :] - sim["force_n"][round(1.0 * fs) :]
        stds.append(float(np.std(err)))
        window_stds += [
            float(np.std(err[i : i + short])) for i in range(0, err.size - short, short)
        ]
    out["static_noise_std_uN"] = round(float(np.mean(stds)) * 1e6, 2)
    out["static_noise_goal_uN"] = 4.0
    out["static_window_s"] = 3.0
    out["static_noise_std_0.4s_windows_uN"] = round(float(np.mean(window_stds)) * 1e6, 2)
    # An unknown constant known from N samples: σ_meas / √N, σ_meas = √R / (k1 G(1)).
    g1 = model.static_gain_m_per_v / model.k2_m_per_v
    sigma_n = math.sqrt(model.measurement_var_m2) / (model.k1_m_per_n * g1)
    out["least_squares_bound_0.4s_uN"] = round(sigma_n / math.sqrt(short) * 1e6, 2)
    # Detection delay of the 1 mN steps.
    delays = []
    for seed in seeds:
        profile, _ = scenario("step_1mN", seed)
        sim = _simulate(model, SECONDS, force=profile, seed=seed)
        est, _got = _run_core(sim, model, force_model="piecewise")
        onset = int(np.argmax(sim["force_n"] != 0))
        found = [d for o, d in est.pipeline.detector.found if abs(o - onset) < 50]
        delays.append((found[0] - onset) / fs * 1e3 if found else math.inf)
    out["step_1mN_detection_ms"] = [round(d, 3) for d in delays]
    out["step_1mN_detection_max_ms"] = round(max(delays), 3)
    # False steps on F = 0 (three runs with 15 V steps: each restart after a transient is a
    # fresh chance of a false alarm).
    false: dict[str, Any] = {}
    for voltage, runs in (("zero", 1), ("square:7.5:2", 3), ("prbs:5", 1)):
        steps = fallbacks = 0
        for i in range(runs):
            sim = _simulate(model, false_seconds, voltage=voltage, seed=600 + i)
            est, _got = _run_core(sim, model, force_model="piecewise")
            steps += est.pipeline.force_steps
            fallbacks += est.pipeline.fallback_episodes
        false[voltage] = {
            "seconds": false_seconds * runs,
            "false_steps": steps,
            "per_100_s": round(steps * 100.0 / (false_seconds * runs), 3),
            "fallback_episodes": fallbacks,
        }
    out["false_steps"] = false
    return out


def section_model_check(seeds: list[int]) -> dict[str, Any]:
    model = paper_model()
    fs = model.rate_hz
    out: dict[str, Any] = {}
    matched: dict[str, Any] = {}
    cases: dict[str, dict[str, Any]] = {
        "F=0": {},
        "1mN_step": {"force": "step:1e-3@0.5"},
        "15V_step": {"voltage": "step:15@0.5"},
        "prbs_5V": {"voltage": "prbs:5"},
        "1mN_step_prbs_10V": {"force": "step:1e-3@0.5", "voltage": "prbs:10"},
        "sine_50Hz": {"force": "sine:5e-4:50"},
    }
    estimators: dict[str, dict[str, Any]] = {
        "switch": {"force_model": "switch"},
        "piecewise": {"force_model": "piecewise"},
        "random-walk": {"force_model": "random-walk"},
        "deflection": {"mode": "deflection"},
    }
    for name, kw in estimators.items():
        oks = {}
        for case, profile in cases.items():
            n_ok = 0
            for seed in seeds[:5]:
                sim = _simulate(model, 1.5, seed=seed, **profile)
                est, _g = _run_core(sim, model, **kw)
                n_ok += bool(est.pipeline.check.run_result()["ok"])
            oks[case] = f"{n_ok}/{len(seeds[:5])}"
        matched[name] = oks
    out["matched_ok"] = matched
    mismatched: dict[str, Any] = {}
    plants: dict[str, dict[str, Any]] = {
        "resonance_x1.02": {"resonance_factor": 1.02},
        "damping_x1.5": {"damping_factor": 1.5},
        "gain_x1.05": {"gain_factor": 1.05},
    }
    for plant, factors in plants.items():
        for voltage in ("prbs:5", "step:15@0.5"):
            for name in ("switch", "deflection"):
                sim = _simulate(model, 2.0, voltage=voltage, seed=seeds[0], **factors)
                truth = sim["deflection_m" if name == "deflection" else "force_n"]
                first: list[float] = []
                errors: list[FloatArray] = []
                sigmas: list[FloatArray] = []

                def watch(
                    est: Any,
                    batch: Batch,
                    *,
                    truth: FloatArray = truth,
                    first: list[float] = first,
                    errors: list[FloatArray] = errors,
                    sigmas: list[FloatArray] = sigmas,
                ) -> None:
                    if not est.pipeline.check.failing:
                        return
                    if not first:
                        first.append(est.pipeline.index / fs)
                    for e in batch.estimates:
                        f = e.force if e.force is not None else e.deflection
                        column = "force_n" if e.force is not None else "deflection_m"
                        sigma = "sigma_n" if e.force is not None else "sigma_m"
                        part = slice(f.seq * 250, (f.seq + 1) * 250)
                        errors.append(f.channels[column] - truth[part])
                        sigmas.append(f.channels[sigma])

                est, _g = _run_core(sim, model, watch=watch, **estimators[name])
                ratio = None
                if errors:
                    e_all, s_all = np.concatenate(errors), np.concatenate(sigmas)
                    ratio = round(float(np.sqrt(np.mean(e_all**2) / np.mean(s_all**2))), 3)
                mismatched[f"{plant} {voltage} {name}"] = {
                    "first_failed_after_s": round(first[0], 3) if first else None,
                    "ok_for_the_run": est.pipeline.check.run_result()["ok"],
                    "error_over_sigma_while_failing": ratio,
                }
    out["mismatched"] = mismatched
    return out


def section_adapt() -> dict[str, Any]:
    from microforce.estimate.adapt import AdaptSettings
    from microforce.estimate.core import SensorEstimator
    from microforce.estimate.pipeline import Settings

    model = paper_model()
    fs = model.rate_hz
    sim = _simulate(
        model, 15.0, voltage="prbs:5", seed=701, resonance_factor=1.02, gain_factor=1.05
    )
    out: dict[str, Any] = {}
    last = slice(round(10.0 * fs), None)
    for name, adapt in (("without", None), ("with", AdaptSettings())):
        est = SensorEstimator(
            "b1", model, Settings(mode="deflection"), adapt=adapt, adapt_in_line=True
        )
        values: dict[int, FloatArray] = {}
        for frame in _frames(sim, model):
            result = est.process_frame(frame)
            assert isinstance(result, Batch)
            for e in result.estimates:
                values[e.deflection.seq] = e.deflection.channels["deflection_m"]
        for e in est.flush().estimates:
            values[e.deflection.seq] = e.deflection.channels["deflection_m"]
        d_hat = np.concatenate([values[s] for s in sorted(values)])
        err = (d_hat[last] - sim["deflection_m"][last]) / model.k1_m_per_n
        out[f"{name}_adapt_worst_uN"] = round(float(np.max(np.abs(err))) * 1e6, 2)
        if est.adapter is not None:
            out["adaptations"] = est.adapter.swaps
            out["last_fit"] = est.adapter.last
    out["goal_uN"] = 50.0
    out["seconds"] = 15.0
    return out


def section_gaps(seeds: list[int]) -> dict[str, Any]:
    model = paper_model()
    fs = model.rate_hz
    out: dict[str, Any] = {}
    # Clock jitter: the same samples, t0 stamped ±20 µs.
    from microforce.bus.frame import encode_frame

    diffs = []
    resets = []
    for seed in seeds[:3]:
        runs = []
        for jitter in (0, 20_000):
            front = FrontEnd(
                FrontEndConfig(
                    model=model,
                    force=parse_profile("step:1e-3@0.5"),
                    seed=seed,
                    clock_jitter_ns=jitter,
                )
            )
            front.start_ns = 1_700_000_000_000_000_000
            est = new_estimator("s1", model, "force")
            values = []
            for adc, _t in front.next_block(100):
                result = est.accept(encode_frame(adc))
                assert result is not None
                values += [e.force.channels["force_n"] for e in result.estimates if e.force]
            values += [e.force.channels["force_n"] for e in est.flush().estimates if e.force]
            runs.append(np.concatenate(values))
            if jitter:
                resets.append(
                    est.resets + est.own_intake.stats.clock_steps + est.own_intake.stats.gaps
                )
        diffs.append(float(np.max(np.abs(runs[0] - runs[1]))))
    out["clock_jitter_20us"] = {
        "resets_clock_steps_gaps": resets,
        "max_estimate_difference_n": max(diffs),
    }
    # A 10-frame gap in a constant force.
    worst = []
    for seed in seeds[:5]:
        sim = _simulate(model, 2.0, force="step:5e-4@0", seed=seed)
        est, got = _run_core(sim, model, drop=lambda s: 40 <= s < 50)
        after = [s for s in sorted(got) if s >= 50]
        F = np.concatenate([got[s][0] for s in after])
        S = np.concatenate([got[s][1] for s in after])
        T = sim["force_n"][50 * 250 : 50 * 250 + F.size]
        ratio = np.abs(F - T) / S
        worst.append(float(np.max(ratio[: round(0.005 * fs)])))
        assert est.resets == 0 and est.pipeline.bridged_gaps == 1
    out["gap_10_frames"] = {
        "max_error_over_sigma_in_5_ms_after": [round(w, 2) for w in worst],
        "bridged": True,
    }
    return out


def run(argv: list[str]) -> dict[str, Any]:
    parser = parser_for("bench accuracy", "the estimator's accuracy against tuned alternatives")
    parser.add_argument("--quick", action="store_true", help="3 seeds, 20 s false-step runs")
    parser.add_argument("--only", action="append", choices=SECTIONS, default=None)
    parser.add_argument("--seeds", type=int, default=None, help="seeds 101.. (default 8)")
    parser.add_argument("--false-seconds", type=float, default=None)
    args = parser.parse_args(argv)
    n = args.seeds or (3 if args.quick else 8)
    seeds = list(range(101, 101 + n))
    false_seconds = args.false_seconds or (20.0 if args.quick else 100.0)
    logging.getLogger("microforce").setLevel(logging.ERROR)  # the scenarios warn on purpose
    result: dict[str, Any] = {"load_average_1min": round(os.getloadavg()[0], 2), "seeds": seeds}
    started = time.monotonic()
    for section in args.only or SECTIONS:
        if section == "scenarios":
            result[section] = section_scenarios(seeds)
        elif section == "lags":
            result[section] = section_lags([111, 112, 113])
        elif section == "piecewise":
            result[section] = section_piecewise(seeds, false_seconds)
        elif section == "model_check":
            result[section] = section_model_check(seeds)
        elif section == "adapt":
            result[section] = section_adapt()
        else:
            result[section] = section_gaps(seeds)
    result["seconds"] = round(time.monotonic() - started, 1)
    result["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    return result
