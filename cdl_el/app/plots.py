"""The paper's figures 3-6 and the estimator errors (matplotlib).

The figures are :class:`matplotlib.figure.Figure` objects made without pyplot, so neither
the global backend nor pyplot's figure list is touched (inline plots in a notebook keep
working); :func:`write_figures` saves them as PNG.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from cdl_el.results import Evaluation


def write_figures(folder: Path, ev: Evaluation) -> list[Path]:
    """Write fig3..fig6 and the estimator errors into ``folder`` as PNG; returns the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in make_figures(ev.trajectory, ev.metrics, ev.orbit).items():
        path = folder / f"{name}.png"
        fig.savefig(path, dpi=110)
        paths.append(path)
    return paths


def _grid(n: int) -> tuple[int, int]:
    """Rows and columns of one panel per joint: at most 3 columns (n = 7: 3 x 3)."""
    cols = min(n, 3)
    return -(-n // cols), cols


def make_figures(tr: dict[str, np.ndarray], metrics: dict,
                 orbit: dict[str, np.ndarray] | None = None) -> dict[str, Figure]:
    """The figures of a run, by name: ``fig3_tracking_error``, ``fig4_joint_tracking``,
    ``fig5_weight_convergence``, ``fig6_learned_dynamics`` (with ``orbit``: the saved model
    and RNEA on the leader's orbit) and ``estimator_errors``."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    t = tr["t"]
    N, n = tr["q"].shape[1], tr["q"].shape[2]
    colors = colormaps["tab10"](np.arange(N) % 10)
    figures: dict[str, Figure] = {}

    def subplots(*shape, **kw):
        fig = Figure(figsize=kw.pop("figsize"))
        return fig, fig.subplots(*shape, **kw)

    events = metrics.get("events", [])

    def save(fig, name):
        # Every time axis marks the run's events (a dotted line where each took effect).
        if events and name != "fig6_learned_dynamics.png":
            for ax in fig.axes:
                lo, hi = ax.get_xlim()
                for e in events:
                    if lo <= e["t_applied"] <= hi:
                        ax.axvline(e["t_applied"], color="0.35", lw=0.9, ls=":", zorder=0)
            fig.axes[0].text(0.995, 0.99, "dotted: " + ", ".join(
                f"{e['kind']} t={e['t_applied']:g} s" for e in events[:4]),
                transform=fig.axes[0].transAxes, ha="right", va="top", fontsize=7,
                color="0.3")
        figures[name.removesuffix(".png")] = fig

    # Fig. 3: tracking error per agent.
    err = np.linalg.norm(tr["q"] - tr["q_leader"][:, None, :], axis=2)
    fig, axes = subplots(1, 2, figsize=(11, 4))
    for i in range(N):
        axes[0].plot(t, err[:, i], color=colors[i], lw=1, label=f"agent {i + 1}")
        axes[1].semilogy(t, np.maximum(err[:, i], 1e-12), color=colors[i], lw=1)
    axes[0].set_xlim(t[0], min(t[-1], 20.0))
    axes[0].set(xlabel="time [s]", ylabel=r"$|q_i - x_{01}|$ [rad]",
                title="Tracking error (first 20 s)")
    axes[1].set(xlabel="time [s]", ylabel=r"$|q_i - x_{01}|$ [rad]",
                title="Tracking error (log scale)")
    axes[0].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save(fig, "fig3_tracking_error.png")

    # Fig. 4: joint angles vs estimator vs leader.
    fig, axes = subplots(n, 1, figsize=(11, 2.6 * n), sharex=True, squeeze=False)
    shown = t <= min(t[-1], 20.0)
    for j in range(n):
        ax = axes[j, 0]
        for i in range(N):
            ax.plot(t[shown], tr["q"][shown, i, j], color=colors[i], lw=1,
                    label=f"agent {i + 1} $q$" if j == 0 else None)
            ax.plot(t[shown], tr["xhat1"][shown, i, j], color=colors[i], lw=0.8, ls=":")
        ax.plot(t[shown], tr["q_leader"][shown, j], color="k", lw=1.6, ls="--", label="leader")
        ax.set_ylabel(f"joint {j + 1} [rad]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(
        r"Joint angles (solid), estimator $\hat{x}_{i1}$ (dotted), leader (dashed)")
    axes[0, 0].legend(fontsize=7, ncol=min(N + 1, 6))
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    save(fig, "fig4_joint_tracking.png")

    # Fig. 5: NN weight convergence (norm of each joint's weight vector), one panel per
    # joint on a grid (readable at 7 joints).
    rows, cols = _grid(n)
    fig, axes = subplots(rows, cols, figsize=(4.6 * cols, 3.2 * rows), squeeze=False)
    for j in range(n):
        ax = axes.flat[j]
        for i in range(N):
            ax.plot(t, tr["W_norm"][:, i, j], color=colors[i], lw=1, label=f"agent {i + 1}")
        ax.set(xlabel="time [s]", ylabel=rf"$\|\hat W_{{i{j + 1}}}\|$ [N m]",
               title=f"NN weights, joint {j + 1}")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    save(fig, "fig5_weight_convergence.png")

    # Fig. 6: the saved model (Wbar^T S on the leader's orbit) against the true H (RNEA), one
    # panel per joint on a grid, every agent in its colour (true solid, saved dashed).
    if orbit:
        to, Hh, Ht = orbit["t"], orbit["H_hat"], orbit["H_rnea"]
        last = to >= to[-1] - metrics["summary"]["tail_duration"]
        fig, axes = subplots(rows, cols, figsize=(4.6 * cols, 3.2 * rows + 0.4),
                             squeeze=False)
        for j in range(n):
            ax = axes.flat[j]
            for i in range(N):
                ax.plot(to[last], Ht[last, i, j], color=colors[i], lw=1.4,
                        label=f"agent {i + 1} true H (RNEA)" if j == 0 else None)
                ax.plot(to[last], Hh[last, i, j], color="k" if N == 1 else colors[i], lw=1.0,
                        ls="--", label=r"saved $\bar W^T S$" if j == 0 and i == 0 else None)
            ax.set(xlabel="time [s]", ylabel=f"H{j + 1} [N m]", title=f"joint {j + 1}")
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[n:]:
            ax.set_visible(False)
        axes.flat[0].legend(fontsize=7)
        fig.suptitle("Learned dynamics on the leader's orbit (last two periods)")
        fig.tight_layout()
        save(fig, "fig6_learned_dynamics.png")

    # Estimator errors (Theorem 1).
    fig, axes = subplots(1, 2, figsize=(11, 4))
    for i in range(N):
        axes[0].semilogy(t, np.maximum(tr["chi_error"][:, i], 1e-16), color=colors[i], lw=1,
                         label=f"agent {i + 1}")
        axes[1].semilogy(t, np.maximum(tr["A_error"][:, i], 1e-16), color=colors[i], lw=1)
    axes[0].set(xlabel="time [s]", ylabel=r"$|\hat\chi_i - \chi_0|$",
                title="Estimator state error")
    axes[1].set(xlabel="time [s]", ylabel=r"$\|\hat A_i - A_0\|_F$",
                title="Estimator matrix error")
    axes[0].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.set_xlim(t[0], min(t[-1], 40.0))
    fig.tight_layout()
    save(fig, "estimator_errors.png")
    return figures
