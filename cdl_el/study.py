"""Studies: a grid of runs over parameter values and seeds, on Dask.

    >>> study = cdl_el.sweep("paper_2dof", grid={"controller.lambda": [1, 2, 4]},
    ...                      seeds=[0, 1], duration=100, out="runs/lambda")
    >>> study.results            # a pandas DataFrame, one row per case

The cases are the Cartesian product of the grid's values and the seeds. Each is an ordinary
run (:func:`cdl_el.api.execute`) written to ``OUT/cases/<case-id>/``, whose id reads as its
grid values (``lambda=2_seed=0``). A case is one Dask task that returns its row of the
results (the summary metrics, read back from its own ``metrics.json``); the arrays stay in
the run directory. Without a scheduler address the engine is a
:class:`dask.distributed.LocalCluster` of process workers, one per core, one thread each,
BLAS limited to one thread; with ``scheduler = "tcp://host:port"``, that cluster. The run
directories are written by the workers, so ``out`` must be on a file system the client and
every worker share (the local cluster's is).

A sweep is resumable: a case whose directory holds a finished run of the same config is
skipped; any other is (re)run. A case is identified by the hash of its config as validated
(every key and default, the URDF files' contents, the cdl-el version; the design step is
deterministic given these), recorded in ``case.json`` next to its run once it has finished,
not by its folder's name. A case
that fails (bad input, divergence, no convergence, a crash) is a row with its status and
message and never stops the others; a worker that dies mid-case has the case rescheduled by
Dask. Ctrl-C cancels what has not finished and writes a consistent table of what has.

Outputs: ``results.csv`` and ``results.parquet`` (one row per case), ``sweep.toml`` (the sweep
as given), ``figures/`` (for each grid key, the main metrics against its values: mean and
spread over the seeds, one line per value of the other keys).
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import os
import re
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from cdl_el import config as config_mod
from cdl_el.api import RunOptions
from cdl_el.errors import CdlError, ConfigError

#: The columns every row has, besides the grid keys.
BASE_COLUMNS = ("case", "seed", "status", "exit_code", "message", "wall_time_s",
                "tracking_error_max_after_transient", "tracking_error_rms_last_two_periods_max",
                "estimator_settling_time_max", "learned_H_relative_rms_max",
                "learned_H_vector_relative_rms_max", "us_per_step", "judged", "config_hash",
                "skipped")
#: The metrics drawn against each grid key.
PLOTTED = (("tracking_error_max_after_transient", "max tracking error after the transient "
                                                  "[rad]"),
           ("estimator_settling_time_max", "estimator settling time [s]"),
           ("learned_H_vector_relative_rms_max", "saved model vs true H (worst agent)"))
#: Exit codes of a case (those of ``cdl-el run``).
EXIT = {"completed": 0, "error": 2, "diverged": 3, "not_converged": 4, "interrupted": 130,
        "failed": 1}
INSTALL_HINT = 'cdl-el sweep needs Dask; pip install "cdl-el[cluster]"'


def _require_dask():
    """The cluster extra is installed (found, not imported: a sweep with nothing left to run
    does not pay for importing Dask)."""
    import importlib.util

    if any(importlib.util.find_spec(m) is None for m in ("dask", "distributed", "pandas")):
        raise CdlError(INSTALL_HINT)


# --- the cases ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """One run of the study."""

    id: str
    values: dict[str, Any]
    seed: int
    options: RunOptions
    config_hash: str | None  # of the resolved config; None: it does not resolve
    error: str | None = None  # why it does not resolve (a one-line ConfigError and co.)


def parse_grid(items: Sequence[str]) -> dict[str, list[Any]]:
    """``KEY=V1,V2,...`` (values as TOML, commas inside brackets or quotes kept) -> grid."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError("--grid", f"expects KEY=V1,V2,..., got {item!r}")
        parts = _split_values(text)
        if key in grid:
            raise ConfigError("--grid", f"{key} is given twice; put all its values in one "
                                        f"--grid {key}=V1,V2,...")
        if not parts:
            raise ConfigError("--grid", f"{key} has no values; give e.g. --grid {key}=1,2")
        grid[key] = [config_mod.parse_override(f"{key}={p}")[1] for p in parts]
    return grid


def _split_values(text: str) -> list[str]:
    parts, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
            continue
        cur += ch
    if cur.strip():
        parts.append(cur.strip())
    return [p for p in parts if p]


