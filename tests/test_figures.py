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


def test_a_large_network_is_drawn_as_a_band_with_its_worst_agent():
    """Beyond MAX_AGENT_LINES agents, every time plot shows the agents' min-max band, their
    median and the agent that ends worst (named in the legend, here the one that ends
    furthest off); the learned-dynamics figure the FIG6_WORST agents furthest off; the
    legends stay short."""
    import numpy as np

    from cdl_el.app.plots import FIG6_WORST, MAX_AGENT_LINES, make_figures

    N, n, T = 40, 2, 300
    t = np.linspace(0.0, 30.0, T)
    q_leader = np.stack([0.8 * np.sin(t), 0.8 * np.cos(t)], axis=1)
    offset = np.linspace(0.01, 0.2, N)
    offset[17] = 0.5  # agent 18 ends worst
    q = q_leader[:, None, :] + offset[None, :, None] * np.exp(-0.01 * t)[:, None, None]
    decay = np.exp(-t)[:, None] * np.linspace(1.0, 2.0, N)[None, :] + 1e-9
    tr = {"t": t, "q": q, "q_leader": q_leader, "W_norm": np.abs(q), "chi_error": decay,
          "A_error": decay}
    H = np.ones((T, N, n))
    Hh = H.copy()
    Hh[:, [3, 9, 17, 21, 30]] += 1.0  # the saved models furthest off
    orbit = {"t": t, "H_hat": Hh, "H_rnea": H}
    metrics = {"summary": {"transient": 5.0, "tail_duration": 10.0}}
    figures = make_figures(tr, metrics, orbit)
    assert N > MAX_AGENT_LINES
    for name in ("fig3_tracking_error", "fig4_joint_tracking", "fig5_weight_convergence",
                 "estimator_errors"):
        labels = [text.get_text() for legend in figures[name].legends
                  for text in legend.get_texts()]
        assert len(labels) <= 6, (name, labels)
        assert any(f"agents 1-{N}" in label for label in labels)
        assert any("median" in label for label in labels)
    labels = [text.get_text() for text in figures["fig3_tracking_error"].legends[0].get_texts()]
    assert "agent 18 (worst at the end)" in labels
    labels = [text.get_text() for text in figures["fig6_learned_dynamics"].legends[0].get_texts()]
    assert sorted({int(label.split()[1].rstrip(":")) for label in labels}) == [4, 10, 18, 22, 31]
    assert len(labels) == 2 * FIG6_WORST


# The rc settings that touch layout or saving: the full suite's (a few seconds each).
@pytest.mark.parametrize("rc", [{}, *(pytest.param(rc, marks=pytest.mark.slow) for rc in (
    {"figure.autolayout": True}, {"savefig.bbox": "tight"}, {"figure.dpi": 200}))])
def test_saved_after_one_layout_the_bytes_are_savefigs(tmp_path, monkeypatch, rc):
    """save_png lays a figure out once and draws it once (savefig draws a laid-out figure
    twice), and writes exactly the bytes savefig writes, under the rc settings that touch
    layout or saving too, for a figure of a run with events, a transient and log axes, and
    for a figure without a layout engine; the figure keeps its engine and dpi, so saving it
    again at another dpi gives savefig's bytes at that dpi."""
    import matplotlib
    import numpy as np
    from matplotlib.figure import Figure

    from cdl_el.app.plots import make_figures, save_png

    t = np.linspace(0.0, 40.0, 401)
    q_leader = np.stack([0.8 * np.sin(t), 0.5 * np.cos(0.7 * t), 0.3 * np.sin(1.3 * t)], 1)
    q = q_leader[:, None, :] + np.array([0.05, -0.1])[:, None] * np.exp(-0.2 * t)[:, None,
                                                                                 None]
    decay = np.exp(-t)[:, None] * np.array([1.0, 2.0]) + 1e-12
    tr = {"t": t, "q": q, "q_leader": q_leader, "chi_error": decay, "A_error": 3 * decay}
    metrics = {"summary": {"transient": 8.0},
               "events": [{"kind": "payload", "mass": 2.0, "agent": 1, "t_applied": 20.0}]}
    draws = []
    original = Figure.draw
    monkeypatch.setattr(Figure, "draw", lambda self, r: (draws.append(self), original(self, r)))
    name = "estimator_errors"  # two log panels, the transient, an event, a figure legend
    with matplotlib.rc_context(rc):
        theirs = make_figures(tr, metrics, only=(name,))[name]
        theirs.savefig(tmp_path / "savefig.png", dpi=110)
        assert len(draws) == 2  # the layout's draw, then the real one
        draws.clear()
        mine = make_figures(tr, metrics, only=(name,))[name]
        engine, figure_dpi = mine.get_layout_engine(), mine.dpi
        save_png(mine, tmp_path / "mine.png")
        if not rc:
            assert len(draws) == 1
        assert (tmp_path / "mine.png").read_bytes() == (tmp_path / "savefig.png").read_bytes()
        assert mine.get_layout_engine() is engine and mine.dpi == figure_dpi
        save_png(mine, tmp_path / "mine_200.png", dpi=200)
        fresh = make_figures(tr, metrics, only=(name,))[name]
        fresh.savefig(tmp_path / "savefig_200.png", dpi=200)
        assert (tmp_path / "mine_200.png").read_bytes() == \
            (tmp_path / "savefig_200.png").read_bytes()
        for saved, save in (("plain_savefig.png", lambda f, p: f.savefig(p, dpi=90)),
                            ("plain.png", lambda f, p: save_png(f, p, dpi=90))):
            plain = Figure(figsize=(3, 2))  # no engine (with figure.autolayout: tight's)
            plain.subplots().plot([0, 1], [1, 0])
            save(plain, tmp_path / saved)
        assert (tmp_path / "plain.png").read_bytes() == \
            (tmp_path / "plain_savefig.png").read_bytes()


