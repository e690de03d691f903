"""Shared fixtures: the paper's runs are simulated once per test session."""

from __future__ import annotations

import json
import os
from pathlib import Path

if os.environ.get("PYTEST_XDIST_WORKER"):
    # Tests two at a time (pytest -n 2, one per core): one BLAS thread each, or two
    # processes' spinning OpenBLAS workers on the same two cores slow both several fold.
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")
    if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) >= 2:
        # Every core already runs a test: a run split over processes (the CLI's default on
        # 2 cores) would gain no wall time, only cost CPU, as each process repeats layer 1
        # and the loop's fixed work (+30-45 % for two arms of 7 DOF). Runs here take one
        # process, and so do their figures (no figure processes either). The split and the
        # figure processes are tested where CDL_EL_PROCESSES is set: test_shares.py,
        # test_figures.py, test_faults.py and test_cli.py's run in two processes.
        os.environ.setdefault("CDL_EL_PROCESSES", "1")

import numpy as np
import pytest

from cdl_el.app.cli import main

REPO = Path(__file__).resolve().parents[1]

#: A one-joint pendulum, 1 kg at 0.25 m: the tests' smallest valid URDF, and the base that
#: the URDF-error tests break one attribute of at a time.
PENDULUM_URDF = """<robot name="pendulum"><link name="base"/>
  <link name="rod"><inertial><origin xyz="0.25 0 0" rpy="0 0 0"/><mass value="1"/>
    <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
  <joint name="j" type="revolute"><parent link="base"/><child link="rod"/>
    <axis xyz="0 -1 0"/><limit lower="-2" upper="2" effort="10" velocity="10"/></joint>
</robot>"""


def run_cli(args: list[str]) -> int:
    return main([*args, "--quiet"])


def load_run(run_dir: Path) -> dict:
    with np.load(run_dir / "trajectory.npz") as f:
        traj = {k: f[k] for k in f.files}
    return {"dir": run_dir, "traj": traj,
            "metrics": json.loads((run_dir / "metrics.json").read_text())}


def paper_scenario(duration: float, **sections):
    """The paper's scenario built for ``duration`` seconds, each given config section merged
    into the paper's (a list, such as ``events``, replaces it)."""
    from cdl_el import config
    from cdl_el.scenario import build

    raw = config.read_raw(config.bundled_config_path())
    base = config.bundled_config_path().parent
    raw["robots"]["urdf"] = [str((base / p).resolve()) for p in raw["robots"]["urdf"]]
    raw["simulation"]["duration"] = duration
    for key, value in sections.items():
        raw[key] = value if isinstance(value, list) else {**raw.get(key, {}), **value}
    return build(config.validate(raw, base))


def saved_model_torque(path: Path, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Hhat(q, dq) of a learned/agent_<i>.npz by its documented formula, with NumPy only:
    S_k = exp(-sum_d ((Z_d - centers_kd) / eta_kd)^2), Hhat = weights^T S, Z = (q, dq)."""
    with np.load(path) as f:
        centers, eta, W = f["centers"], f["eta"], f["weights"]
        assert str(f["input"]) == "q,dq"
    Z = np.c_[q, dq]
    S = np.exp(-((((Z[:, None, :] - centers[None]) / eta) ** 2).sum(-1)))
    return S @ W


@pytest.fixture(scope="session", autouse=True)
def _temporary_files_in_the_session_folder(tmp_path_factory):
    """Python's temporary files of the session under pytest's own folder: ``cdl_el.run``
    without ``out`` writes a run directory (tens of MB) into a fresh temporary folder that is
    the caller's to keep, and pytest prunes its folders of older sessions (/tmp does not)."""
    import tempfile

    before = tempfile.tempdir
    tempfile.tempdir = str(tmp_path_factory.mktemp("tempfile"))
    yield
    tempfile.tempdir = before


@pytest.fixture(scope="session")
def paper_run(tmp_path_factory) -> dict:
    """The paper's full 300 s scenario, adaptive, from the bundled config."""
    out = tmp_path_factory.mktemp("paper") / "run"
    assert run_cli(["--out", str(out)]) == 0
    return load_run(out)


@pytest.fixture(scope="session")
def paper_best_run(tmp_path_factory) -> dict:
    """The paper's 300 s scenario with learning.consolidation = "best"."""
    out = tmp_path_factory.mktemp("paper_best") / "run"
    assert run_cli(["--set", 'learning.consolidation="best"', "--out", str(out),
                    "--no-figures"]) == 0
    return load_run(out)


@pytest.fixture(scope="session")
def reuse_run(tmp_path_factory, paper_run) -> dict:
    """100 s with the paper run's learned models, weights frozen."""
    out = tmp_path_factory.mktemp("reuse") / "run"
    assert run_cli(["--reuse", str(paper_run["dir"]), "--duration", "100", "--out",
                    str(out), "--no-figures"]) == 0
    return load_run(out)


@pytest.fixture(scope="session")
def pd_run(tmp_path_factory) -> dict:
    """100 s of the PD-only baseline (What = 0, no adaptation): it does not track, and says
    so (exit 4, not_converged)."""
    out = tmp_path_factory.mktemp("pd") / "run"
    assert run_cli(["--controller", "pd", "--duration", "100", "--out", str(out)]) == 4
    return load_run(out)


def pytest_collection_modifyitems(config, items) -> None:
    """The long tests (marked ``slow``) first, in file order. Under ``--dist loadgroup``
    pytest-xdist hands out the ``xdist_group`` units first (the largest first), then the
    other tests in this order: the suite ends on short tests that fill both workers instead
    of one long run beside an idle worker."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
