"""The visualiser's pure core: decoded frames in, display columns out. No Zenoh, no Rerun.

`SessionView.add_frame(stream, frame)` takes the frames of one or many sensors, in any
interleaving of streams, and turns them into:

- `Column`s: one entity path, int64 ns acquisition times and float64 values in display units
  (µm, mN, V), ready for one ``rr.send_columns`` call each (`SessionView.take_columns`);
- `BarUpdate`s: the noise histogram and spectrum of a sensor at one acquisition time.

What each entity holds (for sensor ``<s>``; every value is in the unit its name ends with):

| entity                        | from                                   | unit |
|-------------------------------|----------------------------------------|------|
| ``<s>/deflection/measured``   | adc v_out_v: (v_out − offset_v) / volts_per_m | µm |
| ``<s>/deflection/estimated``  | deflection deflection_m                | µm   |
| ``<s>/deflection/truth``      | truth deflection_m (simulation only)   | µm   |
| ``<s>/force/estimated``       | force force_n                          | mN   |
| ``<s>/force/upper``, ``lower``| force force_n ± sigma_n (the ±1σ band) | mN   |
| ``<s>/force/truth``           | truth force_n                          | mN   |
| ``<s>/voltage/actuator``      | adc v_in_v                             | V    |
| ``<s>/noise/residual``        | measured − estimated deflection, paired by frame seq | µm |
| ``<s>/noise/histogram``       | residual histogram over the noise window | counts (µm bins) |
| ``<s>/noise/spectrum``        | Welch amplitude spectral density of it | µm/√Hz per Hz |

Decimation for display: with ``decimate = D > 1`` each frame is cut into buckets of D samples
and each bucket becomes two points, its minimum and its maximum, at the times they were
acquired and in the order they were (so every extreme survives and every point shown is a real
sample). D = 1 shows every sample. The noise histogram and spectrum are always computed from
every sample of the window, never from the decimated points.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import numpy.typing as npt
from scipy import signal

from microforce.bus.errors import ConfigError
from microforce.bus.frame import Frame
from microforce.bus.model import Model, paper_model

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
_T = TypeVar("_T")

UM_PER_M = 1e6
MN_PER_N = 1e3
STREAM_CHANNELS = {
    "adc": ("v_in_v", "v_out_v"),
    "truth": ("deflection_m", "force_n"),
    "deflection": ("deflection_m",),
    "force": ("force_n", "sigma_n"),
}
PENDING_FRAMES = 64
"""Frames of one side (adc or estimate) kept while waiting for the other side's same seq."""


@dataclass(frozen=True)
class ViewConfig:
    """How frames become display data; every buffer it implies is bounded."""

    decimate: int = 25
    noise_window_samples: int = 8192
    noise_update_ns: int = 500_000_000
    histogram_bins: int = 41
    spectrum_segment: int = 1024

    def __post_init__(self) -> None:
        if not 1 <= self.decimate <= 100_000:
            raise ConfigError(f"--decimate must be 1..100000 samples, got {self.decimate}")
        if self.noise_window_samples < 16:
            raise ConfigError("the noise window needs at least 16 samples")
        if self.noise_update_ns <= 0:
            raise ConfigError("the noise update interval must be positive")
        if not 3 <= self.histogram_bins <= 1000:
            raise ConfigError("the noise histogram needs 3..1000 bins")
        if not 16 <= self.spectrum_segment <= self.noise_window_samples:
            raise ConfigError("the spectrum segment must be 16..noise_window_samples samples")

    def decimation_note(self, period_ns: int) -> str:
        """What the view says about decimation, e.g. 'min/max per 25 samples (1 ms)'."""
        if self.decimate == 1:
            return "every sample"
        return f"min/max per {self.decimate} samples ({self.decimate * period_ns / 1e6:g} ms)"


@dataclass(frozen=True)
class Column:
    """One ``send_columns`` call: an entity, its acquisition times (ns) and its values."""

    entity: str
    t_ns: IntArray
    values: FloatArray


@dataclass(frozen=True)
class BarUpdate:
    """A bar chart (noise histogram or spectrum) at one acquisition time."""

    entity: str
    t_ns: int
    values: FloatArray
    abscissa: FloatArray
    width: float  # of each bar, in abscissa units (bin width, frequency step)


@dataclass(frozen=True)
class NoiseSummary:
    """What the noise window says, for the status text."""

    samples: int
    mean_um: float
    std_um: float
    peak_um: float


