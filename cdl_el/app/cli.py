"""Command-line interface: ``cdl-el [run] [CONFIG] [options]``.

``cdl-el`` alone runs the paper's scenario; run options also work without the verb
(``cdl-el --urdf arm.urdf --agents 5``). Errors on bad input are one line on stderr,
exit code 2 (3 for a diverged run, 4 for one that does not track, 130 for an interrupted
one); ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cdl_el import __version__
from cdl_el.api import RunOptions
from cdl_el.errors import CdlError, ConfigError

VERBS = ("run", "sweep", "robots", "configs", "play")
_STARTED = 0.0  # when main() began (for --timings)

EXIT_CODES = """exit codes:
  0    the run completed (and tracks, when it is long enough to judge)
  2    bad input (config, robots, graph, leader, reuse, an existing --out): one line
  3    the simulation diverged (what was computed is kept)
  4    the run completed but does not track (metrics.tolerance after metrics.transient)
  130  interrupted (a consistent partial run is kept)
  141  the output's reader closed it first (cdl-el robots | head), as SIGPIPE would"""

EXIT_OK, EXIT_INPUT, EXIT_DIVERGED, EXIT_NOT_CONVERGED, EXIT_INTERRUPTED = 0, 2, 3, 4, 130
EXIT_PIPE_CLOSED = 141


def _case_arguments(p: argparse.ArgumentParser, out_help: str) -> None:
    """The options of one run that ``run`` and ``sweep`` share (a sweep applies them to
    every case)."""
    p.add_argument("config", nargs="?", default=None,
                   help="scenario TOML file or bundled scenario name (default: paper_2dof)")
    p.add_argument("--duration", type=float, metavar="SECONDS",
                   help="simulated time [s] (default: the config's simulation.duration; 300 for "
                        "the paper)")
    p.add_argument("--out", type=Path, metavar="DIR", help=out_help)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config key, e.g. --set controller.lambda=4 (repeatable)")
    p.add_argument("--urdf", type=Path, metavar="PATH", help="use N copies of this arm")
    p.add_argument("--robot", metavar="NAME",
                   help="use N copies of an example-robot-data arm ('cdl-el robots' lists them)")
    p.add_argument("--agents", type=int, metavar="N",
                   help="number of agents (with --urdf or --robot; default 5)")
    p.add_argument("--chain", metavar="ROOT:TIP",
                   help="only the joints between these two links are the arm; every other "
                        "movable joint is locked (one arm of a bigger robot)")
    p.add_argument("--heterogeneity", type=float, metavar="F",
                   help="scale each agent's link masses/inertias by factors in [1-F, 1+F] "
                        "(default: the config's, 0)")
    p.add_argument("--environment", metavar="WORLD",
                   help="air (default), space (g = 0) or underwater (buoyancy and drag); "
                        "the environment.* keys refine it (SPEC section 7)")
    p.add_argument("--controller", choices=("adaptive", "pd"), default=None,
                   help="'pd': the PD-only baseline (What = 0, no adaptation); default: "
                        "adaptive")
    p.add_argument("--no-figures", action="store_true", help="skip writing figures/")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an error instead of the one-line message")


