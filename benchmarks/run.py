"""Benchmark suite: wall time, us per RK4 step, peak memory and an accuracy check per case.

    python benchmarks/run.py                 # everything (about 5 minutes on 2 cores)
    python benchmarks/run.py --quick         # shorter runs, for a smoke test
    python benchmarks/run.py --json out.json
    python benchmarks/run.py --sweep         # a study on Dask against the same runs in a row
    python benchmarks/run.py --e2e           # the paper's `cdl-el`, end to end, by phase

Every case runs in its own subprocess, so its peak resident memory is its own; "state"
is the simulator's own memory for the state and per-step buffers, records apart. Speed
figures are also given as ratios against the plain reference implementation
(:mod:`cdl_el.simulation.reference`) measured in the same session. Cases:

* ``paper``: the paper's scenario, 300 s, dt = 1e-3, recording at 100 Hz and the true H
  evaluated after the run; accuracy = worst tracking error after 50 s and learned-H error.
* ``paper_dt2``: the same with RK4 at dt = 2e-3; accuracy = max |q - q(dt = 1e-3)|.
* ``reference``: the reference implementation on the paper scenario (a few seconds).
* ``agents_N``: N copies of paper robot 1 on the default binary tree, N = 5 (the paper's
  tree), 20, 100, 500, 1000.
* ``dof_n``: 5 agents of 2, 3, 6 (UR5) and 7 (Panda) DOF, trajectory network.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


# --- worker side ---------------------------------------------------------------------------
def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _paper_raw(duration: float, dt: float = 1e-3) -> dict:
    from cdl_el import config

    raw = config.read_raw(config.bundled_config_path())
    base = config.bundled_config_path().parent
    raw["robots"]["urdf"] = [str((base / p).resolve()) for p in raw["robots"]["urdf"]]
    raw["simulation"].update(duration=duration, dt=dt)
    return raw


def _agents_raw(N: int, duration: float) -> dict:
    raw = _paper_raw(duration)
    raw["robots"] = {"urdf": [raw["robots"]["urdf"][0]], "agents": N}
    # The default topology: the binary tree parent(i) = i // 2 (the paper's tree at N = 5).
    raw["graph"] = {"edges": [[i // 2, i, 1.0] for i in range(1, N + 1)]}
    raw["initial"] = {"q": [0.2, 0.1], "dq": [0.0, 0.0]}
    return raw


def _dof_raw(dof: int, duration: float, folder: Path) -> dict:
    from cdl_el import config
    from cdl_el.world.planar_arm import planar_chain_urdf

    raw = config.read_raw(REPO / "configs" / ("panda_5agents.toml" if dof == 7
                                              else "ur5_5agents.toml"))
    raw["simulation"]["duration"] = duration
    if dof in (2, 3):
        links = {2: [(2.0, 0.35, 0.06125), (0.85, 0.31, 0.02042)],
                 3: [(2.0, 0.4, 0.03), (1.2, 0.35, 0.015), (0.6, 0.25, 0.005)]}[dof]
        path = folder / f"planar{dof}.urdf"
        path.write_text(planar_chain_urdf(links, f"planar{dof}"))
        raw["robots"] = {"urdf": [str(path)], "agents": 5, "heterogeneity": 0.2}
        raw["controller"]["K"] = {2: [20.0, 10.0], 3: [30.0, 15.0, 5.0]}[dof]
        raw["controller"]["Gamma"] = {2: 200.0, 3: 100.0}[dof]
    return raw


def _simulate(raw: dict, evaluate: bool = True) -> tuple[dict, object, object]:
    from cdl_el import config
    from cdl_el.results import evaluate as evaluate_run
    from cdl_el.scenario import build

    scn = build(config.validate(raw, REPO))
    cfg = scn.config
    sim = cfg["simulation"]
    # Warm-up: load the compiled kernels outside the timed region.
    scn.closed_loop().run(20 * sim["dt"], sim["dt"], scn.record_every)
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    res = scn.closed_loop().run(sim["duration"], sim["dt"], scn.record_every, scn.window,
                                sim["divergence_bound"], processes=scn.processes())
    t_sim = time.perf_counter() - t0
    ev = evaluate_run(scn, res, cfg["controller"]["mode"]) if evaluate else None
    wall = time.perf_counter() - t0
    out = {"wall_s": wall, "sim_s": t_sim, "steps": res.steps, "processes": scn.processes(),
           "us_per_step": 1e6 * t_sim / res.steps, "status": res.status,
           "peak_rss_mb": _rss_mb(), "rss_before_run_mb": rss0, "agents": scn.N, "dof": scn.n,
           "state_mb": res.extra["state_bytes"] / 2**20}
    return out, res, ev


def _worker(case: dict) -> dict:
    name = case["name"]
    if name in ("paper", "paper_dt2"):
        dt = 1e-3 if name == "paper" else 2e-3
        out, res, ev = _simulate(_paper_raw(case["duration"], dt))
        s = ev.metrics["summary"]
        out["tracking_error_max_after_transient"] = s["tracking_error_max_after_transient"]
        out["learned_H_relative_rms_max"] = s["learned_H_relative_rms_max"]
        q_path = Path(case["q_file"])
        if name == "paper":
            np.save(q_path, res.q)
        elif q_path.is_file():
            q_ref = np.load(q_path)
            out["max_abs_q_diff_vs_dt1e-3"] = float(np.abs(res.q - q_ref).max())
        return out
    if name == "floor":
        # The plant's floor: the merged ABA calls of the paper run (four per RK4 step) alone.
        from cdl_el import config
        from cdl_el.scenario import build

        scn = build(config.validate(_paper_raw(case["duration"]), REPO))
        N, n = scn.N, scn.n
        q, dq, tau = (np.zeros(N * n) for _ in range(3))
        accel = scn.plant.bind(q, dq, tau)
        accel()
        steps = int(round(case["duration"] / 1e-3))
        t0 = time.perf_counter()
        for _ in range(steps):
            accel()
            accel()
            accel()
            accel()
        wall = time.perf_counter() - t0
        return {"wall_s": wall, "steps": steps, "us_per_step": 1e6 * wall / steps}
    if name == "reference":
        from cdl_el import config
        from cdl_el.scenario import build
        from cdl_el.simulation.reference import simulate

        scn = build(config.validate(_paper_raw(case["duration"]), REPO))
        ref = simulate(scn.plant, scn.leader, scn.graph, scn.network, scn.gains, scn.q0,
                       scn.dq0, case["duration"])
        return {"wall_s": ref.wall_time, "steps": ref.steps,
                "us_per_step": 1e6 * ref.wall_time / ref.steps, "status": "completed",
                "peak_rss_mb": _rss_mb(), "agents": scn.N, "dof": scn.n}
    if name.startswith("agents_"):
        out, res, ev = _simulate(_agents_raw(case["N"], case["duration"]))
        t = res.t
        late = t >= min(50.0, 0.5 * t[-1])
        leader_q = ev.trajectory["q_leader"]
        err = np.linalg.norm(res.q - leader_q[:, None, :], axis=2)
        out["tracking_error_max_late"] = float(err[late].max())
        out["estimator_error_final"] = float(max(res.chi_error[-1].max(), res.A_error[-1].max()))
        return out
    if name.startswith("dof_"):
        with tempfile.TemporaryDirectory() as tmp:
            out, res, ev = _simulate(_dof_raw(case["dof"], case["duration"], Path(tmp)))
        out["active_neurons_max"] = int(max(res.extra["active"]))
        err = np.linalg.norm(res.q - ev.trajectory["q_leader"][:, None, :], axis=2)
        out["tracking_error_max_last_5s"] = float(err[res.t >= res.t[-1] - 5].max())
        return out
    raise ValueError(name)


# --- runner side ---------------------------------------------------------------------------
def cases(quick: bool, q_file: str) -> list[dict]:
    f = 0.1 if quick else 1.0
    out = [
        {"name": "paper", "duration": 300.0 * f, "q_file": q_file},
        {"name": "paper_dt2", "duration": 300.0 * f, "q_file": q_file},
        {"name": "reference", "duration": 3.0 * f if not quick else 0.5},
    ]
    for N, T in ((5, 20.0), (20, 20.0), (100, 100.0), (500, 10.0), (1000, 20.0)):
        out.append({"name": f"agents_{N}", "N": N, "duration": max(T * f, 1.0)})
    for dof in (2, 3, 6, 7):
        out.append({"name": f"dof_{dof}", "dof": dof, "duration": max(20.0 * f, 2.0)})
    return out


def run_case(case: dict) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(case)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        return {"name": case["name"], "error": " ".join(proc.stderr.strip().splitlines()[-1:])}
    return {"name": case["name"], **case, **json.loads(proc.stdout.strip().splitlines()[-1])}


def exponent(rows: list[dict], key: str, lo: int = 20) -> float:
    pts = [(r["agents"], r[key]) for r in rows
           if r["name"].startswith("agents_") and "error" not in r and r["agents"] >= lo]
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def table(rows: list[dict], ref_us: float | None) -> str:
    head = ("| case | agents x DOF | simulated [s] | wall [s] | us/step | x faster than "
            "reference | peak RSS [MB] | state [MB] | accuracy |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['name']} | error: {r['error']} ||||||||")
            continue
        acc = []
        for key, label, fmt in (
            ("tracking_error_max_after_transient", "max e after the transient", ".4f"),
            ("learned_H_relative_rms_max", "learned H", ".2%"),
            ("max_abs_q_diff_vs_dt1e-3", "max dq vs dt=1e-3", ".1e"),
            ("tracking_error_max_late", "max e late", ".3f"),
            ("estimator_error_final", "estimator error at end", ".1e"),
            ("tracking_error_max_last_5s", "max e last 5 s", ".4f"),
            ("active_neurons_max", "neurons", "d"),
        ):
            if key in r and r[key] is not None:
                acc.append(f"{label} {format(r[key], fmt)}")
        if "max_abs_q_diff_vs_dt1e-3" in r:
            acc = [a.replace("max dq", "max |q-q_ref|") for a in acc]
        # A ratio only where the reference ran the same scenario (the paper's).
        workspace = f"{r['state_mb']:.2f}" if "state_mb" in r else "-"
        ratio = (f"{ref_us / r['us_per_step']:.0f}x"
                 if ref_us is not None and r["name"].startswith("paper") else "-")
        lines.append(
            f"| {r['name']} | {r['agents']} x {r['dof']} | {r['duration']:g} | "
            f"{r['wall_s']:.2f} | {r['us_per_step']:.1f} | {ratio} | {r['peak_rss_mb']:.0f} | "
            f"{workspace} | {'; '.join(acc)} |")
    return "\n".join(lines)


#: The study of the sweep benchmark: 8 paper-length cases (300 s each).
SWEEP_GRID = ("controller.lambda", "1.5,2,2.5,3")
SWEEP_SEEDS = (0, 1)


def sweep_benchmark() -> dict:
    """8 paper-length cases (the paper scenario, 300 s, lambda x seed with heterogeneity
    0.1, figures included) as ``cdl-el run`` one after the other, then as one ``cdl-el
    sweep`` on the default local cluster (one worker per core); wall times and their
    ratio, measured in this session."""
    key, values = SWEEP_GRID
    common = ["--heterogeneity", "0.1", "--quiet"]
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        for value in values.split(","):
            for seed in SWEEP_SEEDS:
                subprocess.run([sys.executable, "-m", "cdl_el", "--set", f"{key}={value}",
                                "--seed", str(seed), "--out", f"{tmp}/run-{value}-{seed}",
                                *common], check=True, cwd=tmp)
        serial = time.perf_counter() - started
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "cdl_el", "sweep", "--grid", f"{key}={values}",
                        "--seeds", ",".join(map(str, SWEEP_SEEDS)), "--out", f"{tmp}/study",
                        *common], check=True, cwd=tmp)
        study = time.perf_counter() - started
    n = len(values.split(",")) * len(SWEEP_SEEDS)
    return {"cases": n, "serial_s": serial, "sweep_s": study, "ratio": study / serial,
            "workers": __import__("os").cpu_count()}


def e2e_benchmark(repeats: int = 3) -> dict:
    """The paper's ``cdl-el`` (no arguments: 300 s, figures included) end to end, warm (one
    run first), as a user runs it, with its phases (the CLI's ``--timings``: start-up, the
    heavy imports, the scenario, compilation or cache loading, simulation, evaluation,
    figures, writing); the plant's floor (the same number of merged ABA calls alone) and the
    plain NumPy loop (:mod:`cdl_el.simulation.reference`, 3 s, scaled to 300 s).

    The floor is measured just before each of the ``repeats`` runs, not once after them, so
    that the floors span the same stretch of time as the simulations: on a machine whose
    speed drifts (a shared one), one floor taken minutes away from the runs could skew the
    ratio either way. Noise only ever adds time, so each quantity's least value is its least
    disturbed measurement: simulation / floor is the least simulation over the least floor
    (the two may come from different runs), with each run's ratio against its own floor
    beside it. The phases are those of the run with the least total."""
    floors, runs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "cdl_el", "--out", f"{tmp}/warm", "--quiet"],
                       check=True, cwd=tmp)
        for k in range(repeats):
            floor = run_case({"name": "floor", "duration": 300.0})
            if "error" in floor:
                raise RuntimeError(f"the plant's floor failed: {floor['error']}")
            floors.append(floor["wall_s"])
            started = time.perf_counter()
            subprocess.run([sys.executable, "-m", "cdl_el", "--out", f"{tmp}/run{k}", "--quiet",
                            "--timings", f"{tmp}/t{k}.json"], check=True, cwd=tmp)
            total = time.perf_counter() - started
            runs.append((total, json.loads(Path(f"{tmp}/t{k}.json").read_text())))
    total, phases = min(runs, key=lambda r: r[0])
    ref = run_case({"name": "reference", "duration": 3.0})
    if "error" in ref:
        raise RuntimeError(f"the NumPy reference loop failed: {ref['error']}")
    steps = 300_000
    numpy_loop = ref["us_per_step"] * 1e-6 * steps
    out = {"total_s": total, "startup_s": total - phases["in_process_s"],
           **{k: v for k, v in phases.items() if k != "in_process_s"},
           "other_s": phases["in_process_s"] - sum(v for k, v in phases.items()
                                                   if k != "in_process_s"),
           "floor_s": min(floors), "numpy_loop_s": numpy_loop, "repeats": repeats,
           "totals_s": [r[0] for r in runs], "floors_s": floors,
           "simulation_over_floor_per_run": [r[1]["simulation_s"] / f
                                             for r, f in zip(runs, floors, strict=True)]}
    out["simulation_min_s"] = min(r[1]["simulation_s"] for r in runs)
    out["simulation_over_floor"] = out["simulation_min_s"] / min(floors)
    out["numpy_loop_over_total"] = numpy_loop / total
    return out


def main() -> None:
    p = argparse.ArgumentParser(description="cdl-el benchmark suite")
    p.add_argument("--e2e", action="store_true",
                   help="only the end-to-end paper job, by phase, with the plant's floor")
    p.add_argument("--sweep", action="store_true",
                   help="only the study benchmark: 8 paper-length cases, serial vs Dask")
    p.add_argument("--quick", action="store_true", help="a tenth of the simulated time")
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument("--only", help="comma-separated case names")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(_worker(json.loads(args.worker))))
        return
    if args.e2e:
        r = e2e_benchmark()
        print("| phase | wall [s] |\n|---|---|")
        for key in ("startup_s", "imports_s", "prepare_s", "compile_s", "simulation_s",
                    "evaluation_s", "figures_s", "writing_s", "other_s", "total_s"):
            print(f"| {key[:-2].replace('_', ' ')} | {r[key]:.2f} |")
        per_run = ", ".join(f"{x:.2f}" for x in r["simulation_over_floor_per_run"])
        print(f"\n(phases of the fastest of {r['repeats']} runs; totals "
              f"{', '.join(f'{x:.2f}' for x in r['totals_s'])} s)")
        print(f"plant floor (1.2 M merged ABA calls alone, measured before each run): "
              f"{r['floor_s']:.2f} s, the least of {', '.join(f'{x:.2f}' for x in r['floors_s'])}"
              f" s; simulation / floor = {r['simulation_over_floor']:.2f} (the least simulation, "
              f"{r['simulation_min_s']:.2f} s, over the least floor; each run over its own "
              f"floor: {per_run})")
        print(f"plain NumPy loop for the same 300 s: {r['numpy_loop_s']:.0f} s; "
              f"{r['numpy_loop_over_total']:.1f}x the end-to-end job")
        if args.json:
            args.json.write_text(json.dumps(r, indent=2) + "\n")
        return
    if args.sweep:
        r = sweep_benchmark()
        print(f"| {r['cases']} paper-length cases | one after the other (cdl-el run) | "
              f"cdl-el sweep, local cluster of {r['workers']} workers | ratio |")
        print("|---|---|---|---|")
        print(f"| wall time | {r['serial_s']:.1f} s | {r['sweep_s']:.1f} s | "
              f"{r['ratio']:.2f} |")
        if args.json:
            args.json.write_text(json.dumps(r, indent=2) + "\n")
        return
    with tempfile.TemporaryDirectory() as tmp:
        todo = cases(args.quick, str(Path(tmp) / "paper_q.npy"))
        if args.only:
            keep = set(args.only.split(","))
            todo = [c for c in todo if c["name"] in keep]
        rows = []
        for case in todo:
            print(f"running {case['name']} ...", file=sys.stderr, flush=True)
            rows.append(run_case(case))
    ref = next((r for r in rows if r["name"] == "reference" and "error" not in r), None)
    ref_us = ref["us_per_step"] if ref else None
    summary = {
        "machine": {"cpu_count": __import__("os").cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor(), "python": platform.python_version()},
        "rows": rows,
    }
    agent_rows = [r for r in rows if r["name"].startswith("agents_") and "error" not in r]
    if len([r for r in agent_rows if r["agents"] >= 20]) >= 2:
        summary["agents_exponent_us_per_step"] = exponent(rows, "us_per_step")
        summary["agents_exponent_peak_rss"] = exponent(rows, "peak_rss_mb")
        summary["agents_exponent_state_memory"] = exponent(rows, "state_mb")
        # State memory against N: a straight line (per-agent slope plus a constant, the
        # leader's block), with its worst relative residual.
        pts = np.array([(r["agents"], r["state_mb"]) for r in agent_rows])
        slope, intercept = np.polyfit(pts[:, 0], pts[:, 1], 1)
        fit = slope * pts[:, 0] + intercept
        summary["agents_state_memory_per_agent_kb"] = float(slope * 1024)
        summary["agents_state_memory_constant_mb"] = float(intercept)
        summary["agents_state_memory_linear_fit_max_residual"] = float(
            np.max(np.abs(fit - pts[:, 1]) / pts[:, 1]))
    print(table(rows, ref_us))
    for key in ("agents_exponent_us_per_step", "agents_exponent_peak_rss",
                "agents_exponent_state_memory", "agents_state_memory_per_agent_kb",
                "agents_state_memory_constant_mb", "agents_state_memory_linear_fit_max_residual"):
        if key in summary:
            print(f"{key}: {summary[key]:.3f}")
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