def parse_seeds(text: str) -> list[int]:
    """``0,1,2`` or ``0..9`` (inclusive)."""
    text = text.strip()
    try:
        if ".." in text:
            lo, hi = (int(x) for x in text.split(".."))
            seeds = list(range(lo, hi + 1))
        else:
            seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError("--seeds", f"expects 0,1,2 or 0..9, got {text!r}") from None
    if not seeds or any(s < 0 for s in seeds):
        raise ConfigError("--seeds", f"expects seeds >= 0 like 0,1,2 or 0..9, got {text!r}")
    return seeds


def check_grid_keys(grid: Mapping[str, Sequence[Any]], seeds: Sequence[int] = (0,)) -> None:
    """Every key is a config key (section.name of :data:`~cdl_el.config.SCHEMA`), with at
    least one value; the closest valid key is suggested. A sweep over seeds alone needs two
    seeds or more."""
    import difflib

    valid = [f"{s}.{k}" for s, keys in config_mod.SCHEMA.items() for k in keys]
    if not grid and len(seeds) < 2:
        raise ConfigError("--grid", "the sweep needs a --grid KEY=V1,V2,... or several seeds, "
                                    "e.g. --grid controller.lambda=1,2,4 or --seeds 0..4")
    for key, values in grid.items():
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ConfigError("--grid", f"'{key}' is not a config key{hint}")
        if key == "simulation.seed":
            raise ConfigError("--grid", "give seeds with --seeds, not as a grid key")
        if not isinstance(values, (list, tuple)) or not values:
            raise ConfigError("--grid", f"{key} has no values")


def _case_id(values: Mapping[str, Any], seed: int, keys: Sequence[str]) -> str:
    short = [k.rsplit(".", 1)[-1] for k in keys]
    names = [s if short.count(s) == 1 else k for s, k in zip(short, keys, strict=True)]
    parts = [f"{name}={_text(values[k])}" for name, k in zip(names, keys, strict=True)]
    return "_".join([*parts, f"seed={seed}"])


def _text(value: Any) -> str:
    if isinstance(value, float):
        text = f"{value:g}"
    elif isinstance(value, (list, tuple)):
        text = "-".join(_text(v) for v in value)
    else:
        text = str(value)
    return re.sub(r"[^A-Za-z0-9.+=-]+", "_", text).strip("_") or "x"


def config_hash(cfg: Mapping[str, Any]) -> str:
    """The identity of a case: SHA-256 of its validated config (as TOML), the contents of
    the URDF files it names and the cdl-el version."""
    from cdl_el import __version__

    parts = [config_mod.to_toml(dict(cfg)), __version__]
    for path in cfg["robots"]["urdf"] or []:
        with contextlib.suppress(OSError):
            parts.append(hashlib.sha256(Path(path).read_bytes()).hexdigest())
    return _hash_text("\n".join(parts))


def _hash_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def build_cases(base: RunOptions, grid: Mapping[str, Sequence[Any]], seeds: Sequence[int],
                out: Path) -> list[Case]:
    """The Cartesian product of the grid and the seeds, each case's options and resolved
    config hash (a case whose config does not resolve keeps its one-line error)."""
    from cdl_el.api import validated_config

    keys = list(grid)
    cases = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        values = dict(zip(keys, combo, strict=True))
        for seed in seeds:
            cid = _case_id(values, seed, keys)
            opts = replace(base, overrides=(*base.overrides, *values.items()), seed=seed,
                           out=out / "cases" / cid, figures=base.figures)
            try:
                h, err = config_hash(validated_config(opts)), None
            except CdlError as exc:
                h, err = None, str(exc)
            cases.append(Case(cid, values, seed, opts, h, err))
    ids = [c.id for c in cases]
    if len(set(ids)) != len(ids):
        raise ConfigError("--grid", "two cases would share a folder name; give distinct values")
    return cases


# --- one case, on a worker ------------------------------------------------------------------
def finished(case_dir: Path, expected_hash: str | None) -> bool:
    """A complete run directory of this case's config (``case.json`` is written, atomically,
    after the run directory is complete)."""
    marker = case_dir / "case.json"
    if expected_hash is None or not marker.is_file() or not (case_dir / "metrics.json").is_file():
        return False
    try:
        return json.loads(marker.read_text()).get("config_hash") == expected_hash
    except ValueError:
        return False