def _run_parser() -> argparse.ArgumentParser:
    from cdl_el.config import bundled_scenarios

    p = argparse.ArgumentParser(
        prog="cdl-el",
        description="Composite distributed learning and synchronization of robot-arm networks.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="verbs:\n  run (default)   run a scenario\n  sweep           a study over "
               "grids and seeds ('cdl-el sweep --help')\n  robots          the example-robot-"
               "data arms that load\n  configs         the bundled scenarios\n  play RUN_DIR"
               "    browser playback ('cdl-el play --help')\n\nbundled scenarios: "
               + ", ".join(bundled_scenarios()) + "\n\n" + EXIT_CODES,
    )
    _case_arguments(p, out_help="run directory (default: runs/<scenario>-<timestamp>)")
    p.add_argument("--seed", type=int, metavar="S",
                   help="seed of every random draw (default: the config's simulation.seed, 0)")
    p.add_argument("--reuse", type=Path, metavar="RUN_DIR",
                   help="rerun that run's scenario with its learned models, weights frozen "
                        "(other options still override)")
    p.add_argument("--view", action="store_true",
                   help="stream the simulation live into a meshcat viewer (prints its URL)")
    p.add_argument("--timings", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--version", action="version", version=f"cdl-el {__version__}")
    return p


class _StopFlag:
    """First SIGINT/SIGTERM asks the loop to stop after the current step; a second exits.

    It stays installed while the partial run is evaluated and written. The second signal
    removes the half-written ``partial`` directory and leaves with os._exit: an exception
    raised from a signal handler can land in a finaliser (``__del__``), where Python only
    reports it and carries on writing.
    """

    def __init__(self, partial: Path | None = None) -> None:
        self.requested = False
        self.partial = partial
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)

    def _handle(self, signum: int, frame: object) -> None:
        if self.requested:
            results = sys.modules.get("cdl_el.results")
            # Figure processes and the record figures' folder; whatever happens, exit.
            with contextlib.suppress(Exception):
                if hasattr(results, "discard_rendering"):
                    results.discard_rendering()
            if self.partial is not None:
                shutil.rmtree(self.partial, ignore_errors=True)
            sys.stderr.write("\ncdl-el: second interrupt, exiting now\n")
            sys.stderr.flush()
            os._exit(EXIT_INTERRUPTED)
        self.requested = True
        sys.stderr.write("\ncdl-el: interrupt received, finishing the current step "
                         "(interrupt again to exit at once)\n")

    def __call__(self) -> bool:
        return self.requested


def options_from(args: argparse.Namespace) -> RunOptions:
    """The run options of the parsed command line (``--set`` values parsed as TOML)."""
    from cdl_el import config as config_mod

    return RunOptions(
        config=args.config, duration=args.duration,
        overrides=tuple(config_mod.parse_override(item) for item in args.overrides),
        out=args.out, reuse=args.reuse, controller=args.controller, urdf=args.urdf,
        robot=args.robot, agents=args.agents, heterogeneity=args.heterogeneity,
        seed=args.seed, chain=args.chain, environment=args.environment,
        figures=not args.no_figures)


def run(args: argparse.Namespace) -> int:
    """``cdl-el run``: :func:`cdl_el.api.execute` with a progress bar, Ctrl-C handling, the
    optional live view, the summary and the exit code."""
    from dataclasses import replace

    from cdl_el.api import console_progress, default_out, execute, validated_config

    entered = time.perf_counter()
    options = options_from(args)
    # The config and --out first: bad input is answered in a fraction of a second, before
    # the heavy imports (Pinocchio, numba, SciPy) and the arms' design.
    cfg = validated_config(options)
    out = options.out if options.out is not None else default_out(cfg["scenario"]["name"])
    if out.exists():
        raise ConfigError("--out", f"'{out}' already exists; choose another directory")
    checked = time.perf_counter()
    from cdl_el.results import partial_path, scenario_warnings
    from cdl_el.scenario import build

    imported = time.perf_counter()
    scn = build(cfg)
    prepared = time.perf_counter() - imported + (checked - entered)
    # Known before the run (an arm that is a tree, a world term that does nothing): said
    # now, not after a run of minutes; the run's own warnings follow it.
    said = scenario_warnings(scn)
    for warning in said:
        sys.stderr.write(f"cdl-el: warning: {warning}\n")
    monitor, server = _live_view(scn) if args.view else (None, None)
    with _StopFlag(partial=partial_path(out)) as stop:
        try:
            result, _ = execute(replace(options, out=out), scn,
                                progress=None if args.quiet else console_progress(),
                                should_stop=stop, monitor=monitor)
        finally:
            if server is not None:
                server.close()
    metrics = result.metrics
    if args.timings is not None:
        # For benchmarks/run.py: the phases of this job, and all of it since main() began.
        args.timings.write_text(json.dumps({**result.timings, "prepare_s": prepared,
                                            "imports_s": imported - checked,
                                            "in_process_s": time.perf_counter() - _STARTED}))
    if not args.quiet:
        try:
            print(summary_table(metrics))
            print(f"run directory: {out}", flush=True)
        except BrokenPipeError:
            # The reader has gone (cdl-el | head): the run's own outcome below still counts,
            # and its messages go to stderr.
            if not _reader_gone(sys.stdout):
                raise
            _silence_stdout()
    for warning in metrics.get("warnings", []):
        if warning not in said:
            sys.stderr.write(f"cdl-el: warning: {warning}\n")
    status = metrics["status"]
    if status == "diverged":
        sys.stderr.write(f"cdl-el: error: {metrics['message']}; partial results kept in "
                         f"{out}\n")
        return EXIT_DIVERGED
    if status == "interrupted":
        sys.stderr.write(f"cdl-el: {metrics['message']}; partial results kept in {out}\n")
        return EXIT_INTERRUPTED
    if status == "not_converged":
        sys.stderr.write(f"cdl-el: {metrics['message']}; results kept in {out}\n")
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _live_view(scn):
    """Start a meshcat server and a scene that follows the simulation at about 25 frames
    per simulated second."""
    try:
        import meshcat  # noqa: F401
    except ImportError:
        raise CdlError("--view needs meshcat; pip install meshcat") from None
    from cdl_el.app.playback import MeshcatServer, SceneBuilder, live_recording

    server = MeshcatServer()
    try:
        scene = SceneBuilder(server.visualizer(), live_recording(scn.robots, scn.q0))
    except BaseException:
        server.close()  # not left to atexit: a run's process ends without it (entry())
        raise
    print(f"meshcat: {server.web_url}", flush=True)
    last = [-1.0]

    def monitor(t: float, q, q_ref) -> None:
        if t - last[0] >= 0.04:
            scene.show_state(q, q_ref)
            last[0] = t

    return monitor, server


