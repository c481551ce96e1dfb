"""What an offline command imports: only the heavy modules it uses (start-up is most of a
short recording's time budget; the figures are in `microforce bench offline`)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from numpy.testing import assert_allclose
from scipy import special

from microforce.estimate import modelcheck

pytestmark = pytest.mark.e2e


def test_the_model_checks_limit_is_scipys_chi2_point() -> None:
    expected = float(special.chdtri(modelcheck.LAGS, modelcheck.ALPHA))
    assert_allclose(modelcheck.Q_LIMIT, expected, rtol=1e-12)


def imported(module: str) -> set[str]:
    """The modules a fresh interpreter holds after importing `module`."""
    code = f"import sys, {module}; print(' '.join(sys.modules))"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    return set(result.stdout.split())


@pytest.mark.parametrize(
    ("module", "absent"),
    [
        ("microforce.record.export", {"numba", "scipy", "matplotlib"}),
        ("microforce.record.info", {"numba", "scipy", "matplotlib"}),
        ("microforce.visualize.report", {"numba", "matplotlib"}),
        ("microforce.estimate.identify", {"matplotlib"}),
        ("microforce.estimate.cli", {"matplotlib", "scipy.special"}),
    ],
)
def test_an_offline_command_imports_only_what_it_uses(module: str, absent: set[str]) -> None:
    assert not absent & imported(module)