def row_from_run(case: Case, run_dir: Path, wall: float, skipped: bool) -> dict[str, Any]:
    """The case's row: grid values, seed, status, exit code and the summary metrics, read
    from its ``metrics.json``."""
    m = json.loads((run_dir / "metrics.json").read_text())
    s = m["summary"]
    agents = m["agents"]
    vec = [a.get("learned_H_vector_relative_rms") for a in agents]
    row = {**_row_head(case), "status": m["status"], "exit_code": EXIT.get(m["status"], 1),
           "message": m["message"], "wall_time_s": wall,
           "tracking_error_max_after_transient": s["tracking_error_max_after_transient"],
           "tracking_error_rms_last_two_periods_max":
               s["tracking_error_rms_last_two_periods_max"],
           "estimator_settling_time_max": s["estimator_settling_time_max"],
           "learned_H_relative_rms_max": s["learned_H_relative_rms_max"],
           "learned_H_vector_relative_rms_max": (None if any(v is None for v in vec)
                                                 else max(vec)),
           "us_per_step": m["us_per_step"], "skipped": skipped,
           # a run shorter than metrics.transient is not judged (README, "What a run prints")
           "judged": s.get("judged")}
    for a, v in zip(agents, vec, strict=True):
        row[f"learned_H_vector_relative_rms_agent_{a['agent']}"] = v
    return row


def _skipped_row(case: Case) -> dict[str, Any]:
    """The row of a case finished earlier (with the wall time it took then)."""
    out = Path(case.options.out)
    wall = json.loads((out / "case.json").read_text()).get("wall_time_s", 0.0)
    return row_from_run(case, out, float(wall), skipped=True)


def _row_head(case: Case) -> dict[str, Any]:
    return {"case": case.id, **{k: _cell(v) for k, v in case.values.items()},
            "seed": case.seed, "config_hash": case.config_hash}


def _cell(value: Any) -> Any:
    return json.dumps(value) if isinstance(value, (list, dict)) else value


def _failed_row(case: Case, status: str, message: str, wall: float = 0.0) -> dict[str, Any]:
    return {**_row_head(case), "status": status, "exit_code": EXIT[status],
            "message": message, "wall_time_s": wall, "skipped": False}


def run_case(case: Case) -> dict[str, Any]:
    """Run one case into its directory (or skip it when it is already there) and return its
    row. Never raises for the case's own failures: they are its row."""
    from threadpoolctl import threadpool_limits

    from cdl_el.api import execute
    from cdl_el.simulation.shares import processes_limited

    out = Path(case.options.out)
    if case.error is not None:
        return _failed_row(case, "error", case.error)
    if finished(out, case.config_hash):
        try:
            return _skipped_row(case)
        except (OSError, ValueError, KeyError):
            pass  # an unreadable earlier run: run the case again
    if out.exists():  # an unfinished or stale run of this case: run it again
        shutil.rmtree(out)
    started = time.perf_counter()
    try:
        # A worker is one core of the study already: its runs stay in its process (and a
        # process with Dask's threads must not fork), in this thread whatever the others do.
        with threadpool_limits(limits=1), processes_limited(1):
            execute(case.options)
    except CdlError as exc:
        return _failed_row(case, "error", str(exc), time.perf_counter() - started)
    except Exception as exc:  # a crash of this case is its row, not the sweep's end
        return _failed_row(case, "failed", f"{type(exc).__name__}: {exc}",
                           time.perf_counter() - started)
    wall = time.perf_counter() - started
    try:
        tmp = out / "case.json.tmp"
        tmp.write_text(json.dumps({"case": case.id, "config_hash": case.config_hash,
                                   "values": case.values, "seed": case.seed,
                                   "wall_time_s": wall}, default=str) + "\n")
        tmp.replace(out / "case.json")
        return row_from_run(case, out, wall, skipped=False)
    except (OSError, ValueError, KeyError) as exc:
        return _failed_row(case, "failed", f"{type(exc).__name__}: {exc}", wall)


@contextlib.contextmanager
def _interrupt_flag():
    """An event the first SIGINT or SIGTERM sets, for a loop to poll (the handlers from
    before are back for a second one), as ``cdl-el run`` treats both. A KeyboardInterrupt
    raised at an arbitrary point of Dask's machinery could be lost (in a finaliser or a
    callback) and the sweep would run on; a flag cannot. Outside the main thread (where
    Python delivers no signal) nothing is installed; a signal ignored (SIGINT in a
    background job of a script) or handled outside Python is left as it is."""
    import signal
    import threading

    flag = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            handler = signal.getsignal(sig)
            if handler not in (None, signal.SIG_IGN):
                previous[sig] = handler

    def handle(signum: int, frame: object) -> None:
        flag.set()
        for sig, handler in previous.items():  # a second one: as before the sweep
            signal.signal(sig, handler)

    for sig in previous:
        signal.signal(sig, handle)
    try:
        yield flag
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


