"""Figures stay readable at 7 joints: per-joint panels on a grid (at most 3 columns, at most
2400 px wide at the saved resolution), every text at least 10 px tall at 100 % zoom, the
whole run shown, log axes clipped to the data, and a legend outside the panels."""

from __future__ import annotations

import pytest

import cdl_el
from cdl_el.app.plots import DPI


@pytest.fixture(scope="module", params=["ur5", "panda"])
def arm_figures(request, tmp_path_factory):
    run = cdl_el.run(robot=request.param, agents=5, duration=6, figures=False,
                     out=tmp_path_factory.mktemp(request.param) / "run")
    return run, run.figures()


def test_sizes_and_text_heights(arm_figures):
    """Every figure at most 2400 px wide; every visible text >= 10 px tall (its font size in
    points times DPI / 72)."""
    _, figures = arm_figures
    for name, fig in figures.items():
        width = fig.get_size_inches()[0] * DPI
        assert width <= 2400, (name, width)
        for text in fig.findobj(lambda a: hasattr(a, "get_fontsize") and
                                hasattr(a, "get_text")):
            if text.get_visible() and text.get_text().strip():
                assert text.get_fontsize() * DPI / 72 >= 10, (name, text.get_text())


def test_joint_panels_on_a_grid_and_the_whole_run(arm_figures):
    """One panel per joint in at most 3 columns; time axes span the whole run; the legend
    sits outside the panels (a figure legend, not an axes legend)."""
    run, figures = arm_figures
    n = run.trajectory["q"].shape[2]
    t_end = run.trajectory["t"][-1]
    for name in ("fig4_joint_tracking", "fig5_weight_convergence"):
        axes = [ax for ax in figures[name].axes if ax.get_visible()]
        assert len(axes) == n
        columns = {round(ax.get_position().x0, 3) for ax in axes}
        assert len(columns) <= 3
        for ax in axes:
            assert ax.get_xlim()[1] == pytest.approx(t_end)
            assert ax.get_legend() is None
        assert figures[name].legends
    log = figures["fig3_tracking_error"].axes[1]
    lo, hi = log.get_ylim()
    assert hi / lo <= 10 ** 5.5  # clipped, not down to the exact zero at t = 0
