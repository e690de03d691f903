"""The Python API: run a scenario and look at a run, from a notebook or a script.

    >>> import cdl_el
    >>> run = cdl_el.run("paper_2dof", duration=20)          # the same job as the CLI
    >>> run.metrics["status"], run.path
    >>> H = run.models[0].predict(q, dq)                      # the learned dynamics of agent 1
    >>> figures = run.figures()                               # matplotlib Figures
    >>> again = cdl_el.run("paper_2dof", duration=20, reuse=run)   # frozen weights
    >>> same = cdl_el.load_run(run.path)

:func:`run` is what ``cdl-el run`` does (the CLI is a thin layer over it); errors raise
the exception classes of :mod:`cdl_el.errors`, and a run that diverges or does not track
returns normally with its ``status`` (``"diverged"``, ``"not_converged"``) in
``run.metrics``. Nothing here changes global state: no matplotlib backend is set, no signal
handler is installed.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cdl_el.errors import ConfigError, RunDirectoryError

if TYPE_CHECKING:
    import numpy as np
    from matplotlib.figure import Figure

    from cdl_el.learner.learned import LearnedModel
    from cdl_el.results import Evaluation
    from cdl_el.scenario import Scenario
    from cdl_el.simulation.closed_loop import SimulationResult

#: Options that choose the arm (the CLI's --urdf, --robot, ...).
ARM_OPTIONS = ("urdf", "robot", "agents", "heterogeneity", "seed", "chain", "environment")


@dataclass(frozen=True)
class RunOptions:
    """Everything a run is asked for, from the CLI or from :func:`run`.

    Attributes:
        config: A TOML file, a bundled scenario name, or None (the paper's scenario, the
            arm scenario with ``urdf``/``robot``, or the reused run's scenario).
        duration: Simulated time [s] (overrides ``simulation.duration``).
        overrides: ``(dotted key, value)`` pairs applied to the config in order.
        out: Run directory; None: ``runs/<scenario>-<timestamp>`` (CLI) or a fresh
            temporary directory (API).
        reuse: A run directory whose learned models are reused with frozen weights.
        controller: ``"adaptive"`` or ``"pd"`` (the PD-only baseline).
        urdf, robot, agents, heterogeneity, seed, chain: the arm options.
        environment: "air", "space" or "underwater" (``environment.preset``).
        figures: Write ``figures/``.
    """

    config: str | Path | None = None
    duration: float | None = None
    overrides: tuple[tuple[str, Any], ...] = ()
    out: Path | None = None
    reuse: Path | None = None
    controller: str | None = None
    urdf: Path | None = None
    robot: str | None = None
    agents: int | None = None
    heterogeneity: float | None = None
    seed: int | None = None
    chain: str | None = None
    environment: str | None = None
    figures: bool = True


@dataclass
class Run:
    """A finished run directory: its resolved config, metrics, arrays and learned models.

    Attributes:
        path: The run directory.
        config: The resolved config (``config.toml``).
        metrics: ``metrics.json`` as a dict.
        timings: For a run made in this process, the seconds its phases took
            (``prepare_s``, ``compile_s``, ``simulation_s``, ``evaluation_s``, ``figures_s``,
            ``writing_s``); empty for a loaded one.
    """

    path: Path
    config: dict[str, Any]
    metrics: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict, compare=False)
    _evaluation: Evaluation | None = field(default=None, repr=False, compare=False)

    @property
    def status(self) -> str:
        """``completed``, ``not_converged``, ``diverged`` or ``interrupted``."""
        return str(self.metrics["status"])

    @cached_property
    def trajectory(self) -> dict[str, np.ndarray]:
        """The recorded arrays of ``trajectory.npz`` (see the README for their shapes)."""
        import numpy as np

        with np.load(self.path / "trajectory.npz") as f:
            return {k: f[k] for k in f.files}

    @cached_property
    def models(self) -> list[LearnedModel]:
        """The learned model of every agent, agent 1 first (empty for a PD run)."""
        from cdl_el.learner import learned

        folder = self.path / "learned"
        files = sorted(folder.glob("agent_*.npz"), key=lambda p: int(p.stem.split("_")[1]))
        return [learned.load(p) for p in files]

    def figures(self) -> dict[str, Figure]:
        """The run's figures as matplotlib Figures, by file name (``fig3_tracking_error``,
        ...), drawn without pyplot: the global backend is not touched."""
        import numpy as np

        from cdl_el.app.plots import make_figures

        orbit = None
        if (self.path / "orbit.npz").is_file():
            with np.load(self.path / "orbit.npz") as f:
                orbit = {k: f[k] for k in f.files}
        return make_figures(self.trajectory, self.metrics, orbit)


def load_run(path: str | Path) -> Run:
    """The run in directory ``path`` (written by ``cdl-el`` or :func:`run`)."""
    from cdl_el import config as config_mod

    path = Path(path)
    if not path.is_dir():
        raise RunDirectoryError(f"run directory '{path}' does not exist")
    if not (path / "metrics.json").is_file() or not (path / "config.toml").is_file():
        raise RunDirectoryError(f"'{path}' is not a run directory (no metrics.json / "
                                "config.toml / learned/)")
    try:
        metrics = json.loads((path / "metrics.json").read_text())
    except json.JSONDecodeError as exc:
        raise RunDirectoryError(f"'{path}/metrics.json' is not valid JSON: {exc}") from None
    version = metrics.get("format_version")
    from cdl_el.results import METRICS_FORMAT_VERSION

    if not isinstance(version, int) or version > METRICS_FORMAT_VERSION:
        raise RunDirectoryError(f"'{path}' has format_version {version!r}; this cdl-el reads "
                                f"up to {METRICS_FORMAT_VERSION}: upgrade cdl-el")
    return Run(path, config_mod.read_raw(path / "config.toml"), metrics)


def run(config: str | Path | None = None, *, duration: float | None = None,
        set: Mapping[str, Any] | None = None, out: str | Path | None = None,
        reuse: Run | str | Path | None = None, controller: str | None = None,
        quiet: bool = True, figures: bool = True, **arm_options: Any) -> Run:
    """Run a scenario, as ``cdl-el run`` does, and return the written run.

    Args:
        config: A TOML file or a bundled scenario name; None: the paper's scenario, or the
            arm scenario when ``urdf``/``robot`` is given, or the reused run's scenario.
        duration: Simulated time [s].
        set: Dotted config keys to values, e.g. ``{"controller.lambda": 4}``.
        out: The run directory (must not exist); None: a fresh temporary directory.
        reuse: A :class:`Run` or run directory whose learned models are reused, frozen.
        controller: ``"pd"`` for the PD-only baseline.
        quiet: No progress bar and no summary on the console.
        figures: Write ``figures/``.
        **arm_options: ``urdf``, ``robot``, ``agents``, ``heterogeneity``, ``seed``,
            ``chain``, ``environment``: as the CLI's options of the same names.

    Raises:
        CdlError: bad input (its subclasses name the problem), before any work is done.
    """
    unknown = sorted(set_ for set_ in arm_options if set_ not in ARM_OPTIONS)
    if unknown:
        raise ConfigError("", f"unknown option(s) {', '.join(unknown)}; valid: "
                              f"{', '.join(ARM_OPTIONS)}")
    if controller not in (None, "adaptive", "pd"):
        raise ConfigError("", f"controller must be 'adaptive' or 'pd', got {controller!r}")
    options = RunOptions(
        config=config, duration=duration, overrides=tuple((set or {}).items()),
        out=Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="cdl-el-")) / "run",
        reuse=Path(reuse.path if isinstance(reuse, Run) else reuse) if reuse is not None
        else None, controller=controller, figures=figures,
        **{k: (Path(v) if k == "urdf" else v) for k, v in arm_options.items()})
    result, _ = execute(options, progress=None if quiet else console_progress())
    if not quiet:
        from cdl_el.app.cli import summary_table

        print(summary_table(result.metrics))
        print(f"run directory: {result.path}")
    return result


def console_progress() -> Callable[[float, float], None]:
    """A progress bar on stderr for :func:`execute`'s ``progress``."""
    from tqdm import tqdm

    state: dict[str, Any] = {}

    def progress(t: float, duration: float) -> None:
        bar = state.get("bar")
        if bar is None:
            bar = state["bar"] = tqdm(total=round(duration, 6), unit="s sim",
                                      bar_format="{l_bar}{bar}| {n:.1f}/{total:g} s "
                                                 "[{elapsed}<{remaining}]")
            state["last"] = 0.0
        if t - state["last"] >= duration / 200 or t >= duration - 1e-9:
            bar.update(t - state["last"])
            state["last"] = t
        if t >= duration - 1e-9:
            bar.close()

    return progress