# --- the engine -----------------------------------------------------------------------------
@contextlib.contextmanager
def _client(workers: int | None, scheduler: str | None):
    """A Dask client: of a LocalCluster (process workers, one thread each, BLAS limited to
    one thread), or of the scheduler at ``scheduler``."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError("--scheduler", f"no Dask scheduler answers at {scheduler} "
                                             f"({type(exc).__name__}); start one with "
                                             "'dask scheduler', or drop --scheduler to use "
                                             "a local cluster") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    one = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                            "NUMBA_NUM_THREADS")}
    with dask.config.set({"distributed.nanny.pre-spawn-environ": one,
                          "distributed.worker.daemon": False}), \
            LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                         dashboard_address=":0", silence_logs=40) as cluster, \
            Client(cluster) as client:
        yield client


@dataclass
class Sweep:
    """A finished (or interrupted) study.

    Attributes:
        path: The study directory.
        results: One row per case (pandas DataFrame).
        runs: The case directories, by case id (finished runs only).
    """

    path: Path
    results: Any
    runs: dict[str, Path] = field(default_factory=dict)
    interrupted: bool = False


def execute_sweep(base: RunOptions, grid: Mapping[str, Sequence[Any]], seeds: Sequence[int],
                  out: Path, *, workers: int | None = None, scheduler: str | None = None,
                  progress: Callable[[int, int], None] | None = None,
                  announce: Callable[[str], None] | None = None) -> Sweep:
    """Run (or resume) a study; see the module docstring."""
    _require_dask()
    check_grid_keys(grid, seeds)
    if workers is not None and workers < 1:
        raise ConfigError("--workers", f"must be >= 1, got {workers}")
    base, out = _absolute(base), Path(out).resolve()
    from cdl_el.api import validated_config

    validated_config(base)  # the options every case shares: a one-line error up front
    cases = build_cases(base, grid, seeds, out)
    errors = {c.error for c in cases}
    if None not in errors:
        raise ConfigError("--grid", f"no case of the sweep is valid; the first: "
                                    f"{cases[0].error}")
    rows: dict[str, dict[str, Any]] = {}
    interrupted = False
    todo = []
    for case in cases:
        if case.error is not None:
            rows[case.id] = _failed_row(case, "error", case.error)
        elif finished(Path(case.options.out), case.config_hash):
            rows[case.id] = _skipped_row(case)
        else:
            todo.append(case)
    done = len(rows)
    with contextlib.ExitStack() as stack:
        # Connect first: an unreachable scheduler leaves nothing behind.
        client = stack.enter_context(_client(workers, scheduler)) if todo else None
        (out / "cases").mkdir(parents=True, exist_ok=True)
        _clean_partials(out)
        (out / "sweep.toml").write_text(_sweep_toml(base, grid, seeds, workers, scheduler))
        if progress is not None:
            progress(done, len(cases))
        if client is not None:
            from distributed import as_completed

            if announce is not None:
                link = getattr(client, "dashboard_link", None)
                announce(f"dask: {len(todo)} case(s) to run on "
                         f"{len(client.scheduler_info()['workers'])} worker(s)"
                         + (f"; dashboard {link}" if link else ""))
            futures = {client.submit(run_case, c, key=f"cdl-el-{c.id}-{c.config_hash}",
                                     pure=False): c for c in todo}
            try:
                pending = as_completed(list(futures))
                # Only while the loop polls it: a signal after it acts as before the sweep.
                with _interrupt_flag() as stop:
                    while not pending.is_empty():
                        if stop.is_set():
                            raise KeyboardInterrupt
                        batch = pending.next_batch(block=False)
                        if not batch:
                            stop.wait(0.1)
                        for future in batch:
                            try:
                                row = future.result()
                            except Exception as exc:  # the task died (KilledWorker, ...)
                                row = _failed_row(futures[future], "failed",
                                                  f"{type(exc).__name__}: {exc}")
                            rows[row["case"]] = row
                            done += 1
                            if progress is not None:
                                progress(done, len(cases))
            except KeyboardInterrupt:
                interrupted = True
                client.cancel(list(futures))
    for case in cases:  # a consistent table: every case, as it is on disk
        if case.id not in rows:
            if finished(Path(case.options.out), case.config_hash):
                rows[case.id] = {**_skipped_row(case), "skipped": False}
            else:
                rows[case.id] = _failed_row(case, "interrupted",
                                            "not run: the sweep was interrupted")
    if not interrupted:  # (a remote cluster may still be finishing cancelled tasks)
        _clean_partials(out)
    table = _write_results(out, [rows[c.id] for c in cases], list(grid))
    # Nothing new ran and the figures exist: they stand as they are.
    drawn = all((out / "figures" / f"{_text(k)}.png").is_file() for k in grid)
    if not (drawn and table["skipped"].fillna(False).astype(bool).all()):
        _write_figures(out, table, list(grid))
    runs = {c.id: Path(c.options.out) for c in cases
            if finished(Path(c.options.out), c.config_hash)}
    return Sweep(out, table, runs, interrupted)


def default_out(base: RunOptions, grid: Mapping[str, Sequence[Any]],
                seeds: Sequence[int]) -> Path:
    """``sweeps/<scenario>-<hash of the sweep>``: the same command, the same directory (so
    running it again resumes it)."""
    what = json.dumps({"options": {k: str(v) for k, v in base.__dict__.items()},
                       "grid": {k: [str(x) for x in v] for k, v in grid.items()},
                       "seeds": list(seeds)}, sort_keys=True)
    name = Path(str(base.config)).stem if base.config else (base.robot or (
        Path(base.urdf).stem if base.urdf else config_mod.DEFAULT_SCENARIO))
    return Path("sweeps") / f"{_text(name)}-{_hash_text(what)[:8]}"


def _absolute(base: RunOptions) -> RunOptions:
    """The options with the paths made absolute (the workers may run elsewhere)."""
    config = base.config
    if config is not None and Path(str(config)).exists():
        config = Path(str(config)).resolve()
    urdf = Path(base.urdf).resolve() if base.urdf is not None else None
    return replace(base, config=config, urdf=urdf)


def _clean_partials(out: Path) -> None:
    for p in (out / "cases").glob("*.partial-*"):
        shutil.rmtree(p, ignore_errors=True)


def _sweep_toml(base: RunOptions, grid, seeds, workers, scheduler) -> str:
    import tomli_w

    doc: dict[str, Any] = {"grid": {k: list(v) for k, v in grid.items()},
                           "seeds": list(seeds)}
    opts = {k: (str(v) if isinstance(v, Path) else v) for k, v in base.__dict__.items()
            if v is not None and k not in ("overrides", "out", "figures", "seed")}
    if base.overrides:
        opts["set"] = {k: v for k, v in base.overrides}
    opts["figures"] = base.figures
    doc["run"] = opts
    engine = {k: v for k, v in (("workers", workers), ("scheduler", scheduler))
              if v is not None}
    doc["engine"] = engine or {"local": True}
    doc["command"] = sys.argv
    return tomli_w.dumps(doc)


def _write_results(out: Path, rows: list[dict[str, Any]], keys: list[str]):
    import pandas as pd

    table = pd.DataFrame(rows)
    first = ["case", *keys, *[c for c in BASE_COLUMNS if c != "case"]]
    cols = [c for c in first if c in table.columns] + sorted(
        c for c in table.columns if c not in first)
    table = table.reindex(columns=cols)
    for key in keys:  # a grid of mixed types (10 and [10, 10]) is a column of text
        kinds = {type(v) for v in table[key].dropna()}
        if len(kinds) > 1 and not kinds <= {int, float}:
            table[key] = table[key].map(lambda v: v if v is None else str(v))
    tmp_csv, tmp_pq = out / "results.csv.tmp", out / "results.parquet.tmp"
    table.to_csv(tmp_csv, index=False)
    tmp_csv.replace(out / "results.csv")
    try:
        table.to_parquet(tmp_pq, index=False)
        tmp_pq.replace(out / "results.parquet")
    except Exception as exc:  # the CSV is the table; parquet is a convenience
        tmp_pq.unlink(missing_ok=True)
        sys.stderr.write(f"cdl-el: results.parquet not written ({type(exc).__name__}: "
                         f"{exc}); results.csv has the table\n")
    return table


def _write_figures(out: Path, table, keys: list[str]) -> None:
    """For each grid key: the plotted metrics against its values, mean and spread (min to
    max) over the seeds, one line per combination of the other keys' values."""
    import numpy as np
    from matplotlib.figure import Figure

    from cdl_el.app.plots import save_png

    folder = out / "figures"
    folder.mkdir(exist_ok=True)
    ok = table[table["status"].isin(["completed", "not_converged"])]
    for key in keys:
        fig = Figure(figsize=(5.0 * len(PLOTTED), 3.8), layout="constrained")
        axes = fig.subplots(1, len(PLOTTED), squeeze=False)[0]
        others = [k for k in keys if k != key]
        groups = ok.groupby(others, dropna=False) if others else [((), ok)]
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool)
                      for v in table[key].dropna())
        order = sorted(table[key].dropna().unique(), key=lambda v: (str(type(v)), v))
        for g, (label, sub) in enumerate(groups):
            label = label if isinstance(label, tuple) else (label,)
            name = ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in
                             zip(others, label, strict=True)) or None
            for ax, (metric, _) in zip(axes, PLOTTED, strict=True):
                if metric not in sub:
                    continue
                xs, mean, lo, hi = [], [], [], []
                for x_i, v in enumerate(order):
                    vals = sub.loc[sub[key] == v, metric].astype(float).dropna()
                    if len(vals):
                        xs.append(v if numeric else x_i)
                        mean.append(vals.mean())
                        lo.append(vals.min())
                        hi.append(vals.max())
                if not xs:
                    continue
                color = f"C{g % 10}"
                ax.plot(xs, mean, "-o", color=color, label=name)
                ax.fill_between(xs, lo, hi, color=color, alpha=0.2, lw=0)
        # Values spanning decades (sigma, Gamma, ...) are read on a log axis.
        decades = numeric and order and min(order) > 0 and max(order) >= 20 * min(order)
        for ax, (_, title) in zip(axes, PLOTTED, strict=True):
            ax.set(xlabel=key, title=title)
            if not numeric:
                ax.set_xticks(range(len(order)), [str(v) for v in order])
            elif decades:
                ax.set_xscale("log")
            ax.grid(alpha=0.3)
            vals = np.asarray([line.get_ydata() for line in ax.get_lines()], dtype=object)
            if vals.size and all(np.all(np.asarray(v, float) > 0) for v in vals):
                ax.set_yscale("log")
        if any(ax.get_legend_handles_labels()[1] for ax in axes):
            axes[0].legend(fontsize=8)
        seeds = table["seed"].nunique()
        fig.suptitle(f"{key}: mean over {seeds} seed(s), band from min to max")
        save_png(fig, folder / f"{_text(key)}.png", dpi=90)


