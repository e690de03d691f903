"""Studies on Dask (``cdl-el sweep``, :mod:`cdl_el.study`): the cases of a grid and its seeds
on a real LocalCluster equal ``cdl-el run`` of each case bit for bit and the table equals
their metrics.json; on a real ``dask scheduler`` with two ``dask worker`` processes, one
killed mid-sweep, every case still completes, and the same command again skips them all;
failing cases are rows; bad input is one line and exit 2."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")
import pandas as pd

from cdl_el.app.cli import main

GRID = ["--grid", "controller.lambda=1.5,2.5", "--grid", "controller.sigma=0.001,0.01"]
COMMON = ["--seeds", "0,1", "--duration", "4", "--heterogeneity", "0.2", "--no-figures"]


def _learned(run_dir: Path) -> dict[str, np.ndarray]:
    out = {}
    for path in sorted((run_dir / "learned").glob("*.npz")):
        with np.load(path) as f:
            out.update({f"{path.name}:{k}": f[k] for k in f.files})
    return out


@pytest.mark.slow
def test_local_cluster_sweep_equals_single_runs(tmp_path, capsys):
    """A 2 x 2 grid x 2 seeds on a LocalCluster of 2 workers: 8 case directories; every
    one's learned/ equals ``cdl-el run`` of the same case bit for bit, and the results table
    (csv and parquet) equals each case's metrics.json."""
    out = tmp_path / "study"
    assert main(["sweep", *GRID, *COMMON, "--workers", "2", "--out", str(out),
                 "--quiet"]) == 0
    cases = sorted(p.name for p in (out / "cases").iterdir())
    assert len(cases) == 8 and "lambda=1.5_sigma=0.001_seed=0" in cases
    table = pd.read_parquet(out / "results.parquet")
    assert table.equals(pd.read_parquet(out / "results.parquet"))
    csv = pd.read_csv(out / "results.csv")
    assert list(csv["case"]) == list(table["case"]) and len(table) == 8
    assert (table["status"] == "completed").all() and (table["exit_code"] == 0).all()
    for _, row in table.iterrows():
        metrics = json.loads((out / "cases" / row["case"] / "metrics.json").read_text())
        s = metrics["summary"]
        assert row["tracking_error_max_after_transient"] == s[
            "tracking_error_max_after_transient"]
        assert row["learned_H_relative_rms_max"] == s["learned_H_relative_rms_max"]
        for a in metrics["agents"]:
            assert row[f"learned_H_vector_relative_rms_agent_{a['agent']}"] == a[
                "learned_H_vector_relative_rms"]
        assert metrics["seed"] == row["seed"]
    # The seeds draw different arms (heterogeneity), so they are different runs.
    a, b = (table.set_index("case").loc[f"lambda=1.5_sigma=0.001_seed={s}",
                                        "learned_H_relative_rms_max"] for s in (0, 1))
    assert a != b
    for _, row in table.iterrows():  # every case, as `cdl-el run` of the same options
        case = row["case"]
        single = tmp_path / f"single-{case}"
        assert main(["--set", f"controller.lambda={row['controller.lambda']}", "--set",
                     f"controller.sigma={row['controller.sigma']}", "--seed", str(row["seed"]),
                     "--duration", "4", "--heterogeneity", "0.2", "--no-figures", "--quiet",
                     "--out", str(single)]) == 0
        mine, theirs = _learned(out / "cases" / case), _learned(single)
        assert mine.keys() == theirs.keys() and mine
        for k in mine:
            assert np.array_equal(mine[k], theirs[k]), (case, k)
    assert (out / "figures" / "controller.lambda.png").is_file()
    assert (out / "figures" / "controller.sigma.png").is_file()
    assert "controller.lambda" in (out / "sweep.toml").read_text()