def validated_config(options: RunOptions) -> dict[str, Any]:
    """The config of ``options`` (config, CLI options, arm, reuse) checked against the
    schema, every default filled in, before the robots are loaded and "auto" values
    designed."""
    from cdl_el import config as config_mod

    raw, base_dir = _raw_config(options)
    _apply_options(raw, options)
    return config_mod.validate(raw, base_dir=base_dir)


def prepare(options: RunOptions) -> Scenario:
    """The validated scenario of ``options`` (config, CLI options, arm, reuse), every
    default and "auto" value resolved; nothing is run or written."""
    config = validated_config(options)  # before the heavy imports: bad input fails fast
    from cdl_el.scenario import build

    return build(config)


def execute(options: RunOptions, scenario: Scenario | None = None, *,
            progress: Callable[[float, float], None] | None = None,
            should_stop: Callable[[], bool] | None = None,
            monitor: Callable[[float, Any, Any], None] | None = None
            ) -> tuple[Run, Evaluation]:
    """Prepare (unless ``scenario`` is given), simulate, evaluate and write one run.

    Args:
        options: What to run.
        scenario: ``prepare(options)``, when the caller has built it already.
        progress: Called with (simulated time, duration) at every record.
        should_stop: Polled at every record; True ends the run as "interrupted".
        monitor: Called at every record with (t, q (N, n), q_ref (n,)).

    Returns:
        The written :class:`Run` and its :class:`~cdl_el.results.Evaluation`.
    """
    # The scenario first: bad input fails before the imports below (prepare validates before
    # it imports anything heavy).
    preparing = time.perf_counter()
    scn = prepare(options) if scenario is None else scenario
    prepared = time.perf_counter() - preparing
    from cdl_el.learner import learned
    from cdl_el.results import (
        evaluate,
        evaluate_ahead,
        load_learned_models,
        predraw_record_figures,
        start_record_figures,
        write_run,
    )

    cfg = scn.config
    mode = cfg["controller"]["mode"]
    W0 = centers0 = reused_from = None
    if mode == "frozen":
        if options.reuse is None:
            raise ConfigError("controller.mode", "'frozen' needs --reuse RUN_DIR")
        models = load_learned_models(options.reuse, scn.N)
        for i, model in enumerate(models):
            learned.check_compatible(model, scn.network, scn.n, scn.robots[i].name,
                                     f"--reuse {options.reuse}/learned/agent_{i + 1}.npz")
        W0 = [m.weights for m in models]
        if scn.network.kind == "trajectory":
            centers0 = [m.centers for m in models]
        reused_from = str(Path(options.reuse).resolve())
    out = options.out if options.out is not None else default_out(cfg["scenario"]["name"])
    if out.exists():
        raise ConfigError("--out", f"'{out}' already exists; choose another directory")
    sim = cfg["simulation"]
    duration = sim["duration"]
    loop = scn.closed_loop(W0=W0, adapt=(mode == "adaptive"), centers0=centers0)
    best = mode == "adaptive" and cfg["learning"]["consolidation"] == "best"
    channel = scn.channel()
    predrawn = head_start = None

    def idle(own: SimulationResult, share: tuple[int, int], waiting: Callable[[], bool]
             ) -> None:
        """While the other processes finish their arms: what the evaluation needs of this
        process's own share, then the figures' imports and the figure of layer 1, whose
        records this process has for every agent. Each only if they are still at work:
        once they are done, the evaluation and the figure processes (which draw the
        figure of layer 1 on another core) should start instead (equal shares of a
        thousand arms end together)."""
        nonlocal predrawn, head_start
        if not waiting():
            return
        try:
            head_start = evaluate_ahead(scn, own, share, mode)
        except Exception:  # evaluated with the rest instead (where a real failure shows)
            head_start = None
        if not options.figures or not waiting():
            return
        _import_plotting()
        try:
            predrawn = predraw_record_figures(scn, own, out)
        except Exception:  # drawn with the others instead (where a real failure shows)
            predrawn = None

    try:
        res = loop.run(duration, sim["dt"], scn.record_every, scn.window,
                       sim["divergence_bound"],
                       progress=None if progress is None else (lambda t: progress(t, duration)),
                       should_stop=should_stop, monitor=monitor, timeline=scn.timeline(channel),
                       leakage_off_at=scn.window[0] if best else None,
                       noise=scn.sensor_noise(), channel=channel, processes=scn.processes(),
                       idle=idle)
        if progress is not None and res.status != "completed":
            progress(duration, duration)  # the end, for a progress bar to close
        evaluating = time.perf_counter()
        # The figures of the records alone are rendered by another process meanwhile.
        early = start_record_figures(scn, res, out, predrawn) if options.figures else None
    except BaseException:
        if predrawn is not None:  # (discarding twice is harmless)
            predrawn.discard()
        raise
    try:
        ev = evaluate(scn, res, mode, head_start)
    except BaseException:
        if early is not None:
            early.discard()
        raise
    ev.metrics["reused_from"] = reused_from
    timings = {"prepare_s": prepared, "compile_s": res.compile_time,
               "simulation_s": res.wall_time,
               "evaluation_s": time.perf_counter() - evaluating}
    write_run(out, scn, ev, figures=options.figures, timings=timings, record_figures=early)
    # Read back what was written: a Run is its directory, whether just run or loaded.
    written = load_run(out)
    written._evaluation = ev
    written.timings = timings
    return written, ev