def sweep(config: str | Path | None = None, *, grid: Mapping[str, Sequence[Any]],
          seeds: Sequence[int] = (0,), duration: float | None = None,
          set: Mapping[str, Any] | None = None, out: str | Path | None = None,
          workers: int | None = None, scheduler: str | None = None, figures: bool = False,
          **arm_options: Any) -> Sweep:
    """Run a study from Python (``cdl-el sweep``'s API): the grid ``{dotted key: [values]}``
    times ``seeds``, each case a run with ``set``, ``duration`` and the arm options
    (``robot``, ``urdf``, ``agents``, ``environment``, ...) applied; ``figures``: each case
    also writes its own figures; ``out`` None: ``sweeps/<scenario>-<hash>`` as the CLI.

    The local cluster starts worker processes: in a script, call this under
    ``if __name__ == "__main__":`` (Python's multiprocessing rule)."""
    from cdl_el.api import ARM_OPTIONS

    unknown = sorted(k for k in arm_options if k not in ARM_OPTIONS or k == "seed")
    if unknown:
        raise ConfigError("", f"unknown option(s) {', '.join(unknown)}; valid: "
                              f"{', '.join(k for k in ARM_OPTIONS if k != 'seed')}")
    base = RunOptions(config=config, duration=duration,
                      overrides=tuple((set or {}).items()), figures=figures,
                      **{k: (Path(v) if k == "urdf" else v) for k, v in arm_options.items()})
    for key, values in grid.items():
        if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
            raise ConfigError("grid", f"{key} must map to a list of values, got {values!r}")
    grid = {k: list(v) for k, v in grid.items()}
    seeds = list(seeds)
    target = Path(out) if out is not None else default_out(base, grid, seeds)
    return execute_sweep(base, grid, seeds, target, workers=workers, scheduler=scheduler)


__all__ = ["Case", "Sweep", "build_cases", "execute_sweep", "parse_grid", "parse_seeds",
           "run_case", "sweep"]