def test_record_figures_are_claimed_once_from_either_end(tmp_path):
    """A record figure goes to whoever claims it first, and only to them: the rendering
    process takes them in order, the caller from the last one; nothing is left to claim
    once every figure has an owner."""
    from cdl_el.app.plots import RECORD_FIGURES
    from cdl_el.results import RecordFigures

    pending = RecordFigures(0, tmp_path)
    try:
        assert pending.claim(RECORD_FIGURES[0])
        assert not pending.claim(RECORD_FIGURES[0])
        assert pending.claim_last() == RECORD_FIGURES[-1]
        taken = [pending.claim_last() for _ in RECORD_FIGURES]
        assert taken[: len(RECORD_FIGURES) - 2] == list(RECORD_FIGURES[-2:0:-1])
        assert set(taken[len(RECORD_FIGURES) - 2 :]) == {None}
    finally:
        pending.discard()
    assert not tmp_path.exists()


# The figure processes render every record figure twice (theirs, and again to compare):
# several seconds each, so the full suite's, not the quick tier's.
@pytest.mark.slow
@pytest.mark.parametrize("cut", [False, True])
def test_layer_1_figure_drawn_in_advance_is_the_one_of_the_final_records(tmp_path,
                                                                        monkeypatch, cut):
    """The estimator figure drawn while the other processes finish their arms (from the
    caller's own result, whose layer 1 is the whole network's) is kept when the run's
    records are those it was drawn from, and given up (drawn again by whoever claims it
    next) when the run's end changed them, e.g. a divergence elsewhere cut the records:
    either way the collected PNG is byte for byte the one drawn after the evaluation."""
    from dataclasses import replace

    from conftest import paper_scenario

    from cdl_el.app.plots import RECORD_FIGURES, write_figures
    from cdl_el.results import (
        LAYER_1_FIGURE,
        evaluate,
        predraw_record_figures,
        start_record_figures,
    )

    monkeypatch.setenv("CDL_EL_PROCESSES", "2")
    scn = paper_scenario(2.0)
    res = scn.closed_loop().run(2.0, 1e-3, 10)
    own = res
    if cut:  # what the caller had before the run's end cut it at 3/4 of its records
        keep = 3 * len(res.t) // 4
        res = replace(res, **{k: getattr(res, k)[:keep] for k in (
            "t", "q", "dq", "tau", "e", "r", "H_nn", "dqr", "ddqr", "xhat1", "chi_error",
            "A_error", "W_norm")})
    early = predraw_record_figures(scn, own, tmp_path / "run")
    assert early is not None and LAYER_1_FIGURE in early.predrawn
    assert (early.folder / f"{LAYER_1_FIGURE}.png").is_file()
    pending = start_record_figures(scn, res, tmp_path / "run", early)
    assert pending is early and (LAYER_1_FIGURE in pending.predrawn) == (not cut)
    into = tmp_path / "into"
    into.mkdir()
    assert pending.collect(into) == []
    assert not pending.folder.exists()
    assert sorted(p.name for p in into.iterdir()) == sorted(f"{n}.png" for n in RECORD_FIGURES)
    again = tmp_path / "again"
    write_figures(again, evaluate(scn, res, "adaptive"), processes=1, only=RECORD_FIGURES)
    for name in RECORD_FIGURES:
        assert (into / f"{name}.png").read_bytes() == (again / f"{name}.png").read_bytes(), name