def _import_plotting() -> None:
    import matplotlib.backends.backend_agg
    import matplotlib.figure  # noqa: F401


def default_out(scenario: str) -> Path:
    """``runs/<scenario>-<timestamp>`` (with a counter if that exists)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path("runs") / f"{scenario}-{stamp}"
    k = 1
    while out.exists():
        k += 1
        out = Path("runs") / f"{scenario}-{stamp}-{k}"
    return out


def _raw_config(options: RunOptions) -> tuple[dict[str, Any], Path]:
    """The raw config the options start from, and the folder its relative paths are in."""
    from cdl_el import config as config_mod

    if options.config is None and (options.urdf is not None or options.robot is not None):
        # An arm on its own: the generic arm scenario, named after the arm, designed from
        # its URDF (not the paper's 2-DOF config and gains).
        arm = options.robot if options.robot is not None else _urdf_robot_name(options.urdf)
        return config_mod.arm_preset(arm, options.agents), Path.cwd()
    if options.config is None and options.reuse is not None:
        # --reuse RUN alone reruns that run's scenario with its saved models.
        reused = load_run(options.reuse)
        if not (Path(options.reuse) / "learned").is_dir():
            raise RunDirectoryError(f"'{options.reuse}' is not a run directory (no "
                                    "metrics.json / learned/)")
        raw = reused.config
        # Frozen weights learn nothing: the learning window (resolved for that run's
        # duration) must not refuse a different --duration.
        raw.get("learning", {}).pop("window", None)
        return raw, Path(options.reuse)
    path = config_mod.resolve_config_path(options.config)
    return config_mod.read_raw(path), path.parent


def _urdf_robot_name(path: Path) -> str:
    """The ``<robot name>`` of a URDF file, else the file's stem (a scenario name only; the
    file's contents are checked when the robots are loaded)."""
    import xml.etree.ElementTree as ET

    try:
        name = ET.parse(path).getroot().get("name")
    except (ET.ParseError, OSError):
        name = None
    return name or Path(path).stem


