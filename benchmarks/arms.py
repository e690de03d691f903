"""Every arm out of the box: ``cdl-el --robot NAME --agents 5 --duration 200``, no other option.

    python benchmarks/arms.py                         # every listed arm, F = 0 and 0.3
    python benchmarks/arms.py --only ur5,panda --heterogeneity 0
    python benchmarks/arms.py --urdf path/to/arm.urdf --urdf other.urdf
    python benchmarks/arms.py --json arms.json --jobs 2

Each case is the CLI as a user types it, in its own process (``--jobs`` at a time). The
figures come from the run directory alone, independently of cdl-el's own evaluation
(:func:`check_run`): the saved ``learned/agent_<i>.npz`` evaluated with NumPy by the
README's formula on the recorded leader reference (the last third of the run), against
Pinocchio's ``rnea`` of each agent's own URDF (``robots/agent_<i>.urdf``, as locked and
varied). The bars of the any-arm issue: exit 0, worst tracking error over the last third
<= 0.05 rad, saved model <= 3 % relative RMS as a vector over the joints and <= 5 % on
every joint whose torque RMS exceeds 1 N m, <= 1000 neurons per agent, <= 90 s wall.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

#: The arms the any-arm issue lists (``cdl-el robots`` shows them all).
ARMS = ("ur3", "ur5", "ur10", "ur5_gripper", "panda", "z1", "xarm7", "so100", "so101",
        "kinova", "double_pendulum", "double_pendulum_continuous", "asr_twodof", "finger_edu",
        "talos_left_arm", "baxter_left", "baxter_right", "tiago_arm")

#: The bars: tracking [rad], vector and loaded-joint model error, loaded joint [N m RMS],
#: neurons per agent, wall time [s].
BARS = {"tracking": 0.05, "vector": 0.03, "loaded": 0.05, "loaded_rms": 1.0,
        "neurons": 1000, "wall": 90.0}
#: The saved model's bars of the consolidation issue ("best", the default): vector, loaded.
BEST_BARS = {"vector": 0.01, "loaded": 0.02}


def saved_model(path: Path, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Hhat(q, dq) (T, n) of a learned/agent_<i>.npz by the README's NumPy formula."""
    with np.load(path) as f:
        centers, eta, W = f["centers"], f["eta"], f["weights"]
        if str(f["input"]) != "q,dq":
            raise ValueError(f"{path}: unknown input layout {f['input']}")
    Z = np.c_[q, dq]
    out = np.empty((len(Z), W.shape[1]))
    for lo in range(0, len(Z), 256):  # bounded (chunk, P, d) temporaries
        S = np.exp(-((((Z[lo:lo + 256, None, :] - centers[None]) / eta) ** 2).sum(-1)))
        out[lo:lo + 256] = S @ W
    return out


def check_run(run_dir: str | Path) -> dict:
    """The any-arm figures of one run directory (see the module docstring)."""
    import pinocchio as pin

    run_dir = Path(run_dir)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    with np.load(run_dir / "trajectory.npz") as f:
        t, q, ql, dql, ddql = (f[k] for k in ("t", "q", "q_leader", "dq_leader", "ddq_leader"))
    last = t >= 2.0 * t[-1] / 3.0 - 1e-9
    tracking = float(np.linalg.norm(q[last] - ql[last, None], axis=2).max())
    agents = []
    for i in range(q.shape[1]):
        model = pin.buildModelFromXML((run_dir / "robots" / f"agent_{i + 1}.urdf").read_text())
        data = model.createData()
        neutral = pin.neutral(model)

        def config(theta, model=model, neutral=neutral):
            return theta if model.nq == model.nv else pin.integrate(model, neutral, theta)

        H = np.stack([pin.rnea(model, data, config(a), b, c).copy()
                      for a, b, c in zip(ql[last], dql[last], ddql[last], strict=True)])
        model_file = run_dir / "learned" / f"agent_{i + 1}.npz"
        Hh = saved_model(model_file, ql[last], dql[last])
        rms = np.sqrt(np.mean(H**2, axis=0))
        rel = np.sqrt(np.sum((Hh - H) ** 2, axis=0) / np.sum(H**2, axis=0))
        loaded = rel[rms > BARS["loaded_rms"]]
        with np.load(model_file) as f:
            neurons = int(f["weights"].shape[0])
        agents.append({
            "vector": float(np.sqrt(np.sum((Hh - H) ** 2) / np.sum(H**2))),
            "worst_loaded": float(loaded.max()) if loaded.size else None,
            "per_joint": rel.tolist(), "torque_rms": rms.tolist(), "neurons": neurons})
    loaded = [a["worst_loaded"] for a in agents if a["worst_loaded"] is not None]
    return {"status": metrics["status"], "dof": q.shape[2], "tracking_last_third": tracking,
            "vector_max": max(a["vector"] for a in agents),
            "loaded_max": max(loaded) if loaded else None,
            "neurons_max": max(a["neurons"] for a in agents), "agents": agents}


