"""Estimator settling time over imperfect networks (SPEC section 8), paper scenario.

    python benchmarks/communication.py                 # both sweeps, two runs at a time
    python benchmarks/communication.py --plot docs/communication.png --json comm.json

Two sweeps of the bundled paper scenario (300 s, everything else as shipped), each for both
holds ("predict", the default, and "zero_order"):

* packet loss 0, 0.1, 0.3, 0.5, 0.7 at an exchange period of 10 ms;
* the exchange period 1, 2, 5, 10, 20, 50, 100 ms without loss.

Per case, from the run's ``metrics.json`` and ``trajectory.npz``: the estimator settling time
(the last time any agent's estimator error, max(|chihat_i - chi0|, ||Ahat_i - A0||_F),
is above ``metrics.settling_threshold`` = 1e-3; "never" if it ends above), the error floor
(the largest such error over the last third of the run), the worst tracking error after
100 s and the worst learned joint. One row per case as a Markdown table; ``--plot`` draws
settling time and floor against loss and period.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

LOSSES = (0.0, 0.1, 0.3, 0.5, 0.7)
PERIODS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)
HOLDS = ("predict", "zero_order")


def run_case(case: dict) -> dict:
    import cdl_el

    with tempfile.TemporaryDirectory() as tmp:
        run = cdl_el.run(out=Path(tmp) / "run", figures=False, set={
            "graph.period": case["period"], "graph.loss": case["loss"],
            "graph.hold": case["hold"]})
        tr, m = run.trajectory, run.metrics
        t = tr["t"]
        err = np.maximum(tr["chi_error"], tr["A_error"]).max(axis=1)
        track = np.linalg.norm(tr["q"] - tr["q_leader"][:, None], axis=2).max(axis=1)
        return {**case, "status": m["status"],
                "settling_time": m["summary"]["estimator_settling_time_max"],
                "floor": float(err[t >= t[-1] * 2 / 3].max()),
                "tracking_after_100s": float(track[t >= 100].max()),
                "learned_max": m["summary"]["learned_H_relative_rms_max"],
                "wall_s": m["wall_time_s"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (default 2)")
    p.add_argument("--plot", type=Path, help="write the figure here (PNG)")
    p.add_argument("--json", type=Path, help="write the rows here")
    p.add_argument("--replot", type=Path, metavar="JSON",
                   help="only draw --plot from rows an earlier --json wrote")
    args = p.parse_args(argv)
    if args.replot is not None:
        _plot(json.loads(args.replot.read_text()), args.plot or Path("communication.png"))
        return 0
    cases = ([{"sweep": "loss", "period": 0.01, "loss": x, "hold": h}
              for h in HOLDS for x in LOSSES]
             + [{"sweep": "period", "period": x, "loss": 0.0, "hold": h}
                for h in HOLDS for x in PERIODS])
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(run_case, cases))

    def fmt(v: float | None, spec: str) -> str:
        return "never" if v is None else format(v, spec) + " s"

    for sweep, label in (("loss", "packet loss (period 10 ms)"),
                         ("period", "exchange period (no loss)")):
        print(f"\n| {label} | hold | estimator settling time | error floor (last third) | "
              "max tracking error after 100 s | worst learned joint |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            if r["sweep"] != sweep:
                continue
            x = f"{r['loss']:g}" if sweep == "loss" else f"{1000 * r['period']:g} ms"
            print(f"| {x} | {r['hold']} | {fmt(r['settling_time'], '.1f')} | "
                  f"{r['floor']:.1e} | {r['tracking_after_100s']:.4f} rad | "
                  f"{100 * r['learned_max']:.2f} % |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    if args.plot:
        _plot(rows, args.plot)
    return 0


def _plot(rows: list[dict], path: Path) -> None:
    from matplotlib.figure import Figure

    from cdl_el.app.plots import save_png

    fig = Figure(figsize=(12, 7.2), layout="constrained")
    axes = fig.subplots(2, 2, squeeze=False)
    styles = {"predict": ("tab:blue", "-o"), "zero_order": ("tab:red", "--s")}
    for col, (sweep, xlabel) in enumerate((("loss", "packet loss (period 10 ms)"),
                                           ("period", "exchange period [s] (no loss)"))):
        for hold in HOLDS:
            sel = [r for r in rows if r["sweep"] == sweep and r["hold"] == hold]
            x = np.array([r[sweep] for r in sel])
            settle = np.array([np.nan if r["settling_time"] is None else r["settling_time"]
                               for r in sel])
            floor = np.array([r["floor"] for r in sel])
            color, style = styles[hold]
            axes[0, col].plot(x, settle, style, color=color, label=f"hold = {hold}")
            axes[1, col].semilogy(x, floor, style, color=color, label=f"hold = {hold}")
        for ax in axes[:, col]:
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.3)
            if sweep == "period":
                ax.set_xscale("log")
        axes[0, col].set_ylabel("estimator settling time [s]")
        axes[0, col].set_ylim(0, 1.3 * max(r["settling_time"] or 0 for r in rows))
        axes[0, col].text(0.5, 0.12, "zero_order: never below 1e-3 (its floor, below)",
                          transform=axes[0, col].transAxes, ha="center", color="tab:red",
                          fontsize=9)
        axes[1, col].set_ylabel("estimator error floor, last third")
        axes[1, col].axhline(1e-3, color="0.4", lw=0.8, ls=":", label="settling threshold")
        axes[0, col].legend(fontsize=8)
        axes[1, col].legend(fontsize=8)
    fig.suptitle("Layer 1 over an imperfect network: the paper scenario, 300 s")
    save_png(fig, path, dpi=90)


if __name__ == "__main__":
    sys.exit(main())
