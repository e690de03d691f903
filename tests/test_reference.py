"""The fast closed loop (fused kernels, merged ABA) equals the plain reference implementation."""

from __future__ import annotations

import numpy as np

from cdl_el import config
from cdl_el.reference import simulate
from cdl_el.scenario import build


def test_fast_path_equals_reference_over_20s():
    """Paper scenario, dt = 1e-3, 20 s: max |dq_fast - dq_reference| <= 1e-9 rad/s."""
    raw = config.read_raw(config.bundled_config_path())
    raw["simulation"]["duration"] = 20.0
    scn = build(config.validate(raw, config.bundled_config_path().parent))
    fast = scn.closed_loop().run(20.0, 1e-3, 10)
    ref = simulate(scn.plant, scn.leader, scn.graph, scn.network, scn.gains, scn.q0, scn.dq0,
                   20.0, 1e-3, 10)
    assert fast.dq.shape == ref.dq.shape == (2001, 5, 2)
    assert np.abs(fast.dq - ref.dq).max() <= 1e-9
    assert np.abs(fast.q - ref.q).max() <= 1e-9
    # Not trivially equal: the robots moved and learned something.
    assert np.abs(ref.dq).max() > 0.5
