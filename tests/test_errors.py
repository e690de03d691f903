"""Bad input: exit code 2, a one-line message naming the problem, no traceback, no run dir.

Each row is one distinct bad input; the CLI is called in-process (``main(argv)``) so the
table stays fast, and stderr is captured.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from conftest import PENDULUM_URDF

from cdl_el import config
from cdl_el.app.cli import main
from cdl_el.world.planar_arm import PAPER_ARMS, planar_arm_urdf

MASSLESS_LINK_URDF = """<robot name="massless"><link name="base"/>
  <link name="l1"><inertial><mass value="1.0"/><origin xyz="0.5 0 0"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l2"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="10"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="1 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="10" velocity="10"/></joint>
</robot>"""

FIXED_ONLY_URDF = """<robot name="statue"><link name="a"/><link name="b"/>
  <joint name="j" type="fixed"><parent link="a"/><child link="b"/></joint></robot>"""

BROKEN_REF_URDF = """<robot name="broken"><link name="a"/>
  <joint name="j" type="revolute"><parent link="a"/><child link="nowhere"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"""


def paper_raw() -> dict:
    raw = config.read_raw(config.bundled_config_path())
    base = config.bundled_config_path().parent
    raw["robots"]["urdf"] = [str((base / p).resolve()) for p in raw["robots"]["urdf"]]
    return raw


def write_config(tmp: Path, mutate: Callable[[dict], None]) -> str:
    raw = paper_raw()
    mutate(raw)
    path = tmp / "bad.toml"
    path.write_text(tomli_w.dumps(raw))
    return str(path)


def with_urdf(tmp: Path, text: str, name: str = "arm.urdf") -> str:
    path = tmp / name
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory) -> Path:
    """A 1 s paper run whose learned models the --reuse rows tamper with."""
    out = tmp_path_factory.mktemp("short") / "run"
    assert main(["--duration", "1", "--out", str(out), "--quiet", "--no-figures"]) == 0
    return out


def tampered_run(tmp: Path, source: Path, edit: Callable[[dict], None]) -> str:
    run = tmp / "tampered"
    shutil.copytree(source, run)
    path = run / "learned" / "agent_1.npz"
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    edit(data)
    np.savez(path, **data)
    return str(run)


def _set(section: str, key: str, value):
    return lambda raw: raw.setdefault(section, {}).__setitem__(key, value)


# (id, argv builder (tmp, short_run) -> list[str], phrase in the message)
CASES: list[tuple[str, Callable[[Path, Path], list[str]], str]] = [
    # --- config
    ("unknown-key", lambda t, r: ["--set", "controller.lamda=2"], "did you mean 'lambda'"),
    ("unknown-section", lambda t, r: [write_config(t, lambda c: c.update(simulaton={}))],
     "did you mean 'simulation'"),
    ("wrong-type", lambda t, r: ["--set", 'controller.Gamma="ten"'], "must be a number"),
    ("A0-shape", lambda t, r: ["--set", "leader.A0=[[0, 1], [-1, 0]]"], "2n x 2n = 4 x 4"),
    ("chi0-length", lambda t, r: ["--set", "leader.chi0=[0, 0.8, 0.8]"], "leader.chi0"),
    ("initial-missing-agent", lambda t, r: ["--set", "initial.q=[[0.2, 0.1], [0.3, 0.5]]"],
     "one row of 2 joint values per agent"),
    ("dt-zero", lambda t, r: ["--set", "simulation.dt=0"], "simulation.dt"),
    ("dt-nan", lambda t, r: ["--set", "simulation.dt=nan"], "must be finite"),
    # The paper's gains on a UR3's light wrist: numerically unstable RK4, refused up front.
    ("dt-too-large-for-gains", lambda t, r: ["--robot", "ur3", "--duration", "1", "--set",
                                             "controller.K=10"], "RK4 needs dt"),
    ("unknown-chain-link", lambda t, r: ["--robot", "baxter_left", "--chain", "torso:nope"],
     "is not a link"),
    ("malformed-chain", lambda t, r: ["--robot", "ur5", "--chain", "base_link"],
     "ROOT_LINK:TIP_LINK"),
    ("negative-gain", lambda t, r: ["--set", "controller.K=-10"], "controller.K"),
    ("negative-sigma", lambda t, r: ["--set", "controller.sigma=-1e-3"], "controller.sigma"),
    ("eta-zero", lambda t, r: ["--set", "network.eta=0"], "network.eta"),
    ("window-outside", lambda t, r: ["--set", "learning.window=[0.5, 50]"], "learning.window"),
    ("record-rate", lambda t, r: ["--set", "simulation.record_rate=300"],
     "simulation.record_rate"),
    ("K-length", lambda t, r: ["--set", "controller.K=[1, 2, 3]"], "list of 2 numbers"),
    ("huge-lattice", lambda t, r: ["--set", "network.nodes=100", "--set",
                                   "network.type=\"lattice\""], "network.nodes"),
    ("invalid-toml", lambda t, r: [with_urdf(t, "[controller\nlambda = ", "x.toml")],
     "not valid TOML"),
    ("missing-config", lambda t, r: [str(t / "nope.toml")], "does not exist"),
    ("set-without-equals", lambda t, r: ["--set", "controller.lambda"], "KEY=VALUE"),
    ("agents-zero", lambda t, r: ["--agents", "0"], "--agents"),
    ("frozen-without-reuse", lambda t, r: ["--set", 'controller.mode="frozen"'],
     "needs --reuse"),
    # --- robots
    ("urdf-missing", lambda t, r: ["--urdf", str(t / "none.urdf"), "--agents", "2"],
     "does not exist"),
    ("urdf-malformed", lambda t, r: ["--urdf", with_urdf(t, "<robot><link></robot>"),
                                     "--agents", "2"], "not well-formed XML"),
    ("urdf-rejected", lambda t, r: ["--urdf", with_urdf(t, BROKEN_REF_URDF), "--agents", "2"],
     "Pinocchio cannot build"),
    ("urdf-no-joint", lambda t, r: ["--urdf", with_urdf(t, FIXED_ONLY_URDF), "--agents", "2"],
     "no movable joint"),
    # armar's armar6.urdf (PyPI) ships rpy="1.5707963, 1.3089969 1.5707963".
    ("urdf-comma-in-vector", lambda t, r: ["--urdf", with_urdf(t, PENDULUM_URDF.replace(
        '<axis xyz="0 -1 0"/>', '<axis xyz="0, -1, 0"/>'))], 'write xyz="0 -1 0"'),
    ("urdf-revolute-without-limit", lambda t, r: ["--urdf", with_urdf(t, re.sub(
        "<limit[^>]*>", "", PENDULUM_URDF))], "is revolute but has no <limit>"),
    # Only urdfdom sees this one; its message, not Pinocchio's "not a valid URDF model".
    ("urdf-unknown-joint-type", lambda t, r: ["--urdf", with_urdf(t, PENDULUM_URDF.replace(
        'type="revolute"', 'type="revolving"'))], "no known type [revolving]"),
    ("urdf-massless-link", lambda t, r: ["--urdf", with_urdf(t, MASSLESS_LINK_URDF)],
     "mass matrix is singular"),
    ("dof-mismatch-agents", lambda t, r: [write_config(t, lambda c: c["robots"]["urdf"].__setitem__(
        2, with_urdf(t, PENDULUM_URDF)))], "same number of joints"),
    ("dof-mismatch-leader", lambda t, r: [write_config(t, lambda c: c["robots"].__setitem__(
        "urdf", [with_urdf(t, PENDULUM_URDF)] * 5))], "for robots with n = 1 joints"),
    # --- graph
    ("self-loop", lambda t, r: ["--set", "graph.edges=[[0,1,1.0],[1,1,1.0]]"], "self-loop"),
    ("unknown-node", lambda t, r: ["--set", "graph.edges=[[0,1,1.0],[1,9,1.0]]"],
     "names node 9"),
    ("negative-weight", lambda t, r: ["--set", "graph.edges=[[0,1,-1.0],[1,2,1],[1,3,1],"
                                               "[3,4,1],[4,5,1]]"], "weight"),
    ("unreachable", lambda t, r: ["--set", "graph.edges=[[0,1,1.0],[1,2,1.0],[3,4,1.0],"
                                           "[4,5,1.0]]"], "agent(s) [3, 4, 5] cannot hear"),
    # --- leader
    ("A0-unstable", lambda t, r: ["--set", "leader.A0=[[0.1,0,1,0],[0,0,0,1],[-1,0,0,0],"
                                           "[0,-1,0,0]]"], "imaginary axis"),
    ("A0-defective", lambda t, r: ["--set", "leader.A0=[[0,1,0,0],[0,0,0,0],[0,0,0,1],"
                                            "[0,0,0,0]]"], "defective"),
    # --- reuse
    ("reuse-missing", lambda t, r: ["--reuse", str(t / "no-run")], "does not exist"),
    ("reuse-network", lambda t, r: ["--reuse", str(r), "--set", "network.nodes=3"],
     "field 'centers'"),
    ("reuse-robot", lambda t, r: ["--reuse", tampered_run(t, r, lambda d: d.update(
        robot=np.array("other_arm")))], "field 'robot'"),
    ("reuse-dof", lambda t, r: ["--reuse", tampered_run(t, r, lambda d: d.update(
        weights=d["weights"][:, :1], centers=d["centers"][:, :2], eta=d["eta"][:2]))],
     "field 'dof'"),
    ("reuse-layout", lambda t, r: ["--reuse", tampered_run(t, r, lambda d: d.update(
        input=np.array("dq,q")))], "input layout"),
    ("reuse-future-version", lambda t, r: ["--reuse", tampered_run(t, r, lambda d: d.update(
        format_version=np.array(99)))], "format version 99"),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, tmp_path, short_run, capfd):
    """Exit code 2, the key phrase on one stderr line (also counting what C++ code such as
    urdfdom writes to the process's stderr), no traceback, no run directory."""
    _, build_args, phrase = case
    argv = build_args(tmp_path, short_run)
    out = tmp_path / "out"
    capfd.readouterr()
    code = main([*argv, "--out", str(out), "--duration", "1", "--quiet"])
    err = capfd.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert phrase in lines[0], lines[0]
    assert lines[0].startswith("cdl-el: error: ")
    assert "Traceback" not in err
    assert not out.exists()
    assert not list(tmp_path.glob("out*"))


def test_table_is_large_enough():
    """At least 25 distinct bad inputs across config, robots, graph, leader and reuse."""
    assert len({c[0] for c in CASES}) >= 25


def test_existing_out_directory(tmp_path, capsys):
    """An existing --out is refused before any work, and left untouched."""
    out = tmp_path / "out"
    out.mkdir()
    assert main(["--out", str(out), "--duration", "1", "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert list(out.iterdir()) == []


def test_generated_arm_is_accepted(tmp_path):
    """Control row: a valid 2-DOF URDF with --urdf runs (so the rows above fail for their
    reason, not for a broken harness)."""
    urdf = with_urdf(tmp_path, planar_arm_urdf(PAPER_ARMS[0], "ok"))
    assert main(["--urdf", urdf, "--agents", "2", "--duration", "0.5", "--out",
                 str(tmp_path / "out"), "--quiet", "--no-figures"]) == 0
