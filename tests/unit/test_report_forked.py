"""`visualize.report.Forked`: a computation in a forked child, its result or its error back."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from microforce.bus.errors import ConfigError, OutputError
from microforce.visualize.report import Forked

pytestmark = pytest.mark.unit


def test_the_childs_arrays_come_back_whole() -> None:
    values = np.arange(1_000_000, dtype=np.float64)  # larger than a pipe's buffer
    forked = Forked(lambda: {"x": values * 2.0})
    result = forked.result()
    forked.close()  # after result: nothing left to stop
    np.testing.assert_array_equal(result["x"], values * 2.0)


def test_the_childs_error_is_raised_here() -> None:
    def fails() -> None:
        raise ConfigError("no samples to estimate")

    forked = Forked(fails)
    with pytest.raises(ConfigError, match="no samples to estimate"):
        forked.result()


def test_a_child_that_dies_is_an_output_error() -> None:
    forked = Forked(lambda: os.kill(os.getpid(), signal.SIGKILL))
    with pytest.raises(OutputError, match="force-mode estimate failed"):
        forked.result()


def test_close_stops_a_child_whose_result_is_not_taken() -> None:
    forked = Forked(signal.pause)
    pid = forked._pid
    forked.close()
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)