def decimate_minmax(t_ns: IntArray, values: FloatArray, bucket: int) -> tuple[IntArray, FloatArray]:
    """Each bucket of `bucket` samples → its min and max sample, in acquisition order.

    A last partial bucket is treated the same way; a bucket whose min and max are the same
    sample gives one point. With bucket == 1 the input is returned unchanged.
    """
    n = values.shape[0]
    if bucket <= 1 or n == 0:
        return t_ns, values
    n_full = n // bucket
    picks: list[IntArray] = []
    if n_full:
        block = values[: n_full * bucket].reshape(n_full, bucket)
        base = np.arange(n_full, dtype=np.int64) * bucket
        lo = base + np.argmin(block, axis=1)
        hi = base + np.argmax(block, axis=1)
        pair = np.sort(np.stack([lo, hi], axis=1), axis=1)
        flat = pair.ravel()
        keep = np.ones(flat.shape[0], dtype=bool)
        keep[1::2] = pair[:, 0] != pair[:, 1]
        picks.append(flat[keep])
    if n_full * bucket < n:
        tail = values[n_full * bucket :]
        lo_t = n_full * bucket + int(np.argmin(tail))
        hi_t = n_full * bucket + int(np.argmax(tail))
        picks.append(np.unique(np.array([lo_t, hi_t], dtype=np.int64)))
    index = np.concatenate(picks)
    return t_ns[index], values[index]


def noise_histogram(residual_um: FloatArray, bins: int) -> tuple[FloatArray, FloatArray]:
    """(counts, bin centres in µm) over ±4σ of the window, centred on zero."""
    spread = float(np.std(residual_um))
    half = 4.0 * spread if spread > 0 else 1e-6
    counts, edges = np.histogram(residual_um, bins=bins, range=(-half, half))
    return counts.astype(np.float64), (edges[:-1] + edges[1:]) / 2


def noise_spectrum(
    residual_um: FloatArray, period_ns: int, segment: int
) -> tuple[FloatArray, FloatArray]:
    """(amplitude spectral density in µm/√Hz, frequencies in Hz): Welch, Hann, mean removed."""
    freqs, psd = signal.welch(
        residual_um,
        fs=1e9 / period_ns,
        window="hann",
        nperseg=min(segment, residual_um.shape[0]),
        detrend="constant",
    )
    return np.sqrt(psd).astype(np.float64), freqs.astype(np.float64)


class _Ring:
    """The newest `size` float64 samples, in order (fixed memory)."""

    def __init__(self, size: int) -> None:
        self._data = np.zeros(size, dtype=np.float64)
        self._count = 0
        self._pos = 0

    def extend(self, values: FloatArray) -> None:
        size = self._data.shape[0]
        values = values[-size:]
        n = values.shape[0]
        end = self._pos + n
        if end <= size:
            self._data[self._pos : end] = values
        else:
            first = size - self._pos
            self._data[self._pos :] = values[:first]
            self._data[: n - first] = values[first:]
        self._pos = end % size
        self._count = min(size, self._count + n)

    def values(self) -> FloatArray:
        if self._count < self._data.shape[0]:
            return self._data[: self._count].copy()
        return np.concatenate([self._data[self._pos :], self._data[: self._pos]])

    def __len__(self) -> int:
        return self._count


@dataclass
class SensorView:
    """Everything kept about one sensor: bounded pairing queues and the noise window."""

    sensor: str
    model: Model
    config: ViewConfig
    period_ns: int = 0
    measured: OrderedDict[int, tuple[int, FloatArray]] = field(default_factory=OrderedDict)
    estimated: OrderedDict[int, FloatArray] = field(default_factory=OrderedDict)
    noise: _Ring = field(init=False)
    last_noise_update_ns: int | None = None
    last_t_ns: int | None = None
    summary: NoiseSummary | None = None
    residual_samples: int = 0
    unpaired_frames: int = 0

    def __post_init__(self) -> None:
        self.noise = _Ring(self.config.noise_window_samples)