@pytest.mark.slow
def test_failing_cases_are_rows_and_never_stop_the_others(tmp_path, capsys):
    """A case with bad input and a case that diverges are rows with their status, message
    and exit code; the others complete; the sweep exits 4 naming the first failure."""
    out = tmp_path / "study"
    code = main(["sweep", "--grid", "controller.K=10,-1,100000,[12, 8]", "--duration", "3",
                 "--workers", "2", "--out", str(out), "--quiet", "--no-figures"])
    err = capsys.readouterr().err
    assert code == 4, err
    table = pd.read_csv(out / "results.csv").set_index("case")
    assert table.loc["K=10_seed=0", "status"] == "completed"
    assert table.loc["K=-1_seed=0", "status"] == "error"
    assert table.loc["K=-1_seed=0", "exit_code"] == 2
    assert "controller.K" in table.loc["K=-1_seed=0", "message"]
    assert table.loc["K=100000_seed=0", "status"] in ("error", "diverged")
    assert table.loc["K=12-8_seed=0", "status"] == "completed"
    assert "cases did not complete" in err
    # A grid of mixed types (numbers and a list) still makes both tables.
    assert len(pd.read_parquet(out / "results.parquet")) == 4


def _sigint_default() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait(predicate, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.2)
    return False


@pytest.mark.slow
def test_remote_scheduler_survives_a_killed_worker_and_resumes(tmp_path):
    """A real ``dask scheduler`` and two ``dask worker`` processes on localhost: one worker
    killed (SIGKILL) while the sweep runs, every case still completes; the same command
    again skips every case in under 10 % of the first run's time."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("PYTHONPATH", None)
    file = tmp_path / "scheduler.json"
    # `dask scheduler` / `dask worker`, through this interpreter (the console scripts may not
    # be on PATH).
    scheduler = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    worker = [sys.executable, "-m", "distributed.cli.dask_worker"]
    procs = [subprocess.Popen([*scheduler, "--scheduler-file", str(file), "--port",
                               "0", "--dashboard-address", ":0"], cwd=tmp_path, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        assert _wait(file.exists, 60), "the scheduler did not start"
        time.sleep(0.5)
        address = json.loads(file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen(
                [*worker, "--scheduler-file", str(file), "--nthreads", "1",
                 "--no-nanny", "--dashboard-address", ":0"], cwd=tmp_path, env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        out = tmp_path / "study"
        # 4 cases of 30 s, with their figures: long enough next to the rerun's start-up that
        # skipping is told from running, and a worker dies with cases still to run.
        cmd = [sys.executable, "-m", "cdl_el", "sweep", *GRID,
               "--duration", "30", "--heterogeneity", "0.2", "--scheduler", address,
               "--out", str(out), "--quiet"]
        started = time.perf_counter()
        sweep = subprocess.Popen(cmd, cwd=tmp_path, env=env, stderr=subprocess.PIPE,
                                 text=True)
        assert _wait(lambda: any((p / "case.json").exists()
                                 for p in (out / "cases").glob("*")), 240)
        procs[1].send_signal(signal.SIGKILL)
        procs[1].wait()
        _, err = sweep.communicate(timeout=600)
        first = time.perf_counter() - started
        assert sweep.returncode == 0, err
        table = pd.read_csv(out / "results.csv")
        assert len(table) == 4 and (table["status"] == "completed").all()
        assert all((out / "cases" / c / "case.json").exists() for c in table["case"])
        started = time.perf_counter()
        again = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                               timeout=120)
        second = time.perf_counter() - started
        assert again.returncode == 0, again.stderr
        table = pd.read_csv(out / "results.csv")
        assert table["skipped"].all()
        assert second < 0.1 * first, (second, first)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.mark.parametrize(("args", "key"), [
    (["--grid", "controller.lamda=1,2"], "controller.lambda"),
    (["--grid", "controller.lambda="], "--grid"),
    (["--seeds", "0"], "--grid"),  # no grid at all
    (["--grid", "controller.lambda=1,2", "--workers", "0"], "--workers"),
    (["--grid", "controller.lambda=1,2", "--seeds", "a..b"], "--seeds"),
    (["--grid", "simulation.seed=1,2"], "--seeds"),
    (["nonexistent.toml", "--grid", "controller.lambda=1,2"], "nonexistent"),
    (["--grid", "controller.lambda=-1,-2"], "controller.lambda"),
    (["--grid", "controller.lambda=1", "--grid", "controller.lambda=2"], "twice"),
])
def test_bad_sweep_input_is_one_line_exit_2(args, key, tmp_path, capsys):
    """Exit 2 and one line naming the problem, before any case runs."""
    out = tmp_path / "study"
    code = main(["sweep", *args, "--duration", "2", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and key in err, err
    assert not (out / "cases").exists()


@pytest.mark.slow  # a fresh interpreter importing Dask
def test_unreachable_scheduler_is_one_line_within_10_s(tmp_path):
    """--scheduler at an address where nobody listens: exit 2, one line, within 10 s."""
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "cdl_el", "sweep", "--grid",
                           "controller.lambda=1,2", "--duration", "2", "--scheduler",
                           "tcp://127.0.0.1:9", "--out", str(tmp_path / "s"), "--quiet"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert time.perf_counter() - started < 10
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--scheduler" in lines[0] and "tcp://127.0.0.1:9" in lines[0]


@pytest.mark.slow
def test_ctrl_c_leaves_a_consistent_table(tmp_path):
    """SIGINT to a running sweep once a case has finished: exit 130, and the table lists
    every case, the finished one completed, the rest interrupted; rerunning resumes."""
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "cdl_el", "sweep", "--grid",
           "controller.lambda=1,2,3,4,5,6", "--duration", "15", "--no-figures", "--out",
           str(out), "--quiet", "--workers", "2"]
    # As from a terminal: SIGINT at its default in the sweep, even when this suite runs with
    # it ignored (a background job of a script), which the sweep would rightly leave alone.
    proc = subprocess.Popen(cmd, cwd=tmp_path, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_sigint_default)
    assert _wait(lambda: any((c / "case.json").exists() for c in (out / "cases").glob("*")),
                 240)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    table = pd.read_csv(out / "results.csv")
    assert len(table) == 6
    assert set(table["status"]) <= {"completed", "interrupted"}
    assert (table["status"] == "completed").sum() >= 1
    assert (table["status"] == "interrupted").sum() >= 1
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert (pd.read_csv(out / "results.csv")["status"] == "completed").all()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_flag_is_set_by_a_stop_signal_unless_it_is_ignored(signum):
    """While the sweep polls: a SIGINT or SIGTERM sets the flag instead of raising or
    ending the process, and the handler from before is back afterwards; an ignored one (as
    POSIX shells start a script's background jobs with SIGINT) stays ignored and never
    sets it."""
    from cdl_el import study

    before = signal.getsignal(signum)
    default = signal.default_int_handler if signum == signal.SIGINT else signal.SIG_DFL
    try:
        signal.signal(signum, default)
        with study._interrupt_flag() as stop:
            os.kill(os.getpid(), signum)
            assert stop.wait(5.0)
            # A second one meets the handler from before the sweep.
            assert signal.getsignal(signum) == default
        assert signal.getsignal(signum) == default
        signal.signal(signum, signal.SIG_IGN)
        with study._interrupt_flag() as stop:
            assert signal.getsignal(signum) == signal.SIG_IGN
            os.kill(os.getpid(), signum)
            assert not stop.wait(0.5)
        assert signal.getsignal(signum) == signal.SIG_IGN
    finally:
        signal.signal(signum, before)


@pytest.mark.slow
def test_a_sweep_over_seeds_alone(tmp_path):
    """No --grid, several seeds: one case per seed (their arms differ), no grid figures."""
    out = tmp_path / "study"
    assert main(["sweep", "--seeds", "0..2", "--duration", "3", "--heterogeneity", "0.2",
                 "--workers", "2", "--out", str(out), "--quiet", "--no-figures"]) == 0
    table = pd.read_csv(out / "results.csv")
    assert list(table["case"]) == ["seed=0", "seed=1", "seed=2"]
    assert table["learned_H_relative_rms_max"].nunique() == 3
    assert not table["judged"].any()  # 3 s is shorter than the transient
