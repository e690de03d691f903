"""Watching a run in the browser: meshcat playback, live or as one self-contained HTML file.

Every selected agent is drawn at its own base offset along x (the row centred on the
origin), labelled, with the leader's
reference as a translucent "ghost" of the same arm at the same base, animated from the
recorded trajectory with meshcat's animation controls (play, pause, time slider, speed).

Scene layout (meshcat paths): ``/cdl/agent_<i>`` (the arm, its visuals under
``visuals/``), ``/cdl/ghost_<i>`` (the reference), ``/cdl/label_<i>``. Every root node
carries the agent's base offset; the animation moves the visual nodes below it.

The HTML export needs no server: the meshcat commands are recorded exactly as the meshcat
server would store them and packed with the viewer's JavaScript into one page. The live
server's output is drained by a thread, so it never blocks on a full pipe.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import subprocess
import sys
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from cdl_el.errors import CdlError, RunDirectoryError
from cdl_el.world.robots import example_robot_data_share

#: Spacing of the agents' bases along x [m] (at least; scaled by the arm's reach).
BASE_SPACING = 1.2
GHOST_COLOR = [0.55, 0.55, 0.6, 0.35]


@dataclass
class PlaybackArm:
    """One agent's models for drawing: the arm and its visual geometry."""

    agent: int
    name: str
    model: pin.Model
    visual_model: pin.GeometryModel


@dataclass
class Recording:
    """What playback needs from a run directory."""

    run_dir: Path
    t: np.ndarray
    q: np.ndarray
    q_leader: np.ndarray
    arms: list[PlaybackArm]
    spacing: float


def _package_dirs(run_dir: Path, source: str) -> list[str]:
    dirs = [str(run_dir / "robots"), str(Path(source).parent)]
    with contextlib.suppress(CdlError):
        dirs.append(str(example_robot_data_share()))
    return dirs


def _visual_geometry(agent: int, model: pin.Model, urdf_text: str,
                     package_dirs: list[str]) -> pin.GeometryModel:
    """The arm's visual geometry; missing meshes warn and leave the arm without visuals."""
    try:
        return pin.buildGeomFromUrdfString(model, urdf_text, pin.GeometryType.VISUAL,
                                           package_dirs=package_dirs)
    except Exception as exc:
        warnings.warn(f"agent {agent}: meshes unavailable ({str(exc).splitlines()[0]}); "
                      "drawing it without visuals", stacklevel=2)
        return pin.GeometryModel()


def load_recording(run_dir: str | Path, agents: list[int] | None = None) -> Recording:
    """Read trajectory.npz and robots/ of a run; raises RunDirectoryError with one line."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirectoryError(f"run directory '{run_dir}' does not exist")
    traj = run_dir / "trajectory.npz"
    if not traj.is_file():
        raise RunDirectoryError(f"'{run_dir}' has no trajectory.npz; is it a cdl-el run "
                                "directory?")
    params_file = run_dir / "robots" / "parameters.json"
    if not params_file.is_file():
        raise RunDirectoryError(f"'{run_dir}' has no robots/parameters.json; it was written by "
                                "an older cdl-el, rerun it to play it back")
    try:
        params = json.loads(params_file.read_text())
        with np.load(traj) as f:
            t, q, q_leader = f["t"], f["q"], f["q_leader"]
    except Exception as exc:
        raise RunDirectoryError(f"'{run_dir}' is unreadable: {exc}") from None
    N = q.shape[1]
    chosen = agents or list(range(1, N + 1))
    bad = [a for a in chosen if not 1 <= a <= N]
    if bad:
        raise RunDirectoryError(f"--agents {bad} not in this run (agents 1..{N})")
    arms = []
    for i in chosen:
        entry = params[i - 1]
        urdf = run_dir / "robots" / f"agent_{i}.urdf"
        if not urdf.is_file():
            raise RunDirectoryError(f"'{run_dir}' lacks robots/agent_{i}.urdf")
        text = urdf.read_text()
        try:
            model = pin.buildModelFromXML(text)
        except Exception as exc:
            raise RunDirectoryError(f"robots/agent_{i}.urdf of '{run_dir}' does not load: "
                                    f"{str(exc).splitlines()[0]}") from None
        geom = _visual_geometry(i, model, text, _package_dirs(run_dir, entry["source"]))
        arms.append(PlaybackArm(i, entry.get("robot", f"agent_{i}"), model, geom))
    reach = _reach(arms[0], q[0, chosen[0] - 1]) if arms else 1.0
    return Recording(run_dir, t, q, q_leader, arms, max(BASE_SPACING, 2.2 * reach))


def live_recording(robots, q0: np.ndarray) -> Recording:
    """A Recording without samples, for streaming a running simulation (``run --view``)."""
    arms = []
    for i, robot in enumerate(robots, start=1):
        model = pin.buildModelFromXML(robot.urdf_text)
        geom = _visual_geometry(i, model, robot.urdf_text, robot.package_dirs)
        arms.append(PlaybackArm(i, robot.name, model, geom))
    empty = np.zeros((0, *q0.shape))
    return Recording(Path("."), np.zeros(0), empty, np.zeros((0, q0.shape[1])), arms,
                     max(BASE_SPACING, 2.2 * _reach(arms[0], q0[0])))


def _reach(arm: PlaybackArm, q0: np.ndarray) -> float:
    data = arm.model.createData()
    pin.forwardKinematics(arm.model, data, pin.integrate(arm.model, pin.neutral(arm.model), q0))
    return float(max((np.linalg.norm(o.translation) for o in data.oMi), default=0.5))


def base_offset(rec: Recording, index: int) -> np.ndarray:
    """4x4 pose of the ``index``-th drawn agent's base (0-based order of rec.arms)."""
    T = np.eye(4)
    T[0, 3] = rec.spacing * (index - (len(rec.arms) - 1) / 2)  # the row is centred on 0
    return T


