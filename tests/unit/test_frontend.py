"""The simulated front end reproduces the paper's sensor (MODEL.md's oracle facts)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.signal import find_peaks

from microforce.acquire.frontend import Adc, FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus.frame import FLAG_CLIPPED, Frame, encode_frame
from microforce.bus.model import paper_model

pytestmark = pytest.mark.unit
RATE_HZ = 25_000


def run(seconds: float, **config: object) -> dict[str, np.ndarray]:
    front = FrontEnd(FrontEndConfig(**config), start_ns=1_000_000_000)  # type: ignore[arg-type]
    streams: dict[str, list[np.ndarray]] = {}
    flags = []
    for _ in range(round(seconds * RATE_HZ / front.config.frame_samples)):
        adc, truth = front.next_frames()
        flags.append(adc.flags)
        for frame in (adc, truth):
            for name, values in frame.channels.items():
                streams.setdefault(name, []).append(values)
    out = {name: np.concatenate(parts) for name, parts in streams.items()}
    out["flags"] = np.array(flags)
    return out


def step_response(**config: object) -> np.ndarray:
    return run(0.4, voltage=parse_profile("step:15@0"), noise_scale=0.0, **config)["deflection_m"]


def test_15v_step_settles_where_the_model_says() -> None:
    deflection = step_response()
    assert_allclose(deflection[-2500:].mean(), 1.3703e-5, rtol=0.005)


def test_15v_step_first_peak_overshoots_by_half() -> None:
    assert_allclose(step_response().max(), 2.06e-5, rtol=0.01)


def test_ringing_is_at_714_hz() -> None:
    deflection = step_response()
    window = deflection[125:2500]  # 5 ms .. 100 ms: the pure ringing of the dominant mode
    peaks, _ = find_peaks(window)
    period_s = np.mean(np.diff(peaks)) / RATE_HZ
    assert_allclose(1 / period_s, 713.8, rtol=0.01)


def test_force_and_voltage_see_the_same_dynamics() -> None:
    model = paper_model()
    by_voltage = step_response()
    by_force = run(
        0.4, force=parse_profile(f"step:{15 / model.volts_per_newton}@0"), noise_scale=0.0
    )["deflection_m"]
    assert_allclose(by_force, by_voltage, rtol=1e-9, atol=1e-15)
    assert_allclose(
        by_force[-2500:].mean() / (15 / model.volts_per_newton), 1.23e-3 * 0.99624, rtol=1e-3
    )  # k1 G(1) m/N


def test_gauge_chain_reads_52344_6_volts_per_metre_at_dc() -> None:
    out = run(0.4, voltage=parse_profile("step:15@0"), noise_scale=0.0)
    ratio = out["v_out_v"][-2500:].mean() / out["deflection_m"][-2500:].mean()
    assert_allclose(ratio, 52344.6, rtol=2e-4)  # the ADC's 0.3 mV step is 0.04 % of 0.72 V


def test_gauge_lowpass_attenuates_at_its_cutoff() -> None:
    out = run(
        0.2,
        voltage=parse_profile("sine:1:3100"),
        noise_scale=0.0,
        model=paper_model().with_values(lowpass_hz=3100.0),
    )
    # G already rolls off there; compare the chain output against the deflection it reads.
    ratio = np.std(out["v_out_v"][1000:]) / 52344.6 / np.std(out["deflection_m"][1000:])
    assert 0.6 < ratio < 0.8  # first-order at its corner: 1/sqrt(2) ≈ 0.707 (discretised)


def test_noise_variances_match_the_configured_ones_over_one_second() -> None:
    model = paper_model()
    out = run(1.0, seed=3)
    measured_m2 = np.var(out["v_out_v"] / model.volts_per_m)
    input_v2 = np.var(out["v_in_v"])
    assert_allclose(measured_m2, 9.02e-14, rtol=0.05)
    assert_allclose(input_v2, 8.14e-9, rtol=0.05)
    assert abs(np.mean(out["v_out_v"])) < 3 * np.sqrt(9.02e-14 / 25_000) * model.volts_per_m


def test_noise_is_seeded_and_reproducible() -> None:
    a, b, c = run(0.02, seed=5), run(0.02, seed=5), run(0.02, seed=6)
    assert np.array_equal(a["v_out_v"], b["v_out_v"])
    assert not np.array_equal(a["v_out_v"], c["v_out_v"])


@pytest.mark.parametrize("shape", ["laplace", "uniform"])
def test_other_noise_shapes_keep_the_variance(shape: str) -> None:
    out = run(1.0, seed=1, measurement_noise_shape=shape)
    assert_allclose(np.var(out["v_out_v"] / 52344.6), 9.02e-14, rtol=0.05)


def test_coloured_noise_is_correlated() -> None:
    out = run(1.0, seed=1, measurement_noise_corner_hz=500.0)
    x = out["v_out_v"] - out["v_out_v"].mean()
    lag1 = np.dot(x[:-1], x[1:]) / np.dot(x, x)
    assert lag1 > 0.8
    assert_allclose(np.var(x / 52344.6), 9.02e-14, rtol=0.1)


def test_adc_quantises_to_its_step_and_clips_at_its_rails() -> None:
    adc = Adc(16, 10.0)
    values, clipped = adc.convert(np.array([0.0, 1e-5, 0.0002, 5.0, 12.0, -12.0]))
    step = 20 / 65536
    assert_allclose(values / step, np.rint(values / step), atol=1e-9)
    assert values[1] == 0.0 and values[2] == pytest.approx(step)
    assert values[4] == pytest.approx(10 - step) and values[5] == pytest.approx(-10)
    assert list(clipped) == [2]


def test_a_clipping_voltage_channel_flags_its_frames() -> None:
    out = run(0.1, voltage=parse_profile("step:15@0.05"), noise_scale=0.0, vin_adc=Adc(16, 10.0))
    flags = out["flags"]  # one per 10 ms frame: the step lands in frame 5
    assert not np.any(flags[:5] & FLAG_CLIPPED)
    assert np.all(flags[5:] & FLAG_CLIPPED)
    assert out["v_in_v"].max() < 10.0


def test_frames_are_consecutive_and_times_advance_by_the_period() -> None:
    front = FrontEnd(FrontEndConfig(frame_samples=100), start_ns=5_000)
    frames = [front.next_frames()[0] for _ in range(5)]
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    assert [f.t0_ns for f in frames] == [5_000 + i * 100 * 40_000 for i in range(5)]
    assert all(f.period_ns == 40_000 for f in frames)


def test_mismatch_moves_the_simulated_plant() -> None:
    nominal = step_response()
    mismatched = step_response(gain_factor=1.1, resonance_factor=1.05, damping_factor=2.0)
    assert_allclose(mismatched[-2500:].mean() / nominal[-2500:].mean(), 1.1, rtol=0.005)
    peaks, _ = find_peaks(mismatched[125:2500])
    assert_allclose(RATE_HZ / np.mean(np.diff(peaks)), 713.8 * 1.05, rtol=0.01)


def test_blocks_are_bit_identical_to_frame_by_frame() -> None:
    config = FrontEndConfig(
        voltage=parse_profile("prbs:5"),
        force=parse_profile("sine:1e-3:50"),
        seed=9,
        measurement_noise_corner_hz=800.0,
        frame_samples=100,
    )
    one, block = FrontEnd(config, start_ns=7), FrontEnd(config, start_ns=7)
    singles = [one.next_frames() for _ in range(12)]
    blocks = block.next_block(5) + block.next_block(7)
    for (a1, t1), (a2, t2) in zip(singles, blocks, strict=True):
        assert (a1.seq, a1.t0_ns, a1.flags) == (a2.seq, a2.t0_ns, a2.flags)
        for f1, f2 in ((a1, a2), (t1, t2)):
            for name in f1.channels:
                assert np.array_equal(f1.channels[name], f2.channels[name])


@pytest.mark.parametrize("voltage", ["zero", "step:15@0.001", "prbs:5", "file"])
def test_frames_made_one_at_a_time_equal_checked_frames(voltage: str, tmp_path: Path) -> None:
    # iter_block builds its frames without Frame's checks: they are what Frame() would build.
    if voltage == "file":
        path = tmp_path / "v.csv"
        path.write_text("t_s,v\n0,0\n0.001,3\n0.002,-2\n")
        voltage = f"file:{path}"
    config = FrontEndConfig(voltage=parse_profile(voltage), seed=3, frame_samples=5)
    pairs = list(FrontEnd(config, start_ns=11).iter_block(8))
    assert len(pairs) == 8
    for adc, truth in pairs:
        for frame in (adc, truth):
            checked = Frame(sensor=frame.sensor, seq=frame.seq, t0_ns=frame.t0_ns,
                            period_ns=frame.period_ns, channels=dict(frame.channels),
                            flags=frame.flags)  # fmt: skip
            assert encode_frame(frame) == encode_frame(checked)
            assert frame.n_samples == checked.n_samples == 5
            assert all(v.dtype == np.float64 and v.ndim == 1 for v in frame.channels.values())
    assert [a.seq for a, _ in pairs] == list(range(8))


def test_clock_jitter_moves_only_the_stamps_within_its_bound() -> None:
    """--clock-jitter-ns stamps t0 with a measured clock; the samples stay those of the
    ideal run (the jitter has its own random stream)."""
    ideal = FrontEnd(FrontEndConfig(seed=4))
    jittered = FrontEnd(FrontEndConfig(seed=4, clock_jitter_ns=20_000))
    errors = []
    for _ in range(50):
        (a, ta), (b, tb) = ideal.next_frames(), jittered.next_frames()
        for x, y in ((a, b), (ta, tb)):
            assert x.seq == y.seq
            for name in x.channels:
                assert np.array_equal(x.channels[name], y.channels[name])
        assert tb.t0_ns == b.t0_ns
        errors.append(b.t0_ns - a.t0_ns)
    assert max(abs(e) for e in errors) <= 20_000
    assert len(set(errors)) > 40  # it really jitters
