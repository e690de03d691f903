"""The benchmark runner works end to end (a smoke test: it asserts structure, not speed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

# Runs the benchmark runner in subprocesses: the full suite.
pytestmark = pytest.mark.slow


REPO = Path(__file__).resolve().parents[1]


def test_runner_quick_subset_writes_table_and_json(tmp_path):
    """`benchmarks/run.py --quick --only ...` prints the table and writes JSON with every
    measured field, a ratio against the reference, and the agent-scaling fits."""
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "run.py"), "--quick", "--only",
         "reference,agents_5,agents_20,agents_100", "--json", str(out)],
        capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| agents_20 | 20 x 2 |" in proc.stdout
    summary = json.loads(out.read_text())
    rows = {r["name"]: r for r in summary["rows"]}
    assert set(rows) == {"reference", "agents_5", "agents_20", "agents_100"}
    for name in ("agents_5", "agents_20", "agents_100"):
        r = rows[name]
        assert r["status"] == "completed"
        for key in ("wall_s", "us_per_step", "peak_rss_mb", "state_mb", "steps"):
            assert r[key] > 0, (name, key)
        assert r["estimator_error_final"] >= 0
    assert rows["reference"]["us_per_step"] > rows["agents_5"]["us_per_step"]
    assert summary["agents_state_memory_per_agent_kb"] > 0
    assert "agents_exponent_us_per_step" in summary
