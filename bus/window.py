"""A bounded window of recent values, for the latency and lateness figures in status.

Every process reports percentiles of some delay (acquire: publication lateness; estimate:
receipt-to-publication latency; replay: how late it put messages out). They all keep the
latest `size` values in one fixed numpy ring, so memory does not grow with a run's length.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

DEFAULT_SIZE = 10_000


class Window:
    """The latest `size` values of one figure (any unit; name the unit where it is read)."""

    def __init__(self, size: int = DEFAULT_SIZE) -> None:
        if size < 1:
            raise ValueError(f"a window holds at least one value, not {size}")
        self._values = np.zeros(size, dtype=np.float64)
        self.count = 0
        """Values added since the start (the window holds the last min(count, size))."""
        self.maximum: float | None = None
        """The largest value added since the start (not only those in the window)."""

    def add(self, value: float) -> None:
        self._values[self.count % self._values.size] = value
        self.count += 1
        if self.maximum is None or value > self.maximum:
            self.maximum = value

    def values(self) -> npt.NDArray[np.float64]:
        """The values in the window (oldest first once it has wrapped)."""
        size = self._values.size
        if self.count <= size:
            return self._values[: self.count].copy()
        start = self.count % size
        return np.concatenate((self._values[start:], self._values[:start]))

    def percentile(self, q: float) -> float | None:
        """The q-th percentile (0..100) of the window, or None while it is empty."""
        n = min(self.count, self._values.size)
        return percentiles(self._values[:n], (q,))[0] if n else None

    def summary(self, scale: float = 1.0, digits: int = 4) -> dict[str, float | None]:
        """p50, p99 and max, each times `scale` (e.g. 1e3 for seconds to ms), rounded."""

        def scaled(value: float | None) -> float | None:
            return None if value is None else round(value * scale, digits)

        n = min(self.count, self._values.size)
        p50, p99 = percentiles(self._values[:n], (50, 99)) if n else (None, None)
        return {"p50": scaled(p50), "p99": scaled(p99), "max": scaled(self.maximum)}


def percentiles(values: npt.NDArray[np.float64], qs: tuple[float, ...]) -> list[float]:
    """`np.percentile(values, qs)` (its default, linear interpolation), bit for bit, from a
    partial sort around the order statistics it needs, about a quarter of `np.percentile`'s
    time on a 10 000-value window: a status refresh runs on a live process's main thread,
    between two frames."""
    n = values.size
    positions = [q / 100 * (n - 1) for q in qs]
    kth = sorted({min(int(p) + d, n - 1) for p in positions for d in (0, 1)})
    ordered = np.partition(values, kth)
    out = []
    for p in positions:
        lo = int(p)
        t = p - lo
        a = float(ordered[lo])
        b = float(ordered[min(lo + 1, n - 1)])
        # numpy's lerp: from the nearer end, so that t = 1 gives b exactly.
        out.append(b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t)
    return out
