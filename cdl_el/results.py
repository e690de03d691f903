"""Evaluation of a finished run and the run directory that holds it.

Run directory layout (written under a temporary name, renamed when complete):

    config.toml          the fully resolved config
    metrics.json         summary figures, status, versions, seed, command line
    trajectory.npz       recorded signals (see :data:`TRAJECTORY_KEYS`)
    orbit.npz            the saved models and RNEA on the leader's orbit (t, H_hat, H_rnea)
    learned/agent_<i>.npz  the learned model of agent i (:mod:`cdl_el.learner.learned`)
    figures/*.png        the paper's figures 3-6 and the estimator errors

The true H is computed here, after the run, from the recorded states (evaluation only).
"""

from __future__ import annotations

import functools
import json
import os
import platform
import shutil
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cdl_el import config as config_mod
from cdl_el.blas import one_blas_thread
from cdl_el.errors import RunDirectoryError
from cdl_el.learner import learned
from cdl_el.learner.consolidation import consolidate
from cdl_el.learner.features import pack_z
from cdl_el.npz import write_npz
from cdl_el.scenario import Scenario
from cdl_el.simulation.closed_loop import SimulationResult, steps_and_records

METRICS_FORMAT_VERSION = 1
#: A joint is "loaded" when its torque RMS on the orbit exceeds this [N m]: the per-joint
#: accuracy that matters (a wrist that needs 1e-3 N m has a large relative error of nothing).
LOADED_JOINT_RMS = 1.0

#: Arrays in trajectory.npz: (T,) times, (T, n) leader reference, (T, N, n) per agent,
#: (T, N) estimator errors.
TRAJECTORY_KEYS = (
    "t", "q", "dq", "q_leader", "dq_leader", "ddq_leader", "tau", "e", "r", "H_true", "H_nn",
    "dqr", "ddqr", "xhat1", "chi_error", "A_error", "W_norm",
)


@dataclass
class Evaluation:
    """Derived signals and summary figures of one run."""

    trajectory: dict[str, NDArray]
    metrics: dict[str, Any]
    models: list[learned.LearnedModel]
    orbit: dict[str, NDArray]


