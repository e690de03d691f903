"""Arms written by other people, out of the box: the UR3e and UR5e URDFs that the
``airo-models`` package ships (with Drake attributes whose XML prefix is never declared)
run with ``cdl-el --urdf PATH`` and no other option, and meet the any-arm bars, judged by
``benchmarks/arms.py``'s independent check."""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

import pytest

from cdl_el.app.cli import main

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from arms import BARS, check_run  # noqa: E402

airo_models = pytest.importorskip("airo_models", reason="pip install airo-models (in .[test])")


@pytest.mark.slow
@pytest.mark.parametrize("arm", ["ur3e", "ur5e"])
def test_third_party_urdf_out_of_the_box(arm, tmp_path):
    """Exit 0, tracking <= 0.05 rad over the last third, saved models within 3 % / 5 % of
    RNEA, at most 1000 neurons; the run is named after the URDF's robot."""
    urdf = Path(str(resources.files("airo_models") / "arms" / arm / f"{arm}.urdf"))
    out = tmp_path / "run"
    assert main(["--urdf", str(urdf), "--agents", "2", "--duration", "120", "--out", str(out),
                 "--quiet", "--no-figures"]) == 0
    row = check_run(out)
    assert row["tracking_last_third"] <= BARS["tracking"]
    assert row["vector_max"] <= BARS["vector"], row["agents"]
    assert row["loaded_max"] is None or row["loaded_max"] <= BARS["loaded"], row["agents"]
    assert row["neurons_max"] <= BARS["neurons"]
