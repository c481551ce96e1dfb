"""The report's numbers without the simulation's truth, as on real hardware."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from microforce.acquire.profiles import parse_profile
from microforce.bus.errors import ConfigError
from microforce.bus.model import paper_model
from microforce.estimate.sysid import read_session
from microforce.visualize.report import FIGURES, compute, render, write_html
from tests.unit.test_identify import write_recording

pytestmark = pytest.mark.unit


def test_without_truth_the_noise_is_judged_against_its_own_mean(tmp_path: Path) -> None:
    recording = write_recording(
        tmp_path / "s.mcap", 0.6, voltage=parse_profile("step:15@0.05"), seed=71
    )
    session = read_session(recording)
    data = compute(paper_model(), session.v_in_v, session.v_out_v)
    assert data.truth is None and data.tradeoff == []
    assert data.step == round(0.05 / 4e-5)
    assert data.noise_reduction >= 40
    assert data.kalman.worst_force_error_n <= 50e-6
    paths = render(data, tmp_path)
    assert [p.name for p in paths] == list(FIGURES)
    assert all(p.stat().st_size > 1000 for p in paths)
    assert "truth" not in write_html(data, tmp_path, paths).read_text()
    with pytest.raises(ConfigError, match="static window"):
        compute(paper_model(), session.v_in_v, session.v_out_v, static_window_s=(0.5, 0.501))


def test_the_plotted_envelope_keeps_every_extreme_in_time_order() -> None:
    """A line of 500 000 samples is drawn from at most ~8000 points: each bucket's minimum
    and maximum, in time order, so the global extremes, the first and last samples' times
    and the drawn range are those of the whole line; a short line is drawn as it is."""
    from microforce.visualize.report_figures import MAX_LINE_POINTS, envelope

    rng = np.random.default_rng(8)
    t = np.arange(500_003, dtype=np.float64) * 4e-5
    y = rng.standard_normal(t.size)
    y[123_457] = 9.0  # a spike a plot must not lose
    tt, yy = envelope(t, y)
    assert yy.size <= MAX_LINE_POINTS + 200
    assert np.all(np.diff(tt) >= 0)
    assert yy.max() == 9.0 and yy.min() == y.min()
    assert tt[0] <= t[125] and tt[-1] == t[-1]
    assert set(yy).issubset(set(y))
    short_t, short_y = envelope(t[:100], y[:100])
    assert short_t is not None and np.array_equal(short_y, y[:100])


def test_two_processes_draw_every_figure_while_the_force_mode_runs(tmp_path: Path) -> None:
    """`render_while` with two processes: the child's figures and the parent's are all
    written, and the numbers are `compute`'s."""
    from microforce.visualize.report_data import complete, measure
    from microforce.visualize.report_figures import render_while

    recording = write_recording(
        tmp_path / "s.mcap", 0.6, voltage=parse_profile("step:15@0.05"), seed=72
    )
    session = read_session(recording)
    model = paper_model()
    part = measure(model, session.v_in_v, session.v_out_v)
    data, paths = render_while(
        part, tmp_path, lambda: complete(part, model, session.v_in_v, session.v_out_v),
        processes=2,
    )  # fmt: skip
    assert [p.name for p in paths] == list(FIGURES)
    assert all(p.stat().st_size > 1000 and p.with_suffix(".svg").exists() for p in paths)
    assert data.to_dict() == compute(model, session.v_in_v, session.v_out_v).to_dict()