@functools.cache
def _versions() -> tuple[tuple[str, str], ...]:
    out = {"python": platform.python_version()}
    for dist in ("cdl-el", "pin", "numpy", "scipy", "numba", "matplotlib", "yourdfpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return tuple(out.items())


def versions() -> dict[str, str]:
    """The versions of Python and of the packages a run's numbers depend on (read once per
    process: the packages' metadata takes tens of milliseconds to parse)."""
    return dict(_versions())


def relative_rms(estimate: NDArray, truth: NDArray, axis: int = 0) -> NDArray:
    """sqrt(sum (estimate - truth)^2 / sum truth^2) along ``axis``."""
    num = np.sqrt(np.sum((estimate - truth) ** 2, axis=axis))
    den = np.sqrt(np.sum(truth**2, axis=axis))
    return num / np.where(den > 0, den, np.nan)


def settling_time(t: NDArray, err: NDArray, threshold: float) -> float | None:
    """First time after which ``err`` stays below ``threshold`` (None if it never does)."""
    above = np.nonzero(~(err < threshold))[0]
    if above.size == 0:
        return float(t[0])
    if above[-1] == len(t) - 1:
        return None
    return float(t[above[-1] + 1])


def _leader_states(leader, t: NDArray) -> NDArray:
    """chi0 at the record times: exact, on the uniform grid without one expm per sample."""
    if len(t) < 2:
        return leader.state(t).reshape(len(t), leader.A0.shape[0])
    h = t[1] - t[0]
    if np.allclose(np.diff(t), h, rtol=0, atol=1e-9):
        return leader.states_on_grid(float(t[0]), float(h), len(t))
    return leader.state(t)


def _communication_report(scn: Scenario, res: SimulationResult,
                          agents: list[dict[str, Any]]) -> dict[str, Any]:
    """The network's settings, and per agent (into ``agents``) the time it last had a path
    from the leader (the leader time of the freshest information that can have reached it,
    :class:`~cdl_el.communication.Channel`) and whether its estimator converged (both errors
    below ``metrics.settling_threshold`` at the end). Agents with no path from
    the leader through the edges that were up over the final window are cut off for good
    (:meth:`~cdl_el.communication.Channel.cut_off`), named in one warning."""
    g = scn.config["graph"]
    report: dict[str, Any] = {
        "period": g["period"], "loss": g["loss"], "hold": g["hold"], "timeout": g["timeout"],
        "schedule": g["schedule"], "cut_off_agents": []}
    channel = res.extra.get("channel")
    threshold = scn.config["metrics"]["settling_threshold"]
    t_end = float(res.t[-1]) if len(res.t) else 0.0
    fresh = channel.freshest(t_end) if channel is not None else np.full(scn.N, t_end)
    report["cut_off_agents"] = channel.cut_off(t_end) if channel is not None else []
    for i, entry in enumerate(agents):
        # Connected at the end: a path now; cut off: the freshest leader time it got.
        last = fresh[i] if i + 1 in report["cut_off_agents"] else t_end
        entry["last_path_time"] = None if not np.isfinite(last) else float(last)
        if channel is not None and not g["schedule"]:
            # (a switching topology loses and regains paths every dwell by design)
            entry["leader_outages"] = channel.outages[i]
        entry["estimator_converged"] = bool(
            len(res.t) and max(res.chi_error[-1, i], res.A_error[-1, i]) < threshold)
    cut = report["cut_off_agents"]
    if cut:
        when = sorted({agents[i - 1]["last_path_time"] for i in cut},
                      key=lambda v: -1 if v is None else v)
        times = ", ".join("never" if v is None else f"t = {v:g} s" for v in when)
        report["warning"] = (
            f"agent{'s' if len(cut) > 1 else ''} {', '.join(map(str, cut))} cut off from the "
            f"leader for good (last path from the leader: {times}); "
            "from then on they can only predict it on their own")
    return report


def _environment_warnings(scn: Scenario) -> list[str]:
    """What the user asked of the world but that does nothing (one line each)."""
    env = scn.environment
    if env.joint_friction and not any(np.any(np.asarray(m.damping)) or
                                      np.any(np.asarray(m.friction)) for m in scn.plant.models):
        return ["environment.joint_friction is on, but the URDF gives every joint zero "
                "damping and friction (<dynamics damping=... friction=...>): nothing changed"]
    return []


def _robot_warnings(scn: Scenario) -> list[str]:
    """Said once per arm (URDF and joints): what urdfdom reported of a URDF that Pinocchio
    built a model from anyway; and that a URDF whose movable joints branch (a humanoid, two
    arms, unlocked fingers) is controlled whole, as one arm, with the ``--chain`` that keeps
    one branch (:meth:`~cdl_el.world.robots.Robot.branch_note`), since one arm is usually
    what was meant."""
    out, seen = [], set()
    for robot in scn.robots:
        key = (str(robot.source), tuple(robot.joint_names))
        if key in seen:
            continue
        seen.add(key)
        if robot.parser_notes:
            out.append(f"{robot.name} ({robot.source.name}): urdfdom, the URDF parser inside "
                       f"Pinocchio, reports: {'; '.join(robot.parser_notes)}; the model was "
                       "built anyway, so check those elements of the URDF")
        note = robot.branch_note()
        if note is not None:
            out.append(f"{robot.name} ({robot.source.name}) was controlled whole, as one "
                       f"arm: {note}")
    return out


def scenario_warnings(scn: Scenario) -> list[str]:
    """The warnings a scenario earns before it runs (what the world was asked to do but
    does not, an arm that is really a tree): the CLI prints them before the simulation, so
    a long run of a humanoid is not waited through to learn it; they are in metrics.json's
    ``warnings`` too, after the run's own (the communication's)."""
    return _environment_warnings(scn) + _robot_warnings(scn)


def _has_environment_term(scn: Scenario) -> bool:
    """The world adds something to the arm's air dynamics (space, water, friction)."""
    env = scn.environment
    return env.preset != "air" or env.joint_friction


#: The least work, in records times the plant's merged models, that is given to a forked
#: process (with two CPUs): a paper run gives it 15153 x 1, a run of 1000 arms for 20 s
#: 977 x 32; a short run's is done before a process would have started.
TRUE_H_SPLIT_WORK = 4096


def _epochs(scn: Scenario, res: SimulationResult) -> list[tuple[float, NDArray]]:
    """(start time, indices of its records) of each stretch of the timeline between the
    events that change the world, the first always (possibly without records)."""
    starts = [0.0, *scn.event_times()]
    out = []
    for k, t0 in enumerate(starts):
        t1 = starts[k + 1] if k + 1 < len(starts) else np.inf
        rows = np.flatnonzero((res.t >= t0 - 1e-9) & (res.t < t1 - 1e-9))
        if k == 0 or len(rows):
            out.append((t0, rows))
    return out


def _true_H_rows(scn: Scenario, res: SimulationResult,
                 epochs: list[tuple[float, NDArray]]) -> list[NDArray]:
    """H_true of the records ``rows`` of each epoch, with the plant as it was then (the
    world is left as at the last epoch's start)."""
    out = []
    for t0, rows in epochs:
        scn.world_at(t0)
        out.append(scn.plant.true_H(res.q[rows], res.dq[rows], res.dqr[rows],
                                    res.ddqr[rows]))
    return out


def _true_H_over_timeline(scn: Scenario, res: SimulationResult) -> NDArray:
    """H_true (T, N, n) of every record with the plant as it was at that record: the
    timeline is replayed epoch by epoch (the plant is left as at the last record).

    With two CPUs, a forked process computes the second half of each epoch's records
    meanwhile (when that is at least :data:`TRUE_H_SPLIT_WORK`), from a chunk boundary of
    :meth:`~cdl_el.world.plant.Plant.true_H` on: the same numbers bit for bit. Every sample
    is computed on its own there (Pinocchio per sample, the Coriolis product one
    matrix-vector product per sample), and a cut at a whole chunk also gives every chunk
    the same memory alignment as in one call over all records, for a BLAS whose results
    would depend on it."""
    from cdl_el.simulation.shares import available_processes
    from cdl_el.world.plant import TRUE_H_CHUNK

    epochs = _epochs(scn, res)
    H = np.empty_like(res.q)
    # Halves to the nearest chunk boundary (the caller has the rest of the evaluation too);
    # an epoch of less than half a chunk stays whole.
    cuts = [round(len(rows) / 2 / TRUE_H_CHUNK) * TRUE_H_CHUNK or len(rows)
            for _, rows in epochs]
    later = [(t0, rows[cut:]) for (t0, rows), cut in zip(epochs, cuts, strict=True)
             if cut < len(rows)]
    helper = None
    try:
        if (available_processes() >= 2 and sum(len(rows) for _, rows in later)
                * len(scn.plant.groups) >= TRUE_H_SPLIT_WORK):
            helper = _TrueHHelper.start(scn, res, later)
        here = epochs if helper is None else [
            (t0, rows[:cut]) for (t0, rows), cut in zip(epochs, cuts, strict=True)]
        for (_, rows), part in zip(here, _true_H_rows(scn, res, here), strict=True):
            H[rows] = part
        if helper is not None:
            parts = helper.result()
            if parts is None:  # the process failed or could not write: computed here
                parts = _true_H_rows(scn, res, later)
            for (_, rows), part in zip(later, parts, strict=True):
                H[rows] = part
    finally:
        if helper is not None:
            helper.discard()
        scn.world_at(float(res.t[-1]) if len(res.t) else 0.0)
    return H


@dataclass(eq=False)  # hashed by identity: kept in _RENDERING
class _ForkedWork:
    """A process this one forked (:func:`cdl_el.app.plots.in_child`) and the folder it
    writes into, registered from its making on: a hard exit (:func:`discard_rendering`)
    kills the process and removes the folder."""

    pid: int  # 0 until the process is started, and once it is reaped
    folder: Path

    def __post_init__(self) -> None:
        _RENDERING.add(self)

    def discard(self) -> None:
        """Kill and reap the process unless it was reaped already, and remove its folder;
        forgotten last, so that a hard exit meanwhile still finds it (twice is harmless)."""
        if self.pid > 0:
            from cdl_el.app.plots import kill

            kill(self.pid)
            self.pid = 0
        shutil.rmtree(self.folder, ignore_errors=True)
        _RENDERING.discard(self)


@dataclass(eq=False)
class _TrueHHelper(_ForkedWork):
    """A forked process computing :func:`_true_H_rows` of some epochs into a folder of its
    own."""

    @classmethod
    def start(cls, scn: Scenario, res: SimulationResult,
              epochs: list[tuple[float, NDArray]]) -> _TrueHHelper | None:
        """The process started, or None if it cannot be (no folder, no fork)."""
        import tempfile

        from cdl_el.app.plots import in_child

        try:
            folder = Path(tempfile.mkdtemp(prefix="cdl-el-true-H-"))
        except OSError:
            return None
        helper = cls(0, folder)
        caller = os.getpid()

        def work() -> None:
            parts = _true_H_rows(scn, res, epochs)
            if os.getppid() != caller:  # the caller was killed: nobody will read it
                shutil.rmtree(folder, ignore_errors=True)
                return
            write_npz(folder / "part.tmp", {f"epoch{k}": p for k, p in enumerate(parts)})
            (folder / "part.tmp").rename(folder / "part.npz")  # complete, or absent

        try:
            in_child(work, started=lambda pid: setattr(helper, "pid", pid))
        except OSError:  # no process (fork: EAGAIN, ENOMEM)
            helper.discard()
            return None
        except BaseException:  # (a Ctrl-C as the signals are given back after the fork)
            helper.discard()
            raise
        return helper

    def result(self) -> list[NDArray] | None:
        """Wait for the process: its H per epoch, or None if it failed."""
        from cdl_el.app.plots import reap

        if self.pid <= 0:  # (reaped already: waitpid(0) would reap any child)
            return None
        try:
            status = reap(self.pid)
        except ChildProcessError:  # reaped by someone else (SIGCHLD ignored by a host)
            status = -1
        self.pid = 0
        path = self.folder / "part.npz"
        if status != 0 or not path.is_file():
            return None
        with np.load(path) as f:
            return [f[f"epoch{k}"] for k in range(len(f.files))]


def figure_context(scn: Scenario) -> tuple[float, list[dict[str, Any]]]:
    """The transient [s] that judging skips, the figures shade and the summary's "after
    the transient" figures leave out: ``metrics.transient`` for a run whose last record
    comes after it (a completed one is judged); otherwise (not judged: a smoke test, a first
    look) the first third of the run. And the events with the time each took effect."""
    cfg, sim = scn.config, scn.config["simulation"]
    judging_skips = cfg["metrics"]["transient"]
    # The last record, not the duration: the verdict needs a record after the transient,
    # and a duration need not be a whole number of record periods.
    _, records = steps_and_records(sim["duration"], sim["dt"], scn.record_every)
    last_record = (records - 1) * scn.record_every * sim["dt"]
    # One transient for the verdict and the numbers beside it: a 60 s run judged after
    # 50 s once reported its worst error after 20 s, above the tolerance, as "completed".
    transient = (judging_skips if last_record > judging_skips + 1e-9
                 else sim["duration"] / 3.0)
    return transient, [{**e, "t_applied": t}
                       for e, t in zip(scn.events, scn.event_times(), strict=True)]


@dataclass(eq=False)
class RecordFigures(_ForkedWork):
    """Figures drawn from the records alone, being rendered by a forked process into
    ``folder`` (:func:`start_record_figures`).

    Each figure is claimed before it is drawn, by whoever creates its claim file first: the
    process takes them in order, and the caller, once done with its own work, takes the
    last unclaimed ones (:meth:`claim_last`), so that neither waits long on the other."""

    #: The figures this process claimed (in the rendering process: those it claimed).
    claimed: list[str] = field(default_factory=list)
    #: Those of them drawn into ``folder`` before the process started (while the other
    #: processes finished their arms), with the number of records they were drawn from:
    #: collected with the process's own.
    predrawn: dict[str, int] = field(default_factory=dict)

    def claim(self, name: str) -> bool:
        """Whether this caller now owns figure ``name`` (nobody had claimed it)."""
        try:
            os.close(os.open(self.folder / f"{name}.claim", os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            return False
        self.claimed.append(name)
        return True

    def claim_last(self) -> str | None:
        """The last of the figures nobody has claimed yet, now this caller's; None if the
        process has claimed them all."""
        from cdl_el.app.plots import RECORD_FIGURES

        for name in reversed(RECORD_FIGURES):
            if self.claim(name):
                return name
        return None

    def collect(self, into: Path) -> list[str]:
        """Wait for the process and move its figures into ``into``; returns the names it
        did not write (all of its own if it failed) and this caller did not claim (and
        draw), for the caller to draw."""
        from cdl_el.app.plots import RECORD_FIGURES, reap

        status = reap(self.pid)
        self.pid = 0  # reaped: the pid may be another process's from now on
        missing = []
        for name in RECORD_FIGURES:
            png = self.folder / f"{name}.png"
            if name in self.predrawn:
                if png.is_file():
                    png.replace(into / png.name)
                else:
                    missing.append(name)
                continue
            if name in self.claimed:
                continue
            if status == 0 and png.is_file():
                png.replace(into / png.name)
            else:
                missing.append(name)
        self.discard()
        return missing

    def unclaim(self, name: str) -> None:
        """Give up figure ``name`` (drawn in advance from records the run's end changed):
        whoever claims it next (the process, or the caller from the last) draws it."""
        (self.folder / f"{name}.png").unlink(missing_ok=True)
        (self.folder / f"{name}.claim").unlink(missing_ok=True)
        self.claimed.remove(name)
        del self.predrawn[name]


#: The record figures being rendered by this process's children, and the true H being
#: computed by one: a hard exit (a second Ctrl-C, :func:`discard_rendering`) must not leave
#: their processes or folders behind.
_RENDERING: set[_ForkedWork] = set()


def discard_rendering() -> None:
    """Stop every figure process (and true H process) this process started and remove
    their folders (before a hard exit, which skips ``finally`` blocks)."""
    # Looked up, not imported: this runs in a signal handler, possibly while the plots
    # module is half imported (it has started no process then).
    stop_children = getattr(sys.modules.get("cdl_el.app.plots"), "stop_children", None)
    if stop_children is not None:
        stop_children()
    for pending in list(_RENDERING):
        pending.discard()


def _renders_record_figures_apart(res: SimulationResult) -> bool:
    """Whether the record figures of a run with these records are rendered apart (by a
    forked process, while the run is evaluated): with two CPUs and two records."""
    from cdl_el.simulation.shares import available_processes

    return available_processes() >= 2 and len(res.t) >= 2


def _stage_record_figures(out: Path) -> RecordFigures:
    """The record figures of run ``out``, registered (a hard exit from here on removes
    their folder), with a fresh, empty folder; an OSError if it cannot be made, with
    nothing left behind."""
    pending = RecordFigures(0, partial_path(out).with_name(partial_path(out).name
                                                           + ".figures"))
    try:
        shutil.rmtree(pending.folder, ignore_errors=True)
        pending.folder.mkdir(parents=True)
    except BaseException:
        pending.discard()
        raise
    return pending


def _draw_record_figure(scn: Scenario, records: dict[str, NDArray], name: str,
                        folder: Path) -> None:
    from cdl_el.app.plots import make_figures, save_png

    transient, events = figure_context(scn)
    figure = make_figures(records, {"summary": {"transient": transient}, "events": events},
                          only=(name,))[name]
    save_png(figure, folder / f"{name}.png")


#: The record figure drawn from layer 1 alone, which every process integrates for the
#: whole network: drawn in advance by a process that has finished its arms
#: (:func:`predraw_record_figures`).
LAYER_1_FIGURE = "estimator_errors"


def predraw_record_figures(scn: Scenario, own: SimulationResult, out: Path
                           ) -> RecordFigures | None:
    """While the other processes finish their arms, draw the record figure of layer 1
    (:data:`LAYER_1_FIGURE`) from this process's own result ``own`` (its layer 1 is the
    whole network's) into the record figures' folder, claimed; :func:`start_record_figures`
    takes it over (and gives it up if the run's end changed those records). None when the
    record figures will not be rendered apart (one CPU, fewer than two records) or the
    folder cannot be made."""
    if not _renders_record_figures_apart(own):
        return None
    try:
        pending = _stage_record_figures(out)
    except OSError:
        return None
    try:
        if pending.claim(LAYER_1_FIGURE):
            # (q for the network's size only: the other processes' arms are not in it.)
            _draw_record_figure(scn, {"t": own.t, "q": own.q, "chi_error": own.chi_error,
                                      "A_error": own.A_error}, LAYER_1_FIGURE,
                                pending.folder)
            pending.predrawn[LAYER_1_FIGURE] = len(own.t)
    except BaseException:
        pending.discard()
        raise
    return pending


@one_blas_thread
def start_record_figures(scn: Scenario, res: SimulationResult, out: Path,
                         pending: RecordFigures | None = None) -> RecordFigures | None:
    """Start rendering the figures drawn from the records alone (tracking, joints, weights,
    estimator: :data:`cdl_el.app.plots.RECORD_FIGURES`) in a forked process, while this one
    evaluates the run; :func:`write_run` collects them. ``pending``: those drawn in advance
    (:func:`predraw_record_figures`), kept where the run's records are those they were
    drawn from. None (the figures are then drawn with the others) on one CPU or for a run
    without two records."""
    if not _renders_record_figures_apart(res):
        if pending is not None:
            pending.discard()
        return None
    try:
        q_leader = scn.leader.reference(_leader_states(scn.leader, res.t))[0]
        records = {"t": res.t, "q": res.q, "q_leader": q_leader, "W_norm": res.W_norm,
                   "chi_error": res.chi_error, "A_error": res.A_error}
        from cdl_el.app.plots import RECORD_FIGURES, in_child

        if pending is None:
            pending = _stage_record_figures(out)
        for name, drawn_from in list(pending.predrawn.items()):
            # The run's layer 1 is the caller's own (shares.py), cut to the records every
            # process has: the figure stands unless a stop or a divergence cut them.
            if drawn_from != len(res.t):
                pending.unclaim(name)

        def draw() -> None:
            for name in RECORD_FIGURES:
                if pending.claim(name):
                    _draw_record_figure(scn, records, name, pending.folder)

        in_child(draw, started=lambda pid: setattr(pending, "pid", pid))
    except OSError:  # no folder, or no process (fork: EAGAIN, ENOMEM): drawn later instead
        if pending is not None:
            pending.discard()
        return None
    except BaseException:
        if pending is not None:
            pending.discard()
        raise
    return pending


def _window_mask(res: SimulationResult) -> NDArray:
    """The records inside the learning window [t_a, t_b]."""
    return (res.t >= res.window[0] - 1e-9) & (res.t <= res.window[1] + 1e-9)


def _weights_to_save(res: SimulationResult, mode: str) -> NDArray | None:
    """(N, P, n): the weights a run's models are made of, or None if it has none to save."""
    return {"adaptive": res.W_bar, "frozen": res.W_final, "pd": None}[mode]


def _saved_model(scn: Scenario, res: SimulationResult, mode: str, win: NDArray,
                 i: int) -> learned.LearnedModel | None:
    """Agent ``i``'s learned model as saved: its consolidated weights over the window
    (adaptive), the weights it ran with (frozen), or None (PD learns nothing; an adaptive
    run stopped before its learning window has no average)."""
    W_used = _weights_to_save(res, mode)
    if W_used is None:
        return None
    centers = res.extra.get("centers")
    method = scn.config["learning"]["consolidation"] if mode == "adaptive" else "frozen"
    robot = scn.robots[i]
    # A copy: the saved model must not alias the result's arrays (a split run's parts are
    # assembled into them, shares.py).
    model = learned.from_network(
        scn.network, W_used[i].copy(), centers[i] if centers is not None else None,
        robot=robot.name, urdf=str(robot.source), agent=i + 1,
        window=res.window if mode == "adaptive" else (0.0, 0.0))
    if mode == "adaptive":
        # The learner's own signals over the window (consolidation.py).
        model.weights = consolidate(method, model.weights, pack_z(
            res.q[win, i], res.dq[win, i]), res.tau[win, i], model.centers, model.eta)
    model.meta["consolidation"] = method
    return model


def _orbit_truth(scn: Scenario, res: SimulationResult, chi: NDArray, win: NDArray
                 ) -> dict[str, NDArray]:
    """The leader's orbit over the learning window (all records if it has none) and the
    plant's inverse dynamics there, as it was at the window's end: ``t``, ``q``, ``dq``,
    ``H_rnea`` (T, N, n) and, in a world with a term of its own, ``H_air`` (the same arms
    in air). The plant is left as at the last record."""
    leader, plant = scn.leader, scn.plant
    t_orbit = res.t[win] if win.any() else res.t
    chi_o = chi[win] if win.any() else chi
    qo, dqo, ddqo = leader.reference(chi_o)
    # The saved model against the plant as it was at the end of its learning window.
    scn.world_at(float(t_orbit[-1]) if len(t_orbit) else 0.0)
    try:
        truth = {"t": t_orbit, "q": qo, "dq": dqo,
                 "H_rnea": plant.inverse_dynamics_all(qo, dqo, ddqo)}
        if _has_environment_term(scn):
            # The same arms in air: what the learner would have learned had it modelled
            # the arm and not its world.
            truth["H_air"] = np.stack([plant.inverse_dynamics(i, qo, dqo, ddqo,
                                                              environment=False)
                                       for i in range(scn.N)], 1)
    finally:
        scn.world_at(float(res.t[-1]) if len(res.t) else 0.0)
    return truth


@dataclass(eq=False)
class HeadStart:
    """The parts of :func:`evaluate` that one process's own result already fixes, computed
    while the other processes finish their arms (:func:`evaluate_ahead`): the leader's
    states at the records, the orbit and the plant's inverse dynamics there, and the saved
    models of the process's own agents with their predictions on the orbit. The same
    numbers, bit for bit, as :func:`evaluate` computes from the whole run, which takes them
    from here when the run has the same records and learning window."""

    mode: str
    t: NDArray
    window: tuple[float, float]
    chi: NDArray
    #: The orbit's truth (:func:`_orbit_truth`); empty when the run saves no model.
    truth: dict[str, NDArray]
    #: Per own agent (0-based): its saved model and that model's H on the orbit.
    models: dict[int, learned.LearnedModel]
    H_hat: dict[int, NDArray]

    def fits(self, res: SimulationResult, mode: str) -> bool:
        """Whether this was computed for the records the run ``res`` ended with (a stop or
        a divergence in another process cuts them), its learning window and ``mode``."""
        return (mode == self.mode and tuple(res.window) == self.window
                and len(res.t) == len(self.t) and np.array_equal(res.t, self.t))


@one_blas_thread
def evaluate_ahead(scn: Scenario, own: SimulationResult, share: tuple[int, int],
                   mode: str) -> HeadStart:
    """:class:`HeadStart` from the result ``own`` of the process that integrated agents
    ``share`` = (lo, hi) (its records of layer 1 and the times are the whole network's,
    the arms and weights of lo..hi-1 its own), for :func:`evaluate` of the whole run."""
    versions()  # read once per process: not on the way once the last share is in
    win = _window_mask(own)
    chi = _leader_states(scn.leader, own.t)
    models, H_hat = {}, {}
    if _weights_to_save(own, mode) is None:  # nothing learned to set against the orbit
        return HeadStart(mode, own.t.copy(), tuple(own.window), chi, {}, models, H_hat)
    truth = _orbit_truth(scn, own, chi, win)
    for i in range(*share):
        model = _saved_model(scn, own, mode, win, i)
        if model is not None:
            models[i] = model
    H_hat = dict(zip(models, learned.predict_all(list(models.values()), truth["q"],
                                                 truth["dq"]), strict=True))
    return HeadStart(mode, own.t.copy(), tuple(own.window), chi, truth, models, H_hat)


@one_blas_thread
def evaluate(scn: Scenario, res: SimulationResult, mode: str,
             head_start: HeadStart | None = None) -> Evaluation:
    """True H, tracking and learning figures for a finished (or partial) run (with one BLAS
    thread: :data:`cdl_el.blas.one_blas_thread`). ``head_start``: what
    :func:`evaluate_ahead` computed of it already, used where it :meth:`~HeadStart.fits`
    the run."""
    cfg = scn.config
    leader, plant = scn.leader, scn.plant
    ahead = head_start if head_start is not None and head_start.fits(res, mode) else None
    chi = ahead.chi if ahead is not None else _leader_states(leader, res.t)
    q_ref, dq_ref, ddq_ref = leader.reference(chi)
    H_true = _true_H_over_timeline(scn, res)
    traj = {
        "t": res.t, "q": res.q, "dq": res.dq, "q_leader": q_ref, "dq_leader": dq_ref,
        "ddq_leader": ddq_ref, "tau": res.tau, "e": res.e, "r": res.r, "H_true": H_true,
        "H_nn": res.H_nn, "dqr": res.dqr, "ddqr": res.ddqr, "xhat1": res.xhat1,
        "chi_error": res.chi_error, "A_error": res.A_error, "W_norm": res.W_norm,
    }
    track = np.linalg.norm(res.q - q_ref[:, None, :], axis=2) if len(res.t) else np.zeros((0,))
    mcfg = cfg["metrics"]
    transient, events = figure_context(scn)
    after = res.t >= transient - 1e-9
    period = leader.slowest_period
    tail_len = 2 * period if np.isfinite(period) else cfg["simulation"]["duration"] / 3.0
    tail = res.t >= (res.t[-1] - tail_len - 1e-9) if len(res.t) else after
    win = _window_mask(res)

    # PD has nothing learned; a frozen (reused) run re-saves the weights it ran with.
    method = cfg["learning"]["consolidation"] if mode == "adaptive" else "frozen"
    models: list[learned.LearnedModel] = []
    if _weights_to_save(res, mode) is not None:
        for i in range(scn.N):
            model = ahead.models.get(i) if ahead is not None else None
            models.append(model if model is not None else _saved_model(scn, res, mode, win, i))

    # The learned model on the leader's orbit, against Pinocchio's RNEA there.
    orbit: dict[str, NDArray] = {}
    if models:
        truth = ahead.truth if ahead is not None and ahead.truth else _orbit_truth(
            scn, res, chi, win)
        ahead_H = ahead.H_hat if ahead is not None else {}
        rest = [i for i in range(len(models)) if i not in ahead_H]
        # One evaluation of the features for all agents of a lattice (learned.predict_all).
        H_rest = dict(zip(rest, learned.predict_all([models[i] for i in rest], truth["q"],
                                                    truth["dq"]), strict=True))
        H_hat = np.stack([ahead_H[i] if i in ahead_H else H_rest[i]
                          for i in range(len(models))], 1)
        orbit = {"t": truth["t"], "H_rnea": truth["H_rnea"], "H_hat": H_hat}
        if "H_air" in truth:
            orbit["H_air"] = truth["H_air"]

    agents = []
    for i in range(scn.N):
        entry: dict[str, Any] = {"agent": i + 1, "robot": scn.robots[i].name,
                                 "locked_joints": dict(scn.robots[i].locked)}
        active = int(res.extra["active"][i]) if "active" in res.extra else None
        entry["active_neurons"] = active
        # Per agent: P centres of 2n coordinates and P weights per joint, float64.
        entry["network_memory_bytes"] = None if active is None else active * 3 * scn.n * 8
        entry["estimator_settling_time"] = settling_time(
            res.t, np.maximum(res.chi_error[:, i], res.A_error[:, i]),
            mcfg["settling_threshold"]) if len(res.t) else None
        entry["tracking_error_max_after_transient"] = (
            float(track[after, i].max()) if after.any() else None)
        entry["tracking_error_rms_last_two_periods"] = (
            float(np.sqrt(np.mean(track[tail, i] ** 2))) if tail.any() else None)
        if win.any():
            online, truth = res.H_nn[win, i], H_true[win, i]
            entry["online_H_relative_rms"] = relative_rms(online, truth).tolist()
            entry["online_H_vector_relative_rms"] = float(
                np.sqrt(np.sum((online - truth) ** 2) / np.sum(truth**2)))
        if orbit:
            Hh, Ht = orbit["H_hat"][:, i], orbit["H_rnea"][:, i]
            entry["learned_H_relative_rms"] = relative_rms(Hh, Ht).tolist()
            entry["learned_H_abs_rms"] = np.sqrt(np.mean((Hh - Ht) ** 2, axis=0)).tolist()
            entry["learned_H_vector_relative_rms"] = float(
                np.sqrt(np.sum((Hh - Ht) ** 2) / np.sum(Ht**2)))
            entry["torque_rms"] = np.sqrt(np.mean(Ht**2, axis=0)).tolist()
            loaded = [r for r, rms in zip(entry["learned_H_relative_rms"], entry["torque_rms"],
                                          strict=True) if rms > LOADED_JOINT_RMS]
            entry["learned_H_worst_loaded_joint"] = max(loaded) if loaded else None
            if "H_air" in orbit:
                Ha = orbit["H_air"][:, i]
                entry["learned_H_vs_air_vector_relative_rms"] = float(
                    np.sqrt(np.sum((Hh - Ha) ** 2) / np.sum(Ha**2)))
                entry["learned_H_vs_air_relative_rms"] = relative_rms(Hh, Ha).tolist()
        if plant.torque_limit is not None and len(res.t):
            # Fraction of the records at which the command exceeded the actuator's limit
            # (the plant received the clipped torque).
            entry["torque_saturation_fraction"] = np.mean(
                np.abs(res.tau[:, i]) > plant.torque_limit[i], axis=0).tolist()
        agents.append(entry)

    communication = _communication_report(scn, res, agents)

    def worst(key: str) -> float | None:
        vals = [a[key] for a in agents if a.get(key) is not None]
        return max(vals) if vals else None

    settle = [a["estimator_settling_time"] for a in agents]
    status, message = res.status, res.message
    # A verdict needs the transient to be over: a run shorter than metrics.transient (a
    # smoke test, a first look) is not judged.
    judged = len(res.t) > 0 and res.t[-1] > mcfg["transient"] + 1e-9
    if status == "completed" and judged:  # then ``after`` starts at metrics.transient
        status, message = verdict(scn, res, track, after, agents, mode)
    metrics = {
        "format_version": METRICS_FORMAT_VERSION,
        "status": status,
        "message": message,
        "scenario": cfg["scenario"]["name"],
        "mode": mode,
        "agents": agents,
        "summary": {
            "tolerance": mcfg["tolerance"],
            "judged": bool(judged),
            "estimator_settling_time_max": (None if any(s is None for s in settle)
                                            else max(settle)),
            "tracking_error_max_after_transient": worst("tracking_error_max_after_transient"),
            "tracking_error_rms_last_two_periods_max":
                worst("tracking_error_rms_last_two_periods"),
            "learned_H_relative_rms_max": (
                max(max(a["learned_H_relative_rms"]) for a in agents) if orbit else None),
            "transient": transient,
            "tail_duration": tail_len,
            "learned_H_vs_air_vector_relative_rms_min": (
                min(a["learned_H_vs_air_vector_relative_rms"] for a in agents)
                if "H_air" in orbit else None),
            "torque_saturation_fraction_max": (
                max(max(a["torque_saturation_fraction"]) for a in agents)
                if agents and "torque_saturation_fraction" in agents[0] else None),
        },
        "events": events,
        "communication": communication,
        "warnings": ([communication["warning"]] if communication.get("warning") else [])
                    + scenario_warnings(scn),
        "environment": {**scn.environment.describe(),
                        "torque_limit": cfg["controller"]["torque_limit"]},
        "consolidation": method,
        "window": list(res.window),
        "window_samples": res.window_samples,
        "reference_velocity": cfg["controller"]["reference_velocity"],
        "simulated_time": float(res.t[-1]) if len(res.t) else 0.0,
        "steps": res.steps,
        "wall_time_s": res.wall_time,
        # Kernel compilation (or loading it from numba's cache) is timed apart: us_per_step
        # is the simulation alone.
        "compile_time_s": res.compile_time,
        "processes": res.extra.get("processes", 1),
        "us_per_step": 1e6 * res.wall_time / max(res.steps, 1),
        "seed": cfg["simulation"]["seed"],
        "versions": versions(),
        "command": sys.argv,
    }
    return Evaluation(traj, metrics, models, orbit)


def verdict(scn: Scenario, res: SimulationResult, track: NDArray, after: NDArray,
            agents: list[dict[str, Any]], mode: str = "adaptive") -> tuple[str, str]:
    """``("completed", "")``, or ``("not_converged", why)`` when the worst tracking error
    after ``metrics.transient`` exceeds ``metrics.tolerance``.

    The message names the worst agent and joint, and the likely cause, from what the run
    recorded: an estimator that never settled, a network that ran out of neurons (the arm
    left the orbit), an error back within the tolerance at the end after leaving it again
    once it had been within (bursts), or without (too short), or a steady error (feedback
    too weak to hold the arm until the network has learned).
    """
    cfg = scn.config
    tol = cfg["metrics"]["tolerance"]
    worst = track[after].max(axis=0)
    i = int(np.argmax(worst))
    if worst[i] <= tol:
        return "completed", ""
    k = int(np.nonzero(after)[0][np.argmax(track[after, i])])
    e = res.q[k, i] - scn.leader.reference(_leader_states(scn.leader, res.t[k:k + 1]))[0][0]
    j = int(np.argmax(np.abs(e)))
    joint = scn.robots[i].joint_names[j]
    entry = agents[i]
    net = scn.network
    end_error = float(track[-1, i])
    K = scn.gains.K[j]
    weak = (f"the feedback is too weak to hold the arm while the network learns; raise "
            f"controller.K on joint {j + 1} (now {K:.3g}) or controller.Gamma")
    full = net.kind == "trajectory" and entry.get("active_neurons") == net.max_neurons
    if mode == "pd":
        cause = ("the PD-only baseline learns nothing, and K r alone does not hold the arm "
                 "on the orbit (the gap the learned model closes)")
    elif entry["estimator_settling_time"] is None:
        cause = ("its estimator never settled on the leader (check graph.edges and "
                 "estimator.beta1/beta2)")
    elif end_error <= tol and (burst := _burst(res.t, track[:, i], tol,
                                               entry["estimator_settling_time"],
                                               scn.leader.slowest_period,
                                               int(np.argmax(after)))):
        # Within the tolerance, then far out of it again: not a transient slow to end.
        within, when, peak = burst
        cause = (f"the error was back to {end_error:.3g} rad at the end, but after being "
                 f"within the tolerance at t = {within:g} s it rose again to {peak:.3g} rad "
                 f"at t = {when:g} s: a burst, not a slow transient; ")
        # Not a full network's doing on the case that showed it: iCubGenova03's chain burst
        # as much with 3000 neurons (none full) as with 1000 (all full).
        cause += (f"try a larger controller.K on joint {j + 1} (now {K:.3g})"
                  + (f"; its network is full ({net.max_neurons} neurons)" if full else ""))
    elif end_error <= tol:
        cause = (f"the error was back to {end_error:.3g} rad at the end: a slow transient; "
                 "run longer or raise metrics.transient")
    elif worst[i] > 1.0:
        cause = f"the arm collapsed (an error of {worst[i]:.3g} rad): {weak}"
    elif full:
        cause = (f"its network is full ({net.max_neurons} neurons): the arm left the orbit "
                 "during the transient; raise network.max_neurons or soften the start")
    else:
        cause = f"a steady error ({end_error:.3g} rad at the end): {weak}"
    return "not_converged", (
        f"not converged: agent {i + 1}'s tracking error reached {worst[i]:.3g} rad after "
        f"t = {res.t[np.argmax(after)]:g} s (tolerance metrics.tolerance = {tol:g}), worst "
        f"on joint {j + 1} '{joint}'; likely cause: {cause}")


def _burst(t: NDArray, error: NDArray, tol: float, since: float, hold: float,
           judged_from: int) -> tuple[float, float, float] | None:
    """(when ``error`` came within ``tol`` to stay there for ``hold`` seconds [s], when it
    peaked after that among the judged records, from index ``judged_from`` [s], that peak
    [rad]) if that peak exceeds twice the tolerance, else None: one agent's error over all
    its records.

    Tracking counts from ``since`` on (when the agent's estimator settled: before, the arm
    may cross the orbit on its way to it), also inside the transient, and only where the
    error stayed within the tolerance for ``hold`` (the leader's slowest period; 0 for a
    leader without one): an error passing through the tolerance (an underdamped approach,
    whose norm dips to zero) has not tracked. An arm that tracked from 15 s to 40 s and then
    rose to 3.5 tolerances at 50 s, where judging starts, burst (robosuite's Sawyer); judged
    alone, that error only shrank, which reads as a slow transient. A transient still dying
    out oscillates about the tolerance (the error's norm varies over the orbit's period),
    but does not climb far above it."""
    inside = (error <= tol) & (t >= since - 1e-9)
    # Stretches of consecutive records within the tolerance: [start, end) index pairs.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
    hold = hold if np.isfinite(hold) else 0.0
    stretches = [(a, b) for a, b in zip(edges[::2], edges[1::2], strict=True)
                 if t[b - 1] - t[a] >= hold - 1e-9]
    if not stretches:
        return None
    first = int(stretches[0][0])
    start = max(first, judged_from)
    k = start + int(np.argmax(error[start:]))
    return (float(t[first]), float(t[k]), float(error[k])) if error[k] > 2 * tol else None


def partial_path(out: Path) -> Path:
    """Where :func:`write_run` builds ``out`` before renaming it (one per process)."""
    out = Path(out)
    # Host and process: unique even when workers of several machines share the folder.
    return out.with_name(out.name + f".partial-{platform.node() or 'host'}-{os.getpid()}")


def write_run(out: Path, scn: Scenario, ev: Evaluation, figures: bool = True,
              timings: dict[str, float] | None = None,
              record_figures: RecordFigures | None = None) -> Path:
    """Write the run directory atomically: build ``<out>.partial``, then rename to ``out``.
    ``timings`` receives ``figures_s`` and ``writing_s`` (the rest) [s]; ``record_figures``:
    those already being rendered (:func:`start_record_figures`), collected here."""
    started = time.perf_counter()
    spent_on_figures = 0.0
    out = Path(out)
    if out.exists():
        raise RunDirectoryError(f"output directory '{out}' already exists; choose another --out")
    tmp = partial_path(out)
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        (tmp / "learned").mkdir(parents=True)
        (tmp / "config.toml").write_text(config_mod.to_toml(scn.config))
        (tmp / "metrics.json").write_text(json.dumps(_jsonable(ev.metrics), indent=2) + "\n")
        # Stored, not deflated: float64 records shrink by 15 % only, for twenty times the
        # writing time (0.7 s of a paper run's 30 MB trajectory).
        write_npz(tmp / "trajectory.npz", ev.trajectory)
        if ev.orbit:
            write_npz(tmp / "orbit.npz", ev.orbit)
        for model in ev.models:
            model.save(tmp / "learned" / f"agent_{model.agent}.npz")
        _write_robots(tmp / "robots", scn)
        if figures and len(ev.trajectory["t"]) > 1:
            from cdl_el.app.plots import EVALUATION_FIGURES, write_figures

            drawing = time.perf_counter()
            if record_figures is None:
                write_figures(tmp / "figures", ev)
            else:
                write_figures(tmp / "figures", ev, only=EVALUATION_FIGURES)
                # Then the record figures that process has not started yet, from the last.
                while (name := record_figures.claim_last()) is not None:
                    write_figures(tmp / "figures", ev, processes=1, only=(name,))
                missing = record_figures.collect(tmp / "figures")
                record_figures = None
                if missing:  # its process failed: draw them here
                    write_figures(tmp / "figures", ev, only=tuple(missing))
            spent_on_figures = time.perf_counter() - drawing
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if record_figures is not None:
            record_figures.discard()
    if timings is not None:
        timings["figures_s"] = spent_on_figures
        timings["writing_s"] = time.perf_counter() - started - spent_on_figures
    return out


def _write_robots(folder: Path, scn: Scenario) -> None:
    """Each agent's URDF (after any heterogeneity scaling) and the parameters used."""
    folder.mkdir()
    params = []
    for i, robot in enumerate(scn.robots, start=1):
        (folder / f"agent_{i}.urdf").write_text(robot.urdf_text)
        params.append({"agent": i, "robot": robot.name, "source": str(robot.source),
                       "dof": robot.dof, "joints": robot.joint_names, "locked": robot.locked,
                       **robot.parameters})
    (folder / "parameters.json").write_text(json.dumps(_jsonable(params), indent=2) + "\n")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not np.isfinite(obj) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def load_learned_models(run_dir: str | Path, num_agents: int) -> list[learned.LearnedModel]:
    """``learned/agent_<i>.npz`` for i = 1..num_agents of a finished run."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirectoryError(f"run directory '{run_dir}' does not exist")
    folder = run_dir / "learned"
    files = sorted(folder.glob("agent_*.npz")) if folder.is_dir() else []
    if len(files) != num_agents:
        raise RunDirectoryError(f"'{run_dir}' holds {len(files)} learned models, this run has "
                                f"{num_agents} agents; reuse a run with the same agents")
    return [learned.load(folder / f"agent_{i}.npz") for i in range(1, num_agents + 1)]
