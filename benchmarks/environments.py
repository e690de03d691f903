"""The same learner in every world of SPEC section 7, and how sensor noise degrades it.

    python benchmarks/environments.py                  # both tables, two runs at a time
    python benchmarks/environments.py --only noise --jobs 1

Every case is the CLI as a user types it (``cdl-el ...``, three UR5 arms, 200 s unless the
bundled scenario says otherwise), in its own process. Reported per case, from each run's
``metrics.json``: the worst tracking error over the last third [rad], the saved model's
relative RMS error against the world's true H (vector over the joints, and the worst
joint carrying more than 1 N m RMS), the same saved model against the air RNEA of the same
arms, and the wall time. ``tests/test_environment.py`` checks these numbers independently
(SPEC 7 rewritten with Pinocchio frame Jacobians); this script measures, the tests judge.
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

UR5 = ("--robot", "ur5", "--agents", "3", "--duration", "200")
FRICTION_URDF = "ur5_friction.urdf"

#: (label, CLI arguments) of the worlds.
WORLDS = [
    ("air", UR5),
    ("space", (*UR5, "--environment", "space")),
    ("underwater, fully submerged", (*UR5, "--environment", "underwater")),
    ("underwater, surface at z = 0.45 m (ur5_underwater)", ("ur5_underwater",)),
    ("joint friction (damping 0.5, Coulomb 1.0 on every joint)",
     ("--urdf", FRICTION_URDF, "--agents", "3", "--duration", "200", "--set",
      "environment.joint_friction=true")),
    ("2 kg picked up at 100 s, released at 200 s (ur5_pick_and_place)",
     ("ur5_pick_and_place",)),
]
#: Sensor noise levels (rad, rad/s).
NOISE = [(0.0, 0.0), (1e-4, 1e-3), (1e-3, 1e-2), (3e-3, 3e-2), (1e-2, 1e-1)]


def _friction_urdf(folder: Path) -> Path:
    import re

    from cdl_el.world.robots import load_robot

    text = load_robot("ur5").urdf_text
    text = re.sub(r'(<joint[^>]*type="(?:revolute|continuous)"[^>]*>)',
                  r'\1<dynamics damping="0.5" friction="1.0"/>', re.sub(r"<dynamics[^>]*/>",
                                                                        "", text))
    path = folder / FRICTION_URDF
    path.write_text(text)
    return path


def run_case(label: str, args: tuple[str, ...], folder: Path) -> dict:
    out = folder / f"case{abs(hash(label)) % 10**8}"
    args = tuple(str(folder / a) if a == FRICTION_URDF else a for a in args)
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "cdl_el", *args, "--out", str(out),
                           "--quiet", "--no-figures"], capture_output=True, text=True)
    wall = time.perf_counter() - started
    if not (out / "metrics.json").exists():
        return {"label": label, "exit": proc.returncode, "error": proc.stderr.strip()[-300:]}
    m = json.loads((out / "metrics.json").read_text())
    agents = m["agents"]
    return {
        "label": label, "exit": proc.returncode, "status": m["status"], "wall_s": wall,
        "tracking": m["summary"]["tracking_error_max_after_transient"],
        "vector": max(a["learned_H_vector_relative_rms"] for a in agents),
        "loaded": max(a["learned_H_worst_loaded_joint"] or 0.0 for a in agents),
        "vs_air": (min(a["learned_H_vs_air_vector_relative_rms"] for a in agents)
                   if "learned_H_vs_air_vector_relative_rms" in agents[0] else None),
    }


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f} %"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=("worlds", "noise"), help="one table only")
    p.add_argument("--jobs", type=int, default=2, help="cases at a time (default 2)")
    p.add_argument("--json", type=Path, help="also write the rows here")
    args = p.parse_args(argv)
    cases = []
    if args.only in (None, "worlds"):
        cases += [("worlds", label, a) for label, a in WORLDS]
    if args.only in (None, "noise"):
        cases += [("noise", f"{nq:g} rad, {ndq:g} rad/s",
                   (*UR5, "--set", f"environment.noise_q={nq}", "--set",
                    f"environment.noise_dq={ndq}")) for nq, ndq in NOISE]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        _friction_urdf(folder)
        with ThreadPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(lambda c: {"table": c[0], **run_case(c[1], c[2], folder)},
                                 cases))
    for table in ("worlds", "noise"):
        sel = [r for r in rows if r["table"] == table]
        if not sel:
            continue
        first = "world" if table == "worlds" else "sensor noise (std of q, q')"
        print(f"\n| {first} | exit | max tracking error, last third | saved vs true H "
              "(vector) | worst loaded joint | saved vs air RNEA | wall |")
        print("|---|---|---|---|---|---|---|")
        for r in sel:
            if "error" in r:
                print(f"| {r['label']} | {r['exit']} | {r['error']} | | | | |")
                continue
            print(f"| {r['label']} | {r['exit']} | {r['tracking']:.4f} rad | "
                  f"{_pct(r['vector'])} | {_pct(r['loaded'])} | {_pct(r['vs_air'])} | "
                  f"{r['wall_s']:.0f} s |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0 if all(r.get("exit") == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