def configuration(model: pin.Model, theta: np.ndarray) -> np.ndarray:
    return pin.integrate(model, pin.neutral(model), np.asarray(theta, dtype=float))


def _label_png(text: str) -> bytes:
    from matplotlib.figure import Figure  # no pyplot: the global backend stays as it is

    fig = Figure(figsize=(2.0, 0.5), dpi=100)
    fig.text(0.5, 0.5, text, ha="center", va="center", fontsize=20, color="black")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", transparent=True)
    return buf.getvalue()


def _compact_meshes(root, viz, color) -> None:
    """Resend mesh visuals as binary triangle meshes (float32 vertices, uint32 faces).

    pinocchio's loader embeds COLLADA files as XML text, several MB per link, once per
    arm and per ghost; binary triangles are 3-4x smaller. Meshes with a non-unit scale keep
    pinocchio's form (it applies the scale in every transform).
    """
    import meshcat.geometry as mg

    try:
        import trimesh
    except ImportError:  # pragma: no cover - trimesh comes with yourdfpy
        return
    for obj in viz.visual_model.geometryObjects:
        path = getattr(obj, "meshPath", "")
        if not path or not Path(path).is_file() or not np.allclose(obj.meshScale, 1.0):
            continue
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception:
            continue
        if len(mesh.faces) == 0:
            continue
        rgba = color if color is not None else list(map(float, obj.meshColor))
        r, g, b = (int(255 * min(max(c, 0.0), 1.0)) for c in rgba[:3])
        material = mg.MeshLambertMaterial(color=(r << 16) + (g << 8) + b, opacity=rgba[3],
                                          transparent=rgba[3] < 1.0)
        root[viz.getViewerNodeName(obj, pin.GeometryType.VISUAL)].set_object(
            mg.TriangularMeshGeometry(np.asarray(mesh.vertices, dtype=np.float32),
                                      np.asarray(mesh.faces, dtype=np.uint32)), material)


