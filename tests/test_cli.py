"""The command line: run directory contents, options, and one-line errors on bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from cdl_el.app.cli import main
from cdl_el.results import TRAJECTORY_KEYS
from cdl_el.world.planar_arm import PAPER_ARMS, planar_arm_urdf


@pytest.mark.parametrize("processes", [1, 2])
def test_short_run_writes_complete_run_directory(processes, tmp_path, monkeypatch):
    """config.toml, metrics.json, trajectory.npz (all keys, right shapes), learned models
    and figures; the resolved config records versions and seed in metrics. In one process,
    and in two as on a user's 2 cores (the rest of the suite runs in one, conftest.py): the
    arms split, the record figures drawn while the other process finishes and rendered in
    a process of their own."""
    monkeypatch.setenv("CDL_EL_PROCESSES", str(processes))
    out = tmp_path / "run"
    assert main(["run", "--duration", "3", "--out", str(out), "--quiet"]) == 0
    assert (out / "config.toml").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["seed"] == 0
    assert metrics["processes"] == processes
    assert "pin" in metrics["versions"] and metrics["versions"]["numpy"]
    with np.load(out / "trajectory.npz") as f:
        assert set(TRAJECTORY_KEYS) <= set(f.files)
        T = f["t"].shape[0]
        assert T == 301
        for key in ("q", "dq", "tau", "e", "r", "H_true", "H_nn"):
            assert f[key].shape == (T, 5, 2), key
        for key in ("q_leader", "dq_leader", "ddq_leader"):
            assert f[key].shape == (T, 2), key
    for i in range(1, 6):
        with np.load(out / "learned" / f"agent_{i}.npz") as f:
            assert f["centers"].shape == (256, 4) and f["weights"].shape == (256, 2)
            assert str(f["input"]) == "q,dq"
    figures = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figures == ["estimator_errors.png", "fig3_tracking_error.png",
                       "fig4_joint_tracking.png", "fig5_weight_convergence.png",
                       "fig6_learned_dynamics.png"]
    assert not list(tmp_path.glob("*.partial*"))


def test_progress_bar_shows_the_simulated_duration(capsys):
    """The progress bar's total is the run's duration as given: 0.5 s shows "/0.5 s", not
    a rounded "/0 s"; 300 s shows "/300 s"."""
    from cdl_el.api import console_progress

    for duration in (0.5, 300.0):
        progress = console_progress()
        for t in (duration / 2, duration):
            progress(t, duration)
        err = capsys.readouterr().err
        assert f"{duration:.1f}/{duration:g} s" in err, err  # the bar at its end


@pytest.mark.slow  # a real meshcat server
def test_a_run_with_the_live_view_completes(tmp_path, capsys):
    """``cdl-el run --view``: the meshcat server starts and its address is printed, the
    scene follows the run, and the run completes."""
    pytest.importorskip("meshcat")
    out = tmp_path / "run"
    assert main(["--duration", "0.5", "--view", "--no-figures", "--out", str(out)]) == 0
    assert "meshcat: http://" in capsys.readouterr().out
    assert json.loads((out / "metrics.json").read_text())["status"] == "completed"


def test_urdf_and_agents_without_verb(tmp_path):
    """`cdl-el --urdf arm.urdf --agents 3` runs three copies of one arm."""
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(planar_arm_urdf(PAPER_ARMS[1], "my_arm"))
    out = tmp_path / "run"
    assert main(["--urdf", str(urdf), "--agents", "3", "--duration", "2", "--out", str(out),
                 "--quiet", "--no-figures"]) == 0
    with np.load(out / "trajectory.npz") as f:
        assert f["q"].shape[1:] == (3, 2)
    metrics = json.loads((out / "metrics.json").read_text())
    assert [a["robot"] for a in metrics["agents"]] == ["my_arm"] * 3


def test_arm_scenario_is_named_after_the_arm_and_lists_locked_joints(tmp_path, capsys):
    """`cdl-el --robot panda` runs the generic arm scenario named after the arm (not the
    paper's), five agents by default, and the summary lists the locked finger joints."""
    out = tmp_path / "run"
    assert main(["--robot", "panda", "--duration", "3", "--out", str(out),
                 "--no-figures"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("panda  mode=adaptive")
    assert "locked joints: panda_finger_joint1=0, panda_finger_joint2=0" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scenario"] == "panda" and len(metrics["agents"]) == 5
    assert metrics["agents"][0]["locked_joints"] == {"panda_finger_joint1": 0.0,
                                                     "panda_finger_joint2": 0.0}


def test_set_override_reaches_the_run(tmp_path):
    """--set controller.lambda=4 is in the resolved config of the run."""
    out = tmp_path / "run"
    assert main(["--duration", "1", "--set", "controller.lambda=4", "--out", str(out),
                 "--quiet", "--no-figures"]) == 0
    assert "lambda = 4" in (out / "config.toml").read_text()


@pytest.mark.parametrize(
    "args, phrase",
    [
        (["--set", "controller.lamda=3"], "did you mean 'lambda'"),
        (["--set", "controller.K=[1, 2, 3]"], "controller.K"),
        (["--urdf", "missing.urdf", "--agents", "2"], "does not exist"),
        (["--set", "leader.A0=[[0.1, 1], [-1, 0]]"], "leader.A0"),
        (["--set", "graph.edges=[[0, 1, 1.0], [1, 2, 1.0]]"], "cannot hear the leader"),
        (["--set", "initial.q=[[0.1, 0.2]]"], "initial.q"),
        (["--reuse", "no/such/run"], "does not exist"),
        (["nonexistent.toml"], "does not exist"),
    ],
)
def test_bad_input_is_one_line_exit_2_no_run_dir(tmp_path, args, phrase):
    """Exit code 2, a one-line message with the key phrase, no traceback, no run directory."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "cdl_el.app.cli", *args, "--out", str(out),
                           "--duration", "1", "--quiet"], capture_output=True, text=True,
                          cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and phrase in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists() and not list(tmp_path.glob("run*"))


_HEAVY = ("pinocchio", "numba", "scipy", "matplotlib")
_REFUSED_BEFORE_IMPORTS = """
import sys
from cdl_el.app.cli import main
code = main(sys.argv[1:])
print(code, [m for m in {heavy!r} if m in sys.modules])
"""


@pytest.mark.parametrize("args", [
    ["--set", "controller.lamda=3"],
    ["nonexistent.toml"],
    ["--reuse", "no/such/run"],
    ["--urdf", "missing.urdf", "--agents", "2"],
    ["paper_2dof", "--urdf", "missing.urdf"],  # a config with its own leader
    ["--out", "."],  # exists already
])
def test_config_errors_are_answered_before_the_heavy_imports(tmp_path, args):
    """A misspelled key, a missing config, run or URDF, an existing --out: exit 2 before
    Pinocchio, numba, SciPy or Matplotlib are imported (a fraction of a second, not the
    seconds a run's start-up takes)."""
    proc = subprocess.run([sys.executable, "-c", _REFUSED_BEFORE_IMPORTS.format(heavy=_HEAVY),
                           *args, "--duration", "1", "--quiet"], capture_output=True,
                          text=True, cwd=tmp_path)
    assert proc.stdout.split(maxsplit=1) == ["2", "[]\n"], (proc.stdout, proc.stderr)


def test_malformed_urdf(tmp_path):
    """A URDF that is not XML is refused with the file named."""
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot>")
    proc = subprocess.run([sys.executable, "-m", "cdl_el.app.cli", "--urdf", str(bad), "--agents",
                           "1", "--out", str(tmp_path / "run"), "--quiet"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "not well-formed XML" in proc.stderr
    assert "bad.urdf" in proc.stderr


def test_debug_shows_traceback(tmp_path):
    """--debug re-raises so the traceback is visible."""
    proc = subprocess.run([sys.executable, "-m", "cdl_el.app.cli", "--set", "controller.lamda=1",
                           "--debug", "--out", str(tmp_path / "r")], capture_output=True,
                          text=True)
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_console_script_is_installed():
    """`cdl-el --version` works from the installed entry point."""
    proc = subprocess.run(["cdl-el", "--version"], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.startswith("cdl-el ")


def test_existing_out_is_refused(tmp_path):
    """An existing --out directory is never overwritten."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(["--duration", "1", "--out", str(out), "--quiet"]) == 2
    assert (out / "keep.txt").read_text() == "x"


def test_divergence_at_the_first_record_keeps_a_run(tmp_path, capsys):
    """Even a state out of bounds at t = 0 gives exit 3 and a (tiny) run directory."""
    out = tmp_path / "run"
    assert main(["--duration", "1", "--set", "simulation.divergence_bound=0.1", "--out",
                 str(out), "--quiet", "--no-figures"]) == 3
    assert "diverged at t = 0.000 s" in capsys.readouterr().err
    assert json.loads((out / "metrics.json").read_text())["status"] == "diverged"


def test_reuse_run_config_reloads_and_records_its_source(tmp_path):
    """The resolved config of a --reuse run loads again; metrics name the reused run."""
    from cdl_el import config

    first, second = tmp_path / "a", tmp_path / "b"
    assert main(["--duration", "1", "--out", str(first), "--quiet", "--no-figures"]) == 0
    assert main(["--duration", "1", "--reuse", str(first), "--out", str(second), "--quiet",
                 "--no-figures"]) == 0
    assert config.load(second / "config.toml")["controller"]["mode"] == "frozen"
    metrics = json.loads((second / "metrics.json").read_text())
    assert metrics["reused_from"] == str(first.resolve())


def test_controller_option_overrides_the_config(tmp_path):
    """--controller adaptive wins over controller.mode = "pd" in the config."""
    out = tmp_path / "run"
    assert main(["--duration", "1", "--set", 'controller.mode="pd"', "--controller",
                 "adaptive", "--out", str(out), "--quiet", "--no-figures"]) == 0
    assert json.loads((out / "metrics.json").read_text())["mode"] == "adaptive"


def test_unwritable_output_is_one_line(tmp_path, capsys):
    """An --out that cannot be created is a one-line error with exit code 2."""
    assert main(["--duration", "0.5", "--out", "/proc/cdl-el-test/run", "--quiet",
                 "--no-figures"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cdl-el: error:") and "/proc" in err[0]


@pytest.mark.slow
def test_reuse_alone_reruns_that_runs_scenario(tmp_path):
    """`cdl-el --reuse RUN --duration 50` on a UR5 run needs no other option: the run's own
    scenario comes back, frozen; a folder that is not a run is a one-line error."""
    first = tmp_path / "ur5"
    assert main(["--robot", "ur5", "--agents", "2", "--duration", "60", "--out", str(first),
                 "--quiet", "--no-figures"]) == 0
    again = tmp_path / "again"
    assert main(["--reuse", str(first), "--duration", "50", "--out", str(again), "--quiet",
                 "--no-figures"]) == 0
    metrics = json.loads((again / "metrics.json").read_text())
    assert metrics["scenario"] == "ur5" and metrics["mode"] == "frozen"
    (tmp_path / "empty").mkdir()
    proc = subprocess.run([sys.executable, "-m", "cdl_el", "--reuse", str(tmp_path / "empty"),
                           "--quiet"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2
    assert "not a run directory (no metrics.json" in proc.stderr.strip()


def test_help_lists_exit_codes_scenarios_and_defaults(capsys):
    """--help ends with the verbs, the bundled scenarios and the exit codes; `cdl-el configs`
    lists the bundled scenarios; options are called options in messages."""
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "exit codes:" in text and "4    the run completed but does not track" in text
    assert ("bundled scenarios: panda_5agents, paper_2dof, ur5_5agents, ur5_pick_and_place, "
            "ur5_space, ur5_underwater") in " ".join(text.split())
    assert main(["configs"]) == 0
    assert "paper_2dof" in capsys.readouterr().out
    assert main(["--robot", "ur5", "--agents", "0", "--quiet"]) == 2
    assert "option '--agents': must be >= 1" in capsys.readouterr().err


def _without_unbuffered() -> dict[str, str]:
    """This environment with Python's default buffering (a closed pipe then shows only when
    the buffer is flushed)."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}


@pytest.mark.parametrize("buffered", [True, False])
def test_a_reader_that_closes_the_output_early_is_not_an_error(buffered):
    """``cdl-el robots | head``: the reader closes the pipe before the table is written;
    exit 141 (as SIGPIPE would end a C tool), nothing on stderr, with stdout buffered (the
    default) or not."""
    env = _without_unbuffered() if buffered else {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "cdl_el", "robots"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # long before the interpreter has started, let alone written
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141 and err == b"", err


def test_a_run_whose_reader_has_gone_keeps_its_outcome(tmp_path):
    """``cdl-el ... | head`` on a run that diverges: stdout's reader is gone before the
    summary, yet the exit code is the run's (3) and its message reaches stderr."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "cdl_el", "--duration", "20", "--set",
                             "simulation.divergence_bound=0.9", "--no-figures", "--out",
                             str(out)], env=_without_unbuffered(), cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 3, err
    assert b"diverged at t = " in err and b"Traceback" not in err
    assert (out / "metrics.json").is_file()


_BROKEN_PIPE_ELSEWHERE = """
import sys
from cdl_el.app import cli

def broken(argv):
    raise BrokenPipeError(32, "Broken pipe")

cli.robots_command = broken
sys.exit(cli.main(["robots"]))
"""


def test_a_broken_pipe_elsewhere_is_still_an_error():
    """A broken pipe that is not our output's (a child's, a socket's), with stdout a pipe
    still being read: exit 2 and the one-line error, not the quiet 141."""
    proc = subprocess.run([sys.executable, "-c", _BROKEN_PIPE_ELSEWHERE], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("cdl-el: error: Broken pipe")
    assert len(proc.stderr.splitlines()) == 1