def _apply_options(raw: dict[str, Any], options: RunOptions) -> None:
    """Apply the overrides and the arm options to a raw config, in place."""
    from cdl_el import config as config_mod
    from cdl_el.graph import default_edges

    if options.urdf is not None:  # before the explicit-leader check below loads it
        config_mod.require_urdf_file(options.urdf, "--urdf")
    for key, value in options.overrides:
        config_mod.apply_override(raw, key, value)
    if options.duration is not None:
        raw.setdefault("simulation", {})["duration"] = options.duration
    if options.agents is not None and options.agents < 1:
        raise ConfigError("--agents", f"must be >= 1, got {options.agents}")
    robots = raw.setdefault("robots", {})
    src_list = robots.get("urdf", robots.get("name"))
    old_n = robots.get("agents") or (len(src_list) if isinstance(src_list, list) else 1)
    if options.urdf is not None and options.robot is not None:
        raise ConfigError("--robot", "give either --urdf or --robot, not both")
    if options.heterogeneity is not None:
        robots["heterogeneity"] = options.heterogeneity
    if options.chain is not None:
        robots["chain"] = options.chain
    if options.seed is not None:
        raw.setdefault("simulation", {})["seed"] = options.seed
    if options.environment is not None:
        if options.environment not in config_mod.ENVIRONMENT_PRESETS:
            raise ConfigError("--environment", f"must be one of "
                                               f"{', '.join(config_mod.ENVIRONMENT_PRESETS)}; "
                                               f"got {options.environment!r}")
        raw.setdefault("environment", {})["preset"] = options.environment
    if options.urdf is not None or options.robot is not None:
        robots.pop("urdf", None)
        robots.pop("name", None)
        if options.urdf is not None:
            robots["urdf"] = [str(Path(options.urdf).resolve())]
        else:
            robots["name"] = [options.robot]
        robots["agents"] = options.agents if options.agents is not None else old_n
    elif options.agents is not None:
        srcs = robots.get("urdf", robots.get("name", []))
        srcs = [srcs] if isinstance(srcs, str) else srcs
        if len(srcs) not in (1, options.agents):
            raise ConfigError("--agents", f"the config lists {len(srcs)} robots; give --urdf "
                                          "or --robot to run N copies of one arm")
        robots["agents"] = options.agents
    new_n = robots.get("agents")
    if (options.urdf is not None or options.robot is not None) and "leader" in raw and raw[
            "leader"].get("A0") is not None:
        # Another arm may have another DOF: keep the config's explicit leader only if it fits
        # (checked later); else fall back to the periodic leader around the arm's ready pose.
        from cdl_el.world.robots import ROBOTS, load_urdf, parse_chain, robot_urdf_path

        path = options.urdf if options.urdf is not None else robot_urdf_path(options.robot)
        chain = robots.get("chain")
        arm = load_urdf(path, lock=robots.get("lock_pattern", config_mod.DEFAULT_LOCK_PATTERN)
                        or None, lock_values=robots.get("lock"),
                        chain=parse_chain(chain) if chain is not None else (
                            ROBOTS[options.robot].chain if options.robot is not None else None))
        if len(raw["leader"]["A0"]) != 2 * arm.dof:
            for key in ("A0", "chi0"):
                raw["leader"].pop(key, None)
            raw.pop("initial", None)
            net = raw.get("network", {})
            for key in ("lower", "upper"):
                net.pop(key, None)
    if new_n is not None and new_n != old_n:
        # A different number of agents: cycle the initial conditions and use the default
        # topology unless the config's edges still fit.
        initial = raw.get("initial", {})
        for key in ("q", "dq"):
            rows = initial.get(key)
            if isinstance(rows, list) and rows and isinstance(rows[0], list):
                initial[key] = [rows[i % len(rows)] for i in range(new_n)]
        edges = raw.get("graph", {}).get("edges")
        if edges is not None and (new_n > old_n or any(max(e[:2]) > new_n for e in edges)):
            raw["graph"]["edges"] = [list(e) for e in default_edges(new_n)]
    if options.controller is not None:
        raw.setdefault("controller", {})["mode"] = options.controller
    if options.reuse is not None:
        if options.controller == "pd":
            raise ConfigError("--reuse", "cannot be combined with --controller pd")
        raw.setdefault("controller", {})["mode"] = "frozen"


__all__ = ["Run", "RunOptions", "console_progress", "default_out", "execute", "load_run",
           "prepare", "run"]