class SceneBuilder:
    """Puts the arms, ghosts and labels of a recording into a meshcat visualizer."""

    def __init__(self, vis, rec: Recording) -> None:
        import meshcat.geometry as mg
        from pinocchio.visualize import MeshcatVisualizer

        self.vis, self.rec = vis, rec
        self.viz: list[tuple[int, object, object]] = []  # (column, arm viz, ghost viz)
        root = vis["cdl"]
        for k, arm in enumerate(rec.arms):
            pair = []
            for prefix, color in (("agent", None), ("ghost", GHOST_COLOR)):
                # No collision geometry: it would be embedded (hidden) a second time.
                viz = MeshcatVisualizer(arm.model, pin.GeometryModel(), arm.visual_model)
                viz.initViewer(viewer=root)
                viz.loadViewerModel(rootNodeName=f"{prefix}_{arm.agent}", visual_color=color)
                _compact_meshes(root, viz, color)
                root[f"{prefix}_{arm.agent}"].set_transform(base_offset(rec, k))
                pair.append(viz)
            self.viz.append((k, pair[0], pair[1]))
            png = mg.PngImage(_label_png(f"agent {arm.agent}"))
            label = mg.Mesh(mg.Box([0.6, 0.001, 0.15]),
                            mg.MeshBasicMaterial(map=mg.ImageTexture(png), transparent=True))
            T = base_offset(rec, k)
            T[2, 3] = -0.2
            root[f"label_{arm.agent}"].set_object(label)
            root[f"label_{arm.agent}"].set_transform(T)
        # Look at the row of arms from -y (the planar arms move in the x-z plane); the orbit
        # controls turn about the origin, where the row is centred.
        width = rec.spacing * len(rec.arms)
        vis["/Cameras/default/rotated/<object>"].set_property(
            "position", [0.0, 0.15 * width, 0.45 * width])

    def show(self, sample: int) -> None:
        """Pose every arm and ghost at record ``sample``."""
        self.show_state(self.rec.q[sample], self.rec.q_leader[sample])

    def show_state(self, q: np.ndarray, q_ref: np.ndarray) -> None:
        """Pose every arm at q (N, n) and its ghost at the reference q_ref (n,)."""
        for (_, arm_viz, ghost_viz), arm in zip(self.viz, self.rec.arms, strict=True):
            arm_viz.display(configuration(arm.model, q[arm.agent - 1]))
            ghost_viz.display(configuration(arm.model, q_ref))

    def animate(self, start: float, end: float, fps: float, rate: float | None = None) -> float:
        """Keyframes at ``fps`` over [start, end], played at ``rate`` frames per second
        (default ``fps``: real time); returns the clip's duration [s]."""
        from meshcat.animation import Animation

        t = self.rec.t
        lo = int(np.searchsorted(t, start - 1e-9))
        hi = int(np.searchsorted(t, end + 1e-9, side="right"))
        if hi - lo < 2:
            raise RunDirectoryError(f"the window [{start:g}, {end:g}] s holds fewer than two "
                                    f"records (the run spans {t[0]:g}..{t[-1]:g} s)")
        times = np.arange(t[lo], t[hi - 1] + 1e-9, 1.0 / fps)
        samples = np.unique(np.clip(np.searchsorted(t, times - 1e-9), lo, hi - 1))
        anim = Animation(default_framerate=fps if rate is None else rate)
        for frame, sample in enumerate(samples):
            with anim.at_frame(self.vis, frame) as f:
                self._record_frame(f, sample)
        self.vis.set_animation(anim, play=False, repetitions=1)
        self.samples = samples
        self.anim_fps = fps
        return (len(samples) - 1) / (fps if rate is None else rate)

    def _record_frame(self, frame, sample: int) -> None:
        """Keyframe the world pose of every moving visual of every arm and ghost."""
        root = frame["cdl"]
        for (_, arm_viz, ghost_viz), arm in zip(self.viz, self.rec.arms, strict=True):
            for viz, q in ((arm_viz, self.rec.q[sample, arm.agent - 1]),
                           (ghost_viz, self.rec.q_leader[sample])):
                pin.forwardKinematics(viz.model, viz.data, configuration(arm.model, q))
                pin.updateGeometryPlacements(viz.model, viz.data, viz.visual_model,
                                             viz.visual_data)
                for k, obj in enumerate(viz.visual_model.geometryObjects):
                    if obj.parentJoint == 0:
                        continue  # fixed to the base: no keyframes needed
                    node = root[viz.getViewerNodeName(obj, pin.GeometryType.VISUAL)]
                    node.set_transform(viz.visual_data.oMg[k].homogeneous)
                    if not np.allclose(obj.meshScale, 1.0):
                        node.set_property("scale", "vector3", list(map(float, obj.meshScale)))


# --- self-contained HTML without a server ---------------------------------------------------
class RecordingWindow:
    """A stand-in for meshcat's ZMQ window that keeps the scene as the server would."""

    def __init__(self) -> None:
        from meshcat.servers.tree import SceneTree

        self.tree = SceneTree()

    def send(self, command) -> None:
        import umsgpack
        from meshcat.servers.tree import find_node

        data = command.lower()
        path = [p for p in data["path"].split("/") if p]
        # Single-precision floats: keyframes dominate the file, and float32 (1e-7 relative,
        # what WebGL computes in anyway) is ample for poses.
        packed = umsgpack.packb(data, force_float_precision="single")
        node = find_node(self.tree, path)
        kind = data["type"]
        if kind == "set_object":
            node.object, node.properties = packed, []
        elif kind == "set_transform":
            node.transform = packed
        elif kind == "set_property":
            node.properties.append(packed)
        elif kind == "set_animation":
            node.animation = packed
        elif kind == "delete":
            raise NotImplementedError("delete is not recorded")

    def static_html(self) -> str:
        from meshcat.servers.tree import walk
        from meshcat.servers.zmqserver import VIEWER_ROOT, create_command

        commands = ""
        for node in walk(self.tree):
            for blob in ([node.object] if node.object is not None else []) + node.properties + \
                    [b for b in (node.transform, node.animation) if b is not None]:
                commands += create_command(blob)
        js = Path(VIEWER_ROOT, "main.min.js").read_text()
        return _HTML.format(mainminjs=js, commands=commands)