def _agents_list(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError("--agents", f"expects comma-separated agent numbers like 1,3, got "
                                      f"'{text}'") from None


def play_command(argv: list[str]) -> int:
    """``cdl-el play RUN_DIR``: meshcat playback of a run, live or as one HTML file."""
    p = argparse.ArgumentParser(prog="cdl-el play",
                                description="Play a run back in the browser (meshcat).",
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="exit codes:\n  0    played or written\n  2    bad "
                                       "input (not a run directory, a busy --port, ...)")
    p.add_argument("run_dir", type=Path, help="a cdl-el run directory")
    p.add_argument("--agents", help="comma-separated subset, e.g. 1,3 (default: all)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="playback speed factor (default: 1)")
    p.add_argument("--start", type=float, help="window start [s] (default: the run's start)")
    p.add_argument("--end", type=float, help="window end [s] (default: the run's end)")
    p.add_argument("--fps", type=float, default=20.0,
                   help="animation frames per second (default: 20)")
    p.add_argument("--html", type=Path, metavar="FILE",
                   help="write a self-contained HTML file and exit (default: serve live)")
    p.add_argument("--port", type=int, help="web port of the live server (default: 7000 or "
                                            "the next free one)")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an error instead of the one-line message")
    args = p.parse_args(argv)
    if not args.fps > 0 or not args.speed > 0:
        raise ConfigError("--fps", "--fps and --speed must be > 0")
    try:
        import meshcat  # noqa: F401
    except ImportError:
        raise CdlError("cdl-el play needs meshcat; pip install meshcat") from None
    from cdl_el.app.playback import export_html, serve

    agents = _agents_list(args.agents)
    if args.html is not None:
        info = export_html(args.run_dir, args.html, agents, args.start, args.end, args.fps,
                           args.speed)
        print(f"wrote {info['file']} ({info['bytes'] / 1e6:.1f} MB, {info['frames']} frames, "
              f"{info['duration']:.1f} s, agents {info['agents']})")
        return EXIT_OK
    serve(args.run_dir, agents, args.start, args.end, args.fps, args.speed, args.port)
    return EXIT_OK


def _fmt(v: Any, spec: str = ".4f") -> str:
    return "-" if v is None else format(v, spec)


def summary_table(metrics: dict[str, Any]) -> str:
    """Per-agent table: estimator settling, tracking after the transient, and the learned
    dynamics against the true H: online (What(t)^T S over the window) and saved (the
    consolidated model on the leader's orbit) as vectors over the joints, the worst loaded
    joint, then every joint."""
    s = metrics["summary"]
    lines = [
        f"{metrics['scenario']}  mode={metrics['mode']}  status={metrics['status']}  "
        f"simulated {metrics['simulated_time']:.1f} s in {metrics['wall_time_s']:.1f} s "
        f"({metrics['us_per_step']:.1f} us/step"
        + (f"; kernels compiled in {metrics['compile_time_s']:.1f} s"
           if (metrics.get("compile_time_s") or 0) > 1.0 else "") + ")"
        + (f"  consolidation={metrics['consolidation']}" if metrics.get("consolidation")
           else ""),
        f"{'agent':>5}  {'est. settle [s]':>15}  {'max |e| t>=' + format(s['transient'], 'g'):>14}s"
        f"  {'rms |e| last 2T':>15}  {'H online':>8}  {'H saved':>8}  {'loaded':>7}  "
        "saved per joint (vs the true H on the leader orbit)",
    ]
    locked = {tuple(a.get("locked_joints", {}).items()) for a in metrics["agents"]}
    for group in sorted(locked):
        if group:
            shown = ", ".join(f"{k}={v:g}" for k, v in group[:8])
            more = f" and {len(group) - 8} more" if len(group) > 8 else ""
            lines.insert(1, f"locked joints: {shown}{more}")

    def pct(v: Any) -> str:
        return "-" if v is None else f"{100 * v:.2f}%"

    for a in metrics["agents"]:
        h = a.get("learned_H_relative_rms")
        hs = "  ".join(f"{100 * x:5.2f}%" for x in h) if h else "-"
        if a.get("active_neurons") is not None:
            hs += f"   ({a['active_neurons']} neurons, {a['network_memory_bytes'] / 1024:.0f} KiB)"
        lines.append(
            f"{a['agent']:>5}  {_fmt(a['estimator_settling_time'], '.2f'):>15}  "
            f"{_fmt(a['tracking_error_max_after_transient']):>16}  "
            f"{_fmt(a['tracking_error_rms_last_two_periods'], '.2e'):>15}  "
            f"{pct(a.get('online_H_vector_relative_rms')):>8}  "
            f"{pct(a.get('learned_H_vector_relative_rms')):>8}  "
            f"{pct(a.get('learned_H_worst_loaded_joint')):>7}  {hs}")
    env = metrics.get("environment") or {}
    world = [f"{k}={v}" for k, v in env.items()
             if k != "preset" and v not in (None, False, 0, 0.0, "none")]
    if env and (env.get("preset") != "air" or world):
        lines.insert(1, f"environment: {env.get('preset', 'air')}"
                     + (f" ({', '.join(world)})" if world else ""))
    if s.get("learned_H_vs_air_vector_relative_rms_min") is not None:
        lines.append("saved model vs the same arms in air (the learner learned the world, not "
                     "the arm alone): " + ", ".join(
                         f"agent {a['agent']} {pct(a['learned_H_vs_air_vector_relative_rms'])}"
                         for a in metrics["agents"]))
    comm = metrics.get("communication") or {}
    if comm and (comm.get("period") or comm.get("schedule") or any(
            e.get("kind", "").startswith(("link", "agent")) for e in metrics.get("events", []))):
        lines.insert(1, f"graph: period={comm['period']:g} s  loss={comm['loss']:g}  "
                        f"hold={comm['hold']}  timeout={comm['timeout']:g} s"
                        + (f"  schedule of {len(comm['schedule'])} sets" if comm["schedule"]
                           else ""))
        lines.append("last path from the leader / estimator converged: " + ", ".join(
            f"agent {a['agent']} "
            + ("never" if a.get("last_path_time") is None else f"{a['last_path_time']:g} s")
            + (" / yes" if a.get("estimator_converged") else " / no")
            + "".join(f" (no path {lo:g}-" + ("end" if hi is None else f"{hi:g}") + " s)"
                      for lo, hi in a.get("leader_outages") or [])
            for a in metrics["agents"]))
    if s.get("torque_saturation_fraction_max") is not None:
        lines.append("torque saturated (fraction of records, per joint): " + "; ".join(
            f"agent {a['agent']} " + " ".join(f"{100 * x:.1f}%"
                                               for x in a["torque_saturation_fraction"])
            for a in metrics["agents"]))
    return "\n".join(lines)


def sweep_command(argv: list[str]) -> int:
    """``cdl-el sweep``: the Cartesian product of ``--grid`` values and ``--seeds`` on Dask
    (:mod:`cdl_el.study`); exit 0 when every case completed, 4 when some did not track or
    failed (each is a row with its status), 130 when interrupted."""
    p = argparse.ArgumentParser(
        prog="cdl-el sweep",
        description="A study: one run per combination of --grid values and seeds, on a Dask "
                    "cluster (a local one by default); resumable.",
        epilog="example: cdl-el sweep --grid controller.lambda=1,2,4 --grid "
               "controller.sigma=0.001,0.01 --seeds 0..4 --duration 100 --out runs/study")
    _case_arguments(p, out_help="study directory (default: sweeps/<scenario>-<grid hash>, "
                                "the same for the same sweep, so rerunning resumes it)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a config key and its values (TOML; repeatable: the cases are the "
                        "product)")
    p.add_argument("--seeds", default="0", metavar="0,1,2|0..9",
                   help="simulation.seed of each case (default 0)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="local cluster: N process workers (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://host:port) instead of a local cluster")
    args = p.parse_args(argv)
    from cdl_el import study as sweep_mod

    grid = sweep_mod.parse_grid(args.grid)
    seeds = sweep_mod.parse_seeds(args.seeds)
    sweep_mod.check_grid_keys(grid, seeds)
    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers", f"must be >= 1, got {args.workers}")
    if args.workers is not None and args.scheduler is not None:
        raise ConfigError("--workers", "sizes the local cluster; with --scheduler the "
                                       "cluster has its own workers")
    base = options_from(argparse.Namespace(**{**vars(args), "seed": None, "reuse": None}))
    out = args.out if args.out is not None else sweep_mod.default_out(base, grid, seeds)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        def progress(done: int, total: int) -> None:
            nonlocal bar
            if bar is None:
                bar = tqdm(total=total, unit="case", file=sys.stderr)
            bar.n = done
            bar.refresh()
    else:
        progress = None
    try:
        study = sweep_mod.execute_sweep(
            base, grid, seeds, out, workers=args.workers, scheduler=args.scheduler,
            progress=progress, announce=None if args.quiet else (
                lambda line: print(line, file=sys.stderr, flush=True)))
    finally:
        if bar is not None:
            bar.close()
    table = study.results
    counts = table["status"].value_counts().to_dict()
    skipped = int(table["skipped"].fillna(False).astype(bool).sum())
    if not args.quiet:
        print(f"{len(table)} cases: " + ", ".join(f"{v} {k}" for k, v in counts.items())
              + (f" ({skipped} already done, skipped)" if skipped else ""))
        print(f"results: {out / 'results.csv'}, {out / 'results.parquet'}; figures: "
              f"{out / 'figures'}")
    if study.interrupted:
        sys.stderr.write(f"cdl-el: sweep interrupted; the table in {out} lists every case "
                         "(the unfinished as 'interrupted'); rerun the command to resume\n")
        return EXIT_INTERRUPTED
    bad = table[table["status"] != "completed"]
    if len(bad):
        first = bad.iloc[0]
        sys.stderr.write(f"cdl-el: {len(bad)} of {len(table)} cases did not complete; first: "
                         f"{first['case']}: {first['message']}\n")
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def configs_command(argv: list[str]) -> int:
    """``cdl-el configs``: the bundled scenarios and what they are."""
    p = argparse.ArgumentParser(prog="cdl-el configs",
                                description="List the scenarios bundled with cdl-el.")
    p.parse_args(argv)
    from cdl_el import config as config_mod

    rows = []
    for name in config_mod.bundled_scenarios():
        raw = config_mod.read_raw(config_mod.bundled_config_path(name))
        rows.append((name, raw.get("scenario", {}).get("description", "")))
    width = max(len(r[0]) for r in rows)
    for name, description in rows:
        print(f"{name:<{width}}  {description}")
    print("run one with: cdl-el NAME  (or cdl-el configs/NAME.toml to start from a copy)")
    return EXIT_OK


def robots_command(argv: list[str]) -> int:
    """``cdl-el robots``: the example-robot-data arms that load, with their DOF."""
    p = argparse.ArgumentParser(prog="cdl-el robots",
                                description="List the example-robot-data arms cdl-el can run.")
    p.parse_args(argv)
    from cdl_el.world.robots import ROBOTS, load_robot

    rows = []
    for name, spec in sorted(ROBOTS.items()):
        robot = load_robot(name)
        locked = ", ".join(f"{k}={v:g}" for k, v in list(robot.locked.items())[:2])
        if len(robot.locked) > 2:
            locked += f" (+{len(robot.locked) - 2} more)"
        rows.append((name, str(robot.dof), locked or "-", spec.description))
    head = ("name", "DOF", "locked joints", "description")
    width = [max(len(r[c]) for r in [head, *rows]) for c in range(3)]
    for r in [head, *rows]:
        print(f"{r[0]:<{width[0]}}  {r[1]:>{width[1]}}  {r[2]:<{width[2]}}  {r[3]}")
    return EXIT_OK


def entry() -> None:
    """The ``cdl-el`` console script (and ``python -m cdl_el``): :func:`main`, then exit.

    After a run (the default verb), the process ends without the interpreter's teardown,
    once its output is flushed: everything is written and closed by then, and freeing a
    run's arrays, models and libraries one by one takes about 0.3 s that nobody waits for.
    The other verbs (servers, clusters), and runs under a profiler or a coverage tracer, exit
    as usual.
    """
    code = main()
    other_verb = bool(sys.argv[1:2]) and sys.argv[1] in VERBS and sys.argv[1] != "run"
    # A profiler or coverage tracer writes its data at the interpreter's exit: keep it.
    if other_verb or sys.getprofile() is not None or sys.gettrace() is not None:
        raise SystemExit(code)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe (cdl-el | head)
            stream.flush()
    os._exit(code)


def _reader_gone(stream) -> bool:
    """Whether ``stream`` is a pipe whose reading end was closed (poll reports an error
    on its writing end)."""
    import select

    try:
        poller = select.poll()
        poller.register(stream.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poller.poll(0))
    except (AttributeError, OSError, ValueError):  # no poll, no file descriptor
        return False


def _silence_stdout() -> None:
    """Send stdout to /dev/null, and drop what is buffered for the reader that has gone, so
    that later output and the exit's flush are quiet."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    with contextlib.suppress(OSError, ValueError):
        sys.stdout.flush()  # into /dev/null now


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit code (:func:`entry` is the console script)."""
    global _STARTED
    _STARTED = time.perf_counter()
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    verb = "run"
    if argv and argv[0] in VERBS:
        verb = argv.pop(0)
    try:
        if verb == "run":
            code = run(_run_parser().parse_args(argv))
        elif verb == "sweep":
            code = sweep_command(argv)
        elif verb == "robots":
            code = robots_command(argv)
        elif verb == "configs":
            code = configs_command(argv)
        elif verb == "play":
            code = play_command(argv)
        else:  # pragma: no cover
            raise AssertionError(verb)
        # Here, not at the interpreter's exit: a reader that has gone shows now, as below.
        if sys.stdout is not None:  # (None in a windowless interpreter)
            sys.stdout.flush()
        return code
    except CdlError as exc:
        if debug:
            raise
        sys.stderr.write(f"cdl-el: error: {exc}\n")
        return exc.exit_code
    except OSError as exc:
        if isinstance(exc, BrokenPipeError) and _reader_gone(sys.stdout):
            # The reader closed our output (cdl-el robots | head): nothing is wrong, and
            # nothing is left to say. (Another broken pipe is an error, below.)
            _silence_stdout()
            return EXIT_PIPE_CLOSED
        if debug:
            raise
        sys.stderr.write(f"cdl-el: error: {exc.strerror or exc}: "
                         f"{exc.filename or ''}; check the path and its permissions\n")
        return EXIT_INPUT
    except KeyboardInterrupt:
        if debug:
            raise
        sys.stderr.write("cdl-el: interrupted\n")
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