class SessionView:
    """Turns frames of any number of sensors into display columns and bar-chart updates."""

    def __init__(self, config: ViewConfig, *, models: dict[str, Model] | None = None) -> None:
        self.config = config
        self._models = dict(models or {})
        self.sensors: dict[str, SensorView] = {}
        self._pending: dict[str, list[tuple[IntArray, FloatArray]]] = {}
        self._bars: list[BarUpdate] = []
        self.samples_in = 0
        self.points_out = 0

    def forget(self, sensor: str) -> bool:
        """Drop a sensor's view and what is pending of it; whether it was shown."""
        prefix = f"{sensor}/"
        for entity in [e for e in self._pending if e.startswith(prefix)]:
            del self._pending[entity]
        return self.sensors.pop(sensor, None) is not None

    def sensor(self, sensor: str) -> SensorView:
        view = self.sensors.get(sensor)
        if view is None:
            model = self._models.get(sensor) or self._models.get("*") or paper_model()
            view = self.sensors[sensor] = SensorView(sensor, model, self.config)
        return view

    def add_frame(self, stream: str, frame: Frame) -> None:
        """Take one decoded frame of `stream` (adc, truth, deflection or force).

        Raises ConfigError for an unknown stream and KeyError naming a missing channel;
        the caller counts such a frame as rejected.
        """
        wanted = STREAM_CHANNELS.get(stream)
        if wanted is None:
            raise ConfigError(f"unknown stream {stream!r}")
        for name in wanted:
            if name not in frame.channels:
                raise KeyError(f"{stream} frame has no channel {name!r}")
        view = self.sensor(frame.sensor)
        view.period_ns = frame.period_ns
        t_ns = frame.t_ns()
        end_ns = int(t_ns[-1])
        if view.last_t_ns is None or end_ns > view.last_t_ns:
            view.last_t_ns = end_ns
        s = frame.sensor
        ch = frame.channels
        self.samples_in += frame.n_samples
        if stream == "adc":
            model = view.model
            measured_um = (ch["v_out_v"] - model.offset_v) / model.volts_per_m * UM_PER_M
            self._add(f"{s}/deflection/measured", t_ns, measured_um)
            self._add(f"{s}/voltage/actuator", t_ns, np.asarray(ch["v_in_v"], dtype=np.float64))
            self._pair(view, frame.seq, t_ns, measured=measured_um)
        elif stream == "truth":
            self._add(f"{s}/deflection/truth", t_ns, ch["deflection_m"] * UM_PER_M)
            self._add(f"{s}/force/truth", t_ns, ch["force_n"] * MN_PER_N)
        elif stream == "deflection":
            estimated_um = ch["deflection_m"] * UM_PER_M
            self._add(f"{s}/deflection/estimated", t_ns, estimated_um)
            self._pair(view, frame.seq, t_ns, estimated=estimated_um)
        else:  # force
            force_mn = ch["force_n"] * MN_PER_N
            sigma_mn = ch["sigma_n"] * MN_PER_N
            self._add(f"{s}/force/estimated", t_ns, force_mn)
            self._add(f"{s}/force/upper", t_ns, force_mn + sigma_mn)
            self._add(f"{s}/force/lower", t_ns, force_mn - sigma_mn)

    def _add(self, entity: str, t_ns: IntArray, values: FloatArray) -> None:
        t_d, v_d = decimate_minmax(t_ns, values, self.config.decimate)
        self._pending.setdefault(entity, []).append((t_d, v_d))
        self.points_out += v_d.shape[0]

    def _pair(
        self,
        view: SensorView,
        seq: int,
        t_ns: IntArray,
        *,
        measured: FloatArray | None = None,
        estimated: FloatArray | None = None,
    ) -> None:
        """Residual = measured − estimated for the frame both sides share (same seq)."""
        if measured is not None:
            other = view.estimated.pop(seq, None)
            if other is None:
                _bounded_put(view, view.measured, seq, (int(t_ns[0]), measured))
                return
            estimated = other
        else:
            found = view.measured.pop(seq, None)
            if found is None:
                assert estimated is not None
                _bounded_put(view, view.estimated, seq, estimated)
                return
            measured = found[1]
        assert measured is not None and estimated is not None
        if measured.shape != estimated.shape:
            view.unpaired_frames += 1
            return
        residual = measured - estimated
        self._add(f"{view.sensor}/noise/residual", t_ns, residual)
        view.noise.extend(residual)
        view.residual_samples += residual.shape[0]
        self._maybe_update_noise(view, int(t_ns[-1]))

    def _maybe_update_noise(self, view: SensorView, now_ns: int) -> None:
        last = view.last_noise_update_ns
        if last is not None and now_ns - last < self.config.noise_update_ns:
            return
        if len(view.noise) < self.config.spectrum_segment:
            return
        view.last_noise_update_ns = now_ns
        window = view.noise.values()
        with np.errstate(over="ignore", invalid="ignore"):
            spread = float(np.std(window))
        if not math.isfinite(spread):
            # A sample far beyond the sensor's range (found by tests/fuzz: a frame of 1e308
            # volts) overflows the statistics: no histogram or spectrum from this window.
            return
        counts, centres = noise_histogram(window, self.config.histogram_bins)
        asd, freqs = noise_spectrum(window, view.period_ns, self.config.spectrum_segment)
        s = view.sensor
        bin_um = float(centres[1] - centres[0])
        step_hz = float(freqs[1] - freqs[0])
        self._bars.append(BarUpdate(f"{s}/noise/histogram", now_ns, counts, centres, bin_um))
        self._bars.append(BarUpdate(f"{s}/noise/spectrum", now_ns, asd, freqs, step_hz))
        view.summary = NoiseSummary(
            samples=window.shape[0],
            mean_um=float(np.mean(window)),
            std_um=float(np.std(window)),
            peak_um=float(np.max(np.abs(window))),
        )

    def take_columns(self) -> list[Column]:
        """Everything added since the last call, one Column per entity (times ascending
        within each frame; frames in arrival order)."""
        out = []
        for entity, parts in self._pending.items():
            if len(parts) == 1:
                t_ns, values = parts[0]
            else:
                t_ns = np.concatenate([p[0] for p in parts])
                values = np.concatenate([p[1] for p in parts])
            out.append(Column(entity, t_ns, values))
        self._pending.clear()
        return out

    def take_bars(self) -> list[BarUpdate]:
        bars, self._bars = self._bars, []
        return bars

    def pending_points(self) -> int:
        return sum(p[1].shape[0] for parts in self._pending.values() for p in parts)


def _bounded_put(view: SensorView, queue: OrderedDict[int, _T], seq: int, item: _T) -> None:
    """Queue one side of a pair; the oldest unpaired frame goes when the queue is full."""
    queue[seq] = item
    while len(queue) > PENDING_FRAMES:
        queue.popitem(last=False)
        view.unpaired_frames += 1
