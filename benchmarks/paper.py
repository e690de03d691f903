"""Wall time of the paper's 300 s scenario, and microseconds per RK4 step.

    python benchmarks/paper.py [--duration 300]

Also measures, in the same process, the plant's floor (the Pinocchio ABA calls one RK4
step needs: 4 stages x N agents, called per agent from Python) and reports the closed
loop's cost per step as a ratio against it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cdl_el import config
from cdl_el.scenario import build


def plant_floor_us(scn, steps: int = 20000) -> float:
    """Microseconds per RK4 step spent in 4 x N per-agent ABA calls (SPEC section 6)."""
    import pinocchio as pin

    rng = np.random.default_rng(0)
    q, dq, tau = (rng.normal(size=(scn.N, scn.n)) for _ in range(3))
    models, datas = scn.plant.models, scn.plant.datas
    t0 = time.perf_counter()
    for _ in range(steps):
        for _stage in range(4):
            for i in range(scn.N):
                pin.aba(models[i], datas[i], q[i], dq[i], tau[i])
    return 1e6 * (time.perf_counter() - t0) / steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=300.0)
    args = p.parse_args()
    raw = config.read_raw(config.bundled_config_path())
    raw["simulation"]["duration"] = args.duration
    scn = build(config.validate(raw, config.bundled_config_path().parent))
    sim = scn.config["simulation"]
    # Warm-up: load or compile the kernels outside the timed run.
    build(config.validate({**raw, "simulation": {**raw["simulation"], "duration": 0.01}},
                          config.bundled_config_path().parent)).closed_loop().run(
        0.01, sim["dt"], scn.record_every)
    t0 = time.perf_counter()
    res = scn.closed_loop().run(args.duration, sim["dt"], scn.record_every, scn.window)
    wall = time.perf_counter() - t0
    us = 1e6 * wall / res.steps
    floor = plant_floor_us(scn)
    print(f"paper scenario: {args.duration:g} s simulated, {res.steps} RK4 steps, "
          f"{scn.N} agents x {scn.n} DOF, {scn.network.num_neurons} neurons")
    print(f"wall time        {wall:8.2f} s")
    print(f"per RK4 step     {us:8.2f} us")
    print(f"plant floor      {floor:8.2f} us  (4 x {scn.N} per-agent ABA calls, same process)")
    print(f"ratio to floor   {us / floor:8.2f} x")


if __name__ == "__main__":
    main()
