"""Faults: a diverging run, Ctrl-C mid-run, and bit-identical reruns."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cdl_el.app.cli import main

# Subprocess runs with signals and reruns: the full suite.
pytestmark = pytest.mark.slow


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_divergence_keeps_partial_results(tmp_path, capsys):
    """A bound the motion must exceed stops the run: exit 3, the time and agent named,
    metrics status 'diverged', the trajectory up to that point written."""
    out = tmp_path / "run"
    code = main(["--duration", "20", "--set", "simulation.divergence_bound=0.9",
                 "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 3
    assert "diverged at t = " in err and "agent " in err and str(out) in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "diverged"
    with np.load(out / "trajectory.npz") as f:
        assert 1 < f["t"].size < 2001
        assert np.all(np.isfinite(f["q"]))


def test_divergence_from_a_destabilising_gain(tmp_path, capsys):
    """A huge adaptation gain with a tiny feedback gain blows the loop up: exit 3."""
    out = tmp_path / "run"
    code = main(["--duration", "30", "--set", "controller.Gamma=1e7", "--set",
                 "controller.K=1e-3", "--out", str(out), "--quiet", "--no-figures"])
    assert code == 3, capsys.readouterr().err
    assert json.loads((out / "metrics.json").read_text())["status"] == "diverged"


def _start(args: list[str], cwd: Path) -> tuple[subprocess.Popen, list[bytes]]:
    """The CLI in a subprocess, in two processes as on a user's 2 cores (the suite's runs
    take one): a Ctrl-C reaches the process integrating the other arms too."""
    proc = subprocess.Popen([sys.executable, "-m", "cdl_el.app.cli", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "CDL_EL_PROCESSES": "2"})
    chunks: list[bytes] = []

    def drain():
        while True:
            b = proc.stderr.read1(4096)
            if not b:
                break
            chunks.append(b)

    threading.Thread(target=drain, daemon=True).start()
    return proc, chunks


def _wait_for_progress(chunks: list[bytes], timeout: float = 120.0) -> None:
    """Wait until the progress bar shows simulated time > 1 s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = b"".join(chunks).decode(errors="replace")
        if "/300 s" in text and any(f"| {k}." in text for k in range(1, 300)):
            return
        time.sleep(0.1)
    raise AssertionError("the run never showed progress: " + text[-500:])


def test_sigint_writes_consistent_partial_run(tmp_path):
    """SIGINT mid-run: the current step finishes, the partial run is written with status
    'interrupted', exit code 130."""
    out = tmp_path / "run"
    proc, chunks = _start(["--out", str(out), "--no-figures"], tmp_path)
    _wait_for_progress(chunks)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    assert proc.returncode == 130, b"".join(chunks).decode()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted"
    with np.load(out / "trajectory.npz") as f:
        T = f["t"].size
        assert 100 < T < 30001
        assert f["q"].shape[0] == T and f["H_true"].shape[0] == T
    assert len(list((out / "learned").glob("*.npz"))) in (0, 5)


def test_second_sigint_exits_at_once(tmp_path):
    """A second Ctrl-C exits immediately with 130 and leaves no run directory."""
    out = tmp_path / "run"
    proc, chunks = _start(["--out", str(out)], tmp_path)
    _wait_for_progress(chunks)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)
    log = b"".join(chunks).decode(errors="replace")[-1500:]
    assert proc.returncode == 130, (proc.returncode, log)
    assert not out.exists(), log
    assert not [p for p in os.listdir(tmp_path) if p.startswith("run")], log


_SECOND_SIGINT_WHILE_RENDERING = """
import os, signal, sys
from pathlib import Path
from cdl_el import config, results
from cdl_el.app.cli import _StopFlag
from cdl_el.scenario import build

out = Path(sys.argv[1])
raw = config.read_raw(config.bundled_config_path())
raw["simulation"]["duration"] = 1.0
scn = build(config.validate(raw, config.bundled_config_path().parent))
res = scn.closed_loop().run(1.0, 1e-3, 10)
with _StopFlag(partial=results.partial_path(out)) as stop:
    stop.requested = True  # the first Ctrl-C, already received
    results.partial_path(out).mkdir()
    pending = results.start_record_figures(scn, res, out)
    assert pending is not None and pending.folder.is_dir()
    print(pending.pid, flush=True)
    os.kill(os.getpid(), signal.SIGINT)  # the second, while its figures are rendered
    signal.pause()
"""


def test_second_sigint_while_figures_render_leaves_nothing(tmp_path):
    """A second Ctrl-C that lands while the record figures are being rendered (during the
    evaluation) exits with 130, stops their process and leaves no folder behind."""
    proc = subprocess.run([sys.executable, "-c", _SECOND_SIGINT_WHILE_RENDERING,
                           str(tmp_path / "run")], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "CDL_EL_PROCESSES": "2"})
    assert proc.returncode == 130, proc.stderr
    assert "second interrupt" in proc.stderr
    assert os.listdir(tmp_path) == [], os.listdir(tmp_path)
    child = int(proc.stdout.split()[0])
    with pytest.raises(ProcessLookupError):  # reaped by the process that exited
        os.kill(child, 0)


def test_reruns_are_bit_identical(tmp_path):
    """Same config and seed: byte-identical trajectory.npz and learned models."""
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        assert main(["--duration", "6", "--set", "learning.window=[3.0, 6.0]", "--out",
                     str(out), "--quiet", "--no-figures"]) == 0
        runs.append(out)
    assert digest(runs[0] / "trajectory.npz") == digest(runs[1] / "trajectory.npz")
    for i in range(1, 6):
        name = f"learned/agent_{i}.npz"
        assert digest(runs[0] / name) == digest(runs[1] / name)
    metrics = json.loads((runs[0] / "metrics.json").read_text())
    assert metrics["command"] and metrics["versions"]["cdl-el"]