@pytest.mark.slow
def test_record_process_draws_every_figure_it_claims(tmp_path, monkeypatch):
    """The record-figure process draws each figure nobody else claimed, byte for byte as
    drawn after the evaluation; one the caller claimed is neither drawn by it nor reported
    missing; its folder is gone once collected."""
    from conftest import paper_scenario

    from cdl_el.app.plots import RECORD_FIGURES, write_figures
    from cdl_el.results import evaluate, start_record_figures

    monkeypatch.setenv("CDL_EL_PROCESSES", "2")
    scn = paper_scenario(2.0)
    res = scn.closed_loop().run(2.0, 1e-3, 10)
    pending = start_record_figures(scn, res, tmp_path / "run")
    assert pending is not None
    mine = pending.claim_last()  # the last figure, unless the process got to all first
    into = tmp_path / "into"
    into.mkdir()
    drawn = () if mine is None else (mine,)
    assert pending.collect(into) == []
    assert not pending.folder.exists()
    theirs = [name for name in RECORD_FIGURES if name not in drawn]
    assert sorted(p.name for p in into.iterdir()) == sorted(f"{n}.png" for n in theirs)
    again = tmp_path / "again"
    write_figures(again, evaluate(scn, res, "adaptive"), processes=1, only=tuple(theirs))
    for name in theirs:
        assert (into / f"{name}.png").read_bytes() == (again / f"{name}.png").read_bytes()


def test_figure_processes_leave_signals_to_the_parent_and_stop_on_a_hard_exit():
    """A figure process ignores SIGINT (a Ctrl-C reaches the whole group: the parent
    decides) and finishes its work; stop_children kills and reaps those still running."""
    import os
    import signal
    import time

    from cdl_el.app import plots

    pid = plots.in_child(lambda: time.sleep(0.5))
    os.kill(pid, signal.SIGINT)
    assert plots.reap(pid) == 0  # exited normally, after its work
    slow = plots.in_child(lambda: time.sleep(60))
    started = time.perf_counter()
    plots.stop_children()
    assert time.perf_counter() - started < 10 and not plots._CHILDREN
    with pytest.raises(ChildProcessError):  # reaped already
        os.waitpid(slow, 0)


@pytest.mark.slow
def test_record_figures_rendered_during_the_evaluation_are_the_same(tmp_path, monkeypatch):
    """With two CPUs the figures of the records alone are rendered by a forked process while
    the run is evaluated (that of layer 1 even before, while the other process finished its
    arms): each PNG is byte for byte the one drawn after the evaluation, and no staging
    folder is left behind."""
    from cdl_el import results
    from cdl_el.app.plots import RECORD_FIGURES, write_figures
    from cdl_el.simulation import shares

    monkeypatch.setenv("CDL_EL_PROCESSES", "2")
    # The other process still integrating when the caller's share is done (the caller's
    # idle work waits for nothing otherwise): not left to which of two tests runs faster.
    monkeypatch.setattr(shares._Coordination, "others_behind", lambda self, me: True)
    predrawn = []  # the layer 1 figure, drawn while the other process finished its arms
    original = results.predraw_record_figures

    def predraw(*args):
        predrawn.append(original(*args))
        return predrawn[-1]

    monkeypatch.setattr(results, "predraw_record_figures", predraw)
    run = cdl_el.run(duration=3.0, out=tmp_path / "run")
    assert len(predrawn) == 1 and list(predrawn[0].predrawn) == [results.LAYER_1_FIGURE]
    again = write_figures(tmp_path / "again", run._evaluation, processes=1)
    assert {p.name for p in again} == {p.name for p in (run.path / "figures").iterdir()}
    for name in RECORD_FIGURES:
        assert (run.path / "figures" / f"{name}.png").read_bytes() == \
            (tmp_path / "again" / f"{name}.png").read_bytes(), name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again", "run"]
