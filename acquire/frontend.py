"""The simulated front end of one sensor, as a pure core: no Zenoh, no clock.

    V, F ─► cantilever (model × mismatch) ─► δ ─► gauge low-pass ─► + v ─► × V/m ─► ADC ─► v_out_v
    V + w ─► V-channel ADC ─► v_in_v

- The cantilever is the model's discrete G driven by u = V + (k1/k2) F, so force and voltage
  see the same dynamics (δ = k1 G F + k2 G V); its state is carried across frames.
- v is the measurement noise (variance ``measurement_var_m2`` on δ, white Gaussian by default;
  optionally Laplace/uniform or coloured, to exercise `characterize`).
- w is the input noise: the difference between the voltage the V channel reports and the
  voltage that drives the cantilever (the paper's generator noise, variance ``input_var_v2``).
  It is put on the V reading, which is where the estimator sees it and where `characterize`
  can measure it on a recording with no input.
- Both ADCs quantise and clip for real; a frame with a sample on a rail carries FLAG_CLIPPED.
- ``clock_jitter_ns`` stamps each frame's t0 with a measured clock instead of the ideal one:
  the ideal t0 plus a uniform error in ±clock_jitter_ns (its own random stream, so the
  samples are those of a run without jitter).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import signal

from microforce.acquire.profiles import Profile, parse_profile
from microforce.bus.errors import ConfigError
from microforce.bus.frame import FLAG_CLIPPED, Frame, trusted_frame
from microforce.bus.keys import check_sensor
from microforce.bus.model import Model, paper_model

FloatArray = npt.NDArray[np.float64]
NOISE_SHAPES = ("gaussian", "laplace", "uniform")


@dataclass(frozen=True)
class Adc:
    """A bipolar ADC: `bits` of resolution over ±`range_v`."""

    bits: int
    range_v: float

    def __post_init__(self) -> None:
        if not 2 <= self.bits <= 32:
            raise ConfigError(f"ADC resolution must be 2..32 bits, got {self.bits}")
        if not (math.isfinite(self.range_v) and self.range_v > 0):
            raise ConfigError(f"ADC range must be a positive voltage, got {self.range_v!r}")

    @property
    def step_v(self) -> float:
        return float(2 * self.range_v / 2**self.bits)

    def convert(
        self, volts: FloatArray, frame_samples: int | None = None
    ) -> tuple[FloatArray, npt.NDArray[np.int64]]:
        """Quantise and clip; return (volts as read, samples on a rail per frame of
        `frame_samples`, or in all when it is None)."""
        low, high = -(2 ** (self.bits - 1)), 2 ** (self.bits - 1) - 1
        codes = np.rint(volts / self.step_v)
        on_rail = (codes <= low) | (codes >= high)
        per_frame = on_rail.reshape(-1, frame_samples or on_rail.size).sum(axis=1)
        np.clip(codes, low, high, out=codes)
        return codes * self.step_v, per_frame


@dataclass(frozen=True)
class FrontEndConfig:
    """Everything that defines a simulated sensor run (the scenario)."""

    sensor: str = "s1"
    model: Model = field(default_factory=paper_model)
    voltage: Profile = field(default_factory=lambda: parse_profile("zero"))
    force: Profile = field(default_factory=lambda: parse_profile("zero"))
    frame_samples: int = 250
    seed: int | None = None
    noise_scale: float = 1.0
    measurement_noise_shape: str = "gaussian"
    measurement_noise_corner_hz: float = 0.0  # 0 = white; > 0 = first-order coloured noise
    gain_factor: float = 1.0
    resonance_factor: float = 1.0
    damping_factor: float = 1.0
    vout_adc: Adc = Adc(16, 10.0)
    vin_adc: Adc = Adc(24, 20.0)  # behind a 1:2 divider: the paper's 15 V step fits
    clock_jitter_ns: int = 0  # t0 stamped by a measured clock: ± this much (0 = ideal)

    def __post_init__(self) -> None:
        check_sensor(self.sensor)
        if not 1 <= self.frame_samples <= 1 << 20:
            raise ConfigError(f"frame length must be 1..{1 << 20} samples")
        if not (math.isfinite(self.noise_scale) and self.noise_scale >= 0):
            raise ConfigError(f"noise scale must be >= 0, got {self.noise_scale!r}")
        if self.measurement_noise_shape not in NOISE_SHAPES:
            raise ConfigError(
                f"noise shape must be one of {', '.join(NOISE_SHAPES)}, "
                f"got {self.measurement_noise_shape!r}"
            )
        nyquist = 0.5 / self.model.period_s
        if not 0 <= self.measurement_noise_corner_hz < nyquist:
            raise ConfigError(f"noise corner must be 0 (white) or below {nyquist:g} Hz")
        if not 0 <= self.clock_jitter_ns <= 10**9:
            raise ConfigError(f"clock jitter must be 0..1e9 ns, got {self.clock_jitter_ns!r}")

    @property
    def plant(self) -> Model:
        """The simulated cantilever: the nominal model with the configured mismatch."""
        return self.model.with_mismatch(
            gain_factor=self.gain_factor,
            resonance_factor=self.resonance_factor,
            damping_factor=self.damping_factor,
        )


class FrontEnd:
    """Produces (adc, truth) frame pairs, one block of `frame_samples` at a time."""

    def __init__(self, config: FrontEndConfig, *, start_ns: int = 0) -> None:
        self.config = config
        self.start_ns = start_ns
        self.seq = 0
        plant = config.plant
        self._period_s = plant.period_s
        self.period_ns = plant.period_ns
        self._volts_per_newton = plant.volts_per_newton
        num, den = plant.transfer_function()
        self._num, self._den = num, den
        self._z_defl = np.zeros(max(len(num), len(den)) - 1)
        a = plant.lowpass_pole
        self._lp_b, self._lp_a = np.array([0.0, 1.0 - a]), np.array([1.0, -a])
        self._z_lp = np.zeros(1)
        self._lowpass = plant.lowpass_hz > 0
        self._volts_per_m = plant.volts_per_m
        self._offset_v = plant.offset_v
        scale = config.noise_scale
        self._sigma_meas_m = scale * math.sqrt(plant.measurement_var_m2)
        self._sigma_in_v = scale * math.sqrt(plant.input_var_v2)
        corner = config.measurement_noise_corner_hz
        self._color = math.exp(-2 * math.pi * corner * self._period_s) if corner > 0 else 0.0
        self._z_color = np.zeros(1)
        meas_seed, input_seed, clock_seed = np.random.SeedSequence(config.seed).spawn(3)
        self._rng_meas = np.random.default_rng(meas_seed)
        self._rng_input = np.random.default_rng(input_seed)
        self._rng_clock = np.random.default_rng(clock_seed)
        self.clipped_frames = 0

    @property
    def sample_index(self) -> int:
        """Index of the next sample since the start."""
        return self.seq * self.config.frame_samples

    def _measurement_noise(self, n: int) -> FloatArray:
        shape = self.config.measurement_noise_shape
        rng = self._rng_meas
        if shape == "gaussian":
            unit = rng.standard_normal(n)
        elif shape == "laplace":
            unit = rng.laplace(0.0, 1 / math.sqrt(2), n)  # variance 2 b² = 1
        else:
            unit = rng.uniform(-math.sqrt(3), math.sqrt(3), n)  # variance w²/3 = 1
        if self._color:
            c = self._color
            # AR(1) with unit variance: e(k) = c e(k-1) + sqrt(1 - c²) n(k)
            unit, self._z_color = signal.lfilter(
                [math.sqrt(1 - c * c)], [1.0, -c], unit, zi=self._z_color
            )
        return self._sigma_meas_m * unit

    def next_frames(self) -> tuple[Frame, Frame]:
        """The next (adc, truth) frames."""
        return self.next_block(1)[0]

    def next_block(self, n_frames: int) -> list[tuple[Frame, Frame]]:
        """The next `n_frames` (adc, truth) pairs, simulated in one vectorised pass.

        Bit-identical to as many `next_frames()` calls: the filters carry their state and the
        generators draw the same stream whatever the block size; only the per-call overhead
        is shared (what `--pace max` needs).
        """
        return list(self.iter_block(n_frames))

    def iter_block(self, n_frames: int) -> Iterator[tuple[Frame, Frame]]:
        """`next_block`, with each pair made only when it is asked for: the simulation of
        the whole block runs at the first, each frame is then a few µs (a real-time loop
        spreads the work over its waits). Left before its end, the block's remaining samples
        are skipped (the simulation has moved past them)."""
        frame_n = self.config.frame_samples
        n = n_frames * frame_n
        k0 = self.sample_index
        t_s = (k0 + np.arange(n, dtype=np.float64)) * self._period_s
        voltage_v = self.config.voltage(t_s)
        force_n = self.config.force(t_s)
        u = voltage_v + self._volts_per_newton * force_n
        deflection_m, self._z_defl = signal.lfilter(self._num, self._den, u, zi=self._z_defl)
        if self._lowpass:
            seen_m, self._z_lp = signal.lfilter(self._lp_b, self._lp_a, deflection_m, zi=self._z_lp)
        else:
            seen_m = deflection_m
        v_out = self._volts_per_m * (seen_m + self._measurement_noise(n)) + self._offset_v
        v_in = voltage_v + self._sigma_in_v * self._rng_input.standard_normal(n)
        v_out_v, clipped_out = self.config.vout_adc.convert(v_out, frame_n)
        v_in_v, clipped_in = self.config.vin_adc.convert(v_in, frame_n)
        sensor = self.config.sensor
        for i in range(n_frames):
            start = i * frame_n
            part = slice(start, start + frame_n)
            flags = FLAG_CLIPPED if clipped_out[i] or clipped_in[i] else 0
            if flags:
                self.clipped_frames += 1
            t0_ns = self.start_ns + (k0 + start) * self.period_ns
            if self.config.clock_jitter_ns:
                jitter = self.config.clock_jitter_ns
                t0_ns += int(self._rng_clock.integers(-jitter, jitter, endpoint=True))
            # Valid by construction (a checked sensor id, fixed names, float64 slices of
            # one length): built without Frame's checks (bus.frame.trusted_frame).
            adc = trusted_frame(
                sensor=sensor,
                seq=self.seq,
                t0_ns=t0_ns,
                period_ns=self.period_ns,
                channels={"v_in_v": v_in_v[part], "v_out_v": v_out_v[part]},
                n_samples=frame_n,
                flags=flags,
            )
            truth = trusted_frame(
                sensor=sensor,
                seq=self.seq,
                t0_ns=t0_ns,
                period_ns=self.period_ns,
                channels={"deflection_m": deflection_m[part], "force_n": force_n[part]},
                n_samples=frame_n,
            )
            self.seq += 1
            yield adc, truth
