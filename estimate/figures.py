"""The estimator's accuracy figures on the simulator, as one JSON object.

    python -m microforce.estimate.figures

The same scenarios and seeds as tests/unit/test_estimator.py, which asserts the thresholds;
this prints the measured values (about 15 s):

- ``paper``: the paper's 15 V step, deflection mode: static noise of δ̂ against the raw
  measurement's (ratio), worst-case force error (δ̂ - δ)/k1 from 20 ms on, first peak and
  ringing frequency against the truth;
- ``riccati``: measured steady-state error variance / the Riccati prediction on a 40 s
  matched simulation, both modes (force mode with a random-walk force of the model's
  intensity);
- ``force_step``: an unknown 1 mN force step, the random-walk force model's default tuning:
  static noise and RMS error over the 50 ms after the step for it, the RTS smoother, the best
  2nd-order Butterworth low-pass of δ/k1 (over 60 cut-offs, 30 Hz to 5 kHz) and the one as
  quiet as the filter;
- ``force_modes``: the paper's 15 V step (seed 2) in force mode with each force model, lag 0
  and 2 ms: static noise of δ̂ against the raw measurement's (ratio), and of F̂.

The accuracy against tuned alternatives on held-out scenarios is `microforce bench accuracy`.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import signal

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import Profile, parse_profile
from microforce.bus.model import Model, paper_model
from microforce.estimate.design import design
from microforce.estimate.offline import estimate_arrays

FloatArray = npt.NDArray[np.float64]


def simulate(
    seconds: float,
    *,
    voltage: str | Profile = "zero",
    force: str | Profile = "zero",
    seed: int = 1,
    model: Model | None = None,
    frame_samples: int = 2500,
    **plant: Any,
) -> dict[str, FloatArray]:
    """The simulator (matched model unless told otherwise; `plant`: its other
    `FrontEndConfig` fields, e.g. a mismatch) as flat arrays."""
    config = FrontEndConfig(
        model=model or paper_model(),
        voltage=parse_profile(voltage) if isinstance(voltage, str) else voltage,
        force=parse_profile(force) if isinstance(force, str) else force,
        frame_samples=frame_samples,
        seed=seed,
        **plant,
    )
    front = FrontEnd(config)
    pairs = front.next_block(round(seconds / (frame_samples * config.model.period_s)))
    if front.clipped_frames:  # a scenario must not measure the ADC's rails
        raise ValueError(f"{front.clipped_frames} frames clipped: the scenario is out of range")
    return {
        "v_in_v": np.concatenate([a.channels["v_in_v"] for a, _ in pairs]),
        "v_out_v": np.concatenate([a.channels["v_out_v"] for a, _ in pairs]),
        "deflection_m": np.concatenate([t.channels["deflection_m"] for _, t in pairs]),
        "force_n": np.concatenate([t.channels["force_n"] for _, t in pairs]),
    }


def random_walk_force(seconds: float, q_n2: float, seed: int, period_s: float) -> Profile:
    steps = np.random.default_rng(seed).standard_normal(round(seconds / period_s) + 1)
    walk = np.concatenate([[0.0], np.cumsum(steps * math.sqrt(q_n2))])

    def force(t_s: FloatArray) -> FloatArray:
        return np.asarray(walk[np.rint(t_s / period_s).astype(np.int64)], dtype=np.float64)

    return Profile("random-walk", force)


def ringing_hz(x: FloatArray, period_s: float) -> float:
    peaks, _ = signal.find_peaks(x, prominence=1e-7)
    return float(1.0 / (np.mean(np.diff(peaks[:10])) * period_s))


def paper_scenario(model: Model) -> dict[str, float]:
    ts = model.period_s
    sim = simulate(0.4, voltage="step:15@0.05", seed=2, model=model)
    est = estimate_arrays(model, sim["v_in_v"], sim["v_out_v"], mode="deflection")
    truth = sim["deflection_m"]
    t = np.arange(truth.size) * ts
    static, running, after = t > 0.3, t >= 0.02, t > 0.05
    raw = float(np.std(est["measured_m"][static] - truth[static]))
    filtered = float(np.std(est["deflection_m"][static] - truth[static]))
    worst = float(np.max(np.abs(est["deflection_m"][running] - truth[running])))
    return {
        "raw_static_noise_m": raw,
        "estimate_static_noise_m": filtered,
        "noise_reduction": raw / filtered,
        "worst_force_error_n": worst / model.k1_m_per_n,
        "first_peak_error": float(est["deflection_m"][after].max() / truth[after].max() - 1),
        "ringing_frequency_error": ringing_hz(est["deflection_m"][after], ts)
        / ringing_hz(truth[after], ts)
        - 1,
        "ringing_hz": ringing_hz(truth[after], ts),
    }


def riccati_ratios(model: Model, seconds: float = 40.0) -> dict[str, float]:
    out: dict[str, float] = {}
    for mode in ("deflection", "force"):
        d = design(model, mode)
        force: str | Profile = "zero"
        if mode == "force":
            force = random_walk_force(seconds, model.random_walk_n2_per_sample, 9, model.period_s)
        sim = simulate(seconds, force=force, seed=5, model=model)
        est = estimate_arrays(
            model, sim["v_in_v"], sim["v_out_v"], mode=mode, force_model="random-walk"
        )
        settled = slice(len(d.schedule.K) + 25_000, None)
        err_m = est["deflection_m"][settled] - sim["deflection_m"][settled]
        out[f"{mode}_deflection_ratio"] = float(np.mean(err_m**2) / d.riccati_deflection_var_m2())
        force_var = d.riccati_force_var_n2()
        if force_var is not None:
            err_n = est["force_n"][settled] - sim["force_n"][settled]
            out[f"{mode}_force_ratio"] = float(np.mean(err_n**2) / force_var)
    return out


def force_step(model: Model) -> dict[str, Any]:
    ts = model.period_s
    step_s = 0.5
    sim = simulate(0.7, force=f"step:1e-3@{step_s}", seed=4, model=model)
    static = slice(round(0.1 / ts), round(step_s / ts))
    after = slice(round(step_s / ts), round((step_s + 0.05) / ts))
    truth = sim["force_n"]

    def errors(estimate: FloatArray) -> tuple[float, float]:
        err = estimate - truth
        return float(np.std(err[static])), float(np.sqrt(np.mean(err[after] ** 2)))

    result: dict[str, Any] = {}
    for name, smoother in (("kalman", False), ("smoother", True)):
        est = estimate_arrays(
            model, sim["v_in_v"], sim["v_out_v"], smoother=smoother, force_model="random-walk"
        )
        noise, rms = errors(est["force_n"])
        result[name] = {"static_noise_n": noise, "rms_error_50ms_n": rms}
    raw = est["measured_m"] / model.k1_m_per_n
    cutoffs = np.geomspace(30, 5000, 60)

    def lowpass(fc: float) -> tuple[float, float]:
        b, a = signal.butter(2, fc, fs=1 / ts)
        return errors(np.asarray(signal.lfilter(b, a, raw), dtype=np.float64))

    table = np.array([lowpass(fc) for fc in cutoffs])
    best = int(np.argmin(table[:, 1]))
    result["butterworth_best_rms"] = {
        "cutoff_hz": float(cutoffs[best]),
        "static_noise_n": float(table[best, 0]),
        "rms_error_50ms_n": float(table[best, 1]),
    }
    quiet = result["kalman"]["static_noise_n"]
    fc_same = float(np.interp(quiet, table[:, 0], cutoffs))
    noise, rms = lowpass(fc_same)
    result["butterworth_same_noise"] = {
        "cutoff_hz": fc_same,
        "static_noise_n": noise,
        "rms_error_50ms_n": rms,
    }
    result["butterworth_beats_kalman_on_both"] = bool(
        np.any((table[:, 0] <= quiet) & (table[:, 1] <= result["kalman"]["rms_error_50ms_n"]))
    )
    return result


def force_modes(model: Model) -> dict[str, Any]:
    sim = simulate(0.4, voltage="step:15@0.05", seed=2, model=model)
    truth = sim["deflection_m"]
    static = np.arange(truth.size) * model.period_s > 0.3
    out: dict[str, Any] = {}
    for force_model in ("switch", "piecewise", "random-walk", "smooth"):
        for lag in (0, 50):
            est = estimate_arrays(
                model, sim["v_in_v"], sim["v_out_v"], force_model=force_model, lag_samples=lag
            )
            raw = float(np.std(est["measured_m"][static] - truth[static]))
            filtered = float(np.std(est["deflection_m"][static] - truth[static]))
            out[f"{force_model}_lag{lag}"] = {
                "deflection_noise_reduction": raw / filtered,
                "force_static_noise_n": float(np.std(est["force_n"][static])),
            }
    return out


def figures(model: Model | None = None) -> dict[str, Any]:
    model = model or paper_model()
    return {
        "paper": paper_scenario(model),
        "riccati": riccati_ratios(model),
        "force_step": force_step(model),
        "force_modes": force_modes(model),
    }


if __name__ == "__main__":
    print(json.dumps(figures()))
