"""The paper's figures 3-6 and the estimator errors (matplotlib).

The figures are :class:`matplotlib.figure.Figure` objects made without pyplot, so neither
the global backend nor pyplot's figure list is touched (inline plots in a notebook keep
working); :func:`write_figures` saves them as PNG.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from cdl_el.results import Evaluation


#: The figure processes this process has forked and not reaped yet (:func:`stop_children`).
_CHILDREN: set[int] = set()


def in_child(work: Callable[[], None], started: Callable[[int], None] | None = None) -> int:
    """Run ``work`` (drawing figures) in a forked process and return its pid; the process
    exits with 0 once it is done, 1 if it failed (its parent then draws what is missing).

    The process ignores SIGINT and SIGTERM: they are the parent's to act on, which reaps
    it (:func:`reap`) or, on a hard exit, kills it (:func:`stop_children`). Both are held
    from before the fork until the pid is known here and passed to ``started``
    (:func:`cdl_el.simulation.shares.stop_signals_held`), so that no handler of the
    parent's runs in the child, nor in the parent before the child can be found.
    """
    from cdl_el.simulation.shares import leave_stop_signals_to_parent, stop_signals_held

    with stop_signals_held() as previous:
        pid = os.fork()
        if pid == 0:  # pragma: no cover - runs in the child
            code = 1
            try:
                leave_stop_signals_to_parent(previous)
                work()
                code = 0
            finally:
                os._exit(code)
        _CHILDREN.add(pid)
        if started is not None:
            started(pid)
    return pid


def reap(pid: int) -> int:
    """Wait for figure process ``pid``; its wait status (0: it wrote its figures)."""
    try:
        status = os.waitpid(pid, 0)[1]
    finally:  # (also when it was reaped by someone else: the pid is no longer ours)
        _CHILDREN.discard(pid)
    return status


def kill(pid: int) -> None:
    """Kill and reap figure process ``pid`` (if it is still one of this process's)."""
    if pid in _CHILDREN:
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except OSError:
            pass
        _CHILDREN.discard(pid)


def stop_children() -> None:
    """Kill and reap every figure process not reaped yet (before a hard exit)."""
    for pid in list(_CHILDREN):
        kill(pid)


#: The figures drawn from the records alone (no evaluation): rendered while the run is
#: evaluated (:func:`cdl_el.results.start_record_figures`).
RECORD_FIGURES = ("fig3_tracking_error", "fig4_joint_tracking", "fig5_weight_convergence",
                  "estimator_errors")
#: The figures that need the evaluation (the saved models on the leader's orbit).
EVALUATION_FIGURES = ("fig6_learned_dynamics",)


def write_figures(folder: Path, ev: Evaluation, processes: int | None = None,
                  only: tuple[str, ...] | None = None) -> list[Path]:
    """Write fig3..fig6 and the estimator errors into ``folder`` as PNG; returns the paths.

    Rendering (Agg, about 0.2 s a figure) is most of the time: the figures are shared out
    over ``processes`` forked processes (default: one per CPU this process may use,
    :func:`cdl_el.simulation.shares.available_processes`), by their number of panels. A
    figure a child failed to write is written by the parent. ``only``: these figures alone.
    """
    from cdl_el.simulation.shares import available_processes

    folder.mkdir(parents=True, exist_ok=True)
    figures = make_figures(ev.trajectory, ev.metrics, ev.orbit, only=only)
    paths = {name: folder / f"{name}.png" for name in figures}
    workers = min(len(figures), processes or available_processes())
    loads: list[list[str]] = [[] for _ in range(max(1, workers))]
    for name in sorted(figures, key=lambda k: -len(figures[k].axes)):
        min(loads, key=lambda names: sum(len(figures[k].axes) for k in names)).append(name)
    children = []
    if workers > 1 and hasattr(os, "fork"):
        for names in loads[1:]:
            def draw(names: list[str] = names) -> None:
                for name in names:
                    save_png(figures[name], paths[name])

            children.append((in_child(draw), names))
    else:
        loads = [list(figures)]
    try:
        for name in loads[0]:
            save_png(figures[name], paths[name])
    finally:
        statuses = [(reap(pid), names) for pid, names in children]
    for status, names in statuses:
        for name in names:
            if status != 0 or not paths[name].is_file():
                save_png(figures[name], paths[name])
    return list(paths.values())


def _event_label(event: dict) -> str:
    """``payload 2 kg (agent 1) at 100 s``: the kind, its main field, when."""
    what = event["kind"]
    if "mass" in event:
        what += f" {event['mass']:g} kg"
    if "edge" in event:
        what += f" {event['edge'][0]}->{event['edge'][1]}"
    if event.get("agent") is not None:
        what += f" (agent {event['agent']})"
    return f"{what} at {event['t_applied']:g} s"


def _grid(n: int) -> tuple[int, int]:
    """Rows and columns of one panel per joint: at most 3 columns (n = 7: 3 x 3)."""
    cols = min(n, 3)
    return -(-n // cols), cols


#: Saved resolution [dots per inch]; every text is at least MIN_FONT points, i.e.
#: MIN_FONT * DPI / 72 >= 10 px at 100 % zoom.
DPI = 110
MIN_FONT = 7.5
#: Points per line at most: about three per pixel of a 5-inch panel at DPI (a screen shows
#: no more; the rest costs time, not detail).
MAX_POINTS = 1500
#: Line styles cycled over the agents with the colours, so identical agents stay visible.
LINESTYLES = ("-", "--", "-.", ":")
#: Agents drawn one line each at most; a larger network is drawn as the band its agents
#: span (min to max), their median and the agent that ends worst: a thousand lines (and a
#: thousand legend entries) show nothing more, and cost a minute to draw.
MAX_AGENT_LINES = 10
#: Agents of a larger network in the learned-dynamics figure: the ones furthest off.
FIG6_WORST = 5


def save_png(figure: Figure, path: Path, dpi: float = DPI) -> None:
    """Save ``figure`` as a PNG at ``dpi`` [dots per inch], laid out once.

    ``savefig`` draws a figure that has a layout engine twice: once with rendering disabled,
    which runs the layout, then for real. Here the figure's engine (the constrained layout
    of :func:`make_figures`) runs first, on an Agg canvas at the saved resolution, and is
    off while ``savefig`` draws, so the figure is drawn once: the same bytes, with about a
    sixth less time per figure (the layout itself, every text's extent, is about half of
    what remains). The engine and the figure's dpi are given back afterwards. A figure on
    a canvas of its own (pyplot's, a GUI's) is left to ``savefig``.
    """
    import contextlib

    import matplotlib
    from matplotlib.backend_bases import FigureCanvasBase
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    engine = figure.get_layout_engine()
    canvas = type(figure.canvas)
    if engine is None or canvas not in (FigureCanvasBase, FigureCanvasAgg):
        figure.savefig(path, dpi=dpi)
        return
    if canvas is FigureCanvasBase:  # a figure made without pyplot: give it Agg's renderer
        FigureCanvasAgg(figure)
    original_dpi = figure.dpi
    figure.set_dpi(dpi)
    try:
        if figure.axes:  # as Figure.draw runs the engine
            with contextlib.suppress(ValueError):
                engine.execute(figure)
        # None is "no engine" only while the rc parameters name none.
        with matplotlib.rc_context({"figure.autolayout": False,
                                    "figure.constrained_layout.use": False}):
            figure.set_layout_engine(None)
        figure.savefig(path, dpi=dpi)
    finally:
        figure.set_layout_engine(engine)
        figure.set_dpi(original_dpi)


def _decimated(t: np.ndarray) -> slice:
    return slice(None, None, max(1, -(-len(t) // MAX_POINTS)))


def _log_limits(ax, values: np.ndarray, decades: float) -> None:
    """Clip a log axis to the data's meaningful range: from its largest value down
    ``decades`` decades (not to the exact zeros of t = 0 or round-off)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v) & (v > 0)]
    if v.size:
        top = float(v.max())
        ax.set_ylim(max(float(v.min()), top * 10.0 ** -decades), top * 2.0)


def make_figures(tr: dict[str, np.ndarray], metrics: dict,
                 orbit: dict[str, np.ndarray] | None = None,
                 only: tuple[str, ...] | None = None) -> dict[str, Figure]:
    """The figures of a run, by name: ``fig3_tracking_error``, ``fig4_joint_tracking``,
    ``fig5_weight_convergence``, ``fig6_learned_dynamics`` (with ``orbit``: the saved model
    and RNEA on the leader's orbit) and ``estimator_errors``.

    The whole run is shown, with the transient (``metrics.transient``) shaded and the run's
    events dotted; panels per joint on a grid of at most three columns (about 1500 px wide at
    7 joints); legends outside the data; agents in colour and line style; units on every
    axis."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    t = tr["t"]
    N, n = tr["q"].shape[1], tr["q"].shape[2]
    colors = colormaps["tab10"](np.arange(N) % 10)
    figures: dict[str, Figure] = {}
    every = _decimated(t)
    td = t[every]
    transient = float(metrics.get("summary", {}).get("transient", 0.0))
    events = metrics.get("events", [])

    def style(i: int) -> dict:
        return {"color": colors[i], "ls": LINESTYLES[(i // 10 + i) % len(LINESTYLES)]}

    banded = N > MAX_AGENT_LINES

    def agents(ax, y: np.ndarray, label: str, log: bool = False, worst=None) -> None:
        """Every agent's y (T, N) against the decimated time: one line each, or (many
        agents) their band, median and the worst agent (largest final value unless
        ``worst`` names it, 0-based)."""
        if not banded:
            for i in range(N):
                ax.plot(td, y[:, i], lw=1, label=f"agent {i + 1}{label}", **style(i))
        else:
            k = int(np.nanargmax(np.abs(y[-1]))) if worst is None else worst
            lo, hi = np.nanmin(y, axis=1), np.nanmax(y, axis=1)
            ax.fill_between(td, lo, hi, color="C0", alpha=0.25, lw=0,
                            label=f"agents 1-{N}{label}: min to max")
            ax.plot(td, np.nanmedian(y, axis=1), color="C0", lw=1.2,
                    label=f"median of {N} agents")
            ax.plot(td, y[:, k], color="C3", lw=1,
                    label=f"agent {k + 1} (worst at the end)")
        if log:
            ax.set_yscale("log")

    def subplots(rows: int, cols: int, width: float, height: float, **kw):
        fig = Figure(figsize=(width, height), layout="constrained")
        return fig, fig.subplots(rows, cols, squeeze=False, **kw)

    def time_axis(ax) -> None:
        """Shade the transient, dot the events, grid."""
        if transient > 0 and len(t) and t[-1] > 0:
            ax.axvspan(0.0, min(transient, t[-1]), color="0.93", zorder=0, lw=0)
        for e in events:
            ax.axvline(e["t_applied"], color="0.35", lw=0.9, ls=":", zorder=0)
        ax.set_xlim(t[0], t[-1])
        ax.grid(alpha=0.3)

    def legend(fig, extra: list | None = None) -> None:
        handles, labels = fig.axes[0].get_legend_handles_labels()
        from matplotlib.patches import Patch

        if transient > 0:
            handles.append(Patch(color="0.93"))
            labels.append(f"transient (t < {transient:g} s)")
        if events:
            from matplotlib.lines import Line2D

            handles.append(Line2D([], [], color="0.35", lw=0.9, ls=":"))
            labels.append("events: " + ", ".join(_event_label(e) for e in events[:3])
                          + (f" and {len(events) - 3} more" if len(events) > 3 else ""))
        for h, lab in extra or []:
            handles.append(h)
            labels.append(lab)
        fig.legend(handles, labels, loc="outside right upper", fontsize=8)

    def wanted(name: str) -> bool:
        return only is None or name in only

    # Fig. 3: tracking error per agent, linear and log.
    worst_tracking = None
    if wanted("fig3_tracking_error") or wanted("fig4_joint_tracking"):
        err = np.linalg.norm(tr["q"] - tr["q_leader"][:, None, :], axis=2)
        worst_tracking = int(np.argmax(err[-1]))
    if wanted("fig3_tracking_error"):
        fig, axes = subplots(1, 2, 13, 4.2)
        agents(axes[0, 0], err[every], "")
        agents(axes[0, 1], err[every], "", log=True)
        axes[0, 0].set(xlabel="time [s]", ylabel=r"$|q_i - x_{01}|$ [rad]",
                       title="Tracking error")
        axes[0, 1].set(xlabel="time [s]", ylabel=r"$|q_i - x_{01}|$ [rad]",
                       title="Tracking error (log scale)")
        _log_limits(axes[0, 1], err[t > 0], 5)
        for ax in axes.flat:
            time_axis(ax)
        legend(fig)
        figures["fig3_tracking_error"] = fig

    rows, cols = _grid(n)

    def per_joint(name: str, key: str, label: str, ylabel, title, reference=None,
                  worst=None) -> None:
        """One panel per joint of signal ``tr[key]`` for every agent (and the signal
        ``tr[reference]``)."""
        if not wanted(name):
            return
        fig, axes = subplots(rows, cols, 4.6 * cols + 2.0, 2.9 * rows)
        for j in range(n):
            ax = axes.flat[j]
            agents(ax, tr[key][every, :, j], label, worst=worst)
            if reference is not None:
                ax.plot(td, tr[reference][every, j], color="k", lw=1.2, ls=(0, (1, 1)),
                        label="leader $x_{01}$" if j == 0 else None)
            ax.set(xlabel="time [s]", ylabel=ylabel(j), title=title(j))
            time_axis(ax)
        for ax in list(axes.flat)[n:]:
            ax.set_visible(False)
        legend(fig)
        figures[name] = fig

    # Fig. 4: each joint against the leader's reference, the whole run.
    per_joint("fig4_joint_tracking", "q", " $q_i$", lambda j: f"joint {j + 1} [rad]",
              lambda j: f"joint {j + 1} and the leader's reference", "q_leader",
              worst=worst_tracking)
    # Fig. 5: NN weight convergence (norm of each joint's weight vector).
    per_joint("fig5_weight_convergence", "W_norm", "",
              lambda j: rf"$\|\hat W_{{i{j + 1}}}\|$ [N m]",
              lambda j: f"NN weights, joint {j + 1}")

    # Fig. 6: the saved model (Wbar^T S on the leader's orbit) against the true H (RNEA).
    if orbit and wanted("fig6_learned_dynamics"):
        to, Hh, Ht = orbit["t"], orbit["H_hat"], orbit["H_rnea"]
        last = to >= to[-1] - metrics["summary"]["tail_duration"]
        fig, axes = subplots(rows, cols, 4.6 * cols + 2.0, 2.9 * rows + 0.4)
        # Many agents: the FIG6_WORST whose saved models are furthest off.
        shown = list(range(N))
        if banded:
            off = np.linalg.norm(Hh[last] - Ht[last], axis=(0, 2))
            shown = sorted(np.argsort(off)[::-1][:FIG6_WORST].tolist())
        for j in range(n):
            ax = axes.flat[j]
            for k, i in enumerate(shown):
                color = colors[i] if not banded else colors[k]
                ax.plot(to[last], Ht[last, i, j], color=color, lw=1.6, alpha=0.6,
                        label=f"agent {i + 1}: true H" if j == 0 else None)
                ax.plot(to[last], Hh[last, i, j], color=color, lw=1.0, ls="--",
                        label=rf"agent {i + 1}: saved $\bar W^T S$" if j == 0 else None)
            if "H_air" in orbit:
                # What the arm alone would need: the learner learned the world as well.
                ax.plot(to[last], orbit["H_air"][last, 0, j], color="0.35", lw=1.2, ls=":",
                        label="agent 1: the same arm in air (RNEA)" if j == 0 else None)
            ax.set(xlabel="time [s]", ylabel=f"H{j + 1} [N m]", title=f"joint {j + 1}")
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[n:]:
            ax.set_visible(False)
        world = (metrics.get("environment") or {}).get("preset", "air")
        fig.suptitle("Learned dynamics on the leader's orbit (last two periods)"
                     + (f", {world}: the true H includes the environment"
                        if "H_air" in orbit else "")
                     + (f"; the {FIG6_WORST} of {N} agents furthest off" if banded
                        else ""))
        fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="outside right upper",
                   fontsize=8)
        figures["fig6_learned_dynamics"] = fig

    # Estimator errors (Theorem 1).
    if wanted("estimator_errors"):
        fig, axes = subplots(1, 2, 13, 4.2)
        agents(axes[0, 0], tr["chi_error"][every], "", log=True)
        agents(axes[0, 1], tr["A_error"][every], "", log=True)
        axes[0, 0].set(xlabel="time [s]", ylabel=r"$|\hat\chi_i - \chi_0|$ [rad, rad/s]",
                       title="Estimator state error")
        axes[0, 1].set(xlabel="time [s]", ylabel=r"$\|\hat A_i - A_0\|_F$ [1/s]",
                       title="Estimator matrix error")
        _log_limits(axes[0, 0], tr["chi_error"], 12)
        _log_limits(axes[0, 1], tr["A_error"], 12)
        for ax in axes.flat:
            time_axis(ax)
        legend(fig)
        figures["estimator_errors"] = fig
    return figures
