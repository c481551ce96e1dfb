"""estimate: Kalman estimation of deflection and tip force, live from Zenoh, offline, or in-process.

``from microforce.estimate import Estimator`` (estimate/estimator.py; docs/latency.md)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from microforce.estimate.estimator import Estimator

__all__ = ["Estimator"]


def __getattr__(name: str) -> Any:
    # Imported when asked for: `microforce.estimate.<module>` users (the commands, the offline
    # tools) do not pay for the estimator's imports.
    if name == "Estimator":
        from microforce.estimate.estimator import Estimator

        return Estimator
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