_HTML = """<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>cdl-el playback</title></head>
<body>
<div id="meshcat-pane"></div>
<script>
{mainminjs}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
{commands}
</script>
<style>body {{margin: 0;}} #meshcat-pane {{width: 100vw; height: 100vh; overflow: hidden;}}</style>
</body>
</html>
"""


def export_html(run_dir: str | Path, out: str | Path, agents: list[int] | None = None,
                start: float | None = None, end: float | None = None, fps: float = 20.0,
                speed: float = 1.0) -> dict:
    """Write the animation of a run as one self-contained HTML file; returns a summary."""
    import meshcat

    rec = load_recording(run_dir, agents)
    window = RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    scene = SceneBuilder(vis, rec)
    t0 = rec.t[0] if start is None else start
    t1 = rec.t[-1] if end is None else end
    duration = scene.animate(t0, t1, fps)
    scene.show(int(scene.samples[0]))
    html = window.static_html()
    if speed != 1.0:
        html = html.replace("</script>\n<style>",
                            f"viewer.animator.mixer.timeScale = {float(speed)!r};\n"
                            "</script>\n<style>", 1)
    out = Path(out)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(html)
    tmp.replace(out)
    return {"file": str(out), "frames": len(scene.samples), "duration": duration / speed,
            "agents": [a.agent for a in rec.arms], "bytes": out.stat().st_size}


# --- live server ---------------------------------------------------------------------------
class MeshcatServer:
    """A meshcat server in a subprocess whose output is drained (so it never blocks)."""

    def __init__(self, port: int | None = None) -> None:
        args = [sys.executable, "-u", "-m", "cdl_el.app.meshcat_server"]
        if port is not None:
            args += ["--port", str(port)]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     start_new_session=True, env=dict(os.environ))
        self.zmq_url = self.web_url = None
        lines = []
        while self.web_url is None:
            line = self.proc.stdout.readline().decode(errors="replace")
            if not line:
                self.proc.wait()
                detail = " ".join(x.strip() for x in lines[-2:]) or "no output"
                raise CdlError(f"the meshcat server did not start: {detail}")
            lines.append(line)
            if m := re.search(r"zmq_url=(\S+)", line):
                self.zmq_url = m.group(1)
            if m := re.search(r"web_url=(\S+)", line):
                self.web_url = m.group(1)
            if m := re.search(r"error: (.*)", line):
                self.proc.wait()
                raise CdlError(m.group(1).strip())
        self._drain = threading.Thread(target=self._drain_output, daemon=True)
        self._drain.start()

    def _drain_output(self) -> None:
        for _ in iter(self.proc.stdout.readline, b""):
            pass

    def visualizer(self):
        import meshcat

        return meshcat.Visualizer(zmq_url=self.zmq_url)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def serve(run_dir: str | Path, agents: list[int] | None = None, start: float | None = None,
          end: float | None = None, fps: float = 20.0, speed: float = 1.0,
          port: int | None = None, ready=None) -> None:
    """Start a server, print its URL, load the animation, and wait until interrupted."""
    rec = load_recording(run_dir, agents)
    server = MeshcatServer(port)
    try:
        vis = server.visualizer()
        scene = SceneBuilder(vis, rec)
        t0 = rec.t[0] if start is None else start
        t1 = rec.t[-1] if end is None else end
        # The live viewer's time scale cannot be set from Python: play the frames faster.
        duration = scene.animate(t0, t1, fps, rate=fps * speed)
        scene.show(int(scene.samples[0]))
        print(f"meshcat: {server.web_url}  ({len(scene.samples)} frames, {duration:.1f} s, "
              f"agents {[a.agent for a in rec.arms]}); Ctrl-C to stop", flush=True)
        if ready is not None:
            ready(server)
        server.proc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()