def passes(row: dict) -> bool:
    """Every bar of the any-arm issue (see :data:`BARS`)."""
    return (row["exit"] == 0 and row["tracking_last_third"] <= BARS["tracking"]
            and row["vector_max"] <= BARS["vector"]
            and (row["loaded_max"] is None or row["loaded_max"] <= BARS["loaded"])
            and row["neurons_max"] <= BARS["neurons"] and row["wall_s"] <= BARS["wall"])


def run_case(arm: str, heterogeneity: float, duration: float, agents: int,
             folder: Path, index: int = 0) -> dict:
    """One CLI run, timed from outside, and its figures."""
    source = ["--urdf", arm] if arm.endswith(".urdf") else ["--robot", arm]
    out = folder / f"{index:02d}-{Path(arm).stem}-F{heterogeneity:g}"
    cmd = ["cdl-el", *source, "--agents", str(agents), "--duration", f"{duration:g}",
           "--no-figures", "--quiet", "--out", str(out)]
    if heterogeneity:
        cmd += ["--heterogeneity", f"{heterogeneity:g}"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    row = {"arm": Path(arm).stem if arm.endswith(".urdf") else arm,
           "heterogeneity": heterogeneity, "exit": proc.returncode, "wall_s": wall,
           "stderr": proc.stderr.strip().splitlines()[-1:] if proc.stderr.strip() else []}
    if (out / "metrics.json").is_file():
        row.update(check_run(out))
    else:
        row.update({"status": "no run", "dof": None, "tracking_last_third": float("inf"),
                    "vector_max": float("inf"), "loaded_max": None, "neurons_max": 0})
    row["pass"] = passes(row)
    return row


def table(rows: list[dict]) -> str:
    head = ("| arm | DOF | F | exit | worst tracking, last third [rad] | saved model vs RNEA "
            "(vector, worst agent) | worst loaded joint | neurons | wall [s] | bars |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        loaded = "-" if r["loaded_max"] is None else f"{100 * r['loaded_max']:.2f} %"
        lines.append(
            f"| {r['arm']} | {r['dof']} | {r['heterogeneity']:g} | {r['exit']} | "
            f"{r['tracking_last_third']:.4f} | {100 * r['vector_max']:.2f} % | {loaded} | "
            f"{r['neurons_max']} | {r['wall_s']:.0f} | {'pass' if r['pass'] else 'FAIL'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", help="comma-separated arms (default: every listed arm)")
    p.add_argument("--urdf", action="append", default=[], help="a URDF file (repeatable)")
    p.add_argument("--heterogeneity", type=float, nargs="+", default=[0.0, 0.3])
    p.add_argument("--duration", type=float, default=200.0)
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--jobs", type=int, default=1,
                   help="cases at a time (1 gives honest wall times)")
    p.add_argument("--json", type=Path, help="write the rows as JSON")
    p.add_argument("--keep", type=Path, help="keep the run directories here")
    args = p.parse_args(argv)
    arms = [*(args.only.split(",") if args.only else ([] if args.urdf else ARMS)),
            *map(str, args.urdf)]
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        cases = [(a, f) for a in arms for f in args.heterogeneity]
        with ThreadPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(lambda k: run_case(*cases[k], args.duration, args.agents,
                                                    folder, k), range(len(cases))))
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0 if all(r["pass"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
