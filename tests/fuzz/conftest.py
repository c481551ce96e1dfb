"""Fuzzing with hypothesis: every target takes mutated or generated input and may only answer
with its documented error (a `microforce.bus.errors` class, or argparse's exit 2).

Two profiles: ``ci`` (the default: a short slice, derandomised, so every run of the suite
tries the same cases) and ``fuzz`` (``make fuzz``: MICROFORCE_FUZZ_EXAMPLES cases per target,
random, over 100 000 cases in all). A failure shrinks to a minimal input: add it to the
target's `@example`s so that it stays a regression test.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

EXAMPLES = int(os.environ.get("MICROFORCE_FUZZ_EXAMPLES", "0"))

settings.register_profile(
    "ci",
    max_examples=60,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.register_profile(
    "fuzz",
    max_examples=max(EXAMPLES, 1),
    derandomize=False,
    database=None,
    deadline=None,
    suppress_health_check=list(HealthCheck),
)
settings.load_profile("fuzz" if EXAMPLES else "ci")
